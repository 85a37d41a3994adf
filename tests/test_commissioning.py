"""Commissioning and baseline-relative diagnosis (issue 9), against a truck that is not our model.

The plant of the end-to-end cases is ``airbrake_diag.sim.truck``: its own compiled code, a hose
volume with its own orifice in front of the chamber (two volumes where the thesis lumps V_o1),
a transport delay on the valve's delivery, push-rod friction drawn per application. The
"long hose" truck has twice the bench's hose, an 8 ms delay, a 20 % stronger return spring and
up to 20 N of breakaway friction; its healthy push rod is 38 mm (1.5 in).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from airbrake_diag.diagnostics.baseline import FORMAT_VERSION, Baseline
from airbrake_diag.diagnostics.commissioning import (
    CommissioningConfig,
    commission_chamber,
    commission_frames,
    diagnose_for_commissioning,
)
from airbrake_diag.diagnostics.engine import Diagnostics
from airbrake_diag.diagnostics.robust import FitEntry, FitWindow
from airbrake_diag.diagnostics.transient_fit import Transient, TransientModel, fit_baseline
from airbrake_diag.errors import CommissioningError
from airbrake_diag.io.baseline_file import baseline_json, load_baseline, save_baseline
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.replay import replay_frames
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.sim.sensors import SensorSpec
from airbrake_diag.sim.truck import simulate_truck_frames
from airbrake_diag.vehicle import load_vehicle

SENSOR = SensorSpec(noise_std=0.3, quantum=0.1)
PARAMETER_FAULTS = {"PUSHROD_OUT_OF_ADJUSTMENT", "RESTRICTED_FLOW", "LEAK"}


@pytest.fixture(scope="module")
def bench():
    return load_vehicle()


@pytest.fixture(scope="module")
def baseline(truck_vehicle, long_hose, snap_cycles_100):
    bus = simulate_truck_frames(truck_vehicle, snap_cycles_100, long_hose, sensor=SENSOR, seed=1)
    return commission_frames(truck_vehicle, bus.frames, {"front_left": 38.0},
                             created_at="2026-12-17T08:00:00+00:00", software_version="test")


def diagnose(vehicle, frames, baseline=None):
    pipeline = Pipeline(vehicle)
    diag = Diagnostics(vehicle, baseline=baseline)
    for f in frames:
        records = pipeline.step(f)
        if records:
            diag.consume(records)
    diag.finish(frames[-1].t_ns)
    return diag.summary()


def fault_codes(summary) -> set[str]:
    return {f["code"] for f in summary["faults"]}


# ------------------------------------------------------------------ the fit itself
def test_baseline_fit_separates_dead_volume_flow_preload_and_delay(bench):
    """Known stroke, five noisy applications of a lumped plant with twice the dead volume,
    70 % of the flow, 20 % more preload and a 15 ms delay: each comes back."""
    prm = bench.model_for(bench.chambers[0])
    sc = build_scenario("snap_100", prm)
    i0 = int(np.argmax(sc.pedal_force_n > 1.0))
    sl = slice(i0 - 10, i0 + 700)
    model = TransientModel(prm, 0.0, 5e-4)
    rng = np.random.default_rng(3)
    transients = []
    for _ in range(5):
        z = model.chamber_kpa(38.0, 0.7, sc.t_s[sl], sc.pedal_force_n[sl], sc.plunger_m[sl],
                              sc.supply_pa[sl], prm.flow.p_atm_pa,
                              v_o1_m3=2.0 * prm.chamber.v_o1_m3,
                              f_kbi_n=1.2 * prm.chamber.f_kbi_n, delay_s=0.015)
        z = np.round((z + rng.normal(0.0, 0.3, len(z))) * 10.0) / 10.0
        transients.append(Transient(sc.t_s[sl], sc.pedal_force_n[sl], sc.plunger_m[sl],
                                    sc.supply_pa[sl], z))
    fit = fit_baseline(prm, transients, 38.0, dt_s=5e-4)
    assert fit.v_o1_m3 / prm.chamber.v_o1_m3 == pytest.approx(2.0, rel=0.02)
    assert fit.flow_scale == pytest.approx(0.7, rel=0.02)
    assert fit.f_kbi_n / prm.chamber.f_kbi_n == pytest.approx(1.2, rel=0.02)
    assert fit.delay_s == pytest.approx(0.015, abs=0.001)
    assert fit.rms_kpa < 0.4            # the noise, nothing left unexplained


# ------------------------------------------------- the long-hose truck, end to end
def test_commissioning_learns_the_long_hose_trucks_dead_volume(baseline, long_hose, bench):
    c = baseline.chambers["front_left"]
    truth = long_hose.dead_volume_m3 / bench.model.chamber.v_o1_m3
    assert truth == pytest.approx(1.61, abs=0.01)
    # the lumped V_o1 also absorbs the delay's extra lag: within 30 % of the true dead volume
    assert c.v_o1_m3 / bench.model.chamber.v_o1_m3 == pytest.approx(truth, rel=0.3)
    assert c.stroke_mm == 38.0 and c.stroke_source == "stated"
    assert c.applications == 3
    assert 0.2 < c.noise_kpa < 0.45     # 0.3 kPa noise on a 0.1 kPa quantum, measured at rest
    assert c.delay_s > 0.002            # the line's delay is seen
    assert math.isfinite(c.rms_kpa) and c.rms_kpa < 15.0


@pytest.mark.parametrize("stroke_mm", [38.0, 57.0])
def test_long_hose_truck_against_its_baseline_and_uncommissioned(
        truck_vehicle, long_hose, snap_cycles_100, baseline, stroke_mm):
    """The issue's case: uncommissioned, a healthy long-hose truck read as restricted and its
    57 mm push rod as 28.6 mm. Commissioned, the stroke is within SAE J1953's 3.8 mm and the
    57 mm brake is PUSHROD_OUT_OF_ADJUSTMENT; uncommissioned, no red fault and no
    RESTRICTED_FLOW: the difference from Table I is reported instead."""
    plant = long_hose.with_faults(pushrod_contact_stroke_m=stroke_mm * 1e-3)
    frames = simulate_truck_frames(truck_vehicle, snap_cycles_100, plant, sensor=SENSOR,
                                   seed=2).frames
    comm = diagnose(truck_vehicle, frames, baseline)
    ch = comm["chambers"]["front_left"]
    assert comm["baseline"]["status"] == "commissioned"
    assert abs(ch["stroke_mm"] - stroke_mm) < 3.8
    expect_pushrod = stroke_mm > 44.45 + 6.35
    assert ("PUSHROD_OUT_OF_ADJUSTMENT" in fault_codes(comm)) is expect_pushrod
    assert "RESTRICTED_FLOW" not in fault_codes(comm)
    assert ch["status"] == ("fault" if expect_pushrod else "ok")
    assert ch["spread"]["n"] == 3

    unc = diagnose(truck_vehicle, frames, None)
    assert unc["baseline"]["status"] == "uncommissioned"
    assert not [f for f in unc["faults"] if f["severity"] == "red"]
    assert not fault_codes(unc) & PARAMETER_FAULTS


def test_no_red_fault_uncommissioned_even_where_the_fit_matches(truck_vehicle, snap_cycles_100):
    """Our own model with twice the dead volume (a perfect fit): a 57 mm stroke reads as
    28.5 mm on Table I; reported as a difference with the plausible stroke range, not
    PUSHROD_OUT_OF_ADJUSTMENT, and the halved flow is not RESTRICTED_FLOW."""
    c = truck_vehicle.chambers[0]
    prm = truck_vehicle.model_for(c)
    plant = prm.replace_section("chamber", v_o1_m3=2.0 * prm.chamber.v_o1_m3, x_bmax_m=0.057)
    frames = simulate_frames(truck_vehicle, snap_cycles_100, plant={c.id: plant}, sensor=SENSOR,
                             seed=4).frames
    s = diagnose(truck_vehicle, frames, None)
    ch = s["chambers"]["front_left"]
    assert ch["stroke_mm"] == pytest.approx(28.5, abs=1.0)
    assert ch["flow_scale"] == pytest.approx(0.5, abs=0.03)
    lo, hi = ch["stroke_range_mm"]
    assert lo < 44.45 < hi and lo < 57.0 < hi
    assert not fault_codes(s) & PARAMETER_FAULTS
    text = " ".join(ch["baseline_differences"])
    assert "flow 0.50" in text and "not assessed" in text


# ------------------------------------------------------------------ refusals
def test_refuses_logs_without_a_usable_application(truck_vehicle):
    """The thesis' periodic application never starts from a released chamber: no fit."""
    sc = build_scenario("periodic_70", truck_vehicle.model)
    frames = simulate_frames(truck_vehicle, sc, sensor=SENSOR, seed=1).frames
    with pytest.raises(CommissioningError, match="usable application"):
        commission_frames(truck_vehicle, frames)


