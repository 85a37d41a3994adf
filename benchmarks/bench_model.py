#!/usr/bin/env python3
"""Benchmark: the compiled RK4 brake model against scipy.integrate.solve_ivp on the same equations.

Run ``.venv/bin/python benchmarks/bench_model.py`` (or ``make bench``); ``--json FILE`` also saves
every figure, ``--help`` lists the options. The script exits 0 whether or not a target is met: it
is a benchmark, not a test (``tests/test_bench_smoke.py`` checks that it works, and cross-checks
the two integrators, without timing asserts).

Targets (issue): 1 s of simulated time (10,000 RK4 steps at dt = 1e-4 s) in <= 20 ms on one core,
i.e. >= 50x real time per chamber, and >= 5x faster than solve_ivp integrating the same equations
on the same inputs to the same accuracy, both measured in the same run.

What is timed
-------------
* JIT. The first calls into the numba kernel (a compile, or a load from numba's on-disk cache)
  are made before anything is timed and are printed on their own, with the cache hits/misses.
  Unless ``--no-cold-jit``, a child process also times a compile from an empty cache.
* Our model, on full built-in scenarios (``--scenarios``), two ways: (a) ``BrakeModel.run_series``
  (the whole loop in compiled code); (b) the lockstep a daemon runs: ``set_inputs`` +
  ``advance_to`` + reading ``chamber_pa`` once per 1 kHz input sample, i.e. one compiled call of
  10 RK4 steps per sample with Python in between. Figures: RK4 steps/s, milliseconds per
  simulated second, real-time factor, each the median of ``--repeats`` runs.
* solve_ivp on the first seconds of two scenarios (``--ivp-windows``, default the first 2 s of
  snap_100 and of apply_exhaust_80: rest, a snap or a ramped full application through push-out,
  stroke and shoe contact up to supply pressure, hold, and the release). Our two paths are timed
  on the same windows, so each ratio compares the same inputs in the same run.

"On one core": the process is pinned to one core (``os.sched_setaffinity``; the idlest at start
unless ``--cpu``) and every run is timed twice, by the CPU time of the thread
(``time.thread_time``) and by the wall clock. The verdicts use CPU time, which on a shared machine
(this one runs other jobs) leaves out the time other processes hold the core; on an idle machine
the two agree, and the wall-clock figures are printed alongside. The garbage collector is run
before each timed run.

How solve_ivp integrates the same equations
-------------------------------------------
The kernel's RK4 integrates (4.65) in conservative form, dm/dt = f(P, A_p): the chamber air mass
is the variable and every stage recovers the pressure from it. solve_ivp gets the same thing:
the state is (m_b [, m_sd] [, P_res]) -- the states the configuration makes live; a frozen state
has a zero derivative and would only burden the Jacobian and the error norm -- and the
right-hand side is a small compiled wrapper (``_ivp_rhs``) around the kernel's own functions:
``chamber_pressure_from_mass`` ((4.52) inverted), then ``mass_flows`` (the (4.15)/(4.17)
openings and the (4.66) nozzle flows), called from a Python lambda as solve_ivp requires. Inputs
are held over each input sample (zero-order hold), so solve_ivp is restarted on every input
interval (one call per 1 ms sample): one run across the discontinuous inputs would step over
them. Every call uses solve_ivp's defaults but for method, rtol and atol (``--step-hint`` starts
each call with the previous call's largest step instead: that moves the cost of RK45 and Radau by
some tens of percent either way and can send LSODA into thousands of tiny steps, so it is off by
default).

The discrete states that ``kernel.rk4_step`` updates between its steps are updated here at the
start of every interval, which is the limit of the kernel's per-step rule as dt -> 0:

* x_pe reference of (4.17): the kernel sets it to x_p after every step whose end is not in the
  exhaust phase (``_phase`` of the ``treadle_valve`` openings, with the reference in force).
  Here: at the interval start, with the new inputs and the reference in force; if ``_phase`` is
  not exhaust, the reference becomes x_p. (The kernel's first step of an interval still uses the
  old reference; that lag of one step is part of the RK4 error measured below.)
* stagnation reference (P_o, T_o) of the chamber temperature (4.44): the kernel takes it from the
  openings at the start of each step (atmosphere while x_pv <= 0 < x_ppe, else supply), here
  from the openings at the start of each interval; the masses are re-derived from the pressures
  with that reference at each interval start, as the kernel does at each step start. A supply
  reference that moves inside an interval (the reservoir) is followed continuously, with the
  term that keeps the pressure rather than the mass continuous (the kernel's limit).
* governor (reservoir mode): the kernel's rule at each interval start, and a solve_ivp event
  where the reservoir crosses the cut-in or cut-out inside an interval.
* clamp: the kernel clamps every stage pressure to [min(P_atm, P0), max(P_s, P0)] (P0 at the step
  start); the wrapper clamps the pressure it evaluates the flows at to the same interval (P0 at
  the interval start) and clamps the end state. (4.66) has an infinite slope at the equilibria
  P_b = P_s (inlet open) and P_b = P_atm (exhaust open); unclamped (``--ivp-unclamped``),
  solve_ivp steps across them into reverse flow and back, at the same accuracy (when this was
  written, on the first 2 s of snap_100: RK45 3x slower at rtol 1e-8 and 13x at 1e-10, LSODA
  10x at 1e-9, Radau > 50x at 1e-9).

How "the same accuracy" is established
--------------------------------------
Accuracy is the largest absolute error of the chamber pressure over all 1 kHz samples of a
window [kPa], against a reference solution of the same equations:

1. Reference: solve_ivp DOP853 (explicit, order 8) at rtol = 1e-13, checked against Radau
   (implicit, order 5) at rtol = 1e-12. Their difference is printed: two unrelated methods at
   tolerances near round-off agree to far below every error the reference is used to measure.
   RK4 at dt = 1e-6 s can be printed too (``--fine-rk4``) but is not the reference:
   when this was written its error was larger than that of RK4 at dt = 1e-4 s, because the
   kernel's stroke-phase pressure inversion (``_pressure_from_scaled_mass``) returned about
   1e-12 relative off the root and 100x more steps accumulate 100x more of that.
2. Our error: RK4 at the configured dt (1e-4 s) through run_series and through lockstep, against
   the reference. The target is the larger of the two (and at least twice the reference check's
   difference, so that a target is always resolved by the reference).
3. For each solve_ivp method, rtol goes down from 1e-6 a decade at a time (two while the error is
   > 100x the target) until the error is no worse than the target, then the half decade above
   that first match is tried too; atol = rtol x the scale of each state (the air mass of the
   unstroked chamber at atmosphere, P_atm for the reservoir). Of the matching tolerances, the one
   with the least CPU time is kept. A method that has not matched by rtol = 1e-12 or within
   ``--ivp-budget-s`` is reported as unmatched with its best error, and is left out of the
   verdict.
4. solve_ivp is timed at the kept rtol (median of ``--ivp-repeats`` runs). A ratio is its time
   over ours on the same window; the verdict uses the fastest method matched on every window.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np
import scipy
from scipy.integrate import solve_ivp

from airbrake_diag.model import BrakeModel, ModelParams, kernel, load_params
from airbrake_diag.sim.scenarios import InputSeries, build_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchcore import (  # noqa: E402 - the benchmarks folder is not a package
    Timing,
    _verdict,
    bench_main,
    pin_to_one_core,
    restore_affinity,
    timed,
)

#: Target: milliseconds per simulated second (10,000 RK4 steps at dt = 1e-4 s).
TARGET_MS_PER_SIM_S = 20.0
#: Target: solve_ivp time over ours, at the same accuracy.
TARGET_IVP_RATIO = 5.0

DEFAULT_SCENARIOS = ("snap_100", "apply_exhaust_80", "periodic_70")
DEFAULT_IVP_WINDOWS = (("snap_100", 2.0), ("apply_exhaust_80", 2.0))
DEFAULT_METHODS = ("RK45", "DOP853", "LSODA", "Radau")

#: Reference solutions (see the module docstring).
REFERENCE = ("DOP853", 1e-13)
REFERENCE_CHECK = ("Radau", 1e-12)
FINE_RK4_DT_S = 1e-6
#: Tolerance ladder of the accuracy match.
RTOL_START = 1e-6
RTOL_MIN = 1e-12
RTOL_MAX = 1e-3


# --------------------------------------------------------------------------------- utilities


def window(inputs: InputSeries, duration_s: float | None) -> InputSeries:
    """The first ``duration_s`` [s] of ``inputs`` (all of it for None)."""
    if duration_s is None:
        return inputs
    n = int(np.searchsorted(inputs.t_s, inputs.t_s[0] + duration_s + 1e-9, side="right"))
    n = max(n, 2)
    return InputSeries(inputs.t_s[:n].copy(), inputs.pedal_force_n[:n].copy(),
                       inputs.plunger_m[:n].copy(), inputs.supply_pa[:n].copy(),
                       f"{inputs.name}[0-{duration_s:g}s]")


def sim_seconds(inputs: InputSeries) -> float:
    return float(inputs.t_s[-1] - inputs.t_s[0])


def max_abs_error_kpa(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b| over the samples, Pa arrays in, kPa out."""
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) / 1e3



