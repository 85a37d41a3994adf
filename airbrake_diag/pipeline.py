"""The lockstep pipeline: raw frames in, decoded samples, model estimates and health out.

One :meth:`Pipeline.step` serves the live daemon and replay alike. It never reads a clock:
time arrives with the frame (``RawFrame.t_ns``) or with :meth:`Pipeline.tick`, so the same
frames give the same records, byte for byte.

Lockstep, per chamber: the model (one :class:`BrakeModel` per configured chamber) is advanced
to each frame's timestamp in fixed dt steps with the latest inputs held (zero-order hold). A
treadle or supply frame first advances every model to its timestamp with the old inputs, then
sets the new ones. A chamber frame advances its model and yields the residual measured minus
predicted. Rules for imperfect input:

* stale inputs (no treadle or supply frame for ``timeout_periods`` nominal periods): the
  models stop integrating; when inputs return, each model is resynchronised to its next
  chamber measurement (flagged ``resynced``) instead of integrating across the gap;
* a frame older than the last one from the same source is out of order: counted, logged
  raw, not fed to the model; the same counter and data again is a duplicate, likewise;
* a jump backwards of the frame clock by more than ``BACKWARD_JUMP_S`` (a replayed log
  restarted, a clock step) resets the lockstep state and resynchronises every model;
* counter jumps count lost frames; values outside the configured plausible range are counted
  as out of range and not used; J1939 not-available values are counted and not used;
* error frames and bus-off are counted and reported;
* frames of our PGNs from a source address that is not configured (or of the contract the
  vehicle does not use) are counted per (source address, message): an ``unknown_source``
  event per frame, an ``unconfigured_source`` event once per source, and
  :meth:`Pipeline.unconfigured_sources` for the summary.

The whole vehicle (a config with relay valves, ``VehicleConfig.whole_vehicle``) is
integrated as ONE :class:`VehicleModel` instead of a bench model per chamber: the treadle
valve once, each relay valve with its control line and reservoir, every chamber on its own
valve's delivery. Its inputs are interpolated linearly
between input samples (first-order hold, ``VehicleModel.advance_ramp_to``): sampled at
100 Hz and held they lag every ramp by half a period (measured on the 6x4 tractor at 100 Hz:
2.5-7.4 kPa RMS held against 0.2-0.6 kPa interpolated on apply, apply-exhaust, partial and
periodic applications; a snap, a step of the pedal inside one period, is 2 kPa interpolated
against 5 held when the step falls mid-period). A chamber frame after the last input sample
holds the inputs from it. Each :class:`ChamberEstimate` of a chamber whose valve feeds
several outputs carries its ``feed``: the valve's delivery-junction pressure, supply and
phase at 2 ms since the chamber's previous frame, which the per-wheel diagnosis fits the
chamber's own parameters to (``vehicle_kernel.simulate_feed``).

Both contracts (docs/can-contract.md) give the same records. A packed frame carries several
samples (treadle and supply; up to four chamber pressures), each handled by the rules above
for its own source, in slot order, as if it had come in its own frame at the same time; a
not-available field is a ``not_available`` event of that source only. Under the packed
contract every source is stale after ``timeout_periods`` periods of ``packed_rate_hz``.

Speed: :meth:`Pipeline.step` takes a steady-state shortcut for the common frame (one of our
messages from a configured, fresh source, in order, the next counter, a plausible value, no
timeout due, the model running) with the decoding inlined (:class:`FastLayout`); every other
frame goes through :meth:`Pipeline.step_reference`, the plain composition of the rules above.
The two give the same records for any frames (``tests/test_pipeline_fastpath.py`` holds them
to it on every replay log and on adversarial input). Packed frames have no shortcut: at
100 Hz they are a tenth of the bench contract's frames per chamber, and they go through
:meth:`Pipeline.step_reference`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from airbrake_diag.canbus.codec import DecodeProblem, FastLayout, FrameCodec, contract_of
from airbrake_diag.model import BrakeModel
from airbrake_diag.model.vehicle_model import ChamberOverride, VehicleModel
from airbrake_diag.records import (
    ChamberEstimate,
    HealthEvent,
    HealthSnapshot,
    PressureSample,
    RawFrame,
    TreadleSample,
)
from airbrake_diag.vehicle import VehicleConfig

#: A frame clock jump backwards larger than this [s] restarts the lockstep state.
BACKWARD_JUMP_S = 1.0
#: Health snapshots are emitted every this much frame time [ns].
SNAPSHOT_PERIOD_NS = 1_000_000_000
#: Default rate of the packed contract's frames [Hz] (``[timing] packed_rate_hz``).
PACKED_RATE_HZ = 100.0
#: CAN error class bit for bus-off in SocketCAN error frames (linux/can/error.h CAN_ERR_BUSOFF).
CAN_ERR_BUSOFF = 0x40

#: Health event kinds the pipeline emits (the daemon adds its own: daemon.DAEMON_EVENT_KINDS).
PIPELINE_EVENT_KINDS = {
    "stale": "a source sent no frame for timeout_periods nominal periods",
    "fresh": "a stale source sends again",
    "resync": "a model was reset to the measurement (after stale inputs or a clock jump)",
    "out_of_order": "a frame older than the last one of its source (not used)",
    "duplicate": "the same counter and data again (not used)",
    "lost": "a counter jump: frames missing",
    "out_of_range": "a decoded value outside its plausible range (not used)",
    "not_available": "a J1939 not-available or error value (not used)",
    "unknown_source": "one of our PGNs from an unconfigured source address",
    "unconfigured_source": "the first frame of one of our messages from a source address "
                           "the vehicle config does not name (once per source and message)",
    "short_frame": "fewer data bytes than the message needs",
    "decode_error": "the DBC could not decode the frame",
    "time_jump_back": "the frame clock went back more than BACKWARD_JUMP_S",
    "error_frame": "a CAN error frame",
    "bus_off": "the controller went bus-off",
}

COUNTERS = (
    "frames", "frames_other", "treadle", "chamber", "supply", "error_frames", "bus_off",
    "short_frame", "not_available", "unknown_source", "decode_error", "out_of_range",
    "out_of_order", "duplicate", "lost", "time_jump_back", "resync", "stale_skipped",
)


@dataclass
class _Source:
    """Book-keeping for one message source (treadle, supply or a chamber)."""

    name: str
    timeout_ns: int
    last_t_ns: int | None = None
    last_counter: int | None = None
    last_data: bytes = b""
    stale: bool = True
    window_count: int = 0
    rate_hz: float = 0.0


class _Chamber:
    __slots__ = ("config", "model", "needs_resync", "sum_sq", "n_res", "p_atm", "valve",
                 "shares", "feed_t", "outputs", "p_t", "p_c")

    def __init__(self, config, model: BrakeModel | None, p_atm: float) -> None:
        self.config = config
        self.model = model      # None: the vehicle's VehicleModel
        self.needs_resync = True
        self.sum_sq = 0.0
        self.n_res = 0
        self.p_atm = p_atm
        self.valve = 0          # whole vehicle: its valve's column in the feed records
        self.shares = False     # whole vehicle: its valve feeds several outputs
        self.feed_t = -math.inf  # whole vehicle: time [s] of the feed already handed on
        self.outputs = None     # whole vehicle: its valve's output volumes (FeedContext)
        self.p_t = self.p_c = 0.0  # whole vehicle: push-out, contact pressure [Pa] (4.55)


#: Feed records are kept for this long [s] (a chamber silent for longer resyncs anyway).
FEED_KEEP_S = 1.0
#: Spacing [s] of the feed records of the whole vehicle (``ChamberEstimate.feed``).
FEED_RECORD_S = 2e-3


_VEHICLE_BASELINE = object()


@dataclass(frozen=True)
class FeedSlice:
    """A chamber's feed between two of its frames: the whole vehicle's feed records
    (``VehicleModel.advance_ramp_to``) covering (``t_from_s``, ``t_to_s``], its valve's
    column and its valve's outputs' volume rows. :func:`feed_arrays` turns slices into the
    arrays the per-wheel fit takes."""

    records: tuple
    t_from_s: float
    t_to_s: float
    valve: int
    outputs: np.ndarray


def feed_arrays(slices: list) -> tuple:
    """The feed of consecutive :class:`FeedSlice` s of one chamber as arrays: (t [s], valve
    supply [Pa abs], exhausting 0/1, inlet lift [m], exhaust lift [m], pilot pressure
    [Pa abs], the valve outputs' pressures [Pa abs] (n, n_out), the supply input [Pa abs]),
    as ``transient_fit.FeedTransientModel`` takes them.

    A feed denser than :data:`FEED_RECORD_S` (the model records it at every chamber frame
    too, 1 ms apart at 1 kHz) is thinned to rows at least that far apart (and the last): the
    fit integrates one step per row, so at 1 kHz it would take twice the 100 Hz steps for
    the same window (the wheel's model still reproduces the lockstep to 0.5 kPa RMS,
    ``tests/test_vehicle_diagnosis.py``). A 100 Hz feed (rows 2 ms apart, plus one at each
    frame, where the inputs' slope changes) is kept whole: thinned, it reproduced the
    lockstep to 1.1 kPa RMS instead of 0.5."""
    if not slices:
        raise ValueError("no feed in these slices")
    v = slices[0].valve
    outs = slices[0].outputs
    if any(sl.valve != v for sl in slices):
        raise ValueError("feed slices of different valves")
    # the records the slices share, each once, in time order (consecutive spans of the model)
    unique: dict[int, object] = {}
    for sl in slices:
        for rec in sl.records:
            unique.setdefault(id(rec), rec)
    recs = sorted(unique.values(), key=lambda r: r.t_s[0])
    t = np.concatenate([r.t_s for r in recs])
    # the rows inside any slice's (t_from, t_to]: a +1/-1 mark at each slice's bounds
    a = np.searchsorted(t, [sl.t_from_s for sl in slices], side="right")
    b = np.searchsorted(t, [sl.t_to_s + 1e-12 for sl in slices], side="right")
    mark = np.zeros(len(t) + 1, dtype=np.int64)
    np.add.at(mark, a, 1)
    np.add.at(mark, b, -1)
    rows = np.cumsum(mark[:-1]) > 0
    if not rows.any():
        raise ValueError("no feed in these slices")
    cat = {name: np.concatenate([getattr(r, name) for r in recs])[rows]
           for name in ("supply_pa", "phase", "lift_in", "lift_ex", "ctrl_pa", "p_pa")}
    arrays = [t[rows], cat["supply_pa"][:, v],
              (cat["phase"][:, v] == 2.0).astype(np.float64), cat["lift_in"][:, v],
              cat["lift_ex"][:, v], cat["ctrl_pa"][:, v], cat["p_pa"][:, outs],
              cat["supply_pa"][:, 0]]
    keep = _spaced(arrays[0], FEED_RECORD_S * 0.999)   # the clock's round-off: 0.2 us
    if keep is None:
        return tuple(arrays)
    return tuple(col[keep] for col in arrays)


def _spaced(t: np.ndarray, spacing: float) -> np.ndarray | None:
    """Indices of the rows of ``t`` (increasing) at least ``spacing`` apart, greedily from
    the first, with the last row always kept; None (every row) when most rows are nearly
    that far apart already (median spacing above 3/4 of it)."""
    if len(t) < 3 or float(np.median(np.diff(t))) >= 0.75 * spacing:
        return None
    keep = [0]
    last = t[0]
    for i in range(1, len(t) - 1):
        if t[i] - last >= spacing:
            keep.append(i)
            last = t[i]
    keep.append(len(t) - 1)
    return np.asarray(keep)


def vehicle_diagnosis_model(vehicle: VehicleConfig, t0_s: float = 0.0,
                            supply_pa: float | None = None,
                            baseline=_VEHICLE_BASELINE) -> VehicleModel:
    """The whole vehicle's fault-free model as the diagnosis sees it: the topology with each
    commissioned chamber's dead volume, preload and hose flow scale (``baseline``'s, by
    default the vehicle's own; None: the type defaults)."""
    overrides = {}
    if baseline is _VEHICLE_BASELINE:
        baseline = vehicle.baseline
    if baseline is not None:
        for c in vehicle.chambers:
            b = baseline.for_chamber(c.id)
            if b is not None:
                overrides[c.id] = ChamberOverride(v_o1_m3=b.v_o1_m3, f_kbi_n=b.f_kbi_n,
                                                  flow_scale=b.flow_scale)
    return VehicleModel(vehicle.vehicle_topology(), t0_s=t0_s, supply_pa=supply_pa,
                        overrides=overrides)


#: Route cache entries kept per pipeline (a bus may carry any number of foreign identifiers).
MAX_ROUTES = 1024
_UNSEEN = object()
_TREADLE, _CHAMBER, _SUPPLY = 0, 1, 2
#: Valve phase labels by kernel phase (0 hold, 1 apply, 2 exhaust), as ValvePhase.label.
_PHASE_LABELS = ("hold", "apply", "exhaust")


class Pipeline:
    """Decode, lockstep model and health for one vehicle. Pure: time is in the data."""

    def __init__(self, vehicle: VehicleConfig, codec: FrameCodec | None = None) -> None:
        self.vehicle = vehicle
        self.codec = codec or FrameCodec(vehicle)
        timing = vehicle.timing
        if contract_of(vehicle) == "packed":
            rate_hz = float(getattr(timing, "packed_rate_hz", PACKED_RATE_HZ))
            t_out = int(round(timing.timeout_periods / rate_hz * 1e9))
        else:
            t_out = int(round(timing.timeout_s * 1e9))
        air1 = vehicle.inputs.supply == "air1"
        self._treadle = _Source("treadle", t_out)
        self._supply = _Source("supply", int(round(timing.air1_timeout_s * 1e9)) if air1
                               else t_out)
        self._chambers: dict[str, _Chamber] = {}
        self._chamber_src: dict[str, _Source] = {}
        #: the whole vehicle's one model (None: a bench model per chamber)
        self._vm: VehicleModel | None = None
        self._feed: list = []   # FeedRecords of the last FEED_KEEP_S
        self._charged = False
        if vehicle.whole_vehicle:
            self._vm = vehicle_diagnosis_model(vehicle)
        for c in vehicle.chambers:
            params = vehicle.diagnosis_model_for(c)   # the baseline's, if commissioned
            ch = _Chamber(c, None if self._vm is not None else BrakeModel(params),
                          params.flow.p_atm_pa)
            if self._vm is not None:
                ch.valve = self._vm.valve_index(c.id)
                ch.shares = self._vm.shares_valve(c.id)
                ch.outputs = self._vm.feed_context(c.id).outputs
                cp = self._vm.chamber_params_of(c.id)
                ch.p_t = ch.p_atm + cp.f_kbi_n / cp.a_b_m2
                ch.p_c = ch.p_t + cp.k_b_n_per_m * cp.x_bmax_m / cp.a_b_m2
            self._chambers[c.id] = ch
            self._chamber_src[c.id] = _Source(c.id, t_out)
        self._sources = [self._treadle, self._supply, *self._chamber_src.values()]
        self._chamber_list = list(self._chambers.values())
        self.counters = dict.fromkeys(COUNTERS, 0)
        self._lo_kpa, self._hi_kpa = timing.out_of_range_kpa
        self._max_force = timing.max_pedal_force_n
        self._max_plunger = timing.max_plunger_mm
        self._p_atm = vehicle.model.flow.p_atm_pa
        self._force_n = 0.0
        self._plunger_m = 0.0
        self._supply_pa: float | None = None
        self._t_last_ns: int | None = None
        self._t_model_ns: int | None = None
        self._next_snapshot_ns: int | None = None
        self._window_start_ns: int | None = None
        # steady-state shortcut of step(): the routes of the arbitration ids seen so far, and
        # a time at or before which no source can time out (<= the true earliest deadline)
        self._routes: dict[int, tuple | None] = {}
        self._deadline_ns: float = -math.inf
        # (source address, message) -> [frames, first t_ns] of our PGNs from unknown senders
        self._unconfigured: dict[tuple[int, str], list[int]] = {}

    # ------------------------------------------------------------------ public
    @property
    def inputs_live(self) -> bool:
        """True when both treadle and supply inputs are fresh."""
        return not self._treadle.stale and not self._supply.stale

    def step(self, frame: RawFrame) -> list:
        """Process one frame; returns the records it produced, in order.

        The same records as :meth:`step_reference`; the common frame takes a shortcut.
        """
        t = frame.t_ns
        t_last = self._t_last_ns
        if (t_last is None or frame.is_error or frame.is_remote or not frame.is_extended
                or t < t_last - BACKWARD_JUMP_S * 1e9
                or (t > self._deadline_ns and t > self._refresh_deadline())):
            return self._step_slow(frame)
        route = self._routes.get(frame.arbitration_id, _UNSEEN)
        if route is _UNSEEN:
            route = self._route(frame.arbitration_id)
        data = frame.data
        if route is None or len(data) != 8:
            return self._step_slow(frame)
        out = route[0](t, data, int.from_bytes(data, "little"), route)
        if out is None:
            return self._step_slow(frame)
        if t > t_last:
            self._t_last_ns = t
        nxt = self._next_snapshot_ns
        if nxt is None or t >= nxt:
            self._maybe_snapshot(t, out)
        return out

    def step_reference(self, frame: RawFrame) -> list:
        """Process one frame by the plain rules (module docstring), without the shortcut of
        :meth:`step`: the specification :meth:`step` is tested against."""
        out: list = []
        t = frame.t_ns
        self.counters["frames"] += 1
        if self._t_last_ns is not None and t < self._t_last_ns - BACKWARD_JUMP_S * 1e9:
            self._restart(t, out)
        self._check_timeouts(t, out)
        if frame.is_error:
            self._error_frame(frame, out)
        else:
            items = self.codec.decode_all(frame)
            if not items:
                self.counters["frames_other"] += 1
            for decoded in items:
                if isinstance(decoded, DecodeProblem):
                    self.counters[decoded.kind] += 1
                    out.append(HealthEvent(t, decoded.kind, decoded.source, decoded.detail))
                    if decoded.kind == "unknown_source":
                        self._note_unconfigured(decoded, out)
                elif isinstance(decoded, TreadleSample):
                    self._on_treadle(decoded, frame, out)
                elif decoded.kind == "chamber":
                    self._on_chamber(decoded, frame, out)
                else:
                    self._on_supply(decoded, frame, out)
        if self._t_last_ns is None or t > self._t_last_ns:
            self._t_last_ns = t
        self._maybe_snapshot(t, out)
        return out

    def tick(self, t_ns: int) -> list:
        """Advance the health clock without a frame (the daemon calls this when the bus is
        quiet, so that timeouts fire); returns the records produced."""
        out: list = []
        if self._t_last_ns is not None and t_ns < self._t_last_ns:
            return out
        self._check_timeouts(t_ns, out)
        self._maybe_snapshot(t_ns, out)
        self._refresh_deadline()
        return out

    def run(self, frames: Iterable[RawFrame]) -> list:
        """All records of a whole sequence of frames (replay helper)."""
        out: list = []
        for f in frames:
            out.extend(self.step(f))
        return out

    def unconfigured_sources(self) -> list[dict]:
        """Our messages heard from source addresses the vehicle config does not name, in
        order of first appearance: ``source_address``, ``message`` (DBC name), ``frames``,
        ``first_t_ns`` and a one-line ``text`` for people."""
        return [{"source_address": sa, "message": name, "frames": n, "first_t_ns": first,
                 "text": _unconfigured_text(sa, name)}
                for (sa, name), (n, first) in self._unconfigured.items()]

    def _note_unconfigured(self, problem: DecodeProblem, out: list) -> None:
        key = (problem.source_address, problem.message)
        entry = self._unconfigured.get(key)
        if entry is not None:
            entry[0] += 1
            return
        self._unconfigured[key] = [1, problem.t_ns]
        out.append(HealthEvent(problem.t_ns, "unconfigured_source",
                               f"0x{problem.source_address:02X}",
                               _unconfigured_text(problem.source_address, problem.message)))

    def snapshot(self, t_ns: int) -> HealthSnapshot:
        rms = {cid: (math.sqrt(ch.sum_sq / ch.n_res) if ch.n_res else 0.0)
               for cid, ch in self._chambers.items()}
        return HealthSnapshot(
            t_ns=t_ns, counters=dict(self.counters),
            rates_hz={s.name: s.rate_hz for s in self._sources},
            stale=tuple(s.name for s in self._sources if s.stale),
            residual_rms_kpa=rms)

    # ------------------------------------------------------ the steady-state shortcut
    def _step_slow(self, frame: RawFrame) -> list:
        out = self.step_reference(frame)
        self._refresh_deadline()
        return out

    def _refresh_deadline(self) -> float:
        """The earliest time [ns] after which a fresh source times out (inf if none)."""
        d = math.inf
        for src in self._sources:
            if not src.stale and src.last_t_ns is not None:
                d = min(d, src.last_t_ns + src.timeout_ns)
        self._deadline_ns = d
        return d

    def _route(self, arbitration_id: int) -> tuple | None:
        """The shortcut of frames with ``arbitration_id`` (cached): (handler, source, values
        and counter of its FastLayout, ...); None if there is none."""
        layout: FastLayout | None = (None if self._vm is not None
                                     else self.codec.fast_layout(arbitration_id))
        route: tuple | None = None
        if layout is not None:
            counter = layout.counter
            if layout.kind == "treadle":
                route = (self._fast_treadle, self._treadle, *layout.values[0],
                         *layout.values[1], *counter, layout.source_address)
            elif layout.kind == "supply":
                route = (self._fast_supply, self._supply, *layout.values[0], *counter,
                         layout.source_address)
            else:
                route = (self._fast_chamber, self._chamber_src[layout.chamber_id],
                         *layout.values[0], *counter, layout.source_address,
                         self._chambers[layout.chamber_id], layout.chamber_id)
        if len(self._routes) < MAX_ROUTES:
            self._routes[arbitration_id] = route
        return route

    # The handlers below return the frame's records, or None (having changed nothing) when the
    # frame is not the common case; step() then hands it to step_reference(). Each is the
    # inlined composition of codec.decode, _on_*, _accept (taking the sample without an
    # event: fresh source, not older, not a duplicate, no counter gap) for its common case.
    def _fast_treadle(self, t: int, data: bytes, payload: int, route: tuple) -> list | None:
        (_, src, f_at, f_mask, f_na, f_scale, f_off, x_at, x_mask, x_na, x_scale, x_off,
         c_at, c_mask, sa) = route
        raw_f = (payload >> f_at) & f_mask
        raw_x = (payload >> x_at) & x_mask
        if raw_f >= f_na or raw_x >= x_na or src.stale or t < src.last_t_ns:
            return None
        force = raw_f * f_scale + f_off
        plunger = raw_x * x_scale + x_off
        counter = (payload >> c_at) & c_mask
        last = src.last_counter
        if not (0.0 <= force <= self._max_force and 0.0 <= plunger <= self._max_plunger) or (
                last is not None and ((counter == last and data == src.last_data)
                                      or 0 < (counter - last) % 251 - 1 < 125)):
            return None
        c = self.counters
        c["frames"] += 1
        c["treadle"] += 1
        src.last_t_ns = t
        src.last_counter = counter
        src.last_data = data
        src.window_count += 1
        out = [TreadleSample(t, sa, force, plunger, counter)]
        self._force_n = force
        plunger_m = self._plunger_m = plunger * 1e-3
        self._queue_inputs(t, not self._supply.stale, force, plunger_m)
        return out

    def _fast_supply(self, t: int, data: bytes, payload: int, route: tuple) -> list | None:
        _, src, p_at, p_mask, p_na, p_scale, p_off, c_at, c_mask, sa = route
        raw = (payload >> p_at) & p_mask
        if raw >= p_na or src.stale or t < src.last_t_ns:
            return None
        p = raw * p_scale + p_off
        counter = (payload >> c_at) & c_mask
        last = src.last_counter
        if not self._lo_kpa <= p <= self._hi_kpa or (
                last is not None and ((counter == last and data == src.last_data)
                                      or 0 < (counter - last) % 251 - 1 < 125)):
            return None
        c = self.counters
        c["frames"] += 1
        c["supply"] += 1
        src.last_t_ns = t
        src.last_counter = counter
        src.last_data = data
        src.window_count += 1
        out = [PressureSample(t, sa, "supply", None, p, counter)]
        self._supply_pa = self._p_atm + max(p, 0.0) * 1e3
        self._queue_inputs(t, not self._treadle.stale, self._force_n, self._plunger_m)
        return out

    def _queue_inputs(self, t: int, live: bool, force_n: float, plunger_m: float) -> None:
        """_set_inputs with the inputs at hand."""
        supply = self._supply_pa if self._supply_pa is not None else self._p_atm
        ts = t * 1e-9
        for ch in self._chamber_list:
            if live and not ch.needs_resync:
                ch.model.set_inputs_at(ts, force_n, plunger_m, supply)
            else:
                ch.model.set_inputs(force_n, plunger_m, supply)

    def _fast_chamber(self, t: int, data: bytes, payload: int, route: tuple) -> list | None:
        _, src, p_at, p_mask, p_na, p_scale, p_off, c_at, c_mask, sa, ch, cid = route
        raw = (payload >> p_at) & p_mask
        if (raw >= p_na or src.stale or t < src.last_t_ns or ch.needs_resync
                or self._treadle.stale or self._supply.stale):
            return None
        p = raw * p_scale + p_off
        counter = (payload >> c_at) & c_mask
        last = src.last_counter
        if not self._lo_kpa <= p <= self._hi_kpa or (
                last is not None and ((counter == last and data == src.last_data)
                                      or 0 < (counter - last) % 251 - 1 < 125)):
            return None
        c = self.counters
        c["frames"] += 1
        c["chamber"] += 1
        src.last_t_ns = t
        src.last_counter = counter
        src.last_data = data
        src.window_count += 1
        sample = PressureSample(t, sa, "chamber", cid, p, counter)
        t_model = self._t_model_ns
        if t_model is None or t > t_model:  # _advance_models (inputs are live)
            self._t_model_ns = t
            ts = t * 1e-9
            for other in self._chamber_list:
                if not other.needs_resync:
                    other.model.advance_to(ts)
        model = ch.model
        p_atm = ch.p_atm
        predicted_kpa = (model.chamber_pa - p_atm) * 1e-3
        residual = p - predicted_kpa
        ch.sum_sq += residual * residual
        ch.n_res += 1
        return [sample, ChamberEstimate(
            t, cid, p, predicted_kpa, residual, model.pushrod_m * 1e3,
            model.valve_phase_label, model.chamber_phase, (model.supply_pa - p_atm) * 1e-3,
            False)]

    # ----------------------------------------------------------------- sources
    def _accept(self, src: _Source, t: int, counter: int | None, data: bytes,
                out: list) -> bool:
        """Order, duplicate and loss checks for one source; True if the sample is usable."""
        if src.last_t_ns is not None:
            if t < src.last_t_ns:
                self.counters["out_of_order"] += 1
                out.append(HealthEvent(t, "out_of_order", src.name,
                                       f"{(src.last_t_ns - t) / 1e6:.3f} ms older than the last"))
                return False
            if counter is not None and counter == src.last_counter and data == src.last_data:
                self.counters["duplicate"] += 1
                out.append(HealthEvent(t, "duplicate", src.name, f"counter {counter} repeated"))
                return False
            if counter is not None and src.last_counter is not None:
                gap = (counter - src.last_counter) % 251 - 1
                if 0 < gap < 125:
                    self.counters["lost"] += gap
                    out.append(HealthEvent(t, "lost", src.name, f"{gap} frame(s) missing"))
        if src.stale:
            src.stale = False
            if src.last_t_ns is not None:
                out.append(HealthEvent(t, "fresh", src.name, "frames resumed"))
        src.last_t_ns = t
        src.last_counter = counter
        src.last_data = data
        src.window_count += 1
        return True

    def _advance_models(self, t: int) -> None:
        if not self.inputs_live:
            return
        if self._t_model_ns is not None and t <= self._t_model_ns:
            return
        self._t_model_ns = t
        ts = t * 1e-9
        if self._vm is not None:
            self._keep_feed(self._vm.advance_held_to(ts, FEED_RECORD_S))
            return
        for ch in self._chambers.values():
            if not ch.needs_resync:
                ch.model.advance_to(ts)

    def _set_inputs(self, t: int, live: bool) -> None:
        """New inputs from frame time ``t``: queued in each model (integrated lazily at the
        next chamber frame) while inputs are live, set at once otherwise."""
        supply = self._supply_pa if self._supply_pa is not None else self._p_atm
        ts = t * 1e-9
        vm = self._vm
        if vm is not None:
            if live and self._t_model_ns is not None and t > self._t_model_ns:
                # first-order hold: the span since the model's time ramps to these inputs
                self._keep_feed(vm.advance_ramp_to(ts, self._force_n, self._plunger_m, supply,
                                                   FEED_RECORD_S))
                self._t_model_ns = t
            else:
                vm.set_inputs(self._force_n, self._plunger_m, supply)
                if not live or self._t_model_ns is None:
                    vm.t_s = max(vm.t_s, ts)   # no integration across a gap in the inputs
                    self._t_model_ns = t
                if not self._charged and self._supply_pa is not None:
                    # ASSUMPTION: the relays' reservoirs are charged to the supply at start
                    vm.charge_reservoirs(self._supply_pa)
                    self._charged = True
            return
        for ch in self._chambers.values():
            if live and not ch.needs_resync:
                ch.model.set_inputs_at(ts, self._force_n, self._plunger_m, supply)
            else:
                ch.model.set_inputs(self._force_n, self._plunger_m, supply)

    def _on_treadle(self, s: TreadleSample, frame: RawFrame, out: list) -> None:
        self.counters["treadle"] += 1
        if not (0.0 <= s.pedal_force_n <= self._max_force
                and 0.0 <= s.plunger_mm <= self._max_plunger):
            self.counters["out_of_range"] += 1
            out.append(HealthEvent(s.t_ns, "out_of_range", "treadle",
                                   f"force {s.pedal_force_n:g} N, plunger {s.plunger_mm:g} mm"))
            return
        was_live = self.inputs_live
        if not self._accept(self._treadle, s.t_ns, s.counter, frame.data, out):
            return
        out.append(s)
        self._force_n = s.pedal_force_n
        self._plunger_m = s.plunger_mm * 1e-3
        self._set_inputs(s.t_ns, was_live)

    def _on_supply(self, s: PressureSample, frame: RawFrame, out: list) -> None:
        self.counters["supply"] += 1
        if not self._lo_kpa <= s.pressure_kpa <= self._hi_kpa:
            self.counters["out_of_range"] += 1
            out.append(HealthEvent(s.t_ns, "out_of_range", "supply", f"{s.pressure_kpa:g} kPa"))
            return
        was_live = self.inputs_live
        if not self._accept(self._supply, s.t_ns, s.counter, frame.data, out):
            return
        out.append(s)
        self._supply_pa = self._p_atm + max(s.pressure_kpa, 0.0) * 1e3
        self._set_inputs(s.t_ns, was_live)

    def _on_chamber(self, s: PressureSample, frame: RawFrame, out: list) -> None:
        self.counters["chamber"] += 1
        ch = self._chambers[s.chamber_id]
        if not self._lo_kpa <= s.pressure_kpa <= self._hi_kpa:
            self.counters["out_of_range"] += 1
            out.append(HealthEvent(s.t_ns, "out_of_range", s.chamber_id,
                                   f"{s.pressure_kpa:g} kPa"))
            return
        if not self._accept(self._chamber_src[s.chamber_id], s.t_ns, s.counter, frame.data,
                            out):
            return
        out.append(s)
        if not self.inputs_live:
            self.counters["stale_skipped"] += 1
            ch.needs_resync = True
            return
        self._advance_models(s.t_ns)
        if self._vm is not None:
            self._vehicle_estimate(ch, s, out)
            return
        model = ch.model
        resynced = False
        measured_pa = ch.p_atm + s.pressure_kpa * 1e3
        if ch.needs_resync:
            model.resync(max(model.t_s, s.t_ns * 1e-9), max(measured_pa, ch.p_atm))
            ch.needs_resync = False
            resynced = True
            self.counters["resync"] += 1
            out.append(HealthEvent(s.t_ns, "resync", ch.config.id,
                                   "model resynchronised to the measurement"))
        predicted_kpa = (model.chamber_pa - ch.p_atm) * 1e-3
        residual = s.pressure_kpa - predicted_kpa
        if not resynced:
            ch.sum_sq += residual * residual
            ch.n_res += 1
        out.append(ChamberEstimate(
            t_ns=s.t_ns, chamber_id=ch.config.id, measured_kpa=s.pressure_kpa,
            predicted_kpa=predicted_kpa, residual_kpa=residual,
            pushrod_mm=model.pushrod_m * 1e3, valve_phase=model.valve_phase.label,
            chamber_phase=model.chamber_phase,
            supply_kpa=(model.supply_pa - ch.p_atm) * 1e-3, resynced=resynced))

    def _keep_feed(self, rec) -> None:
        if rec is None or not len(rec.t_s):
            return
        feed = self._feed
        feed.append(rec)
        horizon = rec.t_s[-1] - FEED_KEEP_S
        while len(feed) > 1 and feed[0].t_s[-1] < horizon:
            feed.pop(0)

    def _feed_since(self, ch: _Chamber, t_s: float):
        """The feed records covering the chamber's valve after ``ch.feed_t`` up to ``t_s``
        as a :class:`FeedSlice` (``ChamberEstimate.feed``), or None. Cheap: the records are
        shared and sliced only when a fit asks (:func:`feed_arrays`)."""
        t_from = ch.feed_t
        recs = []
        for rec in reversed(self._feed):   # the newest first: usually one to three
            if rec.t_s[-1] <= t_from:
                break
            recs.append(rec)
        if not recs:
            return None
        recs.reverse()
        return FeedSlice(tuple(recs), t_from, t_s, ch.valve, ch.outputs)

    def _vehicle_estimate(self, ch: _Chamber, s: PressureSample, out: list) -> None:
        """A chamber frame of the whole vehicle: the VehicleModel's chamber against it."""
        vm = self._vm
        cid = ch.config.id
        t_s = s.t_ns * 1e-9
        resynced = False
        measured_pa = ch.p_atm + s.pressure_kpa * 1e3
        if ch.needs_resync:
            vm.resync_chamber(cid, max(measured_pa, ch.p_atm))
            ch.needs_resync = False
            resynced = True
            ch.feed_t = t_s
            self.counters["resync"] += 1
            out.append(HealthEvent(s.t_ns, "resync", cid,
                                   "model resynchronised to the measurement"))
        p = vm.chamber_pa(cid)
        predicted_kpa = (p - ch.p_atm) * 1e-3
        residual = s.pressure_kpa - predicted_kpa
        if not resynced:
            ch.sum_sq += residual * residual
            ch.n_res += 1
        feed = None
        if ch.shares and not resynced:
            feed = self._feed_since(ch, t_s)
        ch.feed_t = t_s
        out.append(ChamberEstimate(
            t_ns=s.t_ns, chamber_id=cid, measured_kpa=s.pressure_kpa,
            predicted_kpa=predicted_kpa, residual_kpa=residual,
            pushrod_mm=vm.pushrod_m(cid) * 1e3,
            valve_phase=_PHASE_LABELS[vm.valve_phase(cid)],
            chamber_phase=1 if p < ch.p_t else 2 if p < ch.p_c else 3,
            supply_kpa=(vm.valve_supply_pa(cid) - ch.p_atm) * 1e-3, resynced=resynced,
            feed=feed))

    # ------------------------------------------------------------------ health
    def _error_frame(self, frame: RawFrame, out: list) -> None:
        self.counters["error_frames"] += 1
        if frame.arbitration_id & CAN_ERR_BUSOFF:
            self.counters["bus_off"] += 1
            out.append(HealthEvent(frame.t_ns, "bus_off", frame.channel or "bus",
                                   "controller went bus-off"))
        else:
            out.append(HealthEvent(frame.t_ns, "error_frame", frame.channel or "bus",
                                   f"error class 0x{frame.arbitration_id:08X}"))

    def _check_timeouts(self, t: int, out: list) -> None:
        for src in self._sources:
            if src.stale or src.last_t_ns is None:
                continue
            if t - src.last_t_ns > src.timeout_ns:
                src.stale = True
                out.append(HealthEvent(t, "stale", src.name,
                                       f"no frame for {(t - src.last_t_ns) / 1e6:.1f} ms"))
                if src is self._treadle or src is self._supply:
                    for ch in self._chambers.values():
                        ch.needs_resync = True
                    # integrate up to the last good input time, not across the gap
                    self._advance_models(src.last_t_ns)

    def _restart(self, t: int, out: list) -> None:
        self.counters["time_jump_back"] += 1
        out.append(HealthEvent(t, "time_jump_back", "clock",
                               f"frame clock went back {(self._t_last_ns - t) / 1e9:.3f} s"))
        for src in self._sources:
            src.last_t_ns = None
            src.last_counter = None
            src.stale = True
        for ch in self._chambers.values():
            ch.needs_resync = True
            if ch.model is not None:
                ch.model.resync(t * 1e-9, ch.model.chamber_pa)
        if self._vm is not None:
            self._vm.t_s = t * 1e-9
            self._feed.clear()
        self._t_model_ns = None
        self._t_last_ns = None
        self._next_snapshot_ns = None
        self._window_start_ns = None

    def _maybe_snapshot(self, t: int, out: list) -> None:
        if self._next_snapshot_ns is None:
            self._next_snapshot_ns = t + SNAPSHOT_PERIOD_NS
            self._window_start_ns = t
            return
        if t < self._next_snapshot_ns:
            return
        span = (t - self._window_start_ns) * 1e-9
        for src in self._sources:
            src.rate_hz = src.window_count / span if span > 0 else 0.0
            src.window_count = 0
        self._window_start_ns = t
        self._next_snapshot_ns = t + SNAPSHOT_PERIOD_NS
        out.append(self.snapshot(t))


def _unconfigured_text(source_address: int, message: str) -> str:
    return f"0x{source_address:02X} sends {message} but is not configured"
