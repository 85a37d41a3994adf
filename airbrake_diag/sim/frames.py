"""The simulator as a bus: a scenario run turned into CAN frames of the DBC contract.

Pure: returns frames, writes nothing. Per input sample i at t_i the treadle frame carries
sample i's force and plunger, the supply frame follows ``supply_offset_s`` later, and each
chamber's frame follows ``chamber_offset_s`` (plus 10 us per further chamber) later with the
simulated plant's chamber pressure at that instant, passed through the sensor model. The plant
is the thesis model with the faults of the scenario, integrated in the same lockstep way the
daemon integrates its model, so a fault-free run's residual is only sensor and encoding error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from airbrake_diag.canbus.codec import FrameCodec
from airbrake_diag.model import BrakeModel, ModelParams
from airbrake_diag.records import RawFrame
from airbrake_diag.sim.scenarios import InputSeries
from airbrake_diag.sim.sensors import SensorSpec, measure
from airbrake_diag.vehicle import VehicleConfig


@dataclass(frozen=True)
class FrameSchedule:
    """Where frames sit relative to each input sample [s]."""

    supply_offset_s: float = 50e-6
    chamber_offset_s: float = 100e-6
    chamber_spacing_s: float = 10e-6
    t0_ns: int = 1_700_000_000_000_000_000  # an absolute epoch, as on a real bus


@dataclass
class SimulatedBus:
    """Frames in time order plus the plant's truth at each chamber frame."""

    frames: list[RawFrame]
    truth_t_s: dict[str, np.ndarray] = field(default_factory=dict)
    truth_kpa: dict[str, np.ndarray] = field(default_factory=dict)
    truth_pushrod_mm: dict[str, np.ndarray] = field(default_factory=dict)


def simulate_frames(vehicle: VehicleConfig, inputs: InputSeries,
                    plant: dict[str, ModelParams] | None = None,
                    sensor: SensorSpec | None = None, seed: int = 0,
                    schedule: FrameSchedule = FrameSchedule(),
                    codec: FrameCodec | None = None) -> SimulatedBus:
    """Run the plant on ``inputs`` and encode treadle, supply and chamber frames.

    ``plant`` maps chamber id to the plant's parameters (faults included); chambers not in it
    use the vehicle's fault-free model. ``sensor`` applies to every chamber pressure [kPa
    gauge] (noise, bias, quantization, low-pass, stuck, dropouts; its rate is ignored: one
    sample per input row). Supply frames carry the plant's supply pressure.
    """
    codec = codec or FrameCodec(vehicle)
    plant = plant or {}
    p_atm = vehicle.model.flow.p_atm_pa
    chambers = vehicle.chambers
    models = {c.id: BrakeModel(plant.get(c.id, vehicle.model_for(c)),
                               t0_s=float(inputs.t_s[0]), supply_pa=float(inputs.supply_pa[0]))
              for c in chambers}
    n = len(inputs)
    truth_t = {c.id: np.empty(n) for c in chambers}
    truth_p = {c.id: np.empty(n) for c in chambers}
    truth_x = {c.id: np.empty(n) for c in chambers}
    supply_kpa = np.empty(n)
    for i in range(n):
        t = float(inputs.t_s[i])
        for k, c in enumerate(chambers):
            m = models[c.id]
            m.advance_to(t)  # the previous row's inputs hold until t_i
            m.set_inputs(inputs.pedal_force_n[i], inputs.plunger_m[i], inputs.supply_pa[i])
            tc = t + schedule.chamber_offset_s + k * schedule.chamber_spacing_s
            m.advance_to(tc)
            truth_t[c.id][i] = tc
            truth_p[c.id][i] = (m.chamber_pa - p_atm) * 1e-3
            truth_x[c.id][i] = m.pushrod_m * 1e3
        supply_kpa[i] = (models[chambers[0].id].supply_pa - p_atm) * 1e-3
    frames = encode_frames(vehicle, inputs, truth_t, truth_p, supply_kpa, sensor, seed,
                           schedule, codec)
    return SimulatedBus(frames, truth_t, truth_p, truth_x)


def encode_frames(vehicle: VehicleConfig, inputs: InputSeries, truth_t: dict[str, np.ndarray],
                  truth_kpa: dict[str, np.ndarray], supply_kpa: np.ndarray,
                  sensor: SensorSpec | None, seed: int, schedule: FrameSchedule,
                  codec: FrameCodec) -> list[RawFrame]:
    """Treadle, supply and chamber frames of a plant's truth, in time order.

    ``truth_t``/``truth_kpa``: per chamber the truth sample times [s] (one per input row, at
    the chamber's schedule slot) and pressures [kPa gauge]; ``supply_kpa`` the plant's supply
    [kPa gauge] per input row. ``sensor`` (rate ignored) applies to the chamber pressures.
    Shared by every plant that simulates a bus (:mod:`airbrake_diag.sim.truck`).
    """
    chambers = vehicle.chambers
    n = len(inputs)
    t_rel = inputs.t_s - inputs.t_s[0]
    rng = np.random.default_rng(seed)
    measured: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for c in chambers:
        if sensor is None:
            measured[c.id] = (truth_t[c.id], truth_kpa[c.id])
        else:
            rate = 1.0 / float(np.median(np.diff(inputs.t_s))) if n > 1 else 1000.0
            spec = SensorSpec(**{**sensor.__dict__, "rate_hz": rate})
            s = measure(truth_t[c.id], truth_kpa[c.id], spec, rng)
            measured[c.id] = (s.t_s, s.values)

    frames: list[tuple[int, int, RawFrame]] = []  # (t_ns, order, frame)
    t0 = schedule.t0_ns
    for i in range(n):
        t_ns = t0 + int(round(t_rel[i] * 1e9))
        arb, data = codec.encode_treadle(float(inputs.pedal_force_n[i]),
                                         float(inputs.plunger_m[i]) * 1e3, i)
        frames.append((t_ns, 0, RawFrame(t_ns, arb, data)))
        ts_ns = t_ns + int(round(schedule.supply_offset_s * 1e9))
        if vehicle.inputs.supply == "air1":
            if i % max(1, int(round(vehicle.timing.nominal_rate_hz
                                    / vehicle.timing.air1_rate_hz))) == 0:
                arb, data = codec.encode_air1(supply_kpa[i], supply_kpa[i], supply_kpa[i])
                frames.append((ts_ns, 1, RawFrame(ts_ns, arb, data)))
        else:
            arb, data = codec.encode_supply(supply_kpa[i], i)
            frames.append((ts_ns, 1, RawFrame(ts_ns, arb, data)))
    # the sample rate of the schedule slots (once: a median per frame cost O(n^2))
    per_s = 1.0 / np.median(np.diff(inputs.t_s)) if n > 1 else 0.0
    for k, c in enumerate(chambers):
        ts, values = measured[c.id]
        for j in range(len(ts)):
            t_ns = t0 + int(round((ts[j] - inputs.t_s[0]) * 1e9))
            # counter from the schedule slot so that a dropout shows as a counter jump
            slot = int(round((ts[j] - truth_t[c.id][0]) * per_s)) if n > 1 else j
            arb, data = codec.encode_chamber(float(values[j]), slot, c.source_address)
            frames.append((t_ns, 2 + k, RawFrame(t_ns, arb, data)))
    frames.sort(key=lambda x: (x[0], x[1]))
    return [f for _, _, f in frames]