def _timed(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    """(CPU seconds by time.thread_time, wall seconds, result) of one call."""
    return timed(fn, time.thread_time)


# ------------------------------------------------------------------------------- our model
def rk4_run_series(params: ModelParams, inputs: InputSeries) -> tuple[np.ndarray, int]:
    """Chamber pressure [Pa abs] at every sample through ``BrakeModel.run_series``; RK4 steps."""
    model = BrakeModel(params, t0_s=float(inputs.t_s[0]), supply_pa=float(inputs.supply_pa[0]))
    res = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    return res.chamber_pa, model.steps


def rk4_lockstep(params: ModelParams, inputs: InputSeries) -> tuple[np.ndarray, int]:
    """The daemon's lockstep: per 1 kHz sample set_inputs + advance_to + read the chamber."""
    t = inputs.t_s.tolist()
    f = inputs.pedal_force_n.tolist()
    x = inputs.plunger_m.tolist()
    ps = inputs.supply_pa.tolist()
    model = BrakeModel(params, t0_s=t[0], supply_pa=ps[0])
    out = [model.chamber_pa]
    for i in range(1, len(t)):
        model.set_inputs(f[i - 1], x[i - 1], ps[i - 1])
        model.advance_to(t[i])
        out.append(model.chamber_pa)
    return np.array(out), model.steps


RK4_PATHS: dict[str, Callable[[ModelParams, InputSeries], tuple[np.ndarray, int]]] = {
    "run_series": rk4_run_series,
    "lockstep": rk4_lockstep,
}


@dataclass
class Throughput:
    """Timing of one of our paths on one input series."""

    path: str
    scenario: str
    sim_s: float
    steps: int
    timing: Timing

    @property
    def ms_per_sim_s(self) -> float:
        return 1e3 * self.timing.cpu / self.sim_s

    @property
    def wall_ms_per_sim_s(self) -> float:
        return 1e3 * self.timing.wall / self.sim_s

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.timing.cpu

    @property
    def realtime_x(self) -> float:
        return self.sim_s / self.timing.cpu

    def as_dict(self) -> dict[str, Any]:
        return {"path": self.path, "scenario": self.scenario, "sim_s": self.sim_s,
                "rk4_steps": self.steps, **self.timing.as_dict(),
                "ms_per_sim_s": self.ms_per_sim_s, "wall_ms_per_sim_s": self.wall_ms_per_sim_s,
                "steps_per_s": self.steps_per_s, "realtime_x": self.realtime_x}


def time_rk4(params: ModelParams, inputs: InputSeries, path: str, repeats: int) -> Throughput:
    """Median CPU and wall time of ``repeats`` runs of one of our paths (JIT already warm)."""
    fn = RK4_PATHS[path]
    timing = Timing()
    steps = 0
    for _ in range(max(1, repeats)):
        cpu, wall, (_p, steps) = _timed(lambda: fn(params, inputs))
        timing.add(cpu, wall)
    return Throughput(path, inputs.name, sim_seconds(inputs), steps, timing)


# --------------------------------------------------------------------------- solve_ivp side
@numba.njit(cache=False, nogil=True)
def _ivp_rhs(y, i_sd, i_res, f_p, x_p, p_supply, x_pe_ref, comp, ref, track, lo, hi, frozen,
             prm, diag):
    """d/dt of y = (m_b [, m_sd] [, P_res]) for solve_ivp, from the kernel's own functions.

    ``ref`` = (P_o, T_o) of the primary then the secondary chamber (4.44); ``track[k]`` = 1 where
    that P_o is the reservoir pressure, which moves: then P_o is taken from y and dm/dt gains
    (dM/dP_o) dP_res/dt, so that the pressure, not the mass, is continuous when P_o moves, which
    is what the kernel's per-step re-reference does in the limit dt -> 0. ``lo``/``hi`` are the
    kernel's stage clamp of (P_b, P_sd, P_res) (with a reservoir, ``hi`` holds P0 and the
    current reservoir pressure completes max(P_s, P0)); ``frozen`` = (P_sd, P_res) where not
    integrated (index -1). Otherwise the same evaluation as one stage of ``kernel.rk4_step``.
    """
    if i_res >= 0:
        p_r = max(y[i_res], lo[2])
    else:
        p_r = frozen[1]
    # the upper clamp is max(supply, P0); a reservoir supply moves, so take it from y
    hi_b = max(hi[0], p_r) if i_res >= 0 else hi[0]
    hi_s = max(hi[1], p_r) if i_res >= 0 else hi[1]
    po_b = p_r if track[0] > 0.5 else ref[0]
    p_b = kernel.chamber_pressure_from_mass(y[0], po_b, ref[1], prm)
    p_b = min(max(p_b, lo[0]), hi_b)
    po_s = p_r if track[1] > 0.5 else ref[2]
    if i_sd >= 0:
        p_sd = kernel.chamber_pressure_from_mass(y[i_sd], po_s, ref[3], prm)
        p_sd = min(max(p_sd, lo[1]), hi_s)
    else:
        p_sd = frozen[0]
    kb, ks, kr = kernel.mass_flows(p_b, p_sd, p_r, f_p, x_p, p_supply, x_pe_ref, comp, prm,
                                   diag)
    out = np.empty(y.shape[0])
    out[0] = kb
    if i_sd >= 0:
        out[i_sd] = ks
    if i_res >= 0:
        dp_res = kr * prm[kernel.R_GAS] * prm[kernel.T_RES] / prm[kernel.V_RES]
        out[i_res] = dp_res
        kexp = (prm[kernel.GAMMA] - 1.0) / prm[kernel.GAMMA]
        if track[0] > 0.5:
            out[0] += kexp * y[0] / po_b * dp_res
        if i_sd >= 0 and track[1] > 0.5:
            out[i_sd] += kexp * y[i_sd] / po_s * dp_res
    return out


def _governor_event(comp: float, gov_in: float, gov_out: float, i_res: int) -> list:
    """solve_ivp event: the reservoir falls to the cut-in (compressor off) or rises to the
    cut-out (compressor on), where the governor switches."""
    level, direction = (gov_out, 1.0) if comp > 0.5 else (gov_in, -1.0)

    def crossing(_t: float, y: np.ndarray) -> float:
        return float(y[i_res]) - level

    crossing.terminal = True  # type: ignore[attr-defined]
    crossing.direction = direction  # type: ignore[attr-defined]
    return [crossing]


@dataclass
class IvpRun:
    """One solve_ivp integration of an input series, one call per input interval."""

    method: str
    rtol: float
    chamber_pa: np.ndarray = field(repr=False)
    secondary_pa: np.ndarray = field(repr=False)
    supply_pa: np.ndarray = field(repr=False)
    cpu_s: float
    wall_s: float
    nfev: int
    njev: int
    steps: int
    calls: int
    warnings: int

    def summary(self) -> dict[str, Any]:
        return {k: v for k, v in vars(self).items() if not isinstance(v, np.ndarray)}


def solve_ivp_series(params: ModelParams, inputs: InputSeries, method: str, rtol: float,
                     atol_rel: float | None = None, step_hint: bool = False,
                     clamp: bool = True) -> IvpRun:
    """Integrate the kernel's equations over ``inputs`` with ``scipy.integrate.solve_ivp``.

    Zero-order hold: one solve_ivp call per input interval, the discrete states updated at the
    interval starts as the module docstring describes. Returns the chamber pressure at every
    sample (row 0 the initial state), like :func:`rk4_run_series`, and the secondary chamber and
    supply (reservoir or regulated) pressures. atol = ``atol_rel`` (default ``rtol``) times each
    state's scale.
    """
    prm = params.kernel_vector()
    diag = np.zeros(kernel.N_DIAG)
    p_atm = float(prm[kernel.P_ATM])
    t_atm = float(prm[kernel.T_ATM])
    t_o = float(prm[kernel.T_O])
    sec = bool(prm[kernel.SEC_ON] > 0.5)
    res = bool(prm[kernel.RES_MODE] > 0.5)
    gov = res and prm[kernel.COMP_ON] > 0.5
    gov_in, gov_out = float(prm[kernel.GOV_IN]), float(prm[kernel.GOV_OUT])
    # the live states and their places in y
    i_sd = 1 if sec else -1
    i_res = (2 if sec else 1) if res else -1
    n_y = 1 + int(sec) + int(res)
    m_scale = kernel.chamber_air_mass(p_atm, p_atm, t_atm, prm)
    ar = rtol if atol_rel is None else atol_rel
    atol = np.full(n_y, ar * m_scale)
    if res:
        atol[i_res] = ar * p_atm
    # the initial state of a fresh BrakeModel
    start = BrakeModel(params, t0_s=float(inputs.t_s[0]), supply_pa=float(inputs.supply_pa[0]))
    p_b, p_sd = start.chamber_pa, start.secondary_chamber_pa
    p_res = start.supply_pa if res else p_atm
    x_ref = 0.0  # BrakeModel starts with the x_pe reference at the plunger's rest position
    comp = 0.0
    t = inputs.t_s.tolist()
    f = inputs.pedal_force_n.tolist()
    x = inputs.plunger_m.tolist()
    ps = inputs.supply_pa.tolist()
    out = np.empty(len(t))
    out[0] = p_b
    out_sd = np.empty(len(t))
    out_sd[0] = p_sd
    out_s = np.array(ps)
    if res:
        out_s[0] = p_res
    ref = np.empty(4)
    track = np.zeros(2)
    lo = np.full(3, -math.inf)
    hi = np.full(3, math.inf)
    frozen = np.array([p_sd, p_res])
    y0 = np.empty(n_y)
    nfev = njev = steps = 0
    h_next: float | None = None
    phase_of, valve = kernel._phase, kernel.treadle_valve
    c0, w0 = time.thread_time(), time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i in range(1, len(t)):
            f_p, x_p, p_in = f[i - 1], x[i - 1], ps[i - 1]
            p_s = p_res if res else p_in
            # x_pe reference: the kernel's after-step rule, at the interval start
            x_pv, x_ppe, _xs, _xr, _fr = valve(p_b, p_sd, p_s, f_p, x_p, x_ref, prm)
            if phase_of(x_pv, x_ppe) != kernel.PHASE_EXHAUST:
                x_ref = x_p
            # stagnation reference of (4.44) from the openings at the interval start
            x_pv, x_ppe, x_sv, x_rpe, _fr = valve(p_b, p_sd, p_s, f_p, x_p, x_ref, prm)
            ref[0], ref[1] = (p_atm, t_atm) if (x_pv <= 0.0 and x_ppe > 0.0) else (p_s, t_o)
            ref[2], ref[3] = (p_atm, t_atm) if (x_sv <= 0.0 and x_rpe > 0.0) else (p_s, t_o)
            if res:  # a supply reference is the reservoir, which moves within the interval
                track[0] = 1.0 if ref[0] != p_atm or ref[1] != t_atm else 0.0
                track[1] = 1.0 if ref[2] != p_atm or ref[3] != t_atm else 0.0
            if clamp:  # with a reservoir, _ivp_rhs adds the moving supply to hi
                lo[0], hi[0] = min(p_atm, p_b), p_b if res else max(p_s, p_b)
                lo[1], hi[1] = min(p_atm, p_sd), p_sd if res else max(p_s, p_sd)
                lo[2] = min(p_atm, p_res)
            y0[0] = kernel.chamber_air_mass(p_b, ref[0], ref[1], prm)
            if sec:
                y0[i_sd] = kernel.chamber_air_mass(p_sd, ref[2], ref[3], prm)
            if res:
                y0[i_res] = p_res
            if gov:  # the kernel's governor rule (after every step), at the interval start
                comp = 1.0 if p_res <= gov_in else (0.0 if p_res >= gov_out else comp)
            first = None if h_next is None else min(h_next, t[i] - t[i - 1])
            t_lo, y_lo = t[i - 1], y0
            while True:  # once, or once more per governor switch inside the interval
                args = (i_sd, i_res, f_p, x_p, p_in, x_ref, comp, ref, track, lo, hi, frozen,
                        prm, diag)
                sol = solve_ivp(lambda _t, y, a=args: _ivp_rhs(y, *a), (t_lo, t[i]), y_lo,
                                method=method, rtol=rtol, atol=atol, first_step=first,
                                events=_governor_event(comp, gov_in, gov_out, i_res) if gov
                                else None)
                if not sol.success:
                    raise RuntimeError(f"solve_ivp {method} rtol={rtol:g} failed at "
                                       f"t = {t_lo:.4f} s: {sol.message}")
                nfev += sol.nfev
                njev += sol.njev
                steps += len(sol.t) - 1
                if step_hint and len(sol.t) > 1:
                    h_next = float(np.max(np.diff(sol.t)))
                if sol.status == 1 and t[i] - float(sol.t_events[0][0]) > 1e-12:
                    t_lo, y_lo = float(sol.t_events[0][0]), sol.y_events[0][0].copy()
                    comp = 1.0 - comp
                    first = None
                    continue
                break
            y = sol.y[:, -1]
            if res:
                p_res = max(float(y[i_res]), lo[2])
                frozen[1] = p_res
                if track[0] > 0.5:
                    ref[0] = p_res
                if track[1] > 0.5:
                    ref[2] = p_res
            hi_b, hi_s = (max(hi[0], p_res), max(hi[1], p_res)) if res else (hi[0], hi[1])
            p_b = min(max(kernel.chamber_pressure_from_mass(y[0], ref[0], ref[1], prm), lo[0]),
                      hi_b)
            if sec:
                p_sd = min(max(kernel.chamber_pressure_from_mass(y[i_sd], ref[2], ref[3], prm),
                               lo[1]), hi_s)
            out[i] = p_b
            out_sd[i] = p_sd
            if res:
                out_s[i] = p_res
    cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
    return IvpRun(method, rtol, out, out_sd, out_s, cpu, wall, nfev, njev, steps, len(t) - 1,
                  len(caught))


@dataclass
class Reference:
    """Reference solution of a window and its check by an unrelated method."""

    window: str
    main: IvpRun
    check: IvpRun | None

    @property
    def chamber_pa(self) -> np.ndarray:
        return self.main.chamber_pa

    @property
    def check_diff_kpa(self) -> float | None:
        if self.check is None:
            return None
        return max_abs_error_kpa(self.main.chamber_pa, self.check.chamber_pa)

    def summary(self) -> dict[str, Any]:
        return {"window": self.window, "reference": self.main.summary(),
                "check": None if self.check is None else self.check.summary(),
                "check_diff_kpa": self.check_diff_kpa}


def reference_solution(params: ModelParams, inputs: InputSeries,
                       check: bool = True) -> Reference:
    """:data:`REFERENCE` solution of ``inputs``, and the :data:`REFERENCE_CHECK` one."""
    main = solve_ivp_series(params, inputs, REFERENCE[0], REFERENCE[1])
    other = (solve_ivp_series(params, inputs, REFERENCE_CHECK[0], REFERENCE_CHECK[1])
             if check else None)
    return Reference(inputs.name, main, other)


@dataclass
class Match:
    """Outcome of tightening one solve_ivp method to a target error on one window."""

    method: str
    window: str
    target_kpa: float
    sim_s: float
    tries: list[dict[str, Any]]
    matched: bool
    rtol: float | None = None
    error_kpa: float | None = None
    nfev: int | None = None
    timing: Timing | None = None

    @property
    def ms_per_sim_s(self) -> float | None:
        return None if self.timing is None else 1e3 * self.timing.cpu / self.sim_s

    @property
    def wall_ms_per_sim_s(self) -> float | None:
        return None if self.timing is None else 1e3 * self.timing.wall / self.sim_s

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in vars(self).items() if k != "timing"}
        if self.timing is not None:
            d.update(self.timing.as_dict())
        d["ms_per_sim_s"] = self.ms_per_sim_s
        d["wall_ms_per_sim_s"] = self.wall_ms_per_sim_s
        return d


