"""MCAP topics of the diagnostics stage (EKF estimates, applications, fault edges, DM1).

Written through :class:`~airbrake_diag.io.mcap_log.McapLog`'s public topic API
(``add_topic`` with a JSON Schema, ``write_raw``), so Foxglove plots every numeric field and
fault edges also appear in ``/log``. Topic table: ``docs/mcap-topics.md``.
"""

from __future__ import annotations

from collections.abc import Iterable

from airbrake_diag.diagnostics.engine import ApplicationReport
from airbrake_diag.diagnostics.estimator import Estimate
from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.io.mcap_log import (
    LOG_ERROR,
    LOG_INFO,
    LOG_WARNING,
    TOPIC_LOG,
    McapLog,
    json_object,
    json_value,
)

TOPIC_APPLICATIONS = "/diag/applications"
TOPIC_FAULTS = "/diag/faults"
TOPIC_ACTIVE = "/diag/active"


def ekf_topic(chamber_id: str) -> str:
    """Per-chamber EKF updates."""
    return f"/diag/{chamber_id}/ekf"


def _num(description: str) -> dict:
    return {"type": "number", "description": description}


def _nnum(description: str) -> dict:
    return {"type": ["number", "null"], "description": description}


def _obj(title: str, description: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": props,
            "required": list(props)}


SCHEMAS: dict[str, dict] = {
    "airbrake_diag.EkfEstimate": _obj(
        "airbrake_diag.EkfEstimate", "One EKF update of a chamber (estimates with 1-sigma)", {
            "t_ns": {"type": "integer", "description": "frame time [ns]"},
            "chamber_id": {"type": "string", "description": "chamber id"},
            "pressure_kpa": _num("filtered chamber pressure [kPa gauge]"),
            "innovation_kpa": _num("measured minus predicted before the update [kPa]"),
            "innovation_var_kpa2": _num("innovation variance S [kPa^2]"),
            "nis": _num("normalised innovation squared y^2/S [-]"),
            "leak_psi_min": _num("leak as applied leakage at 90 psig [psi/min]"),
            "leak_sigma_psi_min": _num("1-sigma of the leak [psi/min]"),
            "stroke_mm": _num("push-rod stroke at shoe contact [mm]"),
            "stroke_sigma_mm": _num("1-sigma of the stroke [mm]"),
            "flow_scale": _num("flow-area scale of valve and line [-]"),
            "flow_sigma": _num("1-sigma of the flow scale [-]"),
        }),
    "airbrake_diag.Application": _obj(
        "airbrake_diag.Application", "One brake application with FMVSS 121 timing and the "
        "chamber's evidence and estimates after it", {
            "t_ns": {"type": "integer", "description": "end of the application [ns]"},
            "chamber": {"type": "string", "description": "chamber id"},
            "start_t_ns": {"type": "integer", "description": "first control movement [ns]"},
            "end_t_ns": {"type": "integer", "description": "end [ns]"},
            "peak_kpa": _num("peak chamber pressure [kPa gauge]"),
            "peak_psig": _num("peak chamber pressure [psig]"),
            "apply_time_s": _nnum("first movement to 60 psi (or 70 % of peak) [s]"),
            "apply_verdict": {"type": "string", "enum": ["pass", "fail", "n/a"],
                              "description": "FMVSS 121 S5.3.3 (0.45 s)"},
            "release_time_s": _nnum("release movement to 5 psi [s]"),
            "release_verdict": {"type": "string", "enum": ["pass", "fail", "n/a"],
                                "description": "FMVSS 121 S5.3.4 (0.55 s)"},
            "complete": {"type": "boolean", "description": "released to 5 psi before the end"},
            "stroke_mm": _num("stroke estimate after it [mm]"),
            "stroke_sigma_mm": _num("its 1-sigma [mm]"),
            "stroke_limit_mm": _num("the chamber's readjustment limit [mm]"),
            "flow_scale": _num("flow-area scale estimate [-]"),
            "flow_sigma": _num("its 1-sigma [-]"),
            "leak_psi_min": _num("leak estimate at 90 psig [psi/min]"),
            "leak_sigma_psi_min": _num("its 1-sigma [psi/min]"),
            "fit_stroke_mm": _nnum("this application's transient fit [mm] (null: none)"),
            "fit_flow_scale": _nnum("this application's transient fit [-]"),
            "fit_rms_kpa": _nnum("RMS residual of the fit [kPa]"),
            "leak_observed_psi_min": _nnum("this hold's applied leakage [psi/min at 90 psig]"),
            "leak_observed_sigma": _nnum("its 1-sigma [psi/min]"),
            "hold_s": _nnum("length of the steady hold used [s]"),
        }),
    "airbrake_diag.FaultEdge": _obj(
        "airbrake_diag.FaultEdge", "A fault raised or cleared", {
            "t_ns": {"type": "integer", "description": "frame time of the edge [ns]"},
            "code": {"type": "string", "description": "fault code (configs/faults.toml)"},
            "chamber": {"type": ["string", "null"], "description": "chamber id or null"},
            "edge": {"type": "string", "enum": ["raised", "cleared"], "description": "edge"},
            "severity": {"type": "string", "enum": ["amber", "red"], "description": "lamp"},
            "spn": {"type": "integer", "description": "DM1 SPN"},
            "fmi": {"type": "integer", "description": "DM1 FMI"},
            "description": {"type": "string", "description": "what the fault means"},
            "detail": {"type": "string", "description": "the evidence at the edge"},
        }),
    "airbrake_diag.ActiveFaults": _obj(
        "airbrake_diag.ActiveFaults", "Active faults as broadcast in DM1 (1 Hz and on change)", {
            "t_ns": {"type": "integer", "description": "frame time [ns]"},
            "amber": {"type": "boolean", "description": "amber warning lamp"},
            "red": {"type": "boolean", "description": "red stop lamp"},
            "faults": {"type": "array", "description": "active DTCs", "items": {
                "type": "object", "properties": {
                    "code": {"type": "string"}, "chamber": {"type": ["string", "null"]},
                    "spn": {"type": "integer"}, "fmi": {"type": "integer"},
                    "occurrences": {"type": "integer"}}}},
        }),
}


