"""The whole vehicle diagnosed as one: one VehicleModel in lockstep, inputs interpolated
between 100 Hz samples, each relay-fed wheel fitted to its own transient from its valve's
feed, and a worn push rod found on the wheel that has it (not on its relay siblings)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from airbrake_diag.diagnostics.commissioning import commission_frames
from airbrake_diag.diagnostics.engine import Diagnostics
from airbrake_diag.diagnostics.transient_fit import FeedTransientModel
from airbrake_diag.model.vehicle_model import VehicleModel, load_topology
from airbrake_diag.pipeline import (
    FEED_RECORD_S,
    Pipeline,
    feed_arrays,
    vehicle_diagnosis_model,
)
from airbrake_diag.records import ChamberEstimate
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.sim.vehicle_sim import simulate_vehicle
from airbrake_diag.vehicle import load_vehicle

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TRACTOR = CONFIGS / "vehicle_tractor_6x4.toml"
TRAILER = CONFIGS / "vehicle_tractor_trailer.toml"


@pytest.fixture(scope="module")
def tractor():
    return load_vehicle(TRACTOR)


def _estimates(vehicle, frames):
    pl = Pipeline(vehicle)
    out = [r for f in frames for r in pl.step(f) if isinstance(r, ChamberEstimate)]
    return pl, out


def _run(vehicle, frames):
    pl, dg = Pipeline(vehicle), Diagnostics(vehicle)
    for f in frames:
        dg.consume(pl.step(f))
    dg.finish()
    return dg


# ------------------------------------------------------------------- inputs between samples
@pytest.mark.parametrize("scenario", ["apply_90", "apply_exhaust_90", "periodic_70"])
def test_inputs_interpolated_between_100hz_samples_track_the_1khz_truth(scenario):
    """Held between 100 Hz samples the inputs lag every ramp by half a period; linear
    between them they do not (pipeline module docstring)."""
    topo = load_topology(TRACTOR)
    inp = build_scenario(scenario, topo.model, rate_hz=1000.0)
    truth = VehicleModel(topo, t0_s=float(inp.t_s[0]), supply_pa=float(inp.supply_pa[0]))
    s = truth.run_series(inp.t_s, inp.pedal_force_n, inp.plunger_m, inp.supply_pa)
    rows = np.arange(5, len(inp.t_s), 10)
    lin = VehicleModel(topo, t0_s=float(inp.t_s[rows[0]]), supply_pa=float(inp.supply_pa[0]))
    held = VehicleModel(topo, t0_s=float(inp.t_s[rows[0]]), supply_pa=float(inp.supply_pa[0]))
    got_lin, got_held = [], []
    for j, i in enumerate(rows):
        if j:
            lin.advance_ramp_to(inp.t_s[i], inp.pedal_force_n[i], inp.plunger_m[i],
                                inp.supply_pa[i])
            held.advance_to(inp.t_s[i])
        else:
            lin.set_inputs(inp.pedal_force_n[i], inp.plunger_m[i], inp.supply_pa[i])
        held.set_inputs(inp.pedal_force_n[i], inp.plunger_m[i], inp.supply_pa[i])
        got_lin.append(lin.chamber_pa("drive1_left"))
        got_held.append(held.chamber_pa("drive1_left"))
    true = s.chamber("drive1_left")[rows]
    rms_lin = np.sqrt(np.mean((np.array(got_lin) - true) ** 2)) / 1e3
    rms_held = np.sqrt(np.mean((np.array(got_held) - true) ** 2)) / 1e3
    assert rms_lin < 1.0
    assert rms_held > 2.0 * rms_lin


# ------------------------------------------------------------------------ the lockstep
def test_one_vehicle_model_tracks_every_wheel_of_a_healthy_tractor_trailer():
    vehicle = load_vehicle(TRAILER)
    assert vehicle.whole_vehicle
    frames = simulate_vehicle(vehicle, "apply_exhaust_90", seed=1).bus.frames
    pl, est = _estimates(vehicle, frames)
    assert pl.counters["resync"] == len(vehicle.chambers)   # once each, at the start
    for c in vehicle.chambers:
        res = np.array([e.residual_kpa for e in est if e.chamber_id == c.id and not e.resynced])
        assert len(res) > 250, c.id
        assert np.sqrt(np.mean(res ** 2)) < 2.5, c.id
        # every wheel of this vehicle is on a valve with several outputs: it has its feed
        assert all(e.feed is not None for e in est if e.chamber_id == c.id and not e.resynced)


def test_the_relays_reservoirs_start_charged_to_the_supply(tractor):
    """An uncharged relay reservoir in the model would read every drive wheel as dead."""
    frames = simulate_vehicle(tractor, "snap_100", seed=2).bus.frames
    _, est = _estimates(tractor, frames)
    peak = max(e.predicted_kpa for e in est if e.chamber_id == "drive1_left")
    assert peak > 500.0


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
def test_a_wheels_own_model_from_its_feed_reproduces_the_lockstep(tractor, rate_hz):
    """The per-wheel fit's model (the wheel's hose from its relay's junction, the relay's
    piston and reservoir, its siblings as recorded) is the lockstep vehicle's, element by
    element: with the lockstep's own values it gives the lockstep's pressure. At 1 kHz the
    feed is thinned to the 100 Hz feed's 2 ms spacing (the fit's cost per run halves) and
    still reproduces it."""
    tractor = dataclasses.replace(tractor, timing=dataclasses.replace(
        tractor.timing, packed_rate_hz=rate_hz))
    frames = simulate_vehicle(tractor, "snap_100", seed=1).bus.frames
    _, est = _estimates(tractor, frames)
    cid = "drive2_right"
    mine = [e for e in est if e.chamber_id == cid and e.feed is not None]
    feed = feed_arrays([e.feed for e in mine])
    assert np.median(np.diff(feed[0])) >= FEED_RECORD_S * 0.999
    t = np.array([e.t_ns * 1e-9 for e in mine])
    pred = np.array([e.predicted_kpa for e in mine])
    c = next(c for c in tractor.chambers if c.id == cid)
    vm = vehicle_diagnosis_model(tractor)
    model = FeedTransientModel(tractor.model_for(c), vm.feed_context(cid), 0.0, 1e-4)
    got = model.chamber_kpa(c_stroke := vm.chamber_params_of(cid).x_bmax_m * 1e3, 1.0, t,
                            feed, vm.topology.model.flow.p_atm_pa)
    assert c_stroke == pytest.approx(38.1)
    assert np.sqrt(np.mean((got - pred) ** 2)) < 0.5


# ----------------------------------------------------------------- diagnosis per wheel
@pytest.fixture(scope="module")
def commissioned_tractor(tractor):
    good = simulate_vehicle(tractor, "snap_cycles_100", seed=3).bus.frames
    baseline = commission_frames(tractor, good)
    return dataclasses.replace(tractor, baseline=baseline)


def test_commissioning_a_whole_tractor_fits_each_wheel_to_its_own_relay_path(
        commissioned_tractor):
    b = commissioned_tractor.baseline
    for c in commissioned_tractor.chambers:
        cb = b.for_chamber(c.id)
        assert cb.rms_kpa < 1.0, c.id            # the model describes every wheel
        assert cb.flow_scale == pytest.approx(1.0, abs=0.05), c.id


def test_a_worn_push_rod_on_one_relay_wheel_is_found_on_that_wheel_only(
        commissioned_tractor):
    frames = simulate_vehicle(commissioned_tractor, "snap_cycles_100", seed=4,
                              faults=["drive2_right:pushrod=70mm"]).bus.frames
    dg = _run(commissioned_tractor, frames)
    est = dg.estimates()
    assert "PUSHROD_OUT_OF_ADJUSTMENT" in est["drive2_right"]["active_faults"]
    assert est["drive2_right"]["status"] == "fault"
    assert est["drive2_right"]["stroke_mm"] == pytest.approx(70.0, abs=3.0)
    for sibling in ("drive1_left", "drive1_right", "drive2_left"):
        # beside it on the same relay valve: its junction is lower, not its push rod
        assert "PUSHROD_OUT_OF_ADJUSTMENT" not in est[sibling]["active_faults"], sibling
        assert est[sibling]["stroke_mm"] == pytest.approx(38.1, abs=3.0), sibling
    for steer in ("steer_left", "steer_right"):
        assert est[steer]["status"] == "ok", steer
        assert est[steer]["stroke_mm"] == pytest.approx(25.4, abs=1.5), steer
    raised = {(e.code, e.chamber_id) for e in dg.edges if e.raised}
    assert ("PUSHROD_OUT_OF_ADJUSTMENT", "drive2_right") in raised
    assert not {cid for code, cid in raised if code == "PUSHROD_OUT_OF_ADJUSTMENT"} - {
        "drive2_right"}


# ------------------------------------------------------------------- silence is not health
@pytest.mark.parametrize("log, mismatched", [
    ("tractor_6x4_healthy.mcap", set()),
    ("tractor_6x4_drive2_right_pushrod72.mcap", {"drive2_right"}),
])
def test_a_relay_wheel_the_model_does_not_explain_is_said_so(log, mismatched):
    """A wheel behind a shared valve has no filter (so no NIS): its lockstep residual over
    each application is its MODEL_MISMATCH evidence. Uncommissioned (Table I), the 6x4 whose
    drive2_right push rod is 72 mm is 114-120 kPa RMS off on that wheel, applications apart:
    MODEL_MISMATCH there, with the residual in its evidence; not on its relay siblings (7-16
    kPa, dragged by the shared valve) nor on the steer wheels (3 kPa), nor on a healthy
    6x4's wheels (2-3 kPa)."""
    from airbrake_diag.replay import replay_file

    logs = Path(__file__).resolve().parents[1] / "replay_logs" / "vehicle"
    summary, _, _ = replay_file(logs / log, None, diagnostics=True)
    raised = [f for f in summary.diagnostics["faults"] if f["code"] == "MODEL_MISMATCH"]
    assert {f["chamber"] for f in raised} == mismatched
    for f in raised:
        assert "lockstep model residual" in f["detail"] and "kPa RMS" in f["detail"]
        rms = float(f["detail"].split("residual ", 1)[1].split(" kPa", 1)[0])
        assert rms > 100.0, f["detail"]