def match_tolerance(params: ModelParams, inputs: InputSeries, method: str,
                    reference_pa: np.ndarray, target_kpa: float, *, repeats: int = 3,
                    budget_s: float = 15.0, rtol_start: float = RTOL_START,
                    rtol_min: float = RTOL_MIN, step_hint: bool = False, clamp: bool = True,
                    log: Callable[[str], None] | None = None) -> Match:
    """Tighten (or loosen) rtol until the error is <= ``target_kpa``; time the cheapest match.

    The ladder of the module docstring: decades down from ``rtol_start`` (two at a time while
    the error is > 100x the target) to the first match, then the half decade above it; of the
    matching tolerances tried, the one with the least CPU time is timed ``repeats`` times.
    ``budget_s`` of CPU time bounds the search (an unfinished search is unmatched).
    """
    tries: list[dict[str, Any]] = []
    spent = 0.0

    def attempt(rtol: float) -> bool:
        nonlocal spent
        run = solve_ivp_series(params, inputs, method, rtol, step_hint=step_hint, clamp=clamp)
        spent += run.cpu_s
        err = max_abs_error_kpa(run.chamber_pa, reference_pa)
        ok = err <= target_kpa
        tries.append({"rtol": rtol, "error_kpa": err, "matched": ok, "cpu_s": run.cpu_s,
                      "wall_s": run.wall_s, "nfev": run.nfev, "steps": run.steps,
                      "warnings": run.warnings})
        if log:
            log(f"    {method:7s} {inputs.name:24s} rtol {rtol:7.1e}  error {err:9.3g} kPa "
                f"{'<=' if ok else '> '} {target_kpa:.3g}  cpu {run.cpu_s:6.2f} s "
                f"(wall {run.wall_s:6.2f})  nfev {run.nfev:7d}"
                + (f"  warnings {run.warnings}" if run.warnings else ""))
        return ok

    def scaled(rtol: float, factor: float) -> float:
        return float(f"{rtol * factor:.3g}")

    if attempt(rtol_start):
        rtol = rtol_start
        while spent < budget_s:  # already good: loosen while it still matches
            rtol = scaled(rtol, 10.0)
            if rtol > RTOL_MAX or not attempt(rtol):
                break
    else:
        prev = rtol_start
        while spent < budget_s:
            jump = 100.0 if tries[-1]["error_kpa"] > 100.0 * target_kpa else 10.0
            rtol = scaled(prev, 1.0 / jump)
            if rtol < rtol_min * 0.999:
                break
            if attempt(rtol):
                half = scaled(rtol, math.sqrt(10.0))
                if half < prev and spent < budget_s:
                    attempt(half)
                break
            prev = rtol
    match = Match(method, inputs.name, target_kpa, sim_seconds(inputs), tries, False)
    matching = [d for d in tries if d["matched"]]
    if not matching:
        best = min(tries, key=lambda d: d["error_kpa"])
        match.rtol, match.error_kpa, match.nfev = best["rtol"], best["error_kpa"], best["nfev"]
        return match
    chosen = min(matching, key=lambda d: d["cpu_s"])
    match.matched = True
    match.rtol, match.error_kpa, match.nfev = chosen["rtol"], chosen["error_kpa"], chosen["nfev"]
    match.timing = Timing([chosen["cpu_s"]], [chosen["wall_s"]])
    for _ in range(max(1, repeats) - 1):
        if spent >= budget_s:
            break
        extra = solve_ivp_series(params, inputs, method, match.rtol, step_hint=step_hint,
                                 clamp=clamp)
        spent += extra.cpu_s
        match.timing.add(extra.cpu_s, extra.wall_s)
    return match


