"""The diagnostics stage end to end: simulator frames -> Pipeline -> Diagnostics (all pure).

Every case plays the frames of a simulated plant with a known fault (or none) through the same
Pipeline.step / Diagnostics.consume path as replay and the daemon, and checks the fault edges a
driver or an inspector would see: which code, which chamber, which DM1 SPN/FMI (from the
catalogue, not from this file), and that nothing else is raised. Plants, sensors and seeds are
fixed, so every run is deterministic.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from airbrake_diag.canbus.codec import FrameCodec
from airbrake_diag.diagnostics.engine import ApplicationReport, Diagnostics
from airbrake_diag.diagnostics.estimator import Estimate
from airbrake_diag.diagnostics.faults import FaultEdge, load_catalogue
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.records import RawFrame
from airbrake_diag.sim.faults import FaultSpec, apply_to_inputs, apply_to_params
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import InputSeries, build_scenario, snap_cycles
from airbrake_diag.sim.sensors import SensorSpec
from airbrake_diag.units import PSI_PA
from airbrake_diag.vehicle import config_dir, load_vehicle

NOISE = SensorSpec(noise_std=0.3)   # the replay logs' sensor: 0.3 kPa white noise
PSI_KPA = PSI_PA / 1000.0
CATALOGUE = load_catalogue(config_dir() / "faults.toml")


# ------------------------------------------------------------------ helpers
@pytest.fixture(scope="module")
def bench():
    return load_vehicle()


def diagnose(vehicle, frames: list[RawFrame]):
    """Frames through a fresh Pipeline and Diagnostics; (diagnostics, every record it made)."""
    pipeline = Pipeline(vehicle)
    diag = Diagnostics(vehicle)
    out: list = []
    for f in frames:
        records = pipeline.step(f)
        if records:
            out.extend(diag.consume(records))
    out.extend(diag.finish(frames[-1].t_ns))
    return diag, out


def simulate(vehicle, inputs, spec: FaultSpec | None = None, *, reservoir=False,
             sensor=NOISE, seed=7, chamber=None):
    """Frames of ``vehicle`` with ``spec`` on ``chamber`` (default the first)."""
    c = chamber or vehicle.chambers[0]
    params = vehicle.model_for(c)
    if reservoir:
        params = params.replace_section("supply", mode="reservoir")
    plant = apply_to_params(params, spec) if spec else params
    if spec is not None:
        inputs = apply_to_inputs(inputs, params, spec)
    return simulate_frames(vehicle, inputs, plant={c.id: plant}, sensor=sensor, seed=seed)


def cycles(vehicle, n: int, supply_psig: float = 100.0):
    return snap_cycles(vehicle.model_for(vehicle.chambers[0]), supply_psig, cycles=n)


def codes(diag) -> list[tuple[str, str | None, bool]]:
    return [(e.code, e.chamber_id, e.raised) for e in diag.edges]


def expected_dtc(code: str, chamber_index: int | None = 0) -> tuple[int, int, str]:
    fd = CATALOGUE[code]
    return fd.spn_for(chamber_index if fd.per_chamber else None), fd.fmi, fd.severity


def check_edge_against_catalogue(edge: FaultEdge, chamber_index: int | None = 0) -> None:
    spn, fmi, severity = expected_dtc(edge.code, chamber_index)
    assert (edge.spn, edge.fmi, edge.severity) == (spn, fmi, severity), edge


def constant_inputs(vehicle, supply_psig, duration_s: float, rate_hz=1000.0) -> InputSeries:
    """Released brake, supply at ``supply_psig`` [psig] (a number or a function of t [s])."""
    p = vehicle.model_for(vehicle.chambers[0])
    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    psig = supply_psig(t) if callable(supply_psig) else np.full(n, float(supply_psig))
    return InputSeries(t, np.zeros(n), np.zeros(n), p.flow.p_atm_pa + psig * PSI_PA, "const")


def rewrite_chamber(vehicle, frames, t_from_s, t_to_s, kpa):
    """Chamber frames between ``t_from_s`` and ``t_to_s`` of the log read ``kpa`` instead
    (counter kept, so only the value is wrong)."""
    codec = FrameCodec(vehicle)
    t0 = frames[0].t_ns
    sa = vehicle.chambers[0].source_address
    out = []
    for f in frames:
        rel = (f.t_ns - t0) * 1e-9
        if t_from_s <= rel < t_to_s and (f.arbitration_id & 0xFF) == sa:
            d = codec.decode(f)
            if d is not None and getattr(d, "kind", None) == "chamber":
                arb, data = codec.encode_chamber(kpa, d.counter, sa)
                f = dataclasses.replace(f, arbitration_id=arb, data=data)
        out.append(f)
    return out


# ------------------------------------------------------------------ shared runs
@pytest.fixture(scope="module")
def pushrod_run(bench):
    """The three-application inspection sequence of replay_logs/pushrod_50mm.mcap."""
    sim = simulate(bench, cycles(bench, 3), FaultSpec(pushrod_contact_stroke_m=0.0508))
    return diagnose(bench, sim.frames)


# ------------------------------------------------------------------ no false alarms
@pytest.mark.parametrize("perturb_seed", [None, 1, 2, 3])
def test_fault_free_and_perturbed_plants_raise_nothing(bench, perturb_seed):
    spec = (FaultSpec(perturb_fraction=0.05, seed=perturb_seed)
            if perturb_seed is not None else None)
    sim = simulate(bench, cycles(bench, 2), spec, seed=perturb_seed or 0)
    diag, _ = diagnose(bench, sim.frames)
    assert diag.edges == []
    assert diag.faults.active() == []
    # the applications were really seen and judged (a stage that saw nothing raises nothing)
    apps = diag.applications
    assert len(apps) == 2
    assert all(a.application.apply_verdict == "pass" and a.application.release_verdict
               == "pass" for a in apps)
    assert all(a.fit_stroke_mm is not None for a in apps)
    # stroke within the SAE J1953 indicator tolerance of the Table I 25.4 mm
    assert all(abs(a.stroke_mm - 25.4) < 3.8 for a in apps)


def test_fault_free_reservoir_supply_raises_nothing_and_sees_no_leak(bench):
    sim = simulate(bench, cycles(bench, 2), FaultSpec(perturb_fraction=0.05, seed=4),
                   reservoir=True)
    diag, _ = diagnose(bench, sim.frames)
    assert diag.edges == []
    est = diag.estimates()["front_left"]
    assert est["leak_observable"] is True and est["leak_observations"] == 2
    assert est["leak_psi_min_at_90psi"] < 1.0


# ------------------------------------------------------------------ each fault kind
def test_pushrod_out_of_adjustment_raises_only_pushrod_after_two_applications(pushrod_run):
    diag, _ = pushrod_run
    assert codes(diag) == [("PUSHROD_OUT_OF_ADJUSTMENT", "front_left", True)]
    (edge,) = diag.edges
    check_edge_against_catalogue(edge)
    assert edge.spn == 520193 and edge.fmi == 7   # the DTC named in the issue
    raise_n = CATALOGUE["PUSHROD_OUT_OF_ADJUSTMENT"].raise_n
    # raised at the end of the raise_n-th application, not before
    assert edge.t_ns == diag.applications[raise_n - 1].t_ns
    (active,) = diag.faults.active()
    assert (active.code, active.chamber_id, active.occurrences) == (
        "PUSHROD_OUT_OF_ADJUSTMENT", "front_left", 1)
    final = diag.estimates()["front_left"]
    assert final["stroke_mm"] == pytest.approx(50.8, abs=1.5)
    assert final["stroke_mm"] > final["stroke_limit_mm"] == pytest.approx(44.45)


def test_one_faulty_application_alone_does_not_raise_pushrod(bench):
    sim = simulate(bench, cycles(bench, 1), FaultSpec(pushrod_contact_stroke_m=0.0508))
    diag, _ = diagnose(bench, sim.frames)
    (app,) = diag.applications
    # the evidence is there (the fit sees the long stroke) ...
    assert app.fit_stroke_mm == pytest.approx(50.8, abs=1.5)
    assert app.fit_stroke_mm > app.stroke_limit_mm
    # ... but one application is never enough
    assert CATALOGUE["PUSHROD_OUT_OF_ADJUSTMENT"].raise_n >= 2
    assert diag.edges == []


def test_pushrod_on_the_second_chamber_names_that_chamber_and_its_spn(bench):
    c0 = bench.chambers[0]
    c1 = dataclasses.replace(c0, id="front_right", source_address=0x22)
    two = dataclasses.replace(bench, chambers=(c0, c1))
    sim = simulate(two, cycles(two, 2), FaultSpec(pushrod_contact_stroke_m=0.0508),
                   chamber=c1)
    diag, _ = diagnose(two, sim.frames)
    assert codes(diag) == [("PUSHROD_OUT_OF_ADJUSTMENT", "front_right", True)]
    check_edge_against_catalogue(diag.edges[0], chamber_index=1)
    assert diag.edges[0].spn == 520193 + 16


def _truth_apply_time_s(sim, inputs) -> float:
    """The plant's own apply time of the first application: first movement to 60 psi."""
    t_move = float(inputs.t_s[np.argmax(inputs.pedal_force_n > 0)])
    t = sim.truth_t_s["front_left"]
    p = sim.truth_kpa["front_left"]
    k = np.argmax((t > t_move) & (p >= 60.0 * PSI_KPA))
    return float(t[k] - t_move)


