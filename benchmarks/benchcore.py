"""Shared scaffolding of the benchmarks: core pinning, load average, verdicts, JSON output."""

from __future__ import annotations

import math
import os
import time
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