def _feed_arrays_slice_by_slice(slices) -> tuple:
    """The plain definition of ``feed_arrays`` before thinning: every slice's rows of every
    record it names, in order (the reference for the vectorised one)."""
    parts = []
    for sl in slices:
        v = sl.valve
        for rec in sl.records:
            rt = rec.t_s
            a = int(np.searchsorted(rt, sl.t_from_s, side="right"))
            b = int(np.searchsorted(rt, sl.t_to_s + 1e-12, side="right"))
            if b > a:
                parts.append((rt[a:b], rec.supply_pa[a:b, v],
                              (rec.phase[a:b, v] == 2.0).astype(np.float64),
                              rec.lift_in[a:b, v], rec.lift_ex[a:b, v], rec.ctrl_pa[a:b, v],
                              rec.p_pa[a:b][:, sl.outputs], rec.supply_pa[a:b, 0]))
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(8))


def test_feed_arrays_are_every_slices_rows_once(tractor):
    """The feed of a run of slices holds each slice's rows exactly once, as the
    slice-by-slice definition, with a gap where frames had no feed (100 Hz: not thinned)."""
    frames = simulate_vehicle(tractor, "snap_100", seed=1).bus.frames
    _, est = _estimates(tractor, frames)
    slices = [e.feed for e in est if e.chamber_id == "drive1_left" and e.feed is not None]
    for run in (slices[:300], slices[:120] + slices[150:300]):
        got = feed_arrays(run)
        want = _feed_arrays_slice_by_slice(run)
        assert np.all(np.diff(got[0]) > 0.0)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)
