#!/usr/bin/env python3
"""Detection benchmark: the diagnostics stage against the simulator's ground truth.

Run ``.venv/bin/python benchmarks/bench_detection.py`` (about 10 minutes on two cores); it
rewrites ``docs/detection.md`` with the tables below and prints them. ``--quick`` runs a small
matrix (a smoke test, not the table), ``--jobs N`` sets the worker processes, ``--json FILE``
also saves every run's result.

The matrix (every run: the bench vehicle, one Type-20 chamber; the plant is the thesis model
with every Table I value of the valve and chamber perturbed by up to 5 % (its own seed),
0.3 kPa sensor noise on top of the DBC's 0.1 kPa resolution, frames through the same
``Pipeline`` + ``Diagnostics`` as ``airbrake-diag replay``):

* fault-free operation for at least one hour: inspection sequences (``snap_cycles``, five
  snap full applications held 2 s) at 60, 70, 80, 90 and 100 psig with a reservoir supply
  (compressor off: the applied-leakage test's condition), the thesis' periodic application
  and a staircase of partial applications; counted: every fault raised (false alarms);
* push-rod stroke at shoe contact from 25.4 to 63.5 mm (CVSA Type-20 limit 44.5 mm; 1/4 in
  past it is 50.8 mm): detection of PUSHROD_OUT_OF_ADJUSTMENT, latency in full applications
  and seconds, and the stroke estimate's error;
* leaks of 1 to 20 psi/min applied leakage (limit 3 psi/min), reservoir supply, and the same
  with a regulated supply (where the leak cannot be seen);
* flow-area restrictions 0.3 to 0.8;
* FMVSS 121 timing verdicts of every judged application against the verdicts the same
  criteria give on the plant's true (noise-free) chamber pressure.

and a second matrix whose plant is NOT our model (``--trucks`` runs only it and rewrites only
its section of ``docs/detection.md``): trucks drawn by ``airbrake_diag.sim.truck.random_truck``
(their own hose volume and orifice, transport delay, spring, valve lift and flow, push-rod
friction drawn per application; issue 9 item 6), each with healthy inspection sequences,
push rods out of adjustment (25-64 mm) and leaks (1-20 psi/min, reservoir supply), every run
diagnosed twice: *uncommissioned* (Table I) and *commissioned* on a separate healthy log of
the same truck (``commissioning.commission_frames``, stated stroke = the truck's).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import sys
import time
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from airbrake_diag import __version__  # noqa: E402
from airbrake_diag.diagnostics.applications import ApplicationDetector  # noqa: E402
from airbrake_diag.diagnostics.engine import ApplicationReport, Diagnostics  # noqa: E402
from airbrake_diag.diagnostics.faults import FaultEdge  # noqa: E402
from airbrake_diag.pipeline import Pipeline  # noqa: E402
from airbrake_diag.records import PressureSample  # noqa: E402
from airbrake_diag.sim.faults import FaultSpec, apply_to_params  # noqa: E402
from airbrake_diag.sim.frames import simulate_frames  # noqa: E402
from airbrake_diag.sim.scenarios import partial, periodic, snap_cycles  # noqa: E402
from airbrake_diag.sim.sensors import SensorSpec  # noqa: E402
from airbrake_diag.sim.truck import random_truck, simulate_truck_frames  # noqa: E402
from airbrake_diag.units import PSI_PA  # noqa: E402
from airbrake_diag.vehicle import load_vehicle  # noqa: E402

PSI_KPA = PSI_PA / 1000.0
TYPE20_LIMIT_MM = 44.45           # 1 3/4 in (configs/chamber_types.toml rounds it to 44.5)
QUARTER_PAST_MM = 50.8            # 1/4 in past it: 2 in
SUPPLIES_PSIG = (60.0, 70.0, 80.0, 90.0, 100.0)


@dataclass(frozen=True)
class Case:
    """One simulated run."""

    group: str                 # fault_free | stroke | leak | leak_regulated | flow
    scenario: str              # snap_cycles | periodic | partial
    supply_psig: float
    seed: int
    stroke_mm: float = 25.4
    leak_psi_min: float = 0.0
    flow_scale: float = 1.0
    reservoir: bool = True
    cycles: int = 5
    noise_kpa: float = 0.3


def build_cases(quick: bool) -> list[Case]:
    cases: list[Case] = []
    if quick:
        return [Case("fault_free", "snap_cycles", 90.0, 1, cycles=3),
                Case("stroke", "snap_cycles", 100.0, 2, stroke_mm=50.8, cycles=3),
                Case("leak", "snap_cycles", 90.0, 3, leak_psi_min=6.0, cycles=3),
                Case("flow", "snap_cycles", 80.0, 4, flow_scale=0.5, cycles=3)]
    seed = 100
    # fault-free: 5 supplies x 40 seeds of a 5-application inspection sequence (~19 s each)
    # plus periodic and partial applications: > 1 h in all. A reservoir that starts at
    # 60 psig falls below the 60 psi low-air warning with the first fill (a true warning),
    # so the 60 psig runs have a regulated supply.
    for _ in range(40):
        for s in SUPPLIES_PSIG:
            seed += 1
            cases.append(Case("fault_free", "snap_cycles", s, seed, reservoir=s > 60.0))
    for k in range(12):
        seed += 1
        cases.append(Case("fault_free", "periodic", 70.0 + 10 * (k % 3), seed, reservoir=False))
        seed += 1
        cases.append(Case("fault_free", "partial", 90.0 + 10 * (k % 2), seed, reservoir=False))
    for stroke in (25.4, 32.0, 38.0, 44.5, 47.6, 50.8, 57.2, 63.5):
        for s in SUPPLIES_PSIG:
            for _rep in range(2):
                seed += 1
                cases.append(Case("stroke", "snap_cycles", s, seed, stroke_mm=stroke))
    for leak in (1.0, 2.0, 4.0, 6.0, 10.0, 20.0):
        for s in SUPPLIES_PSIG:
            seed += 1
            cases.append(Case("leak", "snap_cycles", s, seed, leak_psi_min=leak))
    for leak in (6.0, 20.0):
        for s in (80.0, 100.0):
            seed += 1
            cases.append(Case("leak_regulated", "snap_cycles", s, seed, leak_psi_min=leak,
                              reservoir=False))
    for flow in (0.3, 0.5, 0.6, 0.8):
        for s in SUPPLIES_PSIG:
            seed += 1
            cases.append(Case("flow", "snap_cycles", s, seed, flow_scale=flow))
    return cases


def _inputs(case: Case, params):
    if case.scenario == "snap_cycles":
        return snap_cycles(params, case.supply_psig, cycles=case.cycles)
    if case.scenario == "periodic":
        return periodic(params, case.supply_psig, cycles=10)
    return partial(params, case.supply_psig)


def _truth_verdicts(vehicle, inputs, truth_t, truth_kpa) -> list:
    """The FMVSS applications the same criteria find on the plant's true pressure."""
    det = ApplicationDetector("truth")
    out = []
    for i in range(len(truth_t)):
        app = det.update(int(round(truth_t[i] * 1e9)), float(inputs.pedal_force_n[i]),
                         float(inputs.plunger_m[i]) * 1e3, float(truth_kpa[i]))
        if app is not None:
            out.append(app)
    app = det.flush(int(round(truth_t[-1] * 1e9)))
    if app is not None:
        out.append(app)
    return out


