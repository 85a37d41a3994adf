#!/usr/bin/env python3
"""Benchmark: the whole-vehicle kernel's cost per chamber-step, against plain C, in one run.

Run ``.venv/bin/python benchmarks/bench_vehicle_kernel.py`` (``--help`` for the options). It
exits 0 whether or not a target is met: a benchmark, not a test
(``tests/test_vehicle_model.py`` checks that the C reference and the kernel agree).

Target (issue 10 item 6): the model kernel per chamber-step within 5x of a plain C
implementation of the same RK4 step, measured in the same run; print the cost per chamber and
how it grows from 1 to 12 chambers.

What is timed
-------------
* **Kernel vs C, per chamber-step.** The topology "one treadle valve, n Type-20 chambers on its
  primary delivery" for n = 1, 2, 4, 6, 10, 12 (``--chambers``): the same snap application from
  100 psig (full pedal force held from rest, ``--steps`` RK4 steps of 1e-4 s: push-out,
  stroke, shoe contact, filling to supply) integrated by ``vehicle_kernel.advance`` and by
  ``benchmarks/c_ref/rk4_chamber.c`` (compiled here with ``cc -O2 -shared``, called through
  ctypes once for the whole run, so the call overhead is negligible). Both start from the same
  state; their end pressures must agree (printed: they do to round-off). Cost = CPU time of the
  thread / (steps x chambers), the median of ``--repeats`` runs, the process pinned to one core.
* **Shipped vehicles.** ``configs/vehicle_tractor_6x4.toml`` (6 chambers, 1 relay) and
  ``configs/vehicle_tractor_trailer.toml`` (10 chambers, 2 relays) on the ``snap_100``
  scenario at 1 kHz inputs: (a) ``VehicleModel.run_series`` (the loop in compiled code) and
  (b) the lockstep a daemon would run, ``set_inputs`` + ``advance_to`` once per 1 kHz frame
  from Python. Figures: ns per chamber-step (control lines and valves included in the cost) and
  the real-time factor (simulated seconds per CPU second).
"""

from __future__ import annotations

import argparse
import ctypes
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from benchcore import pin_to_one_core, restore_affinity  # noqa: E402

from airbrake_diag.model import kernel  # noqa: E402
from airbrake_diag.model import vehicle_kernel as vk  # noqa: E402
from airbrake_diag.model.params import load_params  # noqa: E402
from airbrake_diag.model.vehicle_model import (  # noqa: E402
    VehicleModel,
    load_topology,
    topology_from_mapping,
)
from airbrake_diag.sim.scenarios import (  # noqa: E402
    PLUNGER_TRAVEL_FULL_M,
    build_scenario,
    full_force_n,
)
from airbrake_diag.units import psig_to_abs_pa  # noqa: E402

C_SOURCE = ROOT / "benchmarks" / "c_ref" / "rk4_chamber.c"
TARGET_RATIO = 5.0
#: Kernel parameter slots the C reference reads, in its IX_* order.
C_PRM_NAMES = ("a_pv_m2", "a_pv1_m2", "a_pp_m2", "k_ss_n_per_m", "f_1_n", "k_2_n_per_m",
               "l_1_n", "l_2_n_per_m", "x_pt_m", "r_pv_m", "r_pp_m", "inlet_lift_max_m",
               "exhaust_lift_max_m", "c_d", "gamma", "r_j_per_kg_k", "t_o_k", "t_atm_k",
               "p_atm_pa", "line_area_factor", "critical_ratio", "choked_factor")
#: Volume-table columns the C reference reads, in its VC_* order.
C_VOL_COLUMNS = ("a_b_m2", "k_b_n_per_m", "f_kbi_n", "v_o1_m3", "x_bmax_m", "leak_area_m2",
                 "flow_area_scale", "p_t_pa", "p_c_pa", "mu_t", "mu_c")