# --------------------------------------------------------------------------------------- JIT
def _cache_counts() -> tuple[int, int]:
    """numba cache (hits, misses) summed over the kernel's compiled functions."""
    hits = misses = 0
    for obj in vars(kernel).values():
        stats = getattr(obj, "stats", None)
        if stats is not None and hasattr(obj, "py_func"):
            hits += sum(stats.cache_hits.values())
            misses += sum(stats.cache_misses.values())
    return hits, misses


def warm_up(params: ModelParams) -> dict[str, Any]:
    """First calls of everything timed later (kernel, BrakeModel paths, the solve_ivp wrapper)."""
    tiny = window(build_scenario("snap_100", params), 0.003)
    h0, m0 = _cache_counts()
    t0 = time.perf_counter()
    rk4_run_series(params, tiny)
    rk4_lockstep(params, tiny)
    prm = params.kernel_vector()
    kernel.chamber_air_mass(1e5, 1e5, 300.0, prm)
    kernel.chamber_pressure_from_mass(1e-4, 1e5, 300.0, prm)
    t1 = time.perf_counter()
    solve_ivp_series(params, tiny, "RK45", 1e-6)
    t2 = time.perf_counter()
    h1, m1 = _cache_counts()
    return {"kernel_first_calls_s": t1 - t0, "kernel_cache_hits": h1 - h0,
            "kernel_cache_misses": m1 - m0, "ivp_wrapper_compile_s": t2 - t1}


