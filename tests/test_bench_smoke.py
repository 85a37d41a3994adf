"""benchmarks/bench_model.py works, and its solve_ivp integration agrees with our RK4.

The benchmark's own functions run on a short case. No timing is asserted (the figures depend on
the machine and its load); what is asserted is that the script runs end to end, and that two
independent integrators of the one right-hand side -- the kernel's fixed-step RK4 and scipy's
adaptive solve_ivp driving the kernel's ``mass_flows`` through ``bench_model._ivp_rhs`` -- give
the same chamber pressure trace.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from airbrake_diag.model import BrakeModel, Faults
from airbrake_diag.sim.scenarios import PLUNGER_TRAVEL_FULL_M, InputSeries, full_force_n
from airbrake_diag.units import PSI_PA

BENCH_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_model.py"

#: RK4 (dt = 1e-4 s) against solve_ivp at rtol = 1e-10, max |delta P| [Pa]. Justification: the
#: RK4's own error, against a DOP853 rtol = 1e-13 reference that Radau at rtol = 1e-12 confirms
#: to < 1e-3 Pa, is ~1e-3 Pa on snap_100's first 2 s and ~0.4 Pa on apply_exhaust_80's (its
#: ramped release, the worst window the benchmark has); solve_ivp at rtol = 1e-10 is within
#: ~0.01 Pa of the reference. On the short case here the two differ by ~3e-4 Pa (default) and
#: ~1.5 Pa with the reservoir and secondary circuit live, an error of the RK4 of first order in
#: dt (the kernel updates its discrete states between steps: the governor switches one step
#: late, the moving reservoir reference is re-taken per step; at dt = 1e-5 s the chamber's
#: difference is 10x smaller). 5 Pa (7e-6 of the 690 kPa range) keeps >= 3x headroom
#: over those, while a modelling mismatch between the two integrations shows at the kPa level:
#: the negative control below (1 % less discharge coefficient) moves the trace by ~7 kPa.
AGREEMENT_PA = 5.0


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_model", BENCH_PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def short_case(params):
    """0.6 s at 1 kHz: rest, snap full application from 100 psig at 5 ms, the chamber
    through push-out, stroke and shoe contact up to supply and held there, released in one
    sample at 0.5 s. Every regime of the right-hand side, including both square-root
    equilibria (at supply with the inlet open, at atmosphere with the exhaust open)."""
    supply = params.flow.p_atm_pa + 100.0 * PSI_PA
    t = np.arange(601) / 1000.0
    on = (t >= 0.005) & (t < 0.5)
    force = np.where(on, full_force_n(params, supply), 0.0)
    plunger = np.where(on, PLUNGER_TRAVEL_FULL_M, 0.0)
    return InputSeries(t, force, plunger, np.full_like(t, supply), "short_snap")


def _configs(params):
    """The default configuration, and one with every optional state live: the secondary
    circuit, a reservoir with the compressor cutting in at once, and a primary leak."""
    live = (params.replace_section("secondary", enabled=True)
            .replace_section("supply", mode="reservoir", compressor_enabled=True,
                             governor_cut_in_pa=800e3)
            .with_faults(Faults(leak_area_m2=2e-7)))
    return {"default": params, "secondary+reservoir+leak": live}


@pytest.mark.parametrize("config", ["default", "secondary+reservoir+leak"])
def test_rk4_and_solve_ivp_agree(bench, params, short_case, config):
    """Two independent integrators of one right-hand side give one trace (within 5 Pa)."""
    prm = _configs(params)[config]
    p_series, steps = bench.rk4_run_series(prm, short_case)
    p_lock, steps_lock = bench.rk4_lockstep(prm, short_case)
    assert steps == steps_lock == 10 * (len(short_case.t_s) - 1)
    model = BrakeModel(prm, supply_pa=short_case.supply_pa[0])
    series = model.run_series(short_case.t_s, short_case.pedal_force_n, short_case.plunger_m,
                              short_case.supply_pa)
    supply = short_case.supply_pa[0]
    # the case does what it claims: up to (nearly) supply, held, then exhausted
    assert p_series.max() > supply - 30e3
    assert p_series[-1] < supply - 300e3
    methods = ("RK45", "Radau") if config == "default" else ("RK45",)
    for method in methods:
        run = bench.solve_ivp_series(prm, short_case, method, 1e-10)
        assert run.calls == len(short_case.t_s) - 1
        assert run.warnings == 0
        traces = [(p_series, run.chamber_pa), (p_lock, run.chamber_pa),
                  (series.secondary_chamber_pa, run.secondary_pa),
                  (series.supply_pa, run.supply_pa)]
        for ours, theirs in traces:
            diff = np.max(np.abs(ours - theirs))
            assert diff <= AGREEMENT_PA, f"{method}: RK4 and solve_ivp differ by {diff:.3g} Pa"
    if config != "default":  # the optional states really moved
        assert np.ptp(series.secondary_chamber_pa) > 100e3
        assert np.ptp(series.supply_pa) > 1e3


def test_agreement_tolerance_discriminates(bench, params, short_case):
    """Negative control: 1 % less discharge coefficient moves the trace far beyond 5 Pa."""
    changed = params.replace_section("flow", c_d=params.flow.c_d * 0.99)
    p_rk4, _ = bench.rk4_run_series(params, short_case)
    run = bench.solve_ivp_series(changed, short_case, "RK45", 1e-10)
    assert np.max(np.abs(p_rk4 - run.chamber_pa)) > 200.0 * AGREEMENT_PA


def test_tolerance_search_and_throughput(bench, params, short_case):
    case = bench.window(short_case, 0.2)
    reference = bench.reference_solution(params, case)
    assert reference.check_diff_kpa < 1e-5  # DOP853 1e-13 against Radau 1e-12
    target_kpa = 1e-3
    match = bench.match_tolerance(params, case, "RK45", reference.chamber_pa, target_kpa,
                                  repeats=2)
    assert match.matched and match.error_kpa <= target_kpa
    assert [t["rtol"] for t in match.tries][0] == bench.RTOL_START
    assert all(t["matched"] == (t["error_kpa"] <= target_kpa) for t in match.tries)
    assert len(match.timing.cpu_s) == 2 and match.ms_per_sim_s > 0.0
    for path in bench.RK4_PATHS:
        thr = bench.time_rk4(params, case, path, repeats=2)
        assert thr.steps == 10 * (len(case.t_s) - 1)
        assert len(thr.timing.cpu_s) == 2 and thr.steps_per_s > 0.0


def test_main_quick_runs_and_writes_json(bench, tmp_path, capsys):
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    out_file = tmp_path / "bench.json"
    assert bench.main(["--quick", "--json", str(out_file)]) == 0
    printed = capsys.readouterr().out
    assert "Verdicts" in printed and "solve_ivp" in printed
    if affinity is not None:
        assert os.sched_getaffinity(0) == affinity  # the pin is undone
    data = json.loads(out_file.read_text())
    assert {row["path"] for row in data["throughput"]} == {"run_series", "lockstep"}
    assert all(row["rk4_steps"] > 0 and row["ms_per_sim_s"] > 0 for row in data["throughput"])
    assert set(data["verdicts"]["realtime"]) == {"run_series", "lockstep"}
    for w in data["windows"]:
        assert w["target_kpa"] >= max(w["ours"]["run_series"]["error_kpa"],
                                      w["ours"]["lockstep"]["error_kpa"])
        assert {m["method"] for m in w["solve_ivp"]} == {"RK45", "LSODA"}
        for m in w["solve_ivp"]:
            assert m["error_kpa"] is not None and m["tries"]
            if m["matched"]:
                assert m["error_kpa"] <= w["target_kpa"]