def test_refuses_logs_with_faults(truck_vehicle, snap_cycles_100):
    """A leaking chamber is not a known-good brake."""
    from airbrake_diag.sim.faults import FaultSpec, apply_to_params

    c = truck_vehicle.chambers[0]
    prm = truck_vehicle.model_for(c).replace_section("supply", mode="reservoir")
    plant = apply_to_params(prm, FaultSpec(leak_rate_psi_per_min=8.0))
    frames = simulate_frames(truck_vehicle, snap_cycles_100, plant={c.id: plant}, sensor=SENSOR,
                             seed=1).frames
    with pytest.raises(CommissioningError, match="LEAK on front_left"):
        commission_frames(truck_vehicle, frames)


def test_refuses_a_fit_far_above_the_sensor_noise(truck_vehicle, long_hose, snap_cycles_100):
    """A chamber signal the model cannot describe (here 40 kPa of pulsation on top of the
    truck's pressure) is refused with the residual and the noise in the message."""
    frames = simulate_truck_frames(truck_vehicle, snap_cycles_100, long_hose, sensor=SENSOR,
                                   seed=1).frames
    diag = diagnose_for_commissioning(truck_vehicle, frames)
    trs = diag.transients["front_left"]
    bad = [dataclasses.replace(tr, chamber_kpa=tr.chamber_kpa + 40.0 * np.sin(
        2 * np.pi * 7.0 * tr.t_s)) for tr in trs]
    with pytest.raises(CommissioningError, match=r"kPa RMS, \d+x the 0\.\d\d kPa sensor noise"):
        commission_chamber(truck_vehicle, truck_vehicle.chambers[0], bad, 38.0,
                           diag.noise_kpa("front_left"), CommissioningConfig())