def test_restricted_flow_raises_restricted_flow_and_the_slow_apply_the_plant_really_has(
        bench):
    inputs = cycles(bench, 2)
    sim = simulate(bench, inputs, FaultSpec(flow_area_scale=0.5))
    diag, _ = diagnose(bench, sim.frames)
    truth_apply = _truth_apply_time_s(sim, inputs)
    expected = {("RESTRICTED_FLOW", "front_left", True)}
    if truth_apply > 0.45:   # FMVSS 121 S5.3.3
        expected.add(("SLOW_APPLY", "front_left", True))
    assert truth_apply > 0.45   # (the fixture is meant to have both)
    assert set(codes(diag)) == expected and len(diag.edges) == len(expected)
    for e in diag.edges:
        check_edge_against_catalogue(e)
    assert diag.estimates()["front_left"]["flow_scale"] == pytest.approx(0.5, abs=0.05)
    # the stroke is not mistaken for the restriction
    assert diag.estimates()["front_left"]["stroke_mm"] == pytest.approx(25.4, abs=2.0)


def test_leak_with_a_reservoir_supply_raises_only_leak(bench):
    sim = simulate(bench, cycles(bench, 2), FaultSpec(leak_rate_psi_per_min=6.0),
                   reservoir=True)
    diag, _ = diagnose(bench, sim.frames)
    assert codes(diag) == [("LEAK", "front_left", True)]
    check_edge_against_catalogue(diag.edges[0])
    observed = [a.leak_observed_psi_min for a in diag.applications]
    assert all(o is not None and o == pytest.approx(6.0, abs=0.6) for o in observed)
    est = diag.estimates()["front_left"]
    assert est["leak_psi_min_at_90psi"] == pytest.approx(6.0, abs=0.6)