_COLD_JIT_CODE = r"""
import json, time
t0 = time.perf_counter()
from airbrake_diag.model import BrakeModel, load_params
from airbrake_diag.sim.scenarios import build_scenario

t1 = time.perf_counter()
p = load_params()
s = build_scenario("snap_100", p)
m = BrakeModel(p, supply_pa=float(s.supply_pa[0]))
m.run_series(s.t_s[:4], s.pedal_force_n[:4], s.plunger_m[:4], s.supply_pa[:4])
m.set_inputs(0.0, 0.0, float(s.supply_pa[0]))
m.advance_to(m.t_s + 0.001)
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "compile_s": t2 - t1}))
"""


def cold_jit(timeout_s: float = 300.0) -> dict[str, Any]:
    """Compile time of the kernel from an empty numba cache, in a child process."""
    with tempfile.TemporaryDirectory(prefix="bench-numba-cache-") as cache_dir:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
        try:
            proc = subprocess.run([sys.executable, "-c", _COLD_JIT_CODE], env=env,
                                  capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return {"error": f"timed out after {timeout_s:g} s"}
    if proc.returncode != 0:
        lines = proc.stderr.strip().splitlines()
        return {"error": lines[-1] if lines else f"exit status {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------- the run


def _parse_windows(text: str) -> list[tuple[str, float]]:
    out = []
    for item in text.split(","):
        if item.strip():
            name, _, dur = item.strip().partition(":")
            out.append((name, float(dur) if dur else 2.0))
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="bench_model.py", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Model steps per second on one core, and the ratio to "
                    "scipy.integrate.solve_ivp on the same equations at the same accuracy.")
    ap.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS),
                    help="built-in scenarios timed for throughput (comma-separated)")
    ap.add_argument("--duration", type=float, default=None,
                    help="time only the first DURATION s of each throughput scenario")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs of our model (median)")
    ap.add_argument("--ivp-windows",
                    default=",".join(f"{n}:{d:g}" for n, d in DEFAULT_IVP_WINDOWS),
                    help="solve_ivp comparison windows, NAME:SECONDS,...")
    ap.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                    help="solve_ivp methods, comma-separated (BDF, RK23 also work)")
    ap.add_argument("--ivp-repeats", type=int, default=3,
                    help="timed solve_ivp runs at the matched tolerance (median)")
    ap.add_argument("--ivp-budget-s", type=float, default=15.0,
                    help="CPU-time budget of one method's tolerance search on one window")
    ap.add_argument("--step-hint", action="store_true",
                    help="start every solve_ivp call with the previous call's largest step")
    ap.add_argument("--ivp-unclamped", action="store_true",
                    help="no stage clamp in the solve_ivp wrapper (for comparison)")
    ap.add_argument("--no-reference-check", action="store_true",
                    help=f"skip checking the reference against {REFERENCE_CHECK[0]}")
    ap.add_argument("--fine-rk4", action="store_true",
                    help="also print the error of RK4 at dt = 1e-6 s (informational)")
    ap.add_argument("--no-cold-jit", action="store_true",
                    help="skip timing a kernel compile from an empty cache (child process)")
    ap.add_argument("--cpu", type=int, default=None,
                    help="core to pin to (default: the idlest at start)")
    ap.add_argument("--quick", action="store_true",
                    help="a tiny run for smoke tests (0.15 s windows, 1 repeat, RK45 and LSODA, "
                         "no JIT, fine-RK4 or reference checks)")
    ap.add_argument("--json", metavar="FILE", help="also write every figure to FILE")
    return ap


