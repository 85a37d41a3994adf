"""A commissioned baseline: this truck's own healthy values of what the thesis leaves open.

Table I describes the TAMU bench. A truck's delivery hose is longer or shorter (the thesis
lumps hose and chamber into V_o1, (4.55)), its valve and ports pass more or less air (the flow
area of (4.51)/(4.66)), its return spring differs (F_kbi, (4.58)), and a long line adds a
transport delay. Commissioning (:mod:`airbrake_diag.diagnostics.commissioning`) learns those per
chamber from applications on a known-good brake with a stated push-rod stroke; the diagnostics
then judge flow, leak and stroke *against this baseline*: a restriction is a loss of flow since
commissioning, and the stroke is estimated with the commissioned dead volume and preload.

A baseline is data: frozen dataclasses with a versioned JSON form (:meth:`Baseline.to_dict`,
:meth:`Baseline.from_dict`). Reading and writing the file is the shell's
(:mod:`airbrake_diag.io.baseline_file`). Pure: no clock (the creation time is an argument).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from airbrake_diag.errors import CommissioningError
from airbrake_diag.model.params import ModelParams

#: The baseline file format; :meth:`Baseline.from_dict` refuses other versions.
FORMAT = "airbrake-diag baseline"
FORMAT_VERSION = 1
#: ``[vehicle] baseline = "table1"``: Table I holds this vehicle's own values (the TAMU bench).
TABLE1 = "table1"


@dataclass(frozen=True)
class ChamberBaseline:
    """Commissioned values of one chamber, each with its 1-sigma.

    v_o1_m3 : dead volume of hose and chamber before push-out [m^3], (4.55).
    flow_scale : flow area of valve, line and ports relative to Table I's (with its line
        flow-area factor) [-], (4.51)/(4.66).
    f_kbi_n : return-spring preload [N], (4.58); the push-out pressure is F_kbi / A_b.
    delay_s : transport delay between the treadle inputs and the chamber [s].
    stroke_mm : the push-rod stroke at shoe contact it was commissioned with [mm];
        ``stroke_source``: "stated" (measured by the technician) or "nominal" (accepted).
    rms_kpa : RMS residual of the joint fit [kPa]; noise_kpa : the sensor noise measured in
        the same logs [kPa] (the residual's yardstick).
    applications : how many applications the fit used.
    """

    chamber_id: str
    v_o1_m3: float
    v_o1_sigma_m3: float
    flow_scale: float
    flow_sigma: float
    f_kbi_n: float
    f_kbi_sigma_n: float
    delay_s: float
    delay_sigma_s: float
    stroke_mm: float
    stroke_source: str
    rms_kpa: float
    noise_kpa: float
    applications: int
    pushout_kpa: float = float("nan")
    rms_per_application_kpa: tuple[float, ...] = ()

    def apply_to(self, params: ModelParams) -> ModelParams:
        """``params`` (Table I with the chamber type's area) with this chamber's dead volume
        V_o1, preload F_kbi and the flow scale folded into the line flow-area factor, so that
        a flow scale of 1.0 means "as commissioned"."""
        p = params.replace_section("chamber", v_o1_m3=self.v_o1_m3, f_kbi_n=self.f_kbi_n)
        return p.replace_section(
            "flow", line_area_factor=params.flow.line_area_factor * self.flow_scale)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["rms_per_application_kpa"] = list(self.rms_per_application_kpa)
        return d


@dataclass(frozen=True)
class Baseline:
    """A vehicle's commissioned baseline: per chamber :class:`ChamberBaseline`.

    created_at : ISO 8601 UTC time it was made (given by the shell); sources : the logs it
    came from (name, sha256, applications used); software_version : of the tool that made
    it; vehicle_name : the vehicle config's name; origin : where it was loaded from (a path,
    "online commissioning", ...; not stored).
    """

    vehicle_name: str
    created_at: str
    software_version: str
    chambers: dict[str, ChamberBaseline]
    sources: tuple[dict, ...] = ()
    origin: str = field(default="", compare=False)

    def for_chamber(self, chamber_id: str) -> ChamberBaseline | None:
        return self.chambers.get(chamber_id)

    def describe(self) -> dict:
        """The ``baseline`` field of summaries, reports and the stream: which baseline is in
        use and when it was made."""
        return {"status": "commissioned", "origin": self.origin,
                "created_at": self.created_at, "vehicle": self.vehicle_name,
                "software_version": self.software_version,
                "chambers": sorted(self.chambers),
                "format_version": FORMAT_VERSION}

    def to_dict(self) -> dict:
        return {"format": FORMAT, "format_version": FORMAT_VERSION,
                "vehicle": self.vehicle_name, "created_at": self.created_at,
                "software_version": self.software_version,
                "sources": [dict(s) for s in self.sources],
                "chambers": {cid: c.as_dict() for cid, c in sorted(self.chambers.items())}}

    @classmethod
    def from_dict(cls, data: object, origin: str = "") -> Baseline:
        """Check and build a baseline from its JSON form; a clear error on anything else."""
        where = origin or "baseline"
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CommissioningError(f"{where}: not an airbrake-diag baseline file")
        if data.get("format_version") != FORMAT_VERSION:
            raise CommissioningError(
                f"{where}: baseline format version {data.get('format_version')!r}, this "
                f"version reads {FORMAT_VERSION}: commission again")
        chambers = data.get("chambers")
        if not isinstance(chambers, dict) or not chambers:
            raise CommissioningError(f"{where}: the baseline has no chambers")
        names = {f.name: f for f in dataclasses.fields(ChamberBaseline)}
        out: dict[str, ChamberBaseline] = {}
        for cid, c in chambers.items():
            if not isinstance(c, dict):
                raise CommissioningError(f"{where}: chambers.{cid} is not a table")
            unknown = set(c) - set(names)
            missing = {n for n, f in names.items()
                       if f.default is dataclasses.MISSING and n not in c}
            if unknown or missing:
                raise CommissioningError(
                    f"{where}: chambers.{cid}: unknown keys {sorted(unknown)}, "
                    f"missing keys {sorted(missing)}")
            values = dict(c)
            values["rms_per_application_kpa"] = tuple(values.get("rms_per_application_kpa", ()))
            for key, value in values.items():
                if key in ("chamber_id", "stroke_source"):
                    if not isinstance(value, str):
                        raise CommissioningError(f"{where}: chambers.{cid}.{key} must be text")
                elif key == "applications":
                    if not isinstance(value, int) or value < 1:
                        raise CommissioningError(
                            f"{where}: chambers.{cid}.applications must be an integer >= 1")
                elif key == "rms_per_application_kpa":
                    if not all(_finite(v) for v in value):
                        raise CommissioningError(
                            f"{where}: chambers.{cid}.{key} must be finite numbers")
                elif key != "pushout_kpa" and not _finite(value):
                    raise CommissioningError(
                        f"{where}: chambers.{cid}.{key} must be a finite number")
            if values["chamber_id"] != cid:
                raise CommissioningError(f"{where}: chambers.{cid}.chamber_id is "
                                         f"{values['chamber_id']!r}")
            for key in ("v_o1_m3", "flow_scale", "f_kbi_n", "stroke_mm"):
                if values[key] <= 0.0:
                    raise CommissioningError(f"{where}: chambers.{cid}.{key} must be > 0")
            if values["delay_s"] < 0.0:
                raise CommissioningError(f"{where}: chambers.{cid}.delay_s must be >= 0")
            out[cid] = ChamberBaseline(**values)
        sources = data.get("sources", [])
        if not isinstance(sources, list) or not all(isinstance(s, dict) for s in sources):
            raise CommissioningError(f"{where}: sources must be a list of tables")
        return cls(vehicle_name=str(data.get("vehicle", "")),
                   created_at=str(data.get("created_at", "")),
                   software_version=str(data.get("software_version", "")),
                   chambers=out, sources=tuple(sources), origin=origin)


def table1_baseline(vehicle) -> Baseline:
    """Table I as a vehicle's baseline: V_o1, F_kbi and the line flow-area factor as the
    model config holds them, no delay, the stroke Table I's x_bmax."""
    chambers = {}
    for c in vehicle.chambers:
        ch = vehicle.model_for(c).chamber
        chambers[c.id] = ChamberBaseline(
            chamber_id=c.id, v_o1_m3=ch.v_o1_m3, v_o1_sigma_m3=0.0, flow_scale=1.0,
            flow_sigma=0.0, f_kbi_n=ch.f_kbi_n, f_kbi_sigma_n=0.0, delay_s=0.0,
            delay_sigma_s=0.0, stroke_mm=ch.x_bmax_m * 1e3, stroke_source="Table I",
            rms_kpa=float("nan"), noise_kpa=float("nan"), applications=0,
            pushout_kpa=ch.f_kbi_n / ch.a_b_m2 * 1e-3)
    return Baseline(vehicle_name=vehicle.name, created_at="2003 (Table I of the thesis)",
                    software_version="", chambers=chambers,
                    origin="Table I (the vehicle config says the TAMU bench's values are "
                           "this vehicle's)")


def baseline_of(vehicle) -> Baseline | None:
    """The baseline a vehicle config judges against: the one loaded with it, or Table I when
    it says ``baseline = "table1"``; None when uncommissioned."""
    if vehicle.baseline is not None:
        return vehicle.baseline
    if getattr(vehicle, "baseline_path", None) == TABLE1:
        return table1_baseline(vehicle)
    return None


def uncommissioned() -> dict:
    """The ``baseline`` field when the diagnostics run on Table I alone."""
    return {"status": "uncommissioned",
            "note": "no baseline: judged against Table I (the TAMU bench); differences of "
                    "hose volume, valve flow or return spring read as baseline differences, "
                    "not faults. Commission the truck (airbrake-diag commission) to diagnose "
                    "against its own healthy values."}


def _finite(value: object) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))