def build_c_reference(out_dir: Path) -> ctypes.CDLL:
    """Compile ``rk4_chamber.c`` with ``cc -O2 -shared`` and load it."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise SystemExit("no C compiler (cc) found: the C reference cannot be built")
    lib = out_dir / "rk4_chamber.so"
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(C_SOURCE), "-lm"],
                   check=True)
    dll = ctypes.CDLL(str(lib))
    dp = ctypes.POINTER(ctypes.c_double)
    lp = ctypes.POINTER(ctypes.c_long)
    dll.rk4_run.argtypes = [ctypes.c_int, dp, dp, dp, lp, dp, ctypes.c_long, lp,
                            ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_double,
                            ctypes.c_long]
    dll.rk4_run.restype = ctypes.c_int
    return dll


def treadle_topology(n: int):
    """One treadle valve with ``n`` Type-20 chambers on its primary delivery."""
    data = {"vehicle": {"name": f"treadle + {n} chambers", "model_config": "table1.toml"},
            "chambers": [{"id": f"c{i}", "type": "20", "feed": "treadle",
                          "circuit": "primary"} for i in range(n)]}
    return topology_from_mapping(data, f"<{n} chambers>", ROOT / "configs",
                                 model=load_params(None))


class Case:
    """A fresh model state and everything both integrators need for it."""

    def __init__(self, n: int, steps: int) -> None:
        self.topo = treadle_topology(n)
        self.model = VehicleModel(self.topo, supply_pa=self.supply_pa)
        self.n = n
        self.steps = steps
        m = self.model
        self.f_p = full_force_n(self.topo.model, self.supply_pa)
        self.x_p = PLUNGER_TRAVEL_FULL_M
        self.p0 = m._p.copy()
        self.disc0 = m._disc.copy()

    @property
    def supply_pa(self) -> float:
        return psig_to_abs_pa(100.0, load_params(None).flow.p_atm_pa)

    def run_kernel(self) -> np.ndarray:
        m = self.model
        p = self.p0.copy()
        disc = self.disc0.copy()
        p_res = m._p_res.copy()
        hist = m._hist.copy()
        mass = np.zeros_like(m.port_mass_kg)
        vk.advance(p, p_res, disc, hist, self.f_p, self.x_p, self.supply_pa,
                   self.steps * m.dt_s, m.dt_s, m._prm, m._vp, m._kp, m._out_ptr, m._out_idx,
                   m._vflow, m._kflow, mass)
        return p

    def run_c(self, dll: ctypes.CDLL) -> np.ndarray:
        m = self.model
        p = np.ascontiguousarray(self.p0.copy())
        n_k = m._kp.shape[0]
        state = np.array([self.disc0[vk.D_XPE], self.disc0[vk.D_PHASE0 + n_k]])
        ix = np.array([kernel.PARAM_NAMES.index(name) for name in C_PRM_NAMES], dtype=np.int64)
        vc = np.array([vk.VOLUME_COLUMNS.index(c) for c in C_VOL_COLUMNS], dtype=np.int64)
        vp = np.ascontiguousarray(m._vp)
        dp = ctypes.POINTER(ctypes.c_double)
        lp = ctypes.POINTER(ctypes.c_long)
        rc = dll.rk4_run(self.n, p.ctypes.data_as(dp), state.ctypes.data_as(dp),
                         m._prm.ctypes.data_as(dp), ix.ctypes.data_as(lp), vp.ctypes.data_as(dp),
                         vp.shape[1], vc.ctypes.data_as(lp), self.f_p, self.x_p,
                         self.supply_pa, m.dt_s, self.steps)
        if rc != 0:
            raise MemoryError("rk4_run: out of memory")
        return p


def cpu_median(fn, repeats: int) -> float:
    """Median CPU time of the thread [s] over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        times.append(time.thread_time() - t0)
    return statistics.median(times)


