"""Shared scaffolding of the benchmarks: core pinning, load average, verdicts, JSON output."""

from __future__ import annotations

import gc
import json
import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


def _core_busy_ticks(cores: set[int]) -> dict[int, tuple[int, int]]:
    """(busy, total) jiffies per core from /proc/stat."""
    out = {}
    with open("/proc/stat") as fh:
        for line in fh:
            name, *vals = line.split()
            if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cores:
                v = [int(x) for x in vals]
                idle = v[3] + (v[4] if len(v) > 4 else 0)
                out[int(name[3:])] = (sum(v) - idle, sum(v))
    return out



def idlest_core(cores: set[int], sample_s: float = 0.3) -> int:
    """The core with the least busy time over ``sample_s`` (the highest one if unknown)."""
    try:
        a = _core_busy_ticks(cores)
        time.sleep(sample_s)
        b = _core_busy_ticks(cores)
        load = {c: (b[c][0] - a[c][0]) / max(1, b[c][1] - a[c][1]) for c in cores if c in a}
        return min(sorted(load, reverse=True), key=lambda c: load[c])
    except (OSError, KeyError, ValueError):
        return max(cores)



def pin_to_one_core(cpu: int | None = None) -> tuple[int | None, set[int] | None]:
    """Pin this thread, and so the threads it starts later, to one core; returns (the core,
    the previous affinity) or (None, None)."""
    try:
        before = os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return None, None
    core = (idlest_core(before) if len(before) > 1 else min(before)) if cpu is None else cpu
    try:
        os.sched_setaffinity(0, {core})
    except OSError:
        return None, None
    return core, before



def restore_affinity(before: set[int] | None) -> None:
    if before:
        try:
            os.sched_setaffinity(0, before)
        except OSError:
            pass



def loadavg() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except OSError:
        return None



def _verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"



def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj



@dataclass
class Timing:
    """CPU and wall seconds of repeated runs of one thing (medians reported)."""

    cpu_s: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)

    def add(self, cpu: float, wall: float) -> None:
        self.cpu_s.append(cpu)
        self.wall_s.append(wall)

    @property
    def cpu(self) -> float:
        return statistics.median(self.cpu_s)

    @property
    def wall(self) -> float:
        return statistics.median(self.wall_s)

    def as_dict(self) -> dict[str, Any]:
        return {"cpu_s": self.cpu_s, "wall_s": self.wall_s, "median_cpu_s": self.cpu,
                "median_wall_s": self.wall}


def timed(fn: Callable[[], Any], cpu_clock: Callable[[], float]) -> tuple[float, float, Any]:
    """(CPU seconds by ``cpu_clock``, wall seconds, result) of one call, after a collection."""
    gc.collect()
    c0, w0 = cpu_clock(), time.perf_counter()
    out = fn()
    return cpu_clock() - c0, time.perf_counter() - w0, out


def bench_main(build_parser: Callable[[], Any], run: Callable[[Any], dict],
               argv: Sequence[str] | None) -> int:
    """Parse, run, print the total time and write ``--json``; a benchmark always exits 0."""
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    report = run(args)
    report["total_wall_s"] = time.perf_counter() - t0
    print(f"\ntotal benchmark time {report['total_wall_s']:.0f} s wall")
    if args.json:
        Path(args.json).write_text(json.dumps(_jsonable(report), indent=1) + "\n")
        print(f"figures written to {args.json}")
    return 0
