#!/usr/bin/env python3
"""Benchmark: how long ``airbrake-diag --help`` takes, against a bare interpreter start.

Run ``.venv/bin/python benchmarks/bench_cli.py``; ``--runs N`` (default 5) sets how many
subprocesses each figure is the median of, ``--json FILE`` also saves every figure. The script
exits 0 whether or not the target is met: it is a benchmark, not a test
(``tests/test_cli_polish.py`` checks that the parser is built without the model's imports,
which is the behaviour that makes it fast, without timing anything).

Target (issue 12, item 6): ``airbrake-diag --help`` and ``airbrake-diag COMMAND --help`` under
0.5 s (it was ~2.3 s, 1.5 s of CPU importing numba, scipy, filterpy, cantools, pydantic for
a parser). Each figure is the median wall time of N fresh subprocesses, each run in turn with
the baseline ``python -c pass`` in the same loop, so that a change of machine load hits both
alike; the ratio to that baseline is what this code costs on top of Python itself.

Then the modules the ``--help`` process imports, from ``python -X importtime``: the ten with
the largest cumulative import time, and whether any of the heavy libraries (numba, scipy,
matplotlib, cantools, mcap, pydantic, filterpy) is among all of them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 0.5
HEAVY = ("numba", "scipy", "matplotlib", "cantools", "mcap", "pydantic", "filterpy")
ENTRY = [sys.executable, "-m", "airbrake_diag.cli.main"]


def _wall_s(cmd: list[str]) -> tuple[float, float]:
    """(wall time, CPU time user + sys) of one subprocess of ``cmd`` [s] (stdout discarded;
    it must exit 0). The CPU time does not depend on how many other processes share the
    cores; the wall time is what a user waits."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   check=True, env=_env())
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def import_times(cmd_args: list[str]) -> list[tuple[str, int, int]]:
    """(module, self us, cumulative us) of every import of ``ENTRY + cmd_args``, from
    ``-X importtime`` (stderr), in import order."""
    proc = subprocess.run([sys.executable, "-X", "importtime", *ENTRY[1:], *cmd_args], cwd=ROOT,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          check=True, env=_env())
    rows = []
    for line in proc.stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, cum_us, name = line[len("import time:"):].split("|", 2)
        rows.append((name.strip(), int(self_us), int(cum_us)))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="subprocesses per figure")
    parser.add_argument("--json", metavar="FILE", help="also save the figures as JSON")
    parser.add_argument("--commands", nargs="*", default=["replay", "run", "simulate"],
                        help="subcommands whose --help is timed too")
    args = parser.parse_args(argv)

    cases = {"python -c pass": [sys.executable, "-c", "pass"],
             "airbrake-diag --help": [*ENTRY, "--help"]}
    for name in args.commands:
        cases[f"airbrake-diag {name} --help"] = [*ENTRY, name, "--help"]
    for cmd in cases.values():  # warm the page cache and the .pyc files first: not timed
        _wall_s(cmd)
    times: dict[str, list[float]] = {name: [] for name in cases}
    cpu: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.runs):  # interleaved: a load change hits every case alike
        for name, cmd in cases.items():
            wall_s, cpu_s = _wall_s(cmd)
            times[name].append(wall_s)
            cpu[name].append(cpu_s)
    median = {name: statistics.median(v) for name, v in times.items()}
    median_cpu = {name: statistics.median(v) for name, v in cpu.items()}
    base = median["python -c pass"]

    print(f"wall time, median of {args.runs} subprocesses each (load average "
          f"{os.getloadavg()[0]:.2f}, {os.cpu_count()} cores); target < {TARGET_S} s")
    width = max(len(n) for n in cases)
    for name in cases:
        verdict = ("" if name == "python -c pass" else
                   "  meets target" if median[name] < TARGET_S else "  OVER target")
        print(f"  {name:<{width}}  {median[name]:6.3f} s  (min {min(times[name]):.3f}, max "
              f"{max(times[name]):.3f})  {median[name] / base:5.2f}x python -c pass"
              f"  +{median[name] - base:.3f} s{verdict}")
    print("CPU time (user + sys), median: independent of the other processes on the cores")
    for name in cases:
        print(f"  {name:<{width}}  {median_cpu[name]:6.3f} s  "
              f"+{median_cpu[name] - median_cpu['python -c pass']:.3f} s over python -c pass")

    rows = import_times(["--help"])
    top = sorted(rows, key=lambda r: r[2], reverse=True)[:10]
    print(f"\n`airbrake-diag --help` imports {len(rows)} modules; top 10 by cumulative time "
          f"(-X importtime, one run):")
    for name, self_us, cum_us in top:
        print(f"  {cum_us / 1e3:8.1f} ms cumulative  {self_us / 1e3:7.1f} ms self  {name}")
    heavy = sorted({r[0].split(".")[0] for r in rows} & set(HEAVY))
    print(f"heavy libraries imported by --help: {', '.join(heavy) if heavy else 'none'} "
          f"(checked: {', '.join(HEAVY)})")

    if args.json:
        Path(args.json).write_text(json.dumps({
            "runs": args.runs, "median_s": median, "all_s": times, "median_cpu_s": median_cpu,
            "ratio_to_python": {n: median[n] / base for n in cases},
            "import_top10": [{"module": n, "self_us": s, "cumulative_us": c}
                             for n, s, c in top],
            "heavy_imported": heavy}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