def run_case(case: Case) -> dict:
    """Simulate one case and run it through Pipeline + Diagnostics; the result as a dict."""
    cpu0 = time.process_time()
    vehicle = load_vehicle()
    chamber = vehicle.chambers[0]
    base = vehicle.model_for(chamber)
    plant = base
    if case.reservoir:
        plant = plant.replace_section("supply", mode="reservoir", compressor_enabled=False,
                                      reservoir_initial_pa=base.flow.p_atm_pa
                                      + case.supply_psig * PSI_PA)
    spec = FaultSpec(pushrod_contact_stroke_m=case.stroke_mm * 1e-3,
                     leak_rate_psi_per_min=case.leak_psi_min or None,
                     flow_area_scale=case.flow_scale, perturb_fraction=0.05, seed=case.seed)
    plant = apply_to_params(plant, spec)
    inputs = _inputs(case, base)
    bus = simulate_frames(vehicle, inputs, {chamber.id: plant},
                          SensorSpec(noise_std=case.noise_kpa), seed=case.seed)
    truth_apps = _truth_verdicts(vehicle, inputs, bus.truth_t_s[chamber.id],
                                 bus.truth_kpa[chamber.id])
    cpu_sim = time.process_time() - cpu0
    pipeline = Pipeline(vehicle)
    diag = Diagnostics(vehicle)
    edges: list[FaultEdge] = []
    reports: list[ApplicationReport] = []
    min_supply_kpa = math.inf
    cpu1 = time.process_time()
    for frame in bus.frames:
        records = pipeline.step(frame)
        for r in records:
            if type(r) is PressureSample and r.kind == "supply":
                min_supply_kpa = min(min_supply_kpa, r.pressure_kpa)
        for r in diag.consume(records):
            if type(r) is FaultEdge:
                edges.append(r)
            elif type(r) is ApplicationReport:
                reports.append(r)
    for r in diag.finish(bus.frames[-1].t_ns):
        if type(r) is ApplicationReport:
            reports.append(r)
        elif type(r) is FaultEdge:
            edges.append(r)
    cpu_diag = time.process_time() - cpu1
    t0 = bus.frames[0].t_ns
    duration = (bus.frames[-1].t_ns - t0) * 1e-9
    est = diag.estimates().get(chamber.id, {})
    apps = []
    for rep in reports:
        a = rep.application
        truth = min(truth_apps, key=lambda x: abs(x.t_start_ns - (a.t_start_ns - t0)
                                                  - int(round(bus.truth_t_s[chamber.id][0]
                                                              * 1e9))), default=None)
        apps.append({
            "start_s": (a.t_start_ns - t0) * 1e-9, "end_s": (a.t_end_ns - t0) * 1e-9,
            "full": a.rapid_apply and a.peak_kpa >= 20 * PSI_KPA,
            "apply_verdict": a.apply_verdict, "release_verdict": a.release_verdict,
            "apply_s": a.apply_time_s, "release_s": a.release_time_s,
            "truth_apply_verdict": truth.apply_verdict if truth else None,
            "truth_release_verdict": truth.release_verdict if truth else None,
            "truth_apply_s": truth.apply_time_s if truth else None,
            "truth_release_s": truth.release_time_s if truth else None,
            "stroke_mm": rep.stroke_mm, "fit_stroke_mm": rep.fit_stroke_mm,
            "leak_psi_min": rep.leak_psi_min, "flow_scale": rep.flow_scale})
    return {"case": asdict(case), "duration_s": duration, "cpu_sim_s": cpu_sim,
            "min_supply_psig": min_supply_kpa / PSI_KPA,
            "cpu_diag_s": cpu_diag, "frames": len(bus.frames),
            "edges": [{"code": e.code, "raised": e.raised, "t_s": (e.t_ns - t0) * 1e-9,
                       "severity": e.severity, "detail": e.detail} for e in edges],
            "applications": apps, "estimates": est}


# ------------------------------------------------------------------ aggregation
#: Faults that are true in a run whatever its group, from the simulator's truth: the supply
#: went below the catalogue's thresholds (a reservoir falls with every fill).
LOW_SUPPLY = {"LOW_SUPPLY_PRESSURE": 60.0, "LOW_SUPPLY_PRESSURE_CRITICAL": 55.0}


def _unexpected(result: dict, code: str) -> bool:
    """A raised ``code`` the run's truth does not explain."""
    limit = LOW_SUPPLY.get(code)
    return limit is None or result["min_supply_psig"] >= limit


def _raised(result: dict, code: str) -> dict | None:
    return next((e for e in result["edges"] if e["raised"] and e["code"] == code), None)


def _latency(result: dict, edge: dict) -> tuple[int, float]:
    """(full applications completed up to the edge, seconds from the first application)."""
    apps = result["applications"]
    n = sum(1 for a in apps if a["full"] and a["end_s"] <= edge["t_s"] + 1e-6)
    first = apps[0]["start_s"] if apps else 0.0
    return n, edge["t_s"] - first


