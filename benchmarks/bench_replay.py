#!/usr/bin/env python3
"""Benchmark: replay throughput on one core, decoding, the lockstep model and MCAP writing included.

Run ``.venv/bin/python benchmarks/bench_replay.py``; ``--json FILE`` also saves every figure,
``--profile N`` adds a cProfile of one replay (the top N functions), ``--help`` lists the
options. The script exits 0 whether or not the target is met: it is a benchmark, not a test
(``tests/test_bench_pipeline_smoke.py`` checks that it works, without timing asserts).

Target (issue): replaying a single-chamber 1 kHz log with all three signal kinds (treadle,
supply, chamber: 3,000 frames per second of log) runs at >= 20x real time on one core, end to
end: reading the log, ``Pipeline.step`` on every frame (decoding, the model in lockstep, health)
and writing the new MCAP log. The real-time budget of every stage is therefore 1 s of log / 20 =
50 ms of CPU per second of log (16.7 us per frame at 3,000 frames/s); each stage is printed as a
multiple of that budget ("x budget": > 1 means that stage alone already misses the target).

The log
-------
The simulator's periodic application at 70 psig (``periodic_70``, thesis Fig. 15) extended to
``--seconds`` (one cycle per second), on the bench vehicle (one Type-20 chamber), through
:func:`airbrake_diag.sim.frames.simulate_frames`: a treadle, a supply and a chamber frame per
1 ms input sample, on ``vcan0``. It is written, before anything is timed, as an MCAP log the way
the daemon records one (the frames and the records of a pipeline run over them;
``--input-frames-only`` for the frames alone) and as a candump log.

What is timed
-------------
* end to end: :func:`airbrake_diag.replay.replay_file` with no vehicle given, as
  ``airbrake-diag replay IN OUT`` runs it (the MCAP's embedded vehicle config is rebuilt; a
  candump log gets the bench default), once per input format. Split into the frame loop
  (:func:`replay_frames`, timed through its injected clock) and the rest ("setup + close":
  opening the input, loading the vehicle config, the new log's header and metadata, its
  summary at close).
* the breakdown, measured in the same run, interleaved with the end-to-end runs so that a
  change of machine load hits all alike:

  - reading only: ``open_frames(path)`` and iterating its frames (per format);
  - ``Pipeline.step`` only, on the frames in memory (a fresh pipeline each run; the records
    dropped, as a replay drops them after writing); as a baseline ``Pipeline.step_reference``,
    the plain rules without the steady-state shortcut (the same records), and
    ``FrameCodec.decode`` alone on the same frames (what the reference path decodes with;
    the shortcut inlines its decoding);
  - ``McapLog`` writing only: the frames and the records of the pipeline run precomputed,
    written as ``replay_frames`` writes them (``write_frame``, then ``write_records``), file
    open and close included.

  "other" is end to end minus read + step + write: the loop itself, the generator hand-off
  and the setup.

Every figure is the median of ``--repeats`` runs, by process CPU time (``time.process_time``)
and by the wall clock (in brackets). The verdict uses CPU time, which on a shared machine
leaves out the time other processes hold the core; on an idle machine the two agree. The
process is pinned to one core (``os.sched_setaffinity``; the idlest at start unless
``--cpu``). The garbage collector is run before each timed run (and left on during it: its cost
is part of a replay). JIT: the model's numba kernels are loaded (or compiled) by
:func:`airbrake_diag.daemon.warm_up` before anything is timed, then every stage is run once
untimed (this also puts the input files in the page cache); the warm-up time is printed on its
own.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import gc
import math
import os
import platform
import pstats
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from airbrake_diag import __version__
from airbrake_diag.canbus.codec import FrameCodec
from airbrake_diag.daemon import warm_up
from airbrake_diag.io import mcap_log
from airbrake_diag.io.candump import write_candump
from airbrake_diag.io.mcap_log import McapLog
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.records import RawFrame
from airbrake_diag.replay import open_frames, replay_file
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.faults import FaultSpec, apply_to_params
from airbrake_diag.sim.scenarios import InputSeries, periodic, snap_cycles
from airbrake_diag.sim.sensors import SensorSpec
from airbrake_diag.vehicle import VehicleConfig, load_vehicle

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchcore import (  # noqa: E402 - the benchmarks folder is not a package
    Timing,
    _verdict,
    bench_main,
    loadavg,
    pin_to_one_core,
    restore_affinity,
    timed,
)

#: Target: seconds of log replayed per second of CPU, end to end.
TARGET_REALTIME_X = 20.0
#: Target with the diagnostics stage (EKF, applications, fault logic), per chamber at 1 kHz.
TARGET_DIAG_REALTIME_X = 10.0
#: The inspection log for the diagnostics rows: snap applications with a push rod out of
#: adjustment, so that every application is fitted and the fault is raised.
INSPECTION_STROKE_M = 0.0508
DEFAULT_SECONDS = 15.0
DEFAULT_REPEATS = 5
#: Input sample rate of the simulated log [Hz] (one frame of each signal kind per sample).
RATE_HZ = 1000.0
SUPPLY_PSIG = 70.0
CHANNEL = "vcan0"
#: Width of the stage column of the printed table.
W = 48
FORMATS = ("mcap", "candump")


# --------------------------------------------------------------------------------- utilities



def _timed(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    """(CPU seconds by time.process_time, wall seconds, result) of one call."""
    return timed(fn, time.process_time)


# ------------------------------------------------------------------------------------ the log
def log_inputs(vehicle: VehicleConfig, seconds: float) -> InputSeries:
    """``periodic_70`` extended to ``seconds`` [s] of log: one full application and release per
    second (as many cycles as fit), cut at ``seconds``."""
    cycles = max(1, math.ceil(seconds - 0.5))
    full = periodic(vehicle.model, SUPPLY_PSIG, RATE_HZ, cycles=cycles)
    n = min(len(full), int(round(seconds * RATE_HZ)) + 1)
    return InputSeries(full.t_s[:n].copy(), full.pedal_force_n[:n].copy(),
                       full.plunger_m[:n].copy(), full.supply_pa[:n].copy(),
                       f"periodic_{SUPPLY_PSIG:g} x{cycles} cycles, {seconds:g} s")


def build_frames(vehicle: VehicleConfig, seconds: float) -> tuple[list[RawFrame], InputSeries]:
    """The simulated frames of :func:`log_inputs` on :data:`CHANNEL`, as a recorder sees them."""
    inputs = log_inputs(vehicle, seconds)
    sim = simulate_frames(vehicle, inputs)
    return [dataclasses.replace(f, channel=CHANNEL) for f in sim.frames], inputs


def build_inspection_frames(vehicle: VehicleConfig, seconds: float) -> list[RawFrame]:
    """Snap full applications (``snap_cycles`` at 100 psig, one per 4 s, as many as fit in
    ``seconds``) on a plant with its push rod out of adjustment, 0.3 kPa sensor noise: the
    diagnostics stage fits every application and raises PUSHROD_OUT_OF_ADJUSTMENT."""
    chamber = vehicle.chambers[0]
    plant = apply_to_params(vehicle.model_for(chamber),
                            FaultSpec(pushrod_contact_stroke_m=INSPECTION_STROKE_M))
    inputs = snap_cycles(vehicle.model, 100.0, RATE_HZ, cycles=max(1, int(seconds // 4.0)))
    sim = simulate_frames(vehicle, inputs, {chamber.id: plant}, SensorSpec(noise_std=0.3),
                          seed=1)
    return [dataclasses.replace(f, channel=CHANNEL) for f in sim.frames]


def write_inputs(vehicle: VehicleConfig, frames: list[RawFrame], directory: Path,
                 with_records: bool = True) -> dict[str, Path]:
    """The frames as an MCAP log (with the records of a pipeline run, as the daemon records,
    unless not ``with_records``) and as a candump log; {"mcap": path, "candump": path}."""
    mcap_path = directory / "input.mcap"
    pipeline = Pipeline(vehicle)
    with McapLog.open(mcap_path, vehicle, __version__, {"source": "bench_replay"}) as log:
        for f in frames:
            log.write_frame(f)
            records = pipeline.step(f)
            if records and with_records:
                log.write_records(records)
    candump_path = directory / "input.log"
    write_candump(candump_path, frames)
    return {"mcap": mcap_path, "candump": candump_path}


# ---------------------------------------------------------------------------------- the stages
class _MarkClock:
    """A clock for ``replay_frames`` that also notes the process CPU time at each call (it is
    called once before and once after the frame loop when not pacing)."""

    def __init__(self) -> None:
        self.marks: list[tuple[float, float]] = []

    def __call__(self) -> float:
        w = time.perf_counter()
        self.marks.append((time.process_time(), w))
        return w


def replay_once(in_path: Path, out_path: Path, diagnostics: bool = False) -> dict[str, Any]:
    """One end-to-end ``replay_file`` (as the CLI: no vehicle given; with ``diagnostics`` as
    the CLI's default); its CPU and wall time split into the frame loop and the rest, and
    what it wrote."""
    clock = _MarkClock()
    gc.collect()
    c0, w0 = time.process_time(), time.perf_counter()
    summary, _source, _vehicle = replay_file(in_path, out_path, clock=clock,
                                             diagnostics=diagnostics)
    c1, w1 = time.process_time(), time.perf_counter()
    (lc0, lw0), (lc1, lw1) = clock.marks[0], clock.marks[-1]
    return {"cpu_s": c1 - c0, "wall_s": w1 - w0, "loop_cpu_s": lc1 - lc0,
            "loop_wall_s": lw1 - lw0, "frames": summary.frames,
            "duration_s": summary.duration_s, "records": summary.records,
            "faults": [f["code"] for f in (summary.diagnostics or {}).get("faults", [])]}


def read_only(path: Path) -> int:
    """Open a log and iterate its frames; the number of frames."""
    n = 0
    for _ in open_frames(path).frames:
        n += 1
    return n


def pipeline_only(vehicle: VehicleConfig, frames: list[RawFrame], reference: bool = False
                  ) -> int:
    """``Pipeline.step`` (or ``step_reference``) on every frame (a fresh pipeline), the records
    dropped as a replay drops them; the number of records."""
    p = Pipeline(vehicle)
    step = p.step_reference if reference else p.step
    n = 0
    for f in frames:
        n += len(step(f))
    return n


def pipeline_records(vehicle: VehicleConfig, frames: list[RawFrame]) -> list[list]:
    """The records of every frame (for the writing stage; not timed)."""
    step = Pipeline(vehicle).step
    return [step(f) for f in frames]


def decode_only(vehicle: VehicleConfig, frames: list[RawFrame]) -> int:
    """``FrameCodec.decode`` on every frame; the number decoded to something."""
    decode = FrameCodec(vehicle).decode
    n = 0
    for f in frames:
        if decode(f) is not None:
            n += 1
    return n


def write_only(vehicle: VehicleConfig, frames: list[RawFrame], records: list[list],
               out_path: Path) -> dict[str, int]:
    """Write the frames and their precomputed records as ``replay_frames`` does; the counts."""
    log = McapLog.open(out_path, vehicle, None, {"source": "replay", "input_format": "bench"})
    write_frame, write_records = log.write_frame, log.write_records
    try:
        for f, recs in zip(frames, records, strict=True):
            write_frame(f)
            if recs:
                write_records(recs)
    finally:
        log.close()
    return log.counts


def profile_replay(in_path: Path, out_path: Path, top: int, frames: int) -> list[dict[str, Any]]:
    """cProfile of one end-to-end replay: the ``top`` functions by own time, per frame."""
    prof = cProfile.Profile()
    prof.enable()
    replay_file(in_path, out_path)
    prof.disable()
    stats = pstats.Stats(prof)
    total = stats.total_tt
    rows = []
    for (filename, line, name), (_cc, ncalls, tottime, cumtime, _callers) in stats.stats.items():
        rows.append({"function": f"{_short(filename)}:{line}({name})", "calls": ncalls,
                     "tottime_s": tottime, "cumtime_s": cumtime,
                     "tottime_us_per_frame": 1e6 * tottime / frames,
                     "cumtime_us_per_frame": 1e6 * cumtime / frames,
                     "share": tottime / total if total else 0.0})
    rows.sort(key=lambda r: r["tottime_s"], reverse=True)
    return rows[:top]


def _short(filename: str) -> str:
    for marker in ("airbrake_diag/", "site-packages/"):
        at = filename.rfind(marker)
        if at >= 0:
            return filename[at:] if marker == "airbrake_diag/" else filename[at + len(marker):]
    return filename


# ------------------------------------------------------------------------------------ the run
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="bench_replay.py", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Replay throughput (frames/s, real-time factor) on one core, end to end "
                    "and broken down into reading, Pipeline.step and MCAP writing.")
    ap.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                    help="length of the simulated log [s] (3,000 frames per second)")
    ap.add_argument("--repeats", type=int, default=DEFAULT_REPEATS,
                    help="timed runs of every stage (median)")
    ap.add_argument("--input-frames-only", action="store_true",
                    help="the input MCAP holds the frames only (default: frames and records, "
                         "as the daemon records)")
    ap.add_argument("--profile", type=int, metavar="N", default=0,
                    help="also print the top N functions of a cProfile of one replay")
    ap.add_argument("--cpu", type=int, default=None,
                    help="core to pin to (default: the idlest at start)")
    ap.add_argument("--quick", action="store_true",
                    help="a tiny run for smoke tests (1 s of log, 1 repeat)")
    ap.add_argument("--json", metavar="FILE", help="also write every figure to FILE")
    return ap


def _row(label: str, t: Timing, n: int, log_s: float, ref: Timing | None,
         budget_s: float) -> dict[str, Any]:
    per_log_s = t.cpu / log_s
    return {"stage": label, **t.as_dict(), "us_per_frame": 1e6 * t.cpu / n,
            "wall_us_per_frame": 1e6 * t.wall / n,
            "frames_per_s": n / t.cpu if t.cpu > 0 else math.inf,
            "realtime_x": log_s / t.cpu if t.cpu > 0 else math.inf,
            "wall_realtime_x": log_s / t.wall if t.wall > 0 else math.inf,
            "share": (t.cpu / ref.cpu) if ref is not None and ref.cpu > 0 else None,
            "ms_per_log_s": 1e3 * per_log_s, "x_budget": per_log_s / budget_s}


def run(args: argparse.Namespace, out: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the benchmark; prints as it goes and returns every figure."""
    if args.quick:
        args.seconds = min(args.seconds, 1.0)
        args.repeats = 1
    repeats = max(1, args.repeats)
    report: dict[str, Any] = {"options": vars(args).copy()}
    core, before = pin_to_one_core(args.cpu)
    try:
        vehicle = load_vehicle(None)
        load0 = loadavg()
        report["meta"] = {
            "python": platform.python_version(), "airbrake_diag": __version__,
            "machine": platform.machine(), "cpus": os.cpu_count(), "pinned_core": core,
            "loadavg_at_start": load0, "vehicle": vehicle.name,
            "chambers": [c.id for c in vehicle.chambers],
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        out("airbrake-diag replay benchmark")
        out(f"  python {platform.python_version()}, airbrake-diag {__version__}; "
            f"{os.cpu_count()} CPUs, "
            + (f"pinned to core {core}" if core is not None else "not pinned")
            + (f"; load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} at start"
               if load0 else ""))

        # --------------------------------------------------------------------- the log
        t0 = time.perf_counter()
        frames, inputs = build_frames(vehicle, args.seconds)
        sim_s = time.perf_counter() - t0
        n = len(frames)
        log_s = (frames[-1].t_ns - frames[0].t_ns) * 1e-9
        fps_log = n / log_s
        budget_s = 1.0 / TARGET_REALTIME_X  # CPU seconds per second of log
        with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
            d = Path(tmp)
            paths = write_inputs(vehicle, frames, d, with_records=not args.input_frames_only)
            sizes = {k: p.stat().st_size for k, p in paths.items()}
            insp_frames = build_inspection_frames(vehicle, args.seconds)
            insp_dir = d / "inspection"
            insp_dir.mkdir()
            insp_path = write_inputs(vehicle, insp_frames, insp_dir,
                                     with_records=not args.input_frames_only)["mcap"]
            insp_log_s = (insp_frames[-1].t_ns - insp_frames[0].t_ns) * 1e-9
            report["log"] = {"inputs": inputs.name, "frames": n, "log_s": log_s,
                             "frames_per_log_s": fps_log, "input_bytes": sizes,
                             "input_mcap_records": not args.input_frames_only,
                             "simulate_s": sim_s}
            out(f"  log: {inputs.name} on {len(vehicle.chambers)} chamber(s) "
                f"({', '.join(c.id for c in vehicle.chambers)}): {n} frames over {log_s:.2f} s "
                f"= {fps_log:.0f} frames per second of log (simulated in {sim_s:.1f} s)")
            out(f"  inputs: MCAP {sizes['mcap'] / 1e6:.2f} MB ("
                + ("frames only" if args.input_frames_only else "frames + records, as the "
                   "daemon records") + f"), candump {sizes['candump'] / 1e6:.2f} MB")
            out(f"  target: >= {TARGET_REALTIME_X:g}x real time end to end, i.e. a budget of "
                f"{1e3 * budget_s:.0f} ms CPU per second of log = {1e6 * budget_s / fps_log:.1f}"
                f" us per frame")
            out("  times: process CPU time (wall clock in brackets), medians of "
                f"{repeats} run(s)")

            # -------------------------------------------------------------- warm-up
            t0 = time.perf_counter()
            warm_up(vehicle)
            jit_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            records = pipeline_records(vehicle, frames)
            pipeline_only(vehicle, frames)
            pipeline_only(vehicle, frames, reference=True)
            for kind in FORMATS:
                replay_once(paths[kind], d / f"warm-{kind}.mcap")
                read_only(paths[kind])
            replay_once(paths["mcap"], d / "warm-diag.mcap", diagnostics=True)
            replay_once(insp_path, d / "warm-insp.mcap", diagnostics=True)
            decode_only(vehicle, frames)
            write_only(vehicle, frames, records, d / "warm-write.mcap")
            warm_s = time.perf_counter() - t0
            report["warm_up"] = {"jit_s": jit_s, "untimed_pass_s": warm_s}
            out(f"\nWarm-up (excluded): model kernels {jit_s:.2f} s wall (numba load or "
                f"compile), one untimed pass of every stage {warm_s:.1f} s wall")

            # ---------------------------------------------------------------- timing
            e2e = {k: Timing() for k in FORMATS}
            loop = {k: Timing() for k in FORMATS}
            read = {k: Timing() for k in FORMATS}
            step_t, ref_t, decode_t, write_t = Timing(), Timing(), Timing(), Timing()
            diag_periodic, diag_insp = Timing(), Timing()
            outputs: dict[str, dict[str, Any]] = {}
            for r in range(repeats):
                res = replay_once(paths["mcap"], d / "out-diag.mcap", diagnostics=True)
                diag_periodic.add(res["cpu_s"], res["wall_s"])
                res = replay_once(insp_path, d / "out-insp.mcap", diagnostics=True)
                diag_insp.add(res["cpu_s"], res["wall_s"])
                if r == 0:
                    outputs["inspection"] = res
                for kind in FORMATS:
                    res = replay_once(paths[kind], d / f"out-{kind}.mcap")
                    e2e[kind].add(res["cpu_s"], res["wall_s"])
                    loop[kind].add(res["loop_cpu_s"], res["loop_wall_s"])
                    if r == 0:
                        outputs[kind] = res
                for kind in FORMATS:
                    cpu, wall, count = _timed(lambda k=kind: read_only(paths[k]))
                    read[kind].add(cpu, wall)
                    if count != n:
                        raise RuntimeError(f"{kind}: read {count} of {n} frames")
                cpu, wall, _ = _timed(lambda: pipeline_only(vehicle, frames))
                step_t.add(cpu, wall)
                cpu, wall, _ = _timed(lambda: pipeline_only(vehicle, frames, reference=True))
                ref_t.add(cpu, wall)
                cpu, wall, _ = _timed(lambda: decode_only(vehicle, frames))
                decode_t.add(cpu, wall)
                cpu, wall, _ = _timed(lambda: write_only(vehicle, frames, records,
                                                         d / "out-write.mcap"))
                write_t.add(cpu, wall)

            # the output logs: every frame in, and the same derived records from both inputs
            checks = {}
            for kind in FORMATS:
                path = d / f"out-{kind}.mcap"
                in_log = mcap_log.frame_count(path)
                checks[kind] = {"frames_replayed": outputs[kind]["frames"],
                                "frames_in_output": in_log,
                                "records": outputs[kind]["records"],
                                "complete": in_log == n}
            same = outputs["mcap"]["records"] == outputs["candump"]["records"]
            report["output_check"] = {**checks, "same_records_both_formats": same}

            profile_rows = None
            if args.profile > 0:
                profile_rows = profile_replay(paths["mcap"], d / "out-profile.mcap",
                                              args.profile, n)
                report["profile"] = profile_rows

        # --------------------------------------------------------------------- figures
        rows: dict[str, Any] = {}
        out(f"\nReplay of {log_s:.2f} s of log ({n} frames), one core")
        out(f"  {'stage':{W}s} {'us/frame':>8s} {'(wall)':>8s} {'frames/s':>9s} "
            f"{'x real time':>11s} {'share':>6s} {'x budget':>8s}")

        def show(key: str, label: str, t: Timing, ref: Timing | None, indent: int = 0,
                 verdict: str = "") -> None:
            row = _row(label, t, n, log_s, ref, budget_s)
            rows[key] = row
            share = "" if row["share"] is None else f"{100 * row['share']:5.0f}%"
            out(f"  {' ' * indent + label:{W}s} {row['us_per_frame']:8.2f} "
                f"{'(' + format(row['wall_us_per_frame'], '.2f') + ')':>8s} "
                f"{row['frames_per_s']:9.0f} {row['realtime_x']:10.1f}x {share:>6s} "
                f"{row['x_budget']:8.2f}" + (f"  {verdict}" if verdict else ""))

        for kind, label in (("mcap", "MCAP"), ("candump", "candump")):
            ref = e2e[kind]
            ok = ref.cpu > 0 and log_s / ref.cpu >= TARGET_REALTIME_X
            show(f"e2e_{kind}", f"end to end, {label} in (replay_file)", ref, ref, 0,
                 _verdict(ok))
            show(f"loop_{kind}", "frame loop (replay_frames)", loop[kind], ref, 2)
            setup = Timing([a - b for a, b in zip(ref.cpu_s, loop[kind].cpu_s, strict=True)],
                           [a - b for a, b in zip(ref.wall_s, loop[kind].wall_s, strict=True)])
            show(f"setup_{kind}", "setup + close (vehicle, log header/summary)", setup, ref, 2)
            show(f"read_{kind}", f"reading only ({label}: open_frames + iterate)", read[kind],
                 ref, 2)
            show(f"step_{kind}", "Pipeline.step only (frames in memory)", step_t, ref, 2)
            show(f"reference_{kind}", "(Pipeline.step_reference, no shortcut)", ref_t, ref, 4)
            show(f"decode_{kind}", "(FrameCodec.decode alone, as it decodes)", decode_t, ref,
                 4)
            show(f"write_{kind}", "McapLog writing only (records precomputed)", write_t, ref, 2)
            other = Timing([e - a - b - c for e, a, b, c in zip(
                ref.cpu_s, read[kind].cpu_s, step_t.cpu_s, write_t.cpu_s, strict=True)],
                [e - a - b - c for e, a, b, c in zip(
                    ref.wall_s, read[kind].wall_s, step_t.wall_s, write_t.wall_s, strict=True)])
            show(f"other_{kind}", "other (end to end - read - step - write)", other, ref, 2)
        report["stages"] = rows
        out(f"  share: of that format's end to end CPU time; x budget: CPU per second of log / "
            f"{1e3 * budget_s:.0f} ms (1 s of log / {TARGET_REALTIME_X:g})")

        # ------------------------------------------------------------ with diagnostics
        out(f"\nReplay with the diagnostics stage (EKF, applications, fault logic; MCAP in, "
            f"MCAP out), one chamber at 1 kHz; target >= {TARGET_DIAG_REALTIME_X:g}x")
        no_diag = e2e["mcap"]
        diag_rows = {}
        for key, label, t, secs in (
                ("diag_periodic", f"the same log ({inputs.name})", diag_periodic, log_s),
                ("diag_inspection", f"inspection log: {len(insp_frames)} frames, "
                 f"{insp_log_s:.1f} s, snap applications, push rod 50.8 mm", diag_insp,
                 insp_log_s)):
            x = secs / t.cpu if t.cpu > 0 else math.inf
            diag_rows[key] = {"label": label, "cpu_s": t.cpu, "wall_s": t.wall,
                              "log_s": secs, "realtime_x": x,
                              "wall_realtime_x": secs / t.wall if t.wall > 0 else math.inf}
            out(f"  {label}: {1e3 * t.cpu / secs:.1f} ms CPU per s of log, {x:.1f}x real time "
                f"(wall {secs / t.wall:.1f}x)  {_verdict(x >= TARGET_DIAG_REALTIME_X)}")
        ratio = diag_periodic.cpu / no_diag.cpu if no_diag.cpu > 0 else math.inf
        out(f"  the diagnostics stage costs {ratio:.2f}x the replay without it on the same log "
            f"(measured in this run); faults found in the inspection log: "
            f"{', '.join(outputs['inspection']['faults']) or 'none'}")
        diag_rows["diag_vs_plain_x"] = ratio
        report["diagnostics"] = diag_rows

        out("\nOutput logs")
        for kind in FORMATS:
            c = report["output_check"][kind]
            out(f"  from {kind}: {c['frames_in_output']}/{n} frames in the output log "
                f"({'complete' if c['complete'] else 'INCOMPLETE'}); records written: "
                + ", ".join(f"{t} {k}" for t, k in sorted(c["records"].items())
                            if t != mcap_log.TOPIC_FRAMES))
        out("  the same records from both input formats: "
            + ("yes" if report["output_check"]["same_records_both_formats"] else "NO"))

        if profile_rows:
            out("\ncProfile of one end-to-end replay (MCAP in; the profiler adds ~0.5 us per "
                "Python call, so pure-Python functions look dearer than they are)")
            out(f"  {'own us/frame':>12s} {'cum us/frame':>12s} {'calls':>8s} {'own':>5s}  "
                f"function")
            for p in profile_rows:
                out(f"  {p['tottime_us_per_frame']:12.2f} {p['cumtime_us_per_frame']:12.2f} "
                    f"{p['calls']:8d} {100 * p['share']:4.0f}%  {p['function']}")

        # --------------------------------------------------------------------- verdicts
        out("\nVerdicts")
        verdicts = {}
        for kind in FORMATS:
            row = rows[f"e2e_{kind}"]
            ok = row["realtime_x"] >= TARGET_REALTIME_X
            verdicts[kind] = ok
            out(f"  end to end, {kind:7s} in: {row['frames_per_s']:.0f} frames/s, "
                f"{row['realtime_x']:.1f}x real time (wall {row['wall_realtime_x']:.1f}x); "
                f"target >= {TARGET_REALTIME_X:g}x: {_verdict(ok)}")
        worst = max((k for k in rows if k.split("_")[0] in ("read", "step", "write")),
                    key=lambda k: rows[k]["us_per_frame"])
        out(f"  the dearest stage: {rows[worst]['stage']}, {rows[worst]['us_per_frame']:.1f} "
            f"us/frame = {rows[worst]['x_budget']:.2f}x the whole budget")
        speedup = ref_t.cpu / step_t.cpu if step_t.cpu > 0 else math.inf
        report["step_vs_reference_x"] = speedup
        out(f"  Pipeline.step with its steady-state shortcut: {speedup:.2f}x the speed of "
            f"step_reference (the same records; tests/test_pipeline_fastpath.py)")
        for key in ("diag_periodic", "diag_inspection"):
            verdicts[key] = diag_rows[key]["realtime_x"] >= TARGET_DIAG_REALTIME_X
        report["verdicts"] = verdicts
        load1 = loadavg()
        report["meta"]["loadavg_at_end"] = load1
        if load1:
            out(f"  load average {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} at the end")
    finally:
        restore_affinity(before)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(build_parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
