"""The alert stream's messages: records in, JSON text out. Pure: no clock, socket or thread.

The schema is ``schema.json`` beside this module (JSON Schema 2020-12, :data:`MESSAGE_SCHEMA`)
and is described in ``docs/stream.md``. Every message is a JSON object with ``type`` and
``version`` (:data:`STREAM_VERSION`, bumped on any incompatible change). Times are the frame
clock of the records: ``t_ns`` integer nanoseconds and ``t_s`` the same in seconds; pressures
kPa gauge. A number that is not finite (NaN, inf) is sent as ``null``: strict JSON has neither.

Every configured chamber's state (ok, warning, fault, not assessed, silent) is tracked from
what the stream carries by :class:`ChamberStatusTracker` (the ``status`` kind and
``hello.status``, minor version :data:`STREAM_MINOR_VERSION`).

Samples are decimated by frame time (:class:`SampleDecimator`), never by wall time, so that a
replay streams the same samples as the live run it came from.
"""

from __future__ import annotations

import ipaddress
import json
import math
from collections.abc import Sequence
from importlib import resources
from typing import TYPE_CHECKING, Any

from airbrake_diag.errors import AirbrakeDiagError

if TYPE_CHECKING:  # the estimator pulls in filterpy and numba (~1.5 s): the client needs none
    from airbrake_diag.diagnostics.applications import Application
    from airbrake_diag.diagnostics.estimator import Estimate
    from airbrake_diag.diagnostics.faults import FaultEdge
    from airbrake_diag.records import ChamberEstimate

#: Version of the message schema, in every message (bumped on any incompatible change).
STREAM_VERSION = 1
#: Minor version, in ``hello`` (bumped when optional fields or kinds are added): 1 added the
#: baseline, the per-chamber status and the ``status`` kind.
STREAM_MINOR_VERSION = 1
#: The URL path of the stream on the server.
STREAM_PATH = "/stream"
#: The kinds of event message a client gets when it does not subscribe.
KINDS = ("fault", "application", "sample")
#: Kinds a client only gets when it subscribes to them (minor version 1: ``status``).
OPTIONAL_KINDS = ("status",)
#: Everything a ``subscribe`` may name.
SUBSCRIBABLE_KINDS = KINDS + OPTIONAL_KINDS
#: Default decimated sample rate per chamber [Hz of frame time] (the issue asks >= 20 Hz).
DEFAULT_SAMPLE_RATE_HZ = 25.0

#: The JSON Schema every server message validates against.
MESSAGE_SCHEMA: dict = json.loads(
    resources.files(__package__).joinpath("schema.json").read_text(encoding="utf-8"))

#: Nanoseconds per second: t_ns / 1e9 is the correctly rounded t_s (t_ns * 1e-9 is not).
_NS_PER_S = 1e9


class StreamError(AirbrakeDiagError):
    """The alert stream cannot be served or read: a bind failure, a refused or lost
    connection, a message from a server that does not speak this schema version."""


class ClientMessageError(ValueError):
    """A client sent a message the server refuses; ``code`` is the WebSocket close code."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


def is_loopback(host: str | None) -> bool:
    """Whether ``host`` is a loopback address (or ``localhost``); all-interfaces is not."""
    if not host:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def _num(x: float | None) -> float | None:
    """A finite float, or None (for NaN, inf and None)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _time(t_ns: int) -> tuple[int, float]:
    t_ns = int(t_ns)
    return t_ns, t_ns / _NS_PER_S


def fault_message(edge: FaultEdge) -> dict[str, Any]:
    """A :class:`FaultEdge` as a ``fault`` message."""
    t_ns, t_s = _time(edge.t_ns)
    return {"type": "fault", "version": STREAM_VERSION, "t_ns": t_ns, "t_s": t_s,
            "edge": "raised" if edge.raised else "cleared", "code": str(edge.code),
            "chamber_id": None if edge.chamber_id is None else str(edge.chamber_id),
            "severity": str(edge.severity), "spn": int(edge.spn), "fmi": int(edge.fmi),
            "description": str(edge.description), "detail": str(edge.detail)}