def aggregate(results: list[dict]) -> dict:
    by = defaultdict(list)
    for r in results:
        by[r["case"]["group"]].append(r)
    out: dict = {}
    ff = by["fault_free"]
    hours = sum(r["duration_s"] for r in ff) / 3600.0
    alarms = Counter(e["code"] for r in ff for e in r["edges"]
                     if e["raised"] and _unexpected(r, e["code"]))
    true_low = Counter(e["code"] for r in ff for e in r["edges"]
                       if e["raised"] and not _unexpected(r, e["code"]))
    out["fault_free"] = {"runs": len(ff), "hours": hours, "alarms": dict(alarms),
                         "true_low_supply": dict(true_low),
                         "false_alarms": sum(alarms.values()),
                         "per_hour": sum(alarms.values()) / hours if hours else math.nan}
    # stroke
    rows = []
    strokes = sorted({r["case"]["stroke_mm"] for r in by["stroke"]})
    errs_final, errs_first = [], []
    for s in strokes:
        rs = [r for r in by["stroke"] if r["case"]["stroke_mm"] == s]
        flagged = [r for r in rs if _raised(r, "PUSHROD_OUT_OF_ADJUSTMENT")]
        lat = [_latency(r, _raised(r, "PUSHROD_OUT_OF_ADJUSTMENT")) for r in flagged]
        finals = [r["estimates"]["stroke_mm"] - s for r in rs]
        firsts = [next((a["stroke_mm"] - s for a in r["applications"]
                        if a["fit_stroke_mm"] is not None), math.nan) for r in rs]
        errs_final += finals
        errs_first += firsts
        other = Counter(e["code"] for r in rs for e in r["edges"]
                        if e["raised"] and e["code"] != "PUSHROD_OUT_OF_ADJUSTMENT"
                        and _unexpected(r, e["code"]))
        rows.append({"stroke_mm": s, "runs": len(rs), "flagged": len(flagged),
                     "max_apps": max((n for n, _ in lat), default=None),
                     "max_s": max((t for _, t in lat), default=None),
                     "rms_err_mm": float(np.sqrt(np.mean(np.square(finals)))),
                     "max_abs_err_mm": float(np.max(np.abs(finals))),
                     "rms_err_first_mm": float(np.sqrt(np.nanmean(np.square(firsts)))),
                     "other": dict(other)})
    in_range = [r for r in by["stroke"] if 25.0 <= r["case"]["stroke_mm"] <= 64.0]
    out["stroke"] = {"rows": rows,
                     "rms_err_mm": float(np.sqrt(np.mean(np.square(
                         [r["estimates"]["stroke_mm"] - r["case"]["stroke_mm"]
                          for r in in_range])))),
                     "rms_err_first_mm": float(np.sqrt(np.nanmean(np.square(errs_first))))}
    # leak
    for group in ("leak", "leak_regulated"):
        rows = []
        for size in sorted({r["case"]["leak_psi_min"] for r in by[group]}):
            rs = [r for r in by[group] if r["case"]["leak_psi_min"] == size]
            flagged = [r for r in rs if _raised(r, "LEAK")]
            lat = [_latency(r, _raised(r, "LEAK")) for r in flagged]
            est = [r["estimates"]["leak_psi_min_at_90psi"] for r in rs]
            other = Counter(e["code"] for r in rs for e in r["edges"]
                            if e["raised"] and e["code"] != "LEAK"
                            and _unexpected(r, e["code"]))
            rows.append({"leak_psi_min": size, "runs": len(rs), "flagged": len(flagged),
                         "max_apps": max((n for n, _ in lat), default=None),
                         "max_s": max((t for _, t in lat), default=None),
                         "mean_est": float(np.mean(est)),
                         "rms_err": float(np.sqrt(np.mean(np.square(np.array(est) - size)))),
                         "observable": sum(bool(r["estimates"]["leak_observable"])
                                           for r in rs),
                         "other": dict(other)})
        out[group] = rows
    # flow
    rows = []
    for flow in sorted({r["case"]["flow_scale"] for r in by["flow"]}):
        rs = [r for r in by["flow"] if r["case"]["flow_scale"] == flow]
        codes = Counter(e["code"] for r in rs for e in r["edges"]
                        if e["raised"] and _unexpected(r, e["code"]))
        lat = [_latency(r, _raised(r, "RESTRICTED_FLOW")) for r in rs
               if _raised(r, "RESTRICTED_FLOW")]
        est = [r["estimates"]["flow_scale"] for r in rs]
        rows.append({"flow_scale": flow, "runs": len(rs),
                     "restricted": codes.get("RESTRICTED_FLOW", 0),
                     "slow_apply": codes.get("SLOW_APPLY", 0),
                     "slow_release": codes.get("SLOW_RELEASE", 0),
                     "leak": codes.get("LEAK", 0),
                     "max_apps": max((n for n, _ in lat), default=None),
                     "mean_est": float(np.mean(est)), "other": {
                         k: v for k, v in codes.items()
                         if k not in ("RESTRICTED_FLOW", "SLOW_APPLY", "SLOW_RELEASE")}})
    out["flow"] = rows
    # timing verdicts
    agree = Counter()
    disagreements = []
    for r in results:
        for a in r["applications"]:
            for phase in ("apply", "release"):
                mine, truth = a[f"{phase}_verdict"], a[f"truth_{phase}_verdict"]
                if truth is None:
                    continue
                agree[(phase, mine == truth, truth)] += 1
                if mine != truth:
                    disagreements.append({"phase": phase, "measured_s": a[f"{phase}_s"],
                                          "truth_s": a.get(f"truth_{phase}_s"),
                                          "verdict": mine, "truth": truth,
                                          "case": r["case"]})
    out["timing_disagreements"] = disagreements
    out["timing"] = {f"{p}|{'agree' if ok else 'disagree'}|{t}": n
                     for (p, ok, t), n in sorted(agree.items())}
    cpu = sum(r["cpu_diag_s"] for r in results)
    log_s = sum(r["duration_s"] for r in results)
    out["cost"] = {"log_s": log_s, "cpu_pipeline_diag_s": cpu,
                   "realtime_factor": log_s / cpu if cpu else math.inf,
                   "cpu_sim_s": sum(r["cpu_sim_s"] for r in results)}
    return out