def run(args: argparse.Namespace, out: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the benchmark; prints as it goes and returns every figure."""
    if args.quick:
        args.duration = 0.1 if args.duration is None else args.duration
        args.repeats = 1
        args.ivp_windows = "snap_100:0.15,apply_exhaust_80:0.15"
        args.methods = "RK45,LSODA"
        args.ivp_repeats = 1
        args.fine_rk4 = False
        args.no_cold_jit = True
        args.no_reference_check = True
    params = load_params()
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    windows = _parse_windows(args.ivp_windows)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    opts = {"step_hint": args.step_hint, "clamp": not args.ivp_unclamped}
    report: dict[str, Any] = {"options": vars(args).copy()}

    core, before = pin_to_one_core(args.cpu)
    try:
        try:
            load = os.getloadavg()
        except OSError:
            load = None
        report["meta"] = {
            "python": platform.python_version(), "numpy": np.__version__,
            "numba": numba.__version__, "scipy": scipy.__version__,
            "machine": platform.machine(), "cpus": os.cpu_count(), "pinned_core": core,
            "loadavg_at_start": load, "dt_s": params.numerics.dt_s,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        out("airbrake-diag model benchmark")
        out(f"  python {platform.python_version()}, numpy {np.__version__}, numba "
            f"{numba.__version__}, scipy {scipy.__version__}; {os.cpu_count()} CPUs, "
            + (f"pinned to core {core}" if core is not None else "not pinned")
            + (f"; load average {load[0]:.2f} at start" if load else ""))
        out(f"  model: RK4 at dt = {params.numerics.dt_s:g} s, inputs at 1 kHz "
            f"({round(1e-3 / params.numerics.dt_s)} RK4 steps per input sample)")
        out("  times are CPU time of the benchmark thread (wall clock in brackets), medians")

        # ------------------------------------------------------------------------ JIT
        out("\nJIT (excluded from every timing below)")
        if not args.no_cold_jit:
            cold = cold_jit()
            report["cold_jit"] = cold
            if "error" in cold:
                out(f"  kernel compile from an empty numba cache (child process): "
                    f"{cold['error']}")
            else:
                out(f"  kernel compile from an empty numba cache (child process): "
                    f"{cold['compile_s']:.2f} s wall (package import {cold['import_s']:.2f} s)")
        jit = warm_up(params)
        report["jit"] = jit
        how = ("loaded from numba's on-disk cache" if jit["kernel_cache_misses"] == 0
               and jit["kernel_cache_hits"] else "compiled")
        out(f"  kernel first calls in this process: {jit['kernel_first_calls_s']:.2f} s wall "
            f"({how}: {jit['kernel_cache_hits']} cache hits, {jit['kernel_cache_misses']} "
            f"misses)")
        out(f"  solve_ivp right-hand-side wrapper (numba, not cached): "
            f"{jit['ivp_wrapper_compile_s']:.2f} s wall")

        # ----------------------------------------------------------------- throughput
        out(f"\nOur model, median of {args.repeats} runs"
            + (f", first {args.duration:g} s of each scenario" if args.duration else ""))
        out(f"  {'path':10s} {'scenario':24s} {'sim s':>5s} {'RK4 steps':>9s} "
            f"{'ms/sim-s':>8s} {'(wall)':>8s} {'steps/s':>8s} {'x real time':>11s}  target")
        thr: list[Throughput] = []
        for path in RK4_PATHS:
            for name in scenarios:
                inputs = window(build_scenario(name, params), args.duration)
                t = time_rk4(params, inputs, path, args.repeats)
                thr.append(t)
                out(f"  {path:10s} {inputs.name:24s} {t.sim_s:5.2f} {t.steps:9d} "
                    f"{t.ms_per_sim_s:8.2f} {'(' + format(t.wall_ms_per_sim_s, '.2f') + ')':>8s}"
                    f" {t.steps_per_s:8.3g} {t.realtime_x:10.0f}x  "
                    f"{_verdict(t.ms_per_sim_s <= TARGET_MS_PER_SIM_S)}")
        report["throughput"] = [t.as_dict() for t in thr]
        realtime: dict[str, Any] = {}
        for path in RK4_PATHS:
            rows = [t for t in thr if t.path == path]
            sim = sum(t.sim_s for t in rows)
            worst = max(rows, key=lambda r: r.ms_per_sim_s)
            realtime[path] = {
                "ms_per_sim_s_all": 1e3 * sum(t.timing.cpu for t in rows) / sim,
                "wall_ms_per_sim_s_all": 1e3 * sum(t.timing.wall for t in rows) / sim,
                "worst_scenario": worst.scenario, "worst_ms_per_sim_s": worst.ms_per_sim_s,
                "worst_wall_ms_per_sim_s": worst.wall_ms_per_sim_s,
                "pass": worst.ms_per_sim_s <= TARGET_MS_PER_SIM_S}
        report["realtime"] = realtime

        # ------------------------------------------------------------------- accuracy
        out(f"\nAccuracy: max |chamber pressure error| over the 1 kHz samples against the "
            f"reference {REFERENCE[0]} rtol={REFERENCE[1]:g}")
        wins: list[dict[str, Any]] = []
        for name, dur in windows:
            inputs = window(build_scenario(name, params), dur)
            ref = reference_solution(params, inputs, check=not args.no_reference_check)
            w: dict[str, Any] = {"window": inputs.name, "sim_s": sim_seconds(inputs),
                                 "inputs": inputs, "reference": ref}
            if ref.check is None:
                out(f"  {inputs.name}: reference cpu {ref.main.cpu_s:.1f} s; not checked")
            else:
                out(f"  {inputs.name}: reference cpu {ref.main.cpu_s:.1f} s; check "
                    f"{REFERENCE_CHECK[0]} rtol={REFERENCE_CHECK[1]:g} (cpu "
                    f"{ref.check.cpu_s:.1f} s) differs by {ref.check_diff_kpa:.2g} kPa")
            ours: dict[str, Any] = {}
            for path, fn in RK4_PATHS.items():
                p_rk4, _steps = fn(params, inputs)
                ours[path] = {"error_kpa": max_abs_error_kpa(p_rk4, ref.chamber_pa)}
            if args.fine_rk4:
                fine = params.replace_section("numerics", dt_s=FINE_RK4_DT_S)
                cpu, _wall, (p_fine, _s) = _timed(lambda f=fine, i=inputs: rk4_lockstep(f, i))
                w["fine_rk4"] = {"dt_s": FINE_RK4_DT_S, "cpu_s": cpu,
                                 "error_kpa": max_abs_error_kpa(p_fine, ref.chamber_pa)}
                out(f"    RK4 dt={FINE_RK4_DT_S:g} s (lockstep, informational): error "
                    f"{w['fine_rk4']['error_kpa']:.3g} kPa (cpu {cpu:.1f} s)")
            target = max(ours["run_series"]["error_kpa"], ours["lockstep"]["error_kpa"],
                         2.0 * (ref.check_diff_kpa or 0.0))
            w["target_kpa"] = target
            out(f"    our RK4 dt={params.numerics.dt_s:g} s: run_series "
                f"{ours['run_series']['error_kpa']:.3g} kPa, lockstep "
                f"{ours['lockstep']['error_kpa']:.3g} kPa -> solve_ivp target "
                f"<= {target:.3g} kPa")
            for path in RK4_PATHS:  # our time on the same window
                ours[path]["throughput"] = time_rk4(params, inputs, path, args.repeats)
            w["ours"] = ours
            w["matches"] = []
            wins.append(w)

        # ----------------------------------------------------------- tolerance search
        out(f"\nsolve_ivp tolerance search (atol = rtol x state scale; "
            f"{'step hint; ' if opts['step_hint'] else ''}"
            f"{'UNCLAMPED; ' if not opts['clamp'] else ''}"
            f"budget {args.ivp_budget_s:g} s cpu per method and window)")
        for w in wins:
            for method in methods:
                w["matches"].append(match_tolerance(
                    params, w["inputs"], method, w["reference"].chamber_pa, w["target_kpa"],
                    repeats=args.ivp_repeats, budget_s=args.ivp_budget_s, log=out, **opts))

        # ----------------------------------------------------------------- comparison
        out(f"\nAt the same accuracy (solve_ivp: median of {args.ivp_repeats} runs at the kept "
            f"rtol; ratio = its time / ours)")
        out(f"  {'window':24s} {'method':10s} {'rtol':>7s} {'error kPa':>9s} {'nfev':>7s} "
            f"{'ms/sim-s':>8s} {'(wall)':>9s} {'vs run_series':>13s} {'vs lockstep':>11s}")
        for w in wins:
            o = w["ours"]
            for path in RK4_PATHS:
                t = o[path]["throughput"]
                out(f"  {w['window'] if path == 'run_series' else '':24s} {path:10s} "
                    f"{params.numerics.dt_s:7.0e} {o[path]['error_kpa']:9.3g} {'':>7s} "
                    f"{t.ms_per_sim_s:8.2f} {'(' + format(t.wall_ms_per_sim_s, '.2f') + ')':>9s}")
            for m in w["matches"]:
                if not m.matched:
                    out(f"  {'':24s} {m.method:10s} {'-':>7s} {m.error_kpa:9.3g} {'':>7s} "
                        f"not matched (best error, at rtol {m.rtol:.1e})")
                    continue
                r1 = m.timing.cpu / o["run_series"]["throughput"].timing.cpu
                r2 = m.timing.cpu / o["lockstep"]["throughput"].timing.cpu
                out(f"  {'':24s} {m.method:10s} {m.rtol:7.1e} {m.error_kpa:9.3g} {m.nfev:7d} "
                    f"{m.ms_per_sim_s:8.1f} {'(' + format(m.wall_ms_per_sim_s, '.1f') + ')':>9s}"
                    f" {r1:12.1f}x {r2:10.1f}x")

        # over all windows, per method matched on every window
        per_method: dict[str, Any] = {}
        ours_cpu = {p: sum(w["ours"][p]["throughput"].timing.cpu for w in wins)
                    for p in RK4_PATHS}
        ours_wall = {p: sum(w["ours"][p]["throughput"].timing.wall for w in wins)
                     for p in RK4_PATHS}
        for method in methods:
            ms = [m for w in wins for m in w["matches"] if m.method == method]
            if not ms or not all(m.matched for m in ms):
                per_method[method] = {"matched_all": False}
                continue
            cpu = sum(m.timing.cpu for m in ms)
            wall = sum(m.timing.wall for m in ms)
            per_method[method] = {
                "matched_all": True, "cpu_s": cpu, "wall_s": wall,
                **{f"ratio_vs_{p}": cpu / ours_cpu[p] for p in RK4_PATHS},
                **{f"wall_ratio_vs_{p}": wall / ours_wall[p] for p in RK4_PATHS}}
        report["per_method"] = per_method

        # ------------------------------------------------------------------- verdicts
        out("\nVerdicts")
        verdicts: dict[str, Any] = {"realtime": {p: s["pass"] for p, s in realtime.items()}}
        for path, s in realtime.items():
            out(f"  real time, {path:10s}: worst {s['worst_ms_per_sim_s']:.2f} ms per simulated "
                f"second ({s['worst_scenario']}, {1e3 / s['worst_ms_per_sim_s']:.0f}x real "
                f"time; wall {s['worst_wall_ms_per_sim_s']:.2f} ms), all scenarios "
                f"{s['ms_per_sim_s_all']:.2f} ms ({1e3 / s['ms_per_sim_s_all']:.0f}x); target "
                f"<= {TARGET_MS_PER_SIM_S:g} ms (>= {1e3 / TARGET_MS_PER_SIM_S:.0f}x): "
                f"{_verdict(s['pass'])}")
        matched = {k: v for k, v in per_method.items() if v["matched_all"]}
        for method, v in matched.items():
            out(f"  solve_ivp {method:7s} / ours over all windows: "
                f"{v['ratio_vs_run_series']:6.1f}x run_series, {v['ratio_vs_lockstep']:6.1f}x "
                f"lockstep (wall: {v['wall_ratio_vs_run_series']:.1f}x, "
                f"{v['wall_ratio_vs_lockstep']:.1f}x)")
        if matched:
            best = min(matched, key=lambda k: matched[k]["cpu_s"])
            v = matched[best]
            ok1 = v["ratio_vs_run_series"] >= TARGET_IVP_RATIO
            ok2 = v["ratio_vs_lockstep"] >= TARGET_IVP_RATIO
            out(f"  vs the fastest matched solve_ivp method ({best}): run_series "
                f"{v['ratio_vs_run_series']:.1f}x {_verdict(ok1)}, lockstep "
                f"{v['ratio_vs_lockstep']:.1f}x {_verdict(ok2)}; target >= "
                f"{TARGET_IVP_RATIO:g}x")
            verdicts["vs_solve_ivp"] = {"fastest_method": best, "run_series": ok1,
                                        "lockstep": ok2}
        else:
            out("  vs solve_ivp: no method matched the accuracy on every window")
            verdicts["vs_solve_ivp"] = None
        unmatched = [k for k, v in per_method.items() if not v["matched_all"]]
        if unmatched:
            out(f"  not matched on every window, left out: {', '.join(unmatched)}")
        report["verdicts"] = verdicts
        report["windows"] = [
            {"window": w["window"], "sim_s": w["sim_s"], "target_kpa": w["target_kpa"],
             "reference": w["reference"].summary(), "fine_rk4": w.get("fine_rk4"),
             "ours": {p: {"error_kpa": w["ours"][p]["error_kpa"],
                          **w["ours"][p]["throughput"].as_dict()} for p in RK4_PATHS},
             "solve_ivp": [m.as_dict() for m in w["matches"]]}
            for w in wins]
    finally:
        restore_affinity(before)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(build_parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