#: The evidence fields read from an application report (the diagnostics engine's
#: ``ApplicationReport``: an ``application`` plus the chamber's estimates after it).
EVIDENCE_FIELDS = ("stroke_mm", "stroke_sigma_mm", "stroke_limit_mm", "flow_scale",
                   "flow_sigma", "leak_psi_min", "leak_sigma_psi_min", "fit_stroke_mm",
                   "fit_rms_kpa", "leak_observed_psi_min")


def application_message(app: Application, report: Any = None) -> dict[str, Any]:
    """An :class:`Application` as an ``application`` message; times [s] of the frame clock.

    ``report``: an object with the :data:`EVIDENCE_FIELDS` as attributes (missing ones are
    null), or None: then ``evidence`` is null.
    """
    t_ns, t_s = _time(app.t_end_ns)
    evidence = None
    if report is not None:
        evidence = {name: _num(getattr(report, name, None)) for name in EVIDENCE_FIELDS}
        accepted = getattr(report, "fit_accepted", None)
        evidence["fit_accepted"] = None if accepted is None else bool(accepted)
    return {"type": "application", "version": STREAM_VERSION, "t_ns": t_ns, "t_s": t_s,
            "chamber_id": str(app.chamber_id), "t_start_s": app.t_start_ns / _NS_PER_S,
            "t_release_s": None if app.t_release_ns is None else app.t_release_ns / _NS_PER_S,
            "t_end_s": t_s, "peak_kpa": _num(app.peak_kpa),
            "peak_force_n": _num(app.peak_force_n),
            "apply_threshold_kpa": _num(app.apply_threshold_kpa),
            "apply_time_s": _num(app.apply_time_s), "release_time_s": _num(app.release_time_s),
            "apply_verdict": str(app.apply_verdict), "release_verdict": str(app.release_verdict),
            "rapid_apply": bool(app.rapid_apply), "rapid_release": bool(app.rapid_release),
            "complete": bool(app.complete), "fmvss_pass": app.fmvss_pass,
            "evidence": evidence}


def estimate_body(est: Estimate) -> dict[str, Any]:
    """The ``estimate`` object of a sample: an EKF update with its 1-sigma."""
    t_ns, t_s = _time(est.t_ns)
    return {"t_ns": t_ns, "t_s": t_s, "pressure_kpa": _num(est.pressure_kpa),
            "leak_psi_min": _num(est.leak_psi_min), "leak_sigma": _num(est.leak_sigma),
            "stroke_mm": _num(est.stroke_mm), "stroke_sigma": _num(est.stroke_sigma),
            "flow_scale": _num(est.flow_scale), "flow_sigma": _num(est.flow_sigma),
            "innovation_kpa": _num(est.innovation_kpa), "nis": _num(est.nis)}


def sample_message(ce: ChamberEstimate, est: Estimate | None = None) -> dict[str, Any]:
    """A :class:`ChamberEstimate` (and the chamber's latest :class:`Estimate`, if any) as a
    ``sample`` message."""
    t_ns, t_s = _time(ce.t_ns)
    return {"type": "sample", "version": STREAM_VERSION, "t_ns": t_ns, "t_s": t_s,
            "chamber_id": str(ce.chamber_id), "measured_kpa": _num(ce.measured_kpa),
            "predicted_kpa": _num(ce.predicted_kpa), "residual_kpa": _num(ce.residual_kpa),
            "pushrod_mm": _num(ce.pushrod_mm), "valve_phase": str(ce.valve_phase),
            "chamber_phase": int(ce.chamber_phase), "supply_kpa": _num(ce.supply_kpa),
            "resynced": bool(ce.resynced),
            "estimate": None if est is None else estimate_body(est)}


def hello_message(server: str, chambers: tuple[str, ...], sample_rate_hz: float,
                  kinds: frozenset[str], active_faults: list[dict],
                  baseline: dict | None = None, status: dict | None = None) -> dict[str, Any]:
    """The first message of a connection (and the answer to a ``subscribe``).

    ``baseline``: which baseline the diagnostics judge against (``Baseline.describe()`` or
    the ``uncommissioned`` note), None when the server does not know; ``status``: the body
    of the latest ``status`` message (:meth:`ChamberStatusTracker.body`), or None."""
    return {"type": "hello", "version": STREAM_VERSION, "minor_version": STREAM_MINOR_VERSION,
            "server": server, "chambers": list(chambers),
            "sample_rate_hz": float(sample_rate_hz),
            "kinds": [k for k in SUBSCRIBABLE_KINDS if k in kinds],
            "active_faults": list(active_faults), "baseline": baseline, "status": status}


