"""Application detection and FMVSS 121 timing against simulated ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from airbrake_diag.diagnostics.applications import ApplicationDetector, TimingCriteria
from airbrake_diag.model import BrakeModel
from airbrake_diag.sim.faults import FaultSpec, apply_to_inputs, apply_to_params
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.units import PSI_PA
from airbrake_diag.vehicle import config_dir


def detect(params, scenario, spec=None, rate_hz=1000.0):
    inputs = build_scenario(scenario, params, rate_hz=rate_hz)
    plant = params
    if spec is not None:
        plant = apply_to_params(params, spec)
        inputs = apply_to_inputs(inputs, params, spec)
    model = BrakeModel(plant, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    det = ApplicationDetector("c", TimingCriteria.from_toml(config_dir() / "fmvss121.toml"))
    gauge_kpa = (r.chamber_pa - params.flow.p_atm_pa) / 1e3
    apps = []
    for i in range(len(r.t_s)):
        a = det.update(int(round(r.t_s[i] * 1e9)), inputs.pedal_force_n[i],
                       inputs.plunger_m[i] * 1e3, gauge_kpa[i])
        if a:
            apps.append(a)
    tail = det.flush(int(round(r.t_s[-1] * 1e9)))
    return apps + ([tail] if tail else []), r, inputs, gauge_kpa


def crossing(t, p, level, after=0.0, rising=True):
    ok = (t >= after) & ((p >= level) if rising else (p <= level))
    return float(t[np.flatnonzero(ok)[0]])


def test_snap_application_timing_matches_the_trace(params):
    apps, r, inputs, p = detect(params, "snap_100")
    assert len(apps) == 1
    a = apps[0]
    assert a.complete and a.rapid_apply and a.rapid_release
    # independent reading of the same trace: first movement at 0.1 s, release at 1.5 s
    t60 = crossing(r.t_s, p, 60 * PSI_PA / 1e3)
    t5 = crossing(r.t_s, p, 5 * PSI_PA / 1e3, after=1.5, rising=False)
    assert a.apply_time_s == pytest.approx(t60 - 0.1, abs=1e-9)
    assert a.release_time_s == pytest.approx(t5 - 1.5, abs=1e-9)
    assert (a.apply_verdict, a.release_verdict, a.fmvss_pass) == ("pass", "pass", True)
    assert a.peak_kpa == pytest.approx(100 * PSI_PA / 1e3, abs=0.01)


def test_restricted_line_fails_the_apply_time(params):
    apps, *_ = detect(params, "snap_100", FaultSpec(flow_area_scale=0.5))
    (a,) = apps
    assert a.apply_time_s > 0.45
    assert a.apply_verdict == "fail" and a.fmvss_pass is False


def test_out_of_adjustment_push_rod_slows_the_apply(params):
    healthy, *_ = detect(params, "snap_100")
    long, *_ = detect(params, "snap_100", FaultSpec(pushrod_contact_stroke_m=0.0508))
    assert long[0].apply_time_s > healthy[0].apply_time_s + 0.1


def test_low_pressure_system_uses_70_percent_of_maximum(params):
    apps, r, inputs, p = detect(params, "snap_100", FaultSpec(low_supply_psig=60.0))
    (a,) = apps
    assert a.peak_kpa == pytest.approx(60 * PSI_PA / 1e3, abs=0.01)
    assert a.apply_threshold_kpa == pytest.approx(0.7 * a.peak_kpa)
    t42 = crossing(r.t_s, p, 0.7 * a.peak_kpa)
    assert a.apply_time_s == pytest.approx(t42 - 0.1, abs=1e-9)


def test_periodic_applications_are_each_detected(params):
    apps, *_ = detect(params, "periodic_70")
    assert len(apps) == 5
    assert all(a.complete and a.apply_verdict == "pass" for a in apps)
    starts = [a.t_start_ns * 1e-9 for a in apps]
    assert np.allclose(np.diff(starts), 1.0, atol=2e-3)


def test_slow_partial_application_is_timed_but_not_judged(params):
    apps, *_ = detect(params, "partial_90")
    (a,) = apps
    assert not a.rapid_apply
    assert a.apply_verdict == "n/a" and a.fmvss_pass is None
    assert a.apply_time_s is not None


def test_open_application_at_end_of_log_is_flushed(params):
    apps, *_ = detect(params, "apply_90")
    (a,) = apps
    assert not a.complete and a.t_release_ns is None and a.release_verdict == "n/a"