def test_a_leak_below_the_limit_is_measured_but_not_raised(bench):
    sim = simulate(bench, cycles(bench, 2), FaultSpec(leak_rate_psi_per_min=1.5),
                   reservoir=True)
    diag, _ = diagnose(bench, sim.frames)
    assert diag.edges == []
    est = diag.estimates()["front_left"]
    assert est["leak_psi_min_at_90psi"] == pytest.approx(1.5, abs=0.5)


def test_a_regulated_supply_is_not_taken_for_a_reservoir(bench):
    # a regulated supply makes the leak up: it is not observable, and nothing is invented
    sim = simulate(bench, cycles(bench, 2), FaultSpec(leak_rate_psi_per_min=6.0))
    diag, _ = diagnose(bench, sim.frames)
    assert [a.leak_observed_psi_min for a in diag.applications] == [None, None]
    assert diag.estimates()["front_left"]["leak_observable"] is False
    assert "LEAK" not in {e.code for e in diag.edges}


def test_low_supply_55_psig_raises_both_supply_warnings_vehicle_wide(bench):
    inputs = build_scenario("apply_exhaust_70", bench.model)
    sim = simulate(bench, inputs, FaultSpec(low_supply_psig=55.0))
    diag, _ = diagnose(bench, sim.frames)
    assert sorted(codes(diag)) == [("LOW_SUPPLY_PRESSURE", None, True),
                                   ("LOW_SUPPLY_PRESSURE_CRITICAL", None, True)]
    for e in diag.edges:
        check_edge_against_catalogue(e, None)
    assert {(e.spn, e.fmi) for e in diag.edges} == {(46, 18), (46, 1)}