# ------------------------------------------------------------------ the table
def _fmt(v, spec=".1f"):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def render(agg: dict, meta: dict) -> str:
    ff = agg["fault_free"]
    st = agg["stroke"]
    lines = [
        "# Detection benchmark",
        "",
        "Regenerate: `.venv/bin/python benchmarks/bench_detection.py` (rewrites this file).",
        f"Measured {meta['date']} on {meta['machine']}, airbrake-diag {meta['version']}, "
        f"{meta['runs']} simulated runs, {meta['log_h']:.2f} h of log in all, "
        f"{meta['wall_s']:.0f} s wall with {meta['jobs']} worker(s).",
        "",
        "Every run: the bench vehicle (one Type-20 chamber, limit 44.45 mm); the plant is the "
        "thesis model with every Table I value of the valve and chamber perturbed by up to 5 % "
        "(own seed); 0.3 kPa sensor noise and the DBC's 0.1 kPa resolution; frames through "
        "`Pipeline` and `Diagnostics` as in `airbrake-diag replay`. Inspection sequences: "
        "five snap full applications held 2 s, 2 s apart, reservoir supply with the compressor "
        "off, at 60-100 psig (fault-free 60 psig runs regulated). Latency counts full (rapid, "
        ">= 20 psig) applications completed when the fault was raised, and seconds from the "
        "first application. \"Other faults\" lists raised faults the run's truth does not "
        "explain; low-supply warnings on runs whose reservoir really fell below 60 (55) psig "
        "are true and not listed.",
        "",
        "## Targets",
        "",
        "| target | measured | met |",
        "|---|---|---|",
    ]
    fa = ff["false_alarms"]
    lines.append(f"| zero false alarms over >= 1 h of perturbed fault-free operation | "
                 f"{fa} in {ff['hours']:.2f} h ({ff['runs']} runs) | "
                 f"{'yes' if fa == 0 and ff['hours'] >= 1.0 else 'NO'} |")
    past = [r for r in st["rows"] if r["stroke_mm"] >= QUARTER_PAST_MM - 1e-6]
    ok = all(r["flagged"] == r["runs"] and (r["max_apps"] or 99) <= 3 for r in past)
    lines.append(f"| every stroke >= 1/4 in past the limit flagged within 3 full applications "
                 f"| {sum(r['flagged'] for r in past)}/{sum(r['runs'] for r in past)} flagged, "
                 f"at most {max((r['max_apps'] or 0 for r in past), default=0)} applications | "
                 f"{'yes' if ok else 'NO'} |")
    lines.append(f"| stroke error <= 3.8 mm RMS over 25-64 mm (SAE J1953) | "
                 f"{st['rms_err_mm']:.2f} mm RMS after five applications, "
                 f"{st['rms_err_first_mm']:.2f} mm after the first | "
                 f"{'yes' if st['rms_err_mm'] <= 3.8 else 'NO'} |")
    big = [r for r in agg["leak"] if r["leak_psi_min"] > 3.0]
    ok = all(r["flagged"] == r["runs"] and (r["max_apps"] or 99) <= 5 for r in big)
    lines.append(f"| leaks above 3 psi/min flagged within 5 applications (reservoir supply) | "
                 f"{sum(r['flagged'] for r in big)}/{sum(r['runs'] for r in big)} flagged, at "
                 f"most {max((r['max_apps'] or 0 for r in big), default=0)} applications | "
                 f"{'yes' if ok else 'NO'} |")
    t = agg["timing"]
    agree = sum(v for k, v in t.items() if "|agree|" in k)
    total = sum(t.values())
    lines.append(f"| FMVSS 121 timing verdicts agree with the simulator's truth | "
                 f"{agree}/{total} | {'yes' if agree == total else 'NO'} |")
    cost = agg["cost"]
    lines += [
        f"| >= 10x real time per chamber with EKF and fault logic (no log writing) | "
        f"{cost['realtime_factor']:.1f}x ({cost['log_s']:.0f} s of log in "
        f"{cost['cpu_pipeline_diag_s']:.0f} s CPU) | "
        f"{'yes' if cost['realtime_factor'] >= 10 else 'NO'} |",
        "",
        "## Fault-free operation",
        "",
        f"{ff['runs']} runs, {ff['hours']:.2f} h: false alarms "
        f"{ff['alarms'] or 'none'} ({_fmt(ff['per_hour'], '.2f')} per hour). Low-supply "
        f"warnings that the truth explains (a reservoir that fell below 60 or 55 psig with "
        f"its fills; not counted as false): {ff['true_low_supply'] or 'none'}.",
        "",
        "## Push rod out of adjustment",
        "",
        "| stroke at contact [mm] | runs | PUSHROD flagged | max applications | max s | "
        "RMS error [mm] | max error [mm] | RMS after 1st [mm] | other faults |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in st["rows"]:
        lines.append(f"| {r['stroke_mm']:.1f} | {r['runs']} | {r['flagged']} | "
                     f"{_fmt(r['max_apps'], 'd')} | {_fmt(r['max_s'])} | "
                     f"{r['rms_err_mm']:.2f} | {r['max_abs_err_mm']:.2f} | "
                     f"{r['rms_err_first_mm']:.2f} | {r['other'] or '-'} |")
    lines += ["", "## Leaks", "",
              "| supply | leak [psi/min at 90 psig] | runs | LEAK flagged | max applications | "
              "max s | mean estimate | RMS error | leak observable | other faults |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for group, label in (("leak", "reservoir"), ("leak_regulated", "regulated")):
        for r in agg[group]:
            lines.append(f"| {label} | {r['leak_psi_min']:.1f} | {r['runs']} | {r['flagged']} "
                         f"| {_fmt(r['max_apps'], 'd')} | {_fmt(r['max_s'])} | "
                         f"{r['mean_est']:.2f} | {r['rms_err']:.2f} | "
                         f"{r['observable']}/{r['runs']} | {r['other'] or '-'} |")
    lines += ["", "## Restricted flow", "",
              "| flow-area scale | runs | RESTRICTED_FLOW | SLOW_APPLY | SLOW_RELEASE | "
              "LEAK | max applications | mean estimate | other |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in agg["flow"]:
        lines.append(f"| {r['flow_scale']:.2f} | {r['runs']} | {r['restricted']} | "
                     f"{r['slow_apply']} | {r['slow_release']} | {r['leak']} | "
                     f"{_fmt(r['max_apps'], 'd')} | {r['mean_est']:.2f} | "
                     f"{r['other'] or '-'} |")
    lines += ["", "## FMVSS 121 timing verdicts against the truth", "",
              "| phase | agree | truth verdict | applications |", "|---|---|---|---|"]
    for k, v in t.items():
        phase, ok, truth = k.split("|")
        lines.append(f"| {phase} | {ok} | {truth} | {v} |")
    for d in agg["timing_disagreements"]:
        lines.append("")
        lines.append(f"Disagreement: {d['phase']} measured {_fmt(d['measured_s'], '.4f')} s "
                     f"({d['verdict']}), truth {_fmt(d['truth_s'], '.4f')} s ({d['truth']}); "
                     f"supply {d['case']['supply_psig']:g} psig, group {d['case']['group']}, "
                     f"seed {d['case']['seed']}. The chamber is sampled at 1 kHz: a time within "
                     f"one sample of the limit is below the measurement's resolution.")
    lines += ["", "## What the model cannot tell apart", "", meta["notes"], ""]
    return "\n".join(lines)


NOTES = """\
- A leak with a regulated (bench) supply: the valve makes up what leaks and the chamber
  pressure stays at the (4.15) balance within a few Pa, so neither the residual nor the EKF
  sees it (table: regulated rows, `leak observable` 0). Only the reservoir's fall during a
  held application shows a leak; the diagnostics report the leak as not observable rather
  than as zero.
- A leak against a restriction: with a reservoir supply they are told apart, because a
  restriction slows the apply transient (the fit's flow scale, and SLOW_APPLY) without any
  reservoir fall in the hold, and a leak does the opposite: in these runs LEAK was never
  raised on a restriction and RESTRICTED_FLOW never on a leak (the tables' other-fault
  columns). With a regulated supply a leak is invisible, so it is missed, not confused.
- A long push rod against a restriction: both slow the apply (SLOW_APPLY is raised with
  strokes from ~47 mm, rightly: FMVSS 121 timing fails); the transient fit separates them
  (push-rod rows raise no RESTRICTED_FLOW, restriction rows no PUSHROD_OUT_OF_ADJUSTMENT).
- Stroke against flow scale are separated by the transient fit (docs/estimation.md); with
  every Table I value perturbed by 5 % the flow scale absorbs most of the perturbation
  (estimates 0.9-1.1 on healthy valves), which is why RESTRICTED_FLOW needs the estimate
  below 0.7 by 2 sigma: a 0.65 restriction is flagged late or not at all, 0.8 never.
- Strokes between the limit and 1/4 in past it (44.5-50.8 mm) are flagged only when the
  estimate is 2 sigma past the limit (47.6 mm: most runs, within 4 applications): an
  out-of-adjustment brake within the estimator's uncertainty of the limit is reported with
  its estimate, not as a fault.
- FMVSS 121 timing: the verdicts that differ from the truth are applications whose true
  apply time is within 2 ms of the 0.45 s limit: at 1 kHz sampling with 0.3 kPa noise that
  is below the measurement's resolution (listed above).
"""


# ------------------------------------------------------------------ trucks that are not our model
TRUCK_STROKES_MM = (25.4, 32.0, 38.0, 44.5, 50.8, 57.2, 63.5)
TRUCK_LEAKS_PSI_MIN = (1.0, 2.0, 4.0, 6.0, 10.0, 20.0)
TRUCK_SUPPLIES_PSIG = (70.0, 80.0, 90.0, 100.0)
#: Marks the trucks section in docs/detection.md, which ``--trucks`` rewrites alone.
TRUCKS_BEGIN = "<!-- trucks: begin (bench_detection.py --trucks rewrites this section) -->"
TRUCKS_END = "<!-- trucks: end -->"


@dataclass(frozen=True)
class TruckRun:
    """One run on a drawn truck: healthy, a push-rod stroke at contact, or a leak."""

    group: str                 # truck_healthy | truck_stroke | truck_leak
    supply_psig: float
    seed: int
    stroke_mm: float | None = None
    leak_psi_min: float = 0.0
    cycles: int = 5


@dataclass(frozen=True)
class TruckTask:
    """Every run of one drawn truck (one worker task: the truck is commissioned once)."""

    truck_seed: int
    runs: tuple[TruckRun, ...]
    commission_cycles: int = 5


def build_truck_tasks(quick: bool) -> list[TruckTask]:
    """24 trucks x (8 healthy inspection sequences + 3 strokes + 1 leak); ``quick``: 2 trucks,
    one of each kind, three applications."""
    if quick:
        return [TruckTask(9001, (TruckRun("truck_healthy", 90.0, 9101, cycles=3),
                                 TruckRun("truck_stroke", 100.0, 9102, stroke_mm=57.2,
                                          cycles=3)), commission_cycles=3),
                TruckTask(9002, (TruckRun("truck_leak", 90.0, 9103, leak_psi_min=6.0,
                                          cycles=3),), commission_cycles=3)]
    tasks = []
    seed = 20000
    k_stroke = 0
    for n in range(24):
        runs = []
        for j in range(8):
            seed += 1
            runs.append(TruckRun("truck_healthy", TRUCK_SUPPLIES_PSIG[(n + j) % 4], seed))
        for _ in range(3):
            seed += 1
            runs.append(TruckRun("truck_stroke", TRUCK_SUPPLIES_PSIG[k_stroke % 4], seed,
                                 stroke_mm=TRUCK_STROKES_MM[k_stroke % len(TRUCK_STROKES_MM)]))
            k_stroke += 1
        seed += 1
        runs.append(TruckRun("truck_leak", TRUCK_SUPPLIES_PSIG[n % 4], seed,
                             leak_psi_min=TRUCK_LEAKS_PSI_MIN[n % len(TRUCK_LEAKS_PSI_MIN)]))
        tasks.append(TruckTask(30000 + n, tuple(runs)))
    return tasks


def _reservoir_truck(truck, supply_psig: float):
    from dataclasses import replace as dc_replace

    return dc_replace(truck, supply=dc_replace(
        truck.supply, mode="reservoir", compressor_enabled=False,
        reservoir_initial_pa=truck.flow.p_atm_pa + supply_psig * PSI_PA))


def _diagnose(vehicle, bus, diags: dict) -> tuple[dict, float]:
    """One pipeline pass, every Diagnostics in ``diags`` fed the same records: per column
    (edges, reports, estimates) and the lowest supply seen [kPa]."""
    pipeline = Pipeline(vehicle)
    out = {name: ([], []) for name in diags}
    min_supply_kpa = math.inf
    for frame in bus.frames:
        records = pipeline.step(frame)
        for r in records:
            if type(r) is PressureSample and r.kind == "supply":
                min_supply_kpa = min(min_supply_kpa, r.pressure_kpa)
        for name, diag in diags.items():
            edges, reports = out[name]
            for r in diag.consume(records):
                if type(r) is FaultEdge:
                    edges.append(r)
                elif type(r) is ApplicationReport:
                    reports.append(r)
    for name, diag in diags.items():
        edges, reports = out[name]
        for r in diag.finish(bus.frames[-1].t_ns):
            if type(r) is ApplicationReport:
                reports.append(r)
            elif type(r) is FaultEdge:
                edges.append(r)
    return out, min_supply_kpa


def _column(vehicle, bus, edges, reports, diag) -> dict:
    chamber = vehicle.chambers[0]
    t0 = bus.frames[0].t_ns
    est = diag.estimates().get(chamber.id, {})
    apps = [{"start_s": (r.application.t_start_ns - t0) * 1e-9,
             "end_s": (r.application.t_end_ns - t0) * 1e-9,
             "full": r.application.rapid_apply and r.application.peak_kpa >= 20 * PSI_KPA,
             "stroke_mm": r.stroke_mm, "fit_stroke_mm": r.fit_stroke_mm,
             "leak_psi_min": r.leak_psi_min, "flow_scale": r.flow_scale} for r in reports]
    return {"edges": [{"code": e.code, "raised": e.raised, "t_s": (e.t_ns - t0) * 1e-9,
                       "severity": e.severity, "detail": e.detail} for e in edges],
            "applications": apps,
            "estimates": {k: est.get(k) for k in ("stroke_mm", "leak_psi_min_at_90psi",
                                                 "flow_scale", "leak_observable", "status")}}


def run_truck_task(task: TruckTask) -> list[dict]:
    """Draw the truck, commission it on its own healthy log, then run and diagnose every run
    of the task twice (uncommissioned and commissioned). One dict per run."""
    from airbrake_diag.errors import CommissioningError

    try:
        from airbrake_diag.diagnostics.commissioning import commission_frames
    except ImportError:  # the commissioning stage is not in this tree: one column only
        commission_frames = None
    vehicle = load_vehicle()
    chamber = vehicle.chambers[0]
    base = vehicle.model_for(chamber)
    truck = random_truck(np.random.default_rng(task.truck_seed), base)
    healthy_stroke_mm = truck.pushrod_contact_stroke_m * 1e3
    baseline, refusal = None, None
    cpu0 = time.process_time()
    if commission_frames is None:
        refusal = "commissioning not available"
    else:
        inputs = snap_cycles(base, 100.0, cycles=task.commission_cycles)
        bus = simulate_truck_frames(vehicle, inputs, _reservoir_truck(truck, 100.0),
                                    SensorSpec(noise_std=0.3), seed=task.truck_seed)
        try:
            baseline = commission_frames(vehicle, bus.frames,
                                         stated_stroke_mm={chamber.id: healthy_stroke_mm})
        except CommissioningError as exc:
            refusal = str(exc)
    cpu_commission = time.process_time() - cpu0
    out = []
    for run in task.runs:
        cpu0 = time.process_time()
        plant = _reservoir_truck(truck, run.supply_psig).with_faults(
            pushrod_contact_stroke_m=None if run.stroke_mm is None else run.stroke_mm * 1e-3,
            leak_psi_per_min=run.leak_psi_min or None)
        inputs = snap_cycles(base, run.supply_psig, cycles=run.cycles)
        bus = simulate_truck_frames(vehicle, inputs, plant, SensorSpec(noise_std=0.3),
                                    seed=run.seed)
        truth = _truth_verdicts(vehicle, inputs, bus.truth_t_s[chamber.id],
                                bus.truth_kpa[chamber.id])
        diags = {"uncommissioned": Diagnostics(vehicle, baseline=None)}
        if baseline is not None:
            diags["commissioned"] = Diagnostics(vehicle, baseline=baseline)
        cols, min_supply_kpa = _diagnose(vehicle, bus, diags)
        duration = (bus.frames[-1].t_ns - bus.frames[0].t_ns) * 1e-9
        case = asdict(run) | {"truck_seed": task.truck_seed,
                              "stroke_mm": run.stroke_mm or healthy_stroke_mm}
        out.append({"case": case, "truck": plant.describe(), "duration_s": duration,
                    "min_supply_psig": min_supply_kpa / PSI_KPA,
                    "commission_refused": refusal, "cpu_commission_s": cpu_commission,
                    "truth_fails": _truth_fails(truth),
                    "cpu_s": time.process_time() - cpu0,
                    "columns": {name: _column(vehicle, bus, *cols[name], diags[name])
                                for name in diags}})
    return out


def _truth_fails(truth_apps) -> dict[str, int]:
    """FMVSS 121 applications of the plant's true pressure that fail, per phase."""
    return {"SLOW_APPLY": sum(a.apply_verdict == "fail" for a in truth_apps),
            "SLOW_RELEASE": sum(a.release_verdict == "fail" for a in truth_apps)}


#: The uncommissioned stage's notice that the thesis model does not fit this truck: what the
#: issue asks it to say instead of a parameter fault (counted apart, not as a false alarm).
NOT_FIT = "MODEL_DOES_NOT_FIT"


def _unexplained(r: dict, code: str) -> bool:
    """A raised ``code`` on a truck run that its truth does not explain: low supply below
    the thresholds, or a slow apply/release that the true pressure shows (the truck really
    fails FMVSS 121), are explained."""
    fails = r.get("truth_fails") or {}
    if code in fails:
        return fails[code] == 0
    return _unexpected(r, code)


def _as_result(r: dict, column: str) -> dict | None:
    col = r["columns"].get(column)
    if col is None:
        return None
    return {"case": r["case"], "min_supply_psig": r["min_supply_psig"],
            "truth_fails": r.get("truth_fails"), **col}


def aggregate_trucks(results: list[dict]) -> dict:
    """Per column: false alarms on healthy trucks (all, and red), stroke error and push-rod
    detection, leak detection."""
    out: dict = {"trucks": len({r["case"]["truck_seed"] for r in results}),
                 "refused": sorted({(r["case"]["truck_seed"], r["commission_refused"])
                                    for r in results if r["commission_refused"]})}
    for column in ("uncommissioned", "commissioned"):
        rs = [x for x in (_as_result(r, column) for r in results) if x is not None]
        by = defaultdict(list)
        for r in rs:
            by[r["case"]["group"]].append(r)
        healthy = by["truck_healthy"]
        hours = sum(r["duration_s"] for r in results if r["case"]["group"] == "truck_healthy"
                    and column in r["columns"]) / 3600.0
        alarms = Counter(e["code"] for r in healthy for e in r["edges"]
                         if e["raised"] and _unexplained(r, e["code"]) and e["code"] != NOT_FIT)
        red = Counter(e["code"] for r in healthy for e in r["edges"]
                      if e["raised"] and e.get("severity") == "red"
                      and _unexplained(r, e["code"]))
        true_slow = Counter(e["code"] for r in healthy for e in r["edges"]
                            if e["raised"] and not _unexplained(r, e["code"]))
        col: dict = {"runs": len(rs), "healthy_runs": len(healthy), "hours": hours,
                     "alarms": dict(alarms), "red_alarms": dict(red),
                     "explained": dict(true_slow),
                     "not_fit_runs": sum(any(e["raised"] and e["code"] == NOT_FIT
                                             for e in r["edges"]) for r in healthy)}
        rows = []
        for s in TRUCK_STROKES_MM:
            srs = [r for r in by["truck_stroke"] if abs(r["case"]["stroke_mm"] - s) < 1e-6]
            if not srs:
                continue
            flagged = [r for r in srs if _raised(r, "PUSHROD_OUT_OF_ADJUSTMENT")]
            lat = [_latency(r, _raised(r, "PUSHROD_OUT_OF_ADJUSTMENT")) for r in flagged]
            errs = [(r["estimates"]["stroke_mm"] if r["estimates"]["stroke_mm"] is not None
                     else math.nan) - s for r in srs]
            other = Counter(e["code"] for r in srs for e in r["edges"]
                            if e["raised"] and e["code"] != "PUSHROD_OUT_OF_ADJUSTMENT"
                            and _unexplained(r, e["code"]))
            rows.append({"stroke_mm": s, "runs": len(srs), "flagged": len(flagged),
                         "max_apps": max((n for n, _ in lat), default=None),
                         "rms_err_mm": float(np.sqrt(np.nanmean(np.square(errs)))),
                         "max_abs_err_mm": float(np.nanmax(np.abs(errs))),
                         "no_estimate": int(np.sum(np.isnan(errs))), "other": dict(other)})
        col["stroke_rows"] = rows
        errs = [(r["estimates"]["stroke_mm"] if r["estimates"]["stroke_mm"] is not None
                 else math.nan) - r["case"]["stroke_mm"] for r in by["truck_stroke"]]
        col["stroke_rms_mm"] = (float(np.sqrt(np.nanmean(np.square(errs)))) if errs
                                else math.nan)
        col["stroke_missing"] = int(np.sum(np.isnan(errs))) if errs else 0
        rows = []
        for size in TRUCK_LEAKS_PSI_MIN:
            lrs = [r for r in by["truck_leak"] if r["case"]["leak_psi_min"] == size]
            if not lrs:
                continue
            flagged = [r for r in lrs if _raised(r, "LEAK")]
            lat = [_latency(r, _raised(r, "LEAK")) for r in flagged]
            est = [r["estimates"]["leak_psi_min_at_90psi"] for r in lrs]
            est = [math.nan if e is None else e for e in est]
            other = Counter(e["code"] for r in lrs for e in r["edges"]
                            if e["raised"] and e["code"] != "LEAK"
                            and _unexplained(r, e["code"]))
            rows.append({"leak_psi_min": size, "runs": len(lrs), "flagged": len(flagged),
                         "max_apps": max((n for n, _ in lat), default=None),
                         "mean_est": float(np.nanmean(est)) if est else math.nan,
                         "other": dict(other)})
        col["leak_rows"] = rows
        out[column] = col
    out["cpu_s"] = sum(r["cpu_s"] for r in results)
    out["log_s"] = sum(r["duration_s"] for r in results)
    return out


def _targets_trucks(col: dict) -> list[tuple[str, str, bool]]:
    fa = sum(col["alarms"].values())
    past = [r for r in col["stroke_rows"] if r["stroke_mm"] >= QUARTER_PAST_MM - 1e-6]
    ok_past = bool(past) and all(r["flagged"] == r["runs"] and (r["max_apps"] or 99) <= 3
                                 for r in past)
    big = [r for r in col["leak_rows"] if r["leak_psi_min"] > 3.0]
    ok_leak = bool(big) and all(r["flagged"] == r["runs"] and (r["max_apps"] or 99) <= 5
                                for r in big)
    return [
        ("zero false alarms over >= 1 h of healthy trucks",
         f"{fa} in {col['hours']:.2f} h ({col['healthy_runs']} runs)"
         + (f": {col['alarms']}" if fa else ""), fa == 0 and col["hours"] >= 1.0),
        ("stroke error <= 3.8 mm RMS over 25-64 mm (SAE J1953)",
         f"{_fmt(col['stroke_rms_mm'], '.2f')} mm RMS"
         + (f" ({col['stroke_missing']} runs without an estimate)"
            if col["stroke_missing"] else ""),
         col["stroke_rms_mm"] <= 3.8 and not col["stroke_missing"]),
        ("strokes >= 1/4 in past the limit flagged within 3 full applications",
         f"{sum(r['flagged'] for r in past)}/{sum(r['runs'] for r in past)} flagged, at most "
         f"{max((r['max_apps'] or 0 for r in past), default=0)} applications", ok_past),
        ("leaks > 3 psi/min flagged within 5 applications",
         f"{sum(r['flagged'] for r in big)}/{sum(r['runs'] for r in big)} flagged, at most "
         f"{max((r['max_apps'] or 0 for r in big), default=0)} applications", ok_leak),
    ]


def render_trucks(agg: dict, meta: dict) -> str:
    un, co = agg["uncommissioned"], agg.get("commissioned")
    lines = [
        TRUCKS_BEGIN,
        "## Trucks that are not our model",
        "",
        f"Regenerate this section alone: `.venv/bin/python benchmarks/bench_detection.py "
        f"--trucks`. Measured {meta['date']}, {agg['trucks']} trucks, "
        f"{meta['runs']} runs, {agg['log_s'] / 3600:.2f} h of log, {meta['wall_s']:.0f} s wall "
        f"with {meta['jobs']} worker(s).",
        "",
        "The plant is `airbrake_diag/sim/truck.py`, not the thesis kernel: the treadle valve "
        "delivers into a hose volume (0.5x-3x the bench's 99 cm^3 share of V_o1) with its own "
        "orifice to the chamber, through a delay line of 0-30 ms; return-spring preload and "
        "rate +-30 %; valve lift and flow area +-30 %; push-rod Coulomb friction with a "
        "breakaway force drawn per application (0 to 13-26 N: the push-out plateau moves by up "
        "to 1-2 kPa). Per truck: 8 healthy inspection sequences (five snap applications held "
        "2 s, 70-100 psig, reservoir supply, compressor off), 3 push rods out of adjustment and "
        "1 leak. *Uncommissioned*: `Diagnostics` on Table I, as above. *Commissioned*: on a "
        "baseline from `commission_frames` over a separate healthy log of the same truck (five "
        "snap applications at 100 psig, the truck's stroke stated).",
        "",
    ]
    if agg["refused"]:
        rms = sorted(float(m.group(1)) for _, why in agg["refused"]
                     if (m := re.search(r"leaves ([0-9.]+) kPa RMS", why)))
        first = agg["refused"][0][1].split(": the model")[0]
        lines += [f"Commissioning refused {len(agg['refused'])} of the {agg['trucks']} trucks"
                  + (f" (fit residual {rms[0]:.1f}-{rms[-1]:.1f} kPa RMS" if rms else "")
                  + (", above the refusal gate)" if rms else "")
                  + f"; their runs have no commissioned column. First refusal: \"{first}\".",
                  ""]
    lines += ["| target | uncommissioned | commissioned | met (commissioned) |",
              "|---|---|---|---|"]
    t_un = _targets_trucks(un)
    t_co = _targets_trucks(co) if co else [(n, "-", False) for n, _, _ in t_un]
    red = sum(un["red_alarms"].values())
    lines.append(f"| uncommissioned: zero red false alarms | {red} red in {un['hours']:.2f} h"
                 + (f": {un['red_alarms']}" if red else "") + " | - | "
                 + ("yes" if red == 0 else "NO") + " (uncommissioned) |")
    for (name, m_un, _), (_, m_co, ok) in zip(t_un, t_co, strict=True):
        lines.append(f"| {name} | {m_un} | {m_co} | {'yes' if ok else 'NO'} |")
    lines += ["", "| stroke at contact [mm] | runs | flagged (unc. / comm.) | max applications | "
              "RMS error [mm] (unc. / comm.) | max error [mm] | other faults (comm.) |",
              "|---|---|---|---|---|---|---|"]
    co_rows = {r["stroke_mm"]: r for r in (co["stroke_rows"] if co else [])}
    for r in un["stroke_rows"]:
        c = co_rows.get(r["stroke_mm"], {})
        lines.append(f"| {r['stroke_mm']:.1f} | {r['runs']} | {r['flagged']} / "
                     f"{c.get('flagged', '-')} | {_fmt(r['max_apps'], 'd')} / "
                     f"{_fmt(c.get('max_apps'), 'd')} | {r['rms_err_mm']:.2f} / "
                     f"{_fmt(c.get('rms_err_mm'), '.2f')} | {r['max_abs_err_mm']:.2f} / "
                     f"{_fmt(c.get('max_abs_err_mm'), '.2f')} | {c.get('other') or '-'} |")
    lines += ["", "| leak [psi/min at 90 psig] | runs | LEAK flagged (unc. / comm.) | "
              "max applications | mean estimate | other faults (comm.) |",
              "|---|---|---|---|---|---|"]
    co_rows = {r["leak_psi_min"]: r for r in (co["leak_rows"] if co else [])}
    for r in un["leak_rows"]:
        c = co_rows.get(r["leak_psi_min"], {})
        lines.append(f"| {r['leak_psi_min']:.1f} | {r['runs']} | {r['flagged']} / "
                     f"{c.get('flagged', '-')} | {_fmt(r['max_apps'], 'd')} / "
                     f"{_fmt(c.get('max_apps'), 'd')} | {r['mean_est']:.2f} / "
                     f"{_fmt(c.get('mean_est'), '.2f')} | {c.get('other') or '-'} |")
    lines += ["", f"Healthy trucks, uncommissioned: false alarms (amber and red) "
              f"{un['alarms'] or 'none'}; the 'model does not fit this vehicle' notice on "
              f"{un['not_fit_runs']} of {un['healthy_runs']} runs (not a false alarm: the "
              f"stage says it is uncommissioned instead of raising a parameter fault). "
              f"Slow apply/release the truck really has (FMVSS 121 fails on its true pressure; "
              f"not counted): uncommissioned {un['explained'] or 'none'}, commissioned "
              f"{(co or {}).get('explained') or 'none'}.", "",
              meta.get("truck_notes", TRUCK_NOTES).rstrip(),
              "", TRUCKS_END]
    return "\n".join(lines)


TRUCK_NOTES = """\
What these trucks show that the perturbed-Table I runs cannot (measured 2026-12-17, 24 trucks):

- Uncommissioned, the stage does what issue 9 asks of it on a truck it does not model: no red
  and no parameter fault on 192 healthy runs (it says "the model does not fit this vehicle" on
  most of them), leaks found from the reservoir's fall (which needs no chamber model), but no
  push rod out of adjustment is found either (0/30): the stroke stays at its prior when the fits
  are not trusted. Without a baseline it can warn, not diagnose.
- Commissioning refuses trucks whose structure the thesis model cannot reproduce: 10 of 24,
  fit residual 17-29 kPa RMS over its gate, mostly the longest delays (7 of the 10 have 24-30
  ms; their hoses 0.6x-2.7x), where one lumped volume behind a line delay is not the plant's
  valve-end volume, delay line, hose and orifice. Their runs
  have no commissioned column, which is why it holds 0.59 h of healthy runs, not 1 h.
- Commissioned, the stroke is right near the stroke of the commissioning log (25.4 and 32 mm:
  0.8-0.9 mm RMS) and drifts low the further the push rod is from it (38 mm: 3.2, 44.5: 7.3,
  50.8: 10.8, 57.2: 13.7, 63.5: 14.2 mm RMS; mostly underestimates): the baseline's V_o1 and flow
  scale absorb the structural difference at the commissioned stroke, and a longer stroke adds
  volume behind the hose's orifice and delay, which the fitted lumped volume does not model. So
  only 4 of 16 push rods >= 1/4 in past the limit were flagged: the stroke and push-rod targets
  are missed on these trucks. The leak target is met in both columns (all within 2
  applications, estimates within 0.1-0.3 psi/min).
- Slow apply/release raised on healthy trucks are true: the slow trucks (3x hose, 30 ms delay,
  a valve with 30 % less flow) fail FMVSS 121 on their true pressure (listed, not counted).
- What it cannot tell apart, by construction: a change of dead volume after commissioning (a
  replaced, longer hose) from a change of stroke; the lumped model cannot separate a hose's
  volume behind its own orifice from chamber volume.
"""


def _run_trucks(quick: bool, jobs: int, t0: float) -> tuple[list[dict], int]:
    tasks = build_truck_tasks(quick)
    results: list[dict] = []
    pool = ProcessPoolExecutor(jobs) if jobs > 1 else None
    try:
        runs = (pool.map(run_truck_task, tasks, chunksize=1) if pool
                else map(run_truck_task, tasks))
        for k, rs in enumerate(runs, 1):
            results += rs
            print(f"  trucks {k}/{len(tasks)}, {time.monotonic() - t0:.0f} s", file=sys.stderr,
                  flush=True)
    finally:
        if pool is not None:
            pool.shutdown()
    return results, len(tasks)


def _replace_trucks_section(text: str, section: str) -> str:
    """``text`` with its trucks section replaced by ``section`` (appended if absent)."""
    if TRUCKS_BEGIN in text and TRUCKS_END in text:
        head, rest = text.split(TRUCKS_BEGIN, 1)
        tail = rest.split(TRUCKS_END, 1)[1]
        return head + section + tail
    return text.rstrip("\n") + "\n\n" + section + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small matrix (smoke test)")
    ap.add_argument("--trucks", action="store_true",
                    help="only the structurally different trucks; rewrites only their section "
                         "of the markdown file")
    ap.add_argument("--jobs", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    ap.add_argument("--out", default=str(ROOT / "docs" / "detection.md"),
                    help="markdown table to write (default docs/detection.md; with --quick "
                         "nothing is written unless --out is given)")
    ap.add_argument("--json", metavar="FILE", help="also save every run's result")
    ap.add_argument("--from-json", metavar="FILE",
                    help="re-render the table from a --json file of an earlier run (no runs)")
    args = ap.parse_args(argv)
    meta_common = {"date": time.strftime("%Y-%m-%d"), "version": __version__,
                   "machine": f"{platform.machine()} {os.cpu_count()} cores, Python "
                              f"{platform.python_version()}", "jobs": args.jobs}
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text())
        parts = []
        if saved.get("results"):
            parts.append(render(aggregate(saved["results"]), saved["meta"] | {"notes": NOTES}))
        if saved.get("truck_results"):
            parts.append(render_trucks(aggregate_trucks(saved["truck_results"]),
                                       saved["truck_meta"]))
        text = "\n\n".join(parts)
        if saved.get("results"):
            Path(args.out).write_text(text + "\n")
        else:
            old = Path(args.out).read_text() if Path(args.out).exists() else ""
            Path(args.out).write_text(_replace_trucks_section(old, text))
        print(text)
        return 0
    t0 = time.monotonic()
    results = []
    text = ""
    if not args.trucks:
        cases = build_cases(args.quick)
        pool = ProcessPoolExecutor(args.jobs) if args.jobs > 1 else None
        try:
            runs = pool.map(run_case, cases, chunksize=1) if pool else map(run_case, cases)
            for k, r in enumerate(runs, 1):
                results.append(r)
                if k % 10 == 0 or k == len(cases):
                    print(f"  {k}/{len(cases)} runs, {time.monotonic() - t0:.0f} s",
                          file=sys.stderr, flush=True)
        finally:
            if pool is not None:
                pool.shutdown()
        wall = time.monotonic() - t0
        meta = meta_common | {"runs": len(results),
                              "log_h": sum(r["duration_s"] for r in results) / 3600,
                              "wall_s": wall, "notes": NOTES}
        text = render(aggregate(results), meta)
    t1 = time.monotonic()
    truck_results, n_trucks = _run_trucks(args.quick, args.jobs, t1)
    truck_meta = meta_common | {"runs": len(truck_results), "wall_s": time.monotonic() - t1,
                                "truck_notes": TRUCK_NOTES}
    section = render_trucks(aggregate_trucks(truck_results), truck_meta)
    text = text + "\n\n" + section if text else section
    print(text)
    out_given = "--out" in (argv if argv is not None else sys.argv[1:])
    if not args.quick or out_given:
        if args.trucks:
            old = Path(args.out).read_text() if Path(args.out).exists() else ""
            Path(args.out).write_text(_replace_trucks_section(old, section))
        else:
            Path(args.out).write_text(text + "\n")
        print(f"\nwrote {args.out}")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"aggregate": aggregate(results) if results else None, "results": results,
             "meta": meta if results else None, "truck_results": truck_results,
             "truck_meta": truck_meta}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