#: Chamber states of the ``status`` message, as ``Diagnostics.estimates()`` names them.
CHAMBER_STATES = ("ok", "warning", "fault", "not_assessed", "silent")
#: Faults that mean the chamber's sensor is not heard (the chamber is "silent").
SILENCE_CODES = frozenset({"SENSOR_MISSING", "SENSOR_STALE"})


class ChamberStatusTracker:
    """Every configured chamber's state from what the stream carries. Pure.

    The same rule as ``Diagnostics.estimates()``: "silent" (never heard, or SENSOR_MISSING /
    SENSOR_STALE active), "fault" (a red fault active), "warning" (an amber one),
    "not_assessed" (heard, but no application gave accepted stroke/flow or leak evidence),
    "ok". ``chambers``: (id, J1939 source address or None) of every configured chamber;
    chambers first named by a record are added. Each ``on_*`` method returns whether what
    :meth:`body` says changed (a state, a chamber's active faults, heard or assessed, the
    unconfigured sources).
    """

    def __init__(self, chambers: Sequence[tuple[str, int | None]] = ()) -> None:
        self._order: list[str] = []
        self._sa: dict[str, int | None] = {}
        self._heard: set[str] = set()
        self._assessed: set[str] = set()
        self._faults: dict[str, dict[str, str]] = {}     # chamber -> code -> severity
        self._unconfigured: dict[str, str] = {}          # "0x31" -> text
        self.t_ns: int | None = None
        for cid, sa in chambers:
            self._add(str(cid), sa)

    def _add(self, cid: str, sa: int | None = None) -> None:
        if cid not in self._sa:
            self._order.append(cid)
            self._sa[cid] = sa
            self._faults[cid] = {}

    def _snapshot(self) -> tuple:
        return (self.states(), {cid: sorted(f) for cid, f in self._faults.items()},
                frozenset(self._heard), frozenset(self._assessed))

    def _changed(self, before: tuple, t_ns: int) -> bool:
        self.t_ns = int(t_ns)
        return before != self._snapshot()

    def state(self, cid: str) -> str:
        """The state of one chamber (see the class docstring)."""
        faults = self._faults.get(cid, {})
        if cid not in self._heard or SILENCE_CODES & faults.keys():
            return "silent"
        if "red" in faults.values():
            return "fault"
        if faults:
            return "warning"
        return "ok" if cid in self._assessed else "not_assessed"

    def states(self) -> dict[str, str]:
        return {cid: self.state(cid) for cid in self._order}

    def on_heard(self, chamber_id: str, t_ns: int) -> bool:
        """The chamber's first sample (its sensor is heard)."""
        before = self._snapshot()
        self._add(str(chamber_id))
        self._heard.add(str(chamber_id))
        return self._changed(before, t_ns)

    def on_fault(self, message: dict[str, Any]) -> bool:
        """A ``fault`` message (:func:`fault_message`); vehicle-wide faults change no chamber."""
        cid = message.get("chamber_id")
        if cid is None:
            return False
        before = self._snapshot()
        self._add(cid)
        if message["edge"] == "raised":
            self._faults[cid][message["code"]] = message["severity"]
        else:
            self._faults[cid].pop(message["code"], None)
        return self._changed(before, message["t_ns"])

    def on_application(self, message: dict[str, Any]) -> bool:
        """An ``application`` message: accepted stroke/flow or leak evidence assesses it."""
        before = self._snapshot()
        cid = message["chamber_id"]
        self._add(cid)
        ev = message.get("evidence") or {}
        if ev.get("fit_accepted") is True or ev.get("leak_observed_psi_min") is not None:
            self._assessed.add(cid)
        return self._changed(before, message["t_ns"])

    def on_unconfigured(self, source: str, text: str, t_ns: int) -> bool:
        """Our messages from a source address the vehicle config does not name."""
        if source in self._unconfigured:
            return False
        self._unconfigured[source] = str(text)
        self.t_ns = int(t_ns)
        return True

    def body(self) -> dict[str, Any]:
        """The ``status`` object: per chamber its state, active fault codes, whether it was
        heard and assessed, and its source address; the unconfigured sources heard."""
        chambers = {}
        for cid in self._order:
            sa = self._sa[cid]
            chambers[cid] = {"status": self.state(cid),
                             "active_faults": sorted(self._faults[cid]),
                             "heard": cid in self._heard, "assessed": cid in self._assessed,
                             "source_address": sa}
        return {"chambers": chambers,
                "unconfigured_sources": [{"source": k, "text": v}
                                         for k, v in self._unconfigured.items()]}

    def message(self) -> dict[str, Any]:
        """A ``status`` message at the latest change (frame clock)."""
        t_ns, t_s = _time(self.t_ns or 0)
        return {"type": "status", "version": STREAM_VERSION, "t_ns": t_ns, "t_s": t_s,
                **self.body()}