def shipped(path: Path, repeats: int) -> dict[str, float]:
    topo = load_topology(path)
    inputs = build_scenario("snap_100", topo.model, rate_hz=1000.0)
    sim_s = float(inputs.t_s[-1] - inputs.t_s[0])

    def series():
        m = VehicleModel(topo, t0_s=inputs.t_s[0], supply_pa=inputs.supply_pa[0])
        m.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
        return m

    def lockstep():
        m = VehicleModel(topo, t0_s=inputs.t_s[0], supply_pa=inputs.supply_pa[0])
        t, f, x, s = (inputs.t_s.tolist(), inputs.pedal_force_n.tolist(),
                      inputs.plunger_m.tolist(), inputs.supply_pa.tolist())
        for i in range(len(t)):
            m.advance_to(t[i])
            m.set_inputs(f[i], x[i], s[i])
        return m

    steps = series().steps
    lockstep()
    t_series = cpu_median(series, repeats)
    t_lock = cpu_median(lockstep, repeats)
    n = len(topo.chambers)
    return {"chambers": n, "relays": len(topo.relays), "steps": steps, "sim_s": sim_s,
            "series_ns_per_chamber_step": t_series / (steps * n) * 1e9,
            "series_rtf": sim_s / t_series,
            "lockstep_ns_per_chamber_step": t_lock / (steps * n) * 1e9,
            "lockstep_rtf": sim_s / t_lock}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--chambers", default="1,2,4,6,10,12",
                    help="chamber counts of the kernel-vs-C table (default 1,2,4,6,10,12)")
    ap.add_argument("--steps", type=int, default=5000,
                    help="RK4 steps per timed run (default 5000 = 0.5 s of a snap application)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per figure (median)")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin to (default: idlest)")
    ap.add_argument("--no-vehicles", action="store_true",
                    help="skip the shipped-vehicle table (the kernel-vs-C table only)")
    args = ap.parse_args(argv)
    counts = [int(x) for x in args.chambers.split(",") if x.strip()]
    core, before = pin_to_one_core(args.cpu)
    print(f"pinned to core {core}; {args.steps} RK4 steps of 1e-4 s per run, median of "
          f"{args.repeats}, CPU time of the thread")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            dll = build_c_reference(Path(tmp))
            print(f"C reference: cc -O2 -shared {C_SOURCE.relative_to(ROOT)} "
                  f"({time.perf_counter() - t0:.2f} s)")
            t0 = time.perf_counter()
            Case(1, 10).run_kernel()  # compile or load numba's cache before timing
            print(f"numba kernel ready (compile or cache load): {time.perf_counter() - t0:.2f} s")
            print()
            print(" chambers | kernel ns/chamber-step | C ns/chamber-step | kernel/C | "
                  "max |dP| kernel-C [Pa] | kernel x vs 1 chamber")
            base = None
            worst = 0.0
            for n in counts:
                case = Case(n, args.steps)
                pk = case.run_kernel()
                pc = case.run_c(dll)
                dp = float(np.max(np.abs(pk - pc)))
                tk = cpu_median(case.run_kernel, args.repeats) / (args.steps * n) * 1e9
                tc = cpu_median(lambda c=case: c.run_c(dll), args.repeats) / (args.steps * n) * 1e9
                base = tk if base is None else base
                worst = max(worst, tk / tc)
                print(f" {n:8d} | {tk:22.1f} | {tc:17.1f} | {tk / tc:8.2f} | {dp:22.2e} | "
                      f"{tk / base:6.2f}")
            print(f"worst kernel/C ratio {worst:.2f} (target <= {TARGET_RATIO:g}): "
                  f"{'met' if worst <= TARGET_RATIO else 'MISSED'}")
        if args.no_vehicles:
            return 0
        print()
        print(" vehicle                      | chambers | relays | run_series ns/ch-step | "
              "RTF | lockstep@1kHz ns/ch-step | RTF")
        for name in ("vehicle_tractor_6x4.toml", "vehicle_tractor_trailer.toml"):
            r = shipped(ROOT / "configs" / name, args.repeats)
            print(f" {name:28s} | {r['chambers']:8d} | {r['relays']:6d} | "
                  f"{r['series_ns_per_chamber_step']:21.1f} | {r['series_rtf']:5.1f}x | "
                  f"{r['lockstep_ns_per_chamber_step']:24.1f} | {r['lockstep_rtf']:5.1f}x")
        print("RTF: simulated seconds per CPU second (snap_100, 3 s, 1 kHz inputs)")
    finally:
        restore_affinity(before)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