def estimate_pairs(e: Estimate) -> tuple:
    return (("t_ns", e.t_ns), ("chamber_id", e.chamber_id), ("pressure_kpa", e.pressure_kpa),
            ("innovation_kpa", e.innovation_kpa),
            ("innovation_var_kpa2", e.innovation_var_kpa2), ("nis", e.nis),
            ("leak_psi_min", e.leak_psi_min), ("leak_sigma_psi_min", e.leak_sigma),
            ("stroke_mm", e.stroke_mm), ("stroke_sigma_mm", e.stroke_sigma),
            ("flow_scale", e.flow_scale), ("flow_sigma", e.flow_sigma))


def application_dict(r: ApplicationReport) -> dict:
    d = r.as_dict()
    out = {"t_ns": r.t_ns}
    for key in SCHEMAS["airbrake_diag.Application"]["properties"]:
        if key != "t_ns":
            out[key] = d[key]
    return out


def edge_dict(e: FaultEdge) -> dict:
    return {"t_ns": e.t_ns, "code": e.code, "chamber": e.chamber_id,
            "edge": "raised" if e.raised else "cleared", "severity": e.severity,
            "spn": e.spn, "fmi": e.fmi, "description": e.description, "detail": e.detail}


def edge_text(e: FaultEdge) -> str:
    """One readable line: ``RAISED PUSHROD_OUT_OF_ADJUSTMENT front_left (red): detail``."""
    where = f" {e.chamber_id}" if e.chamber_id else ""
    return (f"{'RAISED' if e.raised else 'CLEARED'} {e.code}{where} ({e.severity}, "
            f"SPN {e.spn} FMI {e.fmi}): {e.detail}")


def edge_log_json(e: FaultEdge) -> bytes:
    """The ``/log`` (foxglove.Log) message of a fault edge: ERROR raised red, WARNING raised
    amber, INFO cleared (the MCAP log and the Foxglove live view write the same bytes)."""
    sec, nsec = divmod(e.t_ns, 1_000_000_000)
    level = LOG_INFO if not e.raised else LOG_ERROR if e.severity == "red" else LOG_WARNING
    return json_value({"timestamp": {"sec": sec, "nsec": nsec}, "level": level,
                       "message": edge_text(e), "name": e.chamber_id or "vehicle",
                       "file": "", "line": 0}).encode()


class DiagLogWriter:
    """Writes diagnostics records to an open :class:`McapLog`."""

    def __init__(self, log: McapLog, chamber_ids: Iterable[str]) -> None:
        self.log = log
        self._ekf = {cid: log.add_topic(ekf_topic(cid), "airbrake_diag.EkfEstimate",
                                        SCHEMAS["airbrake_diag.EkfEstimate"])
                     for cid in chamber_ids}
        self._apps = log.add_topic(TOPIC_APPLICATIONS, "airbrake_diag.Application",
                                   SCHEMAS["airbrake_diag.Application"])
        self._faults = log.add_topic(TOPIC_FAULTS, "airbrake_diag.FaultEdge",
                                     SCHEMAS["airbrake_diag.FaultEdge"])
        self._active = log.add_topic(TOPIC_ACTIVE, "airbrake_diag.ActiveFaults",
                                     SCHEMAS["airbrake_diag.ActiveFaults"])
        self._log = log.topics[TOPIC_LOG]

    def write(self, records: Iterable) -> None:
        log = self.log
        for r in records:
            kind = type(r)
            if kind is Estimate:
                cid = self._ekf.get(r.chamber_id)
                if cid is not None:
                    log.write_raw(cid, r.t_ns, json_object(estimate_pairs(r)))
            elif kind is ApplicationReport:
                log.write_json(self._apps, r.t_ns, application_dict(r))
            elif kind is FaultEdge:
                log.write_json(self._faults, r.t_ns, edge_dict(r))
                log.write_raw(self._log, r.t_ns, edge_log_json(r))
            else:
                log.write_records([r])

    def write_active(self, t_ns: int, active: list, amber: bool, red: bool) -> None:
        """The active-fault list (what DM1 broadcasts) at ``t_ns``."""
        self.log.write_json(self._active, t_ns, {
            "t_ns": t_ns, "amber": amber, "red": red,
            "faults": [{"code": a.code, "chamber": a.chamber_id, "spn": a.spn, "fmi": a.fmi,
                        "occurrences": a.occurrences} for a in active]})