def test_refuses_an_implausible_stated_stroke(truck_vehicle, long_hose, snap_cycles_100):
    frames = simulate_truck_frames(truck_vehicle, snap_cycles_100, long_hose, sensor=SENSOR,
                                   seed=1).frames
    with pytest.raises(CommissioningError, match="not a push-rod stroke"):
        commission_frames(truck_vehicle, frames, {"front_left": 380.0})
    with pytest.raises(CommissioningError, match="unknown chambers"):
        commission_frames(truck_vehicle, frames, {"rear_left": 38.0})


# ------------------------------------------------------------------ the file
def test_baseline_file_round_trip_and_bad_files(baseline, tmp_path):
    path = tmp_path / "truck.json"
    save_baseline(baseline, path)
    again = load_baseline(path)
    assert again.chambers == baseline.chambers
    assert again.created_at == "2026-12-17T08:00:00+00:00"
    assert again.describe()["origin"] == str(path)
    data = json.loads(path.read_text())
    assert data["format_version"] == FORMAT_VERSION
    for mutate, message in [
            (lambda d: d.update(format_version=99), "format version 99"),
            (lambda d: d["chambers"]["front_left"].update(v_o1_m3=float("nan")), "finite"),
            (lambda d: d["chambers"]["front_left"].update(v_o1_m3=-1.0), "must be > 0"),
            (lambda d: d["chambers"]["front_left"].update(hose="x"), "unknown keys"),
            (lambda d: d.update(format="something else"), "not an airbrake-diag baseline")]:
        d = json.loads(baseline_json(baseline))
        mutate(d)
        with pytest.raises(CommissioningError, match=message):
            Baseline.from_dict(d, origin="x.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CommissioningError, match="invalid JSON"):
        load_baseline(tmp_path / "junk.json")


def test_the_bench_config_is_judged_on_table1_as_its_baseline(bench):
    s = Diagnostics(bench).summary()
    assert s["baseline"]["status"] == "commissioned"
    assert "Table I" in s["baseline"]["origin"]
    assert s["chambers"]["front_left"]["commissioned"] is True


# ------------------------------------------------------------------ robust combination
def test_fit_window_median_resists_one_outlier_and_follows_a_real_change():
    w = FitWindow(size=5, change_k_sigma=3.0)
    for s in (50.5, 50.9, 50.7, 39.0, 50.8):          # one plateau that wandered: 39 mm
        w.add(FitEntry(s, 1.0, None, 1.5 ** 2, 0.03 ** 2))
    est = w.estimate(1.5, 0.03)
    assert est.stroke_mm == pytest.approx(50.7, abs=0.2) and w.restarts == 0
    assert w.spread(0.0129)["stroke_mm"][0] == 39.0
    w.add(FitEntry(30.0, 1.0, None, 1.5 ** 2, 0.03 ** 2))
    w.add(FitEntry(30.4, 1.0, None, 1.5 ** 2, 0.03 ** 2))   # two in a row: a real change
    assert w.restarts == 1
    assert w.estimate(1.5, 0.03).stroke_mm == pytest.approx(30.2, abs=0.1)


# ------------------------------------------------------------------ poor fits
def test_a_poor_fit_never_raises_a_parameter_fault(bench, snap_cycles_100):
    """A 57 mm push rod seen through a sensor that smears the transient (a 3 Hz low-pass):
    the fits are far worse than the noise, so they are not stroke evidence:
    MODEL_DOES_NOT_FIT, never PUSHROD_OUT_OF_ADJUSTMENT or RESTRICTED_FLOW."""
    c = bench.chambers[0]
    plant = bench.model_for(c).replace_section("chamber", x_bmax_m=0.057)
    frames = simulate_frames(bench, snap_cycles_100, plant={c.id: plant},
                             sensor=SensorSpec(noise_std=0.3, lowpass_hz=3.0), seed=5).frames
    s = diagnose(bench, frames)   # the bench's own baseline (Table I)
    codes = fault_codes(s)
    assert "MODEL_DOES_NOT_FIT" in codes
    assert not codes & PARAMETER_FAULTS
    ch = s["chambers"]["front_left"]
    assert ch["poor_fits"] == 3 and ch["stroke_fits"] == 0
    assert all(a["fit_accepted"] is False for a in s["applications"] if a["fit_rms_kpa"])


# ------------------------------------------------------------------ silent wheels
def test_a_never_heard_chamber_is_missing_not_healthy(bench, snap_cycles_100):
    """A second chamber configured at 0x22 that never sends: SENSOR_MISSING, status silent;
    the first chamber is assessed as usual."""
    c0 = bench.chambers[0]
    two = dataclasses.replace(bench, chambers=(c0, dataclasses.replace(
        c0, id="front_right", source_address=0x22)))
    frames = simulate_frames(bench, snap_cycles_100, sensor=SENSOR, seed=1).frames   # only 0x21
    s = diagnose(two, frames)
    missing = [f for f in s["faults"] if f["code"] == "SENSOR_MISSING"]
    assert [f["chamber"] for f in missing] == ["front_right"]
    assert missing[0]["raised_at_s"] == pytest.approx(2.0, abs=0.05)
    assert "0x22" in missing[0]["detail"]
    assert s["chambers"]["front_right"]["status"] == "silent"
    assert s["chambers"]["front_right"]["frames"] == 0
    assert s["chambers"]["front_left"]["status"] == "ok"


def test_a_short_log_without_a_configured_chamber_still_says_so(bench):
    """A 1 s log (shorter than the 2 s missing timeout) with no frame of the chamber."""
    sc = build_scenario("apply_60", bench.model)
    frames = [f for f in simulate_frames(bench, sc, sensor=SENSOR, seed=1).frames
              if f.arbitration_id & 0xFF != 0x21 and f.t_ns < frames_t0(sc) + 1_000_000_000]
    s = diagnose(bench, frames)
    assert [f["code"] for f in s["faults"]] == ["SENSOR_MISSING"]
    assert s["chambers"]["front_left"]["status"] == "silent"


def frames_t0(sc) -> int:
    from airbrake_diag.sim.frames import FrameSchedule

    return FrameSchedule().t0_ns + int(round(sc.t_s[0] * 1e9))


def test_an_unconfigured_source_address_is_named_in_the_summary(bench, snap_cycles_100):
    """Frames of ABD_Chamber from 0x31, which the vehicle config does not name."""
    c0 = bench.chambers[0]
    two = dataclasses.replace(bench, chambers=(c0, dataclasses.replace(
        c0, id="rear_left", source_address=0x31)))
    frames = simulate_frames(two, snap_cycles_100, sensor=SENSOR, seed=1).frames
    summary = replay_frames(frames, Pipeline(bench), diagnostics=Diagnostics(bench))
    unconfigured = summary.diagnostics["unconfigured_sources"]
    assert [u["source_address"] for u in unconfigured] == [0x31]
    assert "0x31" in unconfigured[0]["text"] and "not configured" in unconfigured[0]["text"]
    assert unconfigured[0]["frames"] > 10_000