def test_supply_between_55_and_60_psig_is_a_warning_only(bench):
    sim = simulate(bench, constant_inputs(bench, 58.0, 3.0))
    diag, _ = diagnose(bench, sim.frames)
    assert codes(diag) == [("LOW_SUPPLY_PRESSURE", None, True)]
    # raised after raise_s of the condition, not on the first low sample
    rel = (diag.edges[0].t_ns - diag.t0_ns) * 1e-9
    assert rel >= CATALOGUE["LOW_SUPPLY_PRESSURE"].raise_s


def test_low_supply_clears_when_the_supply_is_back_for_longer_than_clear_s(bench):
    t_back = 4.0
    inputs = constant_inputs(bench, lambda t: np.where(t < t_back, 55.0, 100.0), 11.0)
    sim = simulate(bench, inputs)
    diag, _ = diagnose(bench, sim.frames)
    by = {(e.code, e.raised): e for e in diag.edges}
    assert set(by) == {("LOW_SUPPLY_PRESSURE", True), ("LOW_SUPPLY_PRESSURE", False),
                       ("LOW_SUPPLY_PRESSURE_CRITICAL", True),
                       ("LOW_SUPPLY_PRESSURE_CRITICAL", False)}
    for code in ("LOW_SUPPLY_PRESSURE", "LOW_SUPPLY_PRESSURE_CRITICAL"):
        cleared = (by[(code, False)].t_ns - diag.t0_ns) * 1e-9
        clear_s = CATALOGUE[code].clear_s
        assert t_back + clear_s <= cleared < t_back + clear_s + 0.1
    assert diag.faults.active() == []
    # the summary pairs each raise with its clear
    s = diag.summary()
    assert all(f["cleared_at_s"] is not None and f["cleared_at_s"] > f["raised_at_s"]
               for f in s["faults"])


def test_a_stale_chamber_sensor_raises_sensor_stale_and_clears_when_frames_return(bench):
    inputs = build_scenario("apply_exhaust_90", bench.model)
    sim = simulate(bench, inputs, sensor=SensorSpec(noise_std=0.3, gap_s=(0.5, 1.2)))
    diag, _ = diagnose(bench, sim.frames)
    assert codes(diag) == [("SENSOR_STALE", "front_left", True),
                           ("SENSOR_STALE", "front_left", False)]
    check_edge_against_catalogue(diag.edges[0])
    raised, cleared = ((e.t_ns - diag.t0_ns) * 1e-9 for e in diag.edges)
    fd = CATALOGUE["SENSOR_STALE"]
    assert 0.5 + fd.raise_s <= raised < 1.2
    assert cleared >= 1.2 + fd.clear_s


