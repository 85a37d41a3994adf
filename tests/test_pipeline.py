"""The lockstep pipeline against simulated buses: clean, faulty, and with bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from airbrake_diag.pipeline import Pipeline
from airbrake_diag.records import ChamberEstimate, HealthEvent, HealthSnapshot, RawFrame
from airbrake_diag.sim.faults import FaultSpec, apply_to_params
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import load_vehicle


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def clean_bus(vehicle):
    return simulate_frames(vehicle, build_scenario("apply_exhaust_90", vehicle.model))


def estimates(records):
    return [r for r in records if isinstance(r, ChamberEstimate)]


def events(records, kind=None):
    return [r for r in records if isinstance(r, HealthEvent) and (kind is None or r.kind == kind)]


def chamber_frames(bus, vehicle):
    sa = vehicle.chambers[0].source_address
    return [i for i, f in enumerate(bus.frames) if (f.arbitration_id >> 8) & 0xFFFF == 0xFF11
            and f.arbitration_id & 0xFF == sa]


def test_fault_free_lockstep_residual_is_encoding_noise_only(vehicle, clean_bus):
    p = Pipeline(vehicle)
    recs = p.run(clean_bus.frames)
    est = estimates(recs)
    assert len(est) == len(clean_bus.truth_kpa["front_left"])
    res = np.array([e.residual_kpa for e in est if not e.resynced])
    # chamber pressure is sent at 0.1 kPa resolution and the force at 1 N (0.47 kPa of hold
    # pressure per N by (4.15)): the residual stays within a few tenths of a kPa
    assert np.sqrt(np.mean(res**2)) < 0.1
    assert np.max(np.abs(res)) < 0.5
    assert [e.kind for e in events(recs)] == ["resync"]  # only the start-up sync
    # the model's push-rod stroke reaches the Table I contact stroke during the application
    assert max(e.pushrod_mm for e in est) == pytest.approx(25.4, abs=1e-6)
    assert {e.valve_phase for e in est} >= {"apply", "exhaust"}


def test_residual_reveals_a_restricted_line(vehicle):
    """The fault-free model against a plant with half the flow area: the measured pressure
    lags the model on the way up (negative residual) and on the way down (positive)."""
    inputs = build_scenario("apply_exhaust_90", vehicle.model)
    plant = apply_to_params(vehicle.model_for(vehicle.chambers[0]), FaultSpec(flow_area_scale=0.5))
    bus = simulate_frames(vehicle, inputs, plant={"front_left": plant})
    est = estimates(Pipeline(vehicle).run(bus.frames))
    t = np.array([(e.t_ns - est[0].t_ns) * 1e-9 for e in est])
    res = np.array([e.residual_kpa for e in est])
    assert res[(t > 0.2) & (t < 0.5)].min() < -50.0
    assert res[(t > 1.8) & (t < 2.0)].max() > 50.0
    # and none at the steady full application: a restriction leaves no steady-state offset
    assert np.abs(res[(t > 1.2) & (t < 1.7)]).max() < 0.5


def test_stale_inputs_stop_the_model_and_resync_it(vehicle, clean_bus):
    """A 50 ms gap in the treadle frames: stale after 10 periods, no integration across the
    gap, resync to the next chamber measurement when the frames return."""
    t0 = clean_bus.frames[0].t_ns
    gap = (t0 + int(0.40e9), t0 + int(0.45e9))
    frames = [f for f in clean_bus.frames
              if not (gap[0] <= f.t_ns < gap[1] and (f.arbitration_id >> 8) & 0xFFFF == 0xFF10)]
    p = Pipeline(vehicle)
    recs = p.run(frames)
    stale = events(recs, "stale")
    assert [e.source for e in stale] == ["treadle"]
    # declared stale once 10 ms (10 nominal periods) of silence have passed, within a period
    last = max(f.t_ns for f in frames if f.t_ns < gap[0]
               and (f.arbitration_id >> 8) & 0xFFFF == 0xFF10)
    assert 0.010 < (stale[0].t_ns - last) * 1e-9 <= 0.011
    fresh = events(recs, "fresh")
    assert [e.source for e in fresh] == ["treadle"]
    resynced = [e for e in estimates(recs) if e.resynced]
    assert len(resynced) == 2  # start-up and after the gap
    assert resynced[1].t_ns > fresh[0].t_ns
    assert p.counters["stale_skipped"] > 30
    # after the resync the model is back in lockstep
    after = [e.residual_kpa for e in estimates(recs) if e.t_ns > resynced[1].t_ns]
    assert np.max(np.abs(after)) < 0.5


def test_out_of_order_duplicate_and_lost_frames_are_counted_not_used(vehicle, clean_bus):
    frames = list(clean_bus.frames)
    idx = chamber_frames(clean_bus, vehicle)
    a, b = idx[100], idx[101]
    frames[a], frames[b] = frames[b], frames[a]   # chamber frames out of order
    dup_at = idx[200]
    frames.insert(dup_at + 1, frames[dup_at])     # the same frame twice
    lost = set(idx[300:303])                      # three chamber frames missing
    frames = [f for i, f in enumerate(frames) if i not in lost]
    p = Pipeline(vehicle)
    recs = p.run(frames)
    assert p.counters["out_of_order"] == 1
    assert p.counters["duplicate"] == 1
    assert p.counters["lost"] >= 3
    assert len(events(recs, "out_of_order")) == 1
    res = np.array([e.residual_kpa for e in estimates(recs) if not e.resynced])
    assert np.max(np.abs(res)) < 0.5  # none of it disturbed the lockstep


def test_backward_time_jump_restarts_the_lockstep(vehicle, clean_bus):
    frames = clean_bus.frames[:4500] + clean_bus.frames[:4500]  # 1.5 s back
    p = Pipeline(vehicle)
    recs = p.run(frames)
    assert p.counters["time_jump_back"] == 1
    assert len([e for e in estimates(recs) if e.resynced]) == 2
    res = [e.residual_kpa for e in estimates(recs) if not e.resynced]
    assert np.max(np.abs(res)) < 0.5


def test_error_frames_bus_off_and_out_of_range(vehicle, clean_bus):
    codec = Pipeline(vehicle).codec
    t = clean_bus.frames[10].t_ns
    arb, data = codec.encode_chamber(4000.0, 7, vehicle.chambers[0].source_address)
    extra = [RawFrame(t, 0x40, bytes(8), is_error=True, channel="vcan0"),
             RawFrame(t, 0x04, bytes(8), is_error=True, channel="vcan0"),
             RawFrame(t, arb, data)]
    p = Pipeline(vehicle)
    recs = p.run(clean_bus.frames[:10] + extra + clean_bus.frames[10:50])
    assert p.counters["error_frames"] == 2 and p.counters["bus_off"] == 1
    assert [e.kind for e in events(recs) if e.kind != "resync"] == [
        "bus_off", "error_frame", "out_of_range"]


def test_health_snapshots_report_rates(vehicle, clean_bus):
    recs = Pipeline(vehicle).run(clean_bus.frames)
    snaps = [r for r in recs if isinstance(r, HealthSnapshot)]
    t0 = clean_bus.frames[0].t_ns
    # one per second of frame time over the 3 s log
    assert [round((s.t_ns - t0) * 1e-9, 3) for s in snaps] == [1.0, 2.0, 3.0]
    for s in snaps:
        for name in ("treadle", "supply", "front_left"):
            assert s.rates_hz[name] == pytest.approx(1000.0, rel=0.01)
        assert s.stale == ()
        assert s.residual_rms_kpa["front_left"] < 0.1


def test_foreign_traffic_is_ignored(vehicle, clean_bus):
    foreign = [RawFrame(f.t_ns, 0x0CF00400, bytes(8)) for f in clean_bus.frames[::3]]
    mixed = sorted(clean_bus.frames + foreign, key=lambda f: f.t_ns)
    p = Pipeline(vehicle)
    a = estimates(p.run(mixed))
    b = estimates(Pipeline(vehicle).run(clean_bus.frames))
    assert p.counters["frames_other"] == len(foreign)
    assert a == b


def test_deterministic(vehicle, clean_bus):
    assert Pipeline(vehicle).run(clean_bus.frames) == Pipeline(vehicle).run(clean_bus.frames)


def test_two_chambers_told_apart_by_source_address(vehicle, tmp_path):
    text = vehicle.text + '''
[[chambers]]
id = "front_right"
source_address = 0x22
circuit = "primary"
type = "20"
long_stroke = false
'''
    from airbrake_diag.vehicle import config_dir

    for f in ("table1.toml", "airbrake.dbc", "chamber_types.toml"):
        (tmp_path / f).write_text((config_dir() / f).read_text())
    (tmp_path / "v.toml").write_text(text)
    two = load_vehicle(tmp_path / "v.toml")
    inputs = build_scenario("snap_100", two.model)
    inputs = dataclasses.replace(inputs, t_s=inputs.t_s[:1200],
                                 pedal_force_n=inputs.pedal_force_n[:1200],
                                 plunger_m=inputs.plunger_m[:1200],
                                 supply_pa=inputs.supply_pa[:1200])
    leaky = apply_to_params(two.model_for(two.chambers[1]), FaultSpec(flow_area_scale=0.3))
    bus = simulate_frames(two, inputs, plant={"front_right": leaky})
    est = estimates(Pipeline(two).run(bus.frames))
    by = {cid: np.array([e.residual_kpa for e in est if e.chamber_id == cid])
          for cid in ("front_left", "front_right")}
    assert len(by["front_left"]) == len(by["front_right"]) == 1200
    assert np.abs(by["front_left"]).max() < 0.5
    assert np.abs(by["front_right"]).max() > 50.0


def test_every_event_kind_is_documented(vehicle, clean_bus):
    from airbrake_diag.pipeline import PIPELINE_EVENT_KINDS

    codec = Pipeline(vehicle).codec
    t = clean_bus.frames[10].t_ns
    arb, data = codec.encode_chamber(4000.0, 7, vehicle.chambers[0].source_address)
    bad = [RawFrame(t, 0x40, bytes(8), is_error=True), RawFrame(t, 0x04, bytes(8), is_error=True),
           RawFrame(t, arb, data), RawFrame(t, arb, data[:3]),
           RawFrame(t, arb & ~0xFF | 0x55, data), RawFrame(t, arb, b"\xff\xff" + data[2:])]
    frames = clean_bus.frames[:10] + bad + clean_bus.frames[10:2000]
    frames = frames[:500] + frames[520:] + frames[:600]  # a gap, then a clock jump back
    recs = Pipeline(vehicle).run(frames)
    kinds = {e.kind for e in events(recs)}
    assert len(kinds) >= 9
    assert kinds <= set(PIPELINE_EVENT_KINDS)