def dropped_message(count: int) -> dict[str, Any]:
    """Told to one client: ``count`` messages were skipped because it read too slowly."""
    return {"type": "dropped", "version": STREAM_VERSION, "count": int(count)}


def encode(message: dict[str, Any]) -> str:
    """Compact strict JSON (raises ValueError on a non-finite number)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False)


class SampleDecimator:
    """Decimate each chamber's samples to ``rate_hz`` by frame time.

    Frame time is cut into slots of ``1 / rate_hz``; the first sample of each chamber in a
    slot is due, the rest are not. A chamber sampled faster than ``rate_hz`` so gives exactly
    ``rate_hz`` samples per second of frame time (the spacing of two samples is under two
    slots). A time that goes back (a replay restarted, a clock jump) lands in another slot and
    is due, so the decimator follows it at once.
    """

    def __init__(self, rate_hz: float = DEFAULT_SAMPLE_RATE_HZ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"sample rate must be a finite number > 0 Hz, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        #: Slot length [ns], at least 1.
        self.period_ns = max(1, round(1e9 / rate_hz))
        self._slot: dict[str, int] = {}

    def due(self, chamber_id: str, t_ns: int) -> bool:
        """Whether the sample of ``chamber_id`` at frame time ``t_ns`` [ns] is to be sent."""
        slot = t_ns // self.period_ns
        if self._slot.get(chamber_id) == slot:
            return False
        self._slot[chamber_id] = slot
        return True

    def reset(self) -> None:
        """Forget every chamber: the next sample of each is due."""
        self._slot.clear()


#: Longest client message the server reads [bytes]; longer ones close the connection (1009).
MAX_CLIENT_MESSAGE_BYTES = 4096


def parse_client_message(message: str | bytes) -> frozenset[str]:
    """The kinds a ``subscribe`` message asks for, or :class:`ClientMessageError`.

    The one message a client may send: ``{"type": "subscribe", "kinds": [...]}`` with a
    non-empty subset of :data:`SUBSCRIBABLE_KINDS` (``version`` optional, and then 1).
    Binary frames are refused with close code 1003 (unsupported data); anything else with
    1008 (policy violation).
    """
    if isinstance(message, bytes | bytearray | memoryview):
        raise ClientMessageError(1003, "binary messages are not accepted")
    try:
        data = json.loads(message)
    except (ValueError, RecursionError):
        raise ClientMessageError(1008, "not JSON") from None
    if not isinstance(data, dict) or data.get("type") != "subscribe":
        raise ClientMessageError(1008, 'expected {"type": "subscribe", "kinds": [...]}')
    unknown = set(data) - {"type", "version", "kinds"}
    if unknown:
        raise ClientMessageError(1008, f"unknown keys {sorted(unknown)[:4]}")
    if "version" in data and data["version"] != STREAM_VERSION:
        raise ClientMessageError(1008, f"this server speaks version {STREAM_VERSION}")
    kinds = data.get("kinds")
    if (not isinstance(kinds, list) or not kinds
            or not all(isinstance(k, str) and k in SUBSCRIBABLE_KINDS for k in kinds)):
        raise ClientMessageError(1008, f"kinds must be a non-empty list of "
                                       f"{list(SUBSCRIBABLE_KINDS)}")
    return frozenset(kinds)


def subscribe_message(kinds: list[str] | tuple[str, ...]) -> str:
    """The text of a ``subscribe`` message (what a client sends)."""
    return encode({"type": "subscribe", "version": STREAM_VERSION, "kinds": list(kinds)})