def test_short_out_of_range_chamber_values_raise_out_of_range_and_clear(bench):
    inputs = build_scenario("apply_exhaust_90", bench.model)
    frames = simulate(bench, inputs).frames
    frames = rewrite_chamber(bench, frames, 0.5, 0.8, 2000.0)   # above the 1500 kPa range
    diag, _ = diagnose(bench, frames)
    assert codes(diag) == [("SENSOR_OUT_OF_RANGE", "front_left", True),
                           ("SENSOR_OUT_OF_RANGE", "front_left", False)]
    check_edge_against_catalogue(diag.edges[0])
    raised, cleared = ((e.t_ns - diag.t0_ns) * 1e-9 for e in diag.edges)
    fd = CATALOGUE["SENSOR_OUT_OF_RANGE"]
    assert 0.5 + fd.raise_s <= raised < 0.8
    assert cleared >= 0.8 + fd.clear_s


def test_out_of_range_from_the_first_frame_raises_only_out_of_range(bench):
    inputs = build_scenario("apply_exhaust_90", bench.model)
    sim = simulate(bench, inputs, sensor=SensorSpec(noise_std=0.3, bias=1700.0))
    diag, _ = diagnose(bench, sim.frames)
    assert codes(diag) == [("SENSOR_OUT_OF_RANGE", "front_left", True)]


def test_out_of_range_after_valid_frames_raises_only_out_of_range(bench):
    inputs = build_scenario("apply_exhaust_90", bench.model)
    sim = simulate(bench, inputs, sensor=SensorSpec(noise_std=0.3, stuck_from_s=0.5,
                                                    stuck_value=2000.0))
    diag, _ = diagnose(bench, sim.frames)
    assert codes(diag) == [("SENSOR_OUT_OF_RANGE", "front_left", True)]


def test_a_stuck_chamber_sensor_raises_only_sensor_stuck(bench):
    inputs = build_scenario("apply_exhaust_90", bench.model)
    sim = simulate(bench, inputs, sensor=SensorSpec(noise_std=0.3, stuck_from_s=1.0))
    diag, _ = diagnose(bench, sim.frames)
    assert codes(diag) == [("SENSOR_STUCK", "front_left", True)]
    check_edge_against_catalogue(diag.edges[0])
    # it sticks at 1.0 s, during the hold: only the release (1.8 s) makes the model move
    # away from it, and then raise_s must pass
    rel = (diag.edges[0].t_ns - diag.t0_ns) * 1e-9
    assert rel >= 1.8 + CATALOGUE["SENSOR_STUCK"].raise_s


# ------------------------------------------------------------------ clock and robustness
def test_frames_restarting_clock_jump_back_neither_crashes_nor_raises(bench):
    frames = simulate(bench, cycles(bench, 2), seed=1).frames
    t0 = frames[0].t_ns
    cut = next(i for i, f in enumerate(frames) if f.t_ns - t0 > 5.0e9)  # mid application 2
    diag, _ = diagnose(bench, frames[:cut] + frames)   # the log restarts from its beginning
    assert diag.edges == []
    # the applications after the restart are detected and judged as before
    after = [a for a in diag.applications if a.application.t_start_ns >= t0
             and a.application.complete and a.application.apply_verdict == "pass"]
    assert len(after) >= 3   # first app, then both again after the restart
    summary = diag.summary()
    json.dumps(summary, allow_nan=False)


def test_a_faulty_plant_across_a_clock_jump_still_raises_once(bench):
    frames = simulate(bench, cycles(bench, 2), FaultSpec(pushrod_contact_stroke_m=0.0508),
                      seed=3).frames
    diag, _ = diagnose(bench, frames + frames)
    assert codes(diag) == [("PUSHROD_OUT_OF_ADJUSTMENT", "front_left", True)]


def test_a_stale_chamber_clears_after_the_log_restarts_with_its_frames(bench):
    inputs = build_scenario("apply_exhaust_90", bench.model)
    gap = simulate(bench, inputs, sensor=SensorSpec(noise_std=0.3, gap_s=(1.0, 3.5))).frames
    healthy = simulate(bench, inputs).frames     # the log restarts; the chamber is back
    diag, _ = diagnose(bench, gap + healthy)
    assert codes(diag)[0] == ("SENSOR_STALE", "front_left", True)
    assert codes(diag)[-1] == ("SENSOR_STALE", "front_left", False)
    assert diag.faults.active() == []


# ------------------------------------------------------------------ outputs
def test_summary_is_strict_json_with_the_documented_keys(pushrod_run):
    diag, _ = pushrod_run
    s = diag.summary()
    text = json.dumps(s, allow_nan=False)      # NaN or inf would make invalid JSON
    back = json.loads(text)
    assert {"faults", "applications", "chambers"} <= set(back)
    (fault,) = back["faults"]
    assert {"code", "chamber", "severity", "raised_at_s", "cleared_at_s"} <= set(fault)
    assert (fault["code"], fault["chamber"], fault["severity"], fault["cleared_at_s"]) == (
        "PUSHROD_OUT_OF_ADJUSTMENT", "front_left", "red", None)
    assert fault["raised_at_s"] == pytest.approx(
        (diag.edges[0].t_ns - diag.t0_ns) * 1e-9)
    assert len(back["applications"]) == 3
    for a in back["applications"]:
        assert {"start_s", "end_s", "peak_kpa", "apply_time_s", "apply_verdict",
                "release_time_s", "release_verdict", "stroke_mm", "leak_psi_min"} <= set(a)
        assert 0.0 <= a["start_s"] < a["end_s"]
        assert a["apply_verdict"] in ("pass", "fail", "n/a")
    ch = back["chambers"]["front_left"]
    for key in ("stroke_mm", "stroke_sigma_mm", "leak_psi_min_at_90psi", "leak_sigma_psi_min",
                "flow_scale", "flow_sigma"):
        assert isinstance(ch[key], float) and math.isfinite(ch[key]), key
    assert ch["stroke_sigma_mm"] > 0


def test_records_are_estimates_applications_and_edges(pushrod_run):
    diag, out = pushrod_run
    kinds = {type(r) for r in out}
    assert kinds == {Estimate, ApplicationReport, FaultEdge}
    assert [r for r in out if type(r) is FaultEdge] == diag.edges
    assert [r for r in out if type(r) is ApplicationReport] == diag.applications
    est = [r for r in out if type(r) is Estimate]
    assert all(math.isfinite(e.nis) and e.innovation_var_kpa2 > 0 for e in est)


def test_two_runs_are_identical(bench):
    frames = simulate(bench, cycles(bench, 1), FaultSpec(flow_area_scale=0.8), seed=5).frames
    d1, out1 = diagnose(bench, frames)
    d2, out2 = diagnose(bench, frames)
    assert out1 == out2
    assert json.dumps(d1.summary()) == json.dumps(d2.summary())


def test_a_biased_sensor_is_a_model_mismatch_and_a_healthy_one_is_not(bench):
    """MODEL_MISMATCH: a chamber sensor that reads 40 kPa on a released brake (a drifted
    offset, still in range and still noisy, so neither out of range nor stuck) leaves
    innovations the parameters cannot explain: raised after its 5 s debounce. The same
    released brake with a healthy sensor raises nothing."""
    inputs = constant_inputs(bench, 100.0, 9.0)
    diag, _ = diagnose(bench, simulate(bench, inputs, sensor=SensorSpec(noise_std=0.3,
                                                                       bias=40.0)).frames)
    assert codes(diag) == [("MODEL_MISMATCH", "front_left", True)]
    edge = diag.edges[0]
    check_edge_against_catalogue(edge)
    assert 5.0 <= (edge.t_ns - diag.t0_ns) * 1e-9 < 8.0
    healthy, _ = diagnose(bench, simulate(bench, inputs).frames)
    assert codes(healthy) == []
