"""The long fuzz and fault run of issue 11; writes ``docs/reliability.md``.

Runs ``tests/test_fuzz_suite.py`` with a large budget (``--examples`` per unit-weight target,
default 1000: >= 100,000 generated inputs across the targets), then the measurement tests of
the hardening suite (the 20 s subscribe flood's hub memory, the stop with a hung ``recv``),
and renders the figures into ``docs/reliability.md`` with the error path, the exit statuses
and the bounds (the prose lives here, so that one command regenerates the whole page)::

    .venv/bin/python benchmarks/fuzz_suite.py                 # ~3-5 min here; writes the doc
    .venv/bin/python benchmarks/fuzz_suite.py --examples 200  # a quicker look
    .venv/bin/python benchmarks/fuzz_suite.py --from-json docs/reliability-fuzz.json
                                   # re-render: the saved fuzz counts, fresh measurements
    AIRBRAKE_FUZZ_EXAMPLES=1000 .venv/bin/python -m pytest tests/test_fuzz_suite.py  # same run,
                                                                 # no doc

Exit status 1 if any target failed (a traceback, a lost frame); the doc is then not written.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from airbrake_diag.cli.main import EXIT_STATUSES  # noqa: E402 - after the path

DOC = ROOT / "docs" / "reliability.md"
#: The counts of the last long run, kept beside the page (``--from-json`` re-renders it).
COUNTS_JSON = ROOT / "docs" / "reliability-fuzz.json"

TARGETS = {
    "candump_line": "candump line parser (text, hostile lines: 6000-digit seconds, ids to "
                    "2^70, 100-byte data, CAN FD)",
    "candump_block": "candump file reader: compiled block parser = text path, valid frames "
                     "among garbage lines, CRLF",
    "mcap_reader": "MCAP reader, metadata and recover on mutated bytes of "
                   "replay_logs/fault_free_60.mcap (bit flips, cuts, splices, absurd u64s)",
    "replay_frames": "replay of hostile frame streams (times < 0, >= 2^64, 10^4000; 1 MiB data; "
                     "impossible ids) into an MCAP log",
    "codec_pipeline": "codec + pipeline: random ids, data, flags, times back and forth",
    "csv_reader": "CSV input reader: random and nearly valid files (NaN, 1e400, 5000 digits)",
    "client_message": "alert stream client message parser (random text, binary, JSON, "
                      "deep nesting)",
    "vehicle_config": "vehicle config loader: line mutations of configs/vehicle_bench.toml "
                      "(types, ranges, unknown and duplicate keys)",
}


def run(cmd: list[str], env: dict[str, str], timeout_s: float) -> subprocess.CompletedProcess:
    print("$", " ".join(cmd), flush=True)
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout_s)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=1000,
                    help="examples per unit-weight target (default 1000: >= 100,000 inputs)")
    ap.add_argument("--out", type=Path, default=DOC, help="the page to write")
    ap.add_argument("--counts", type=Path, default=COUNTS_JSON,
                    help="where the fuzz counts are saved (JSON)")
    ap.add_argument("--from-json", type=Path, metavar="COUNTS.json",
                    help="do not fuzz: render the counts saved by an earlier run")
    args = ap.parse_args(argv)

    if args.from_json is not None:
        saved = json.loads(args.from_json.read_text())
    else:
        with tempfile.TemporaryDirectory() as tmp:
            report = Path(tmp) / "fuzz.json"
            env = dict(os.environ, AIRBRAKE_FUZZ_EXAMPLES=str(args.examples),
                       AIRBRAKE_FUZZ_REPORT=str(report))
            t0 = time.monotonic()
            cpu0 = os.times()
            fuzz = run([sys.executable, "-m", "pytest", "tests/test_fuzz_suite.py", "-q",
                        "-p", "no:cacheprovider", "--timeout=3000"], env, 3600)
            cpu1 = os.times()
            print(fuzz.stdout[-2000:], fuzz.stderr[-2000:])
            counts = json.loads(report.read_text()) if report.exists() else {}
        if fuzz.returncode != 0:
            print("fuzz suite FAILED: docs/reliability.md not written", file=sys.stderr)
            return 1
        saved = {"examples": args.examples, "wall_s": time.monotonic() - t0,
                 "cpu_s": (cpu1.children_user + cpu1.children_system
                           - cpu0.children_user - cpu0.children_system),
                 "load_average": os.getloadavg()[0],
                 "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), "counts": counts}
        args.counts.write_text(json.dumps(saved, indent=1, sort_keys=True) + "\n")
    counts = saved["counts"]

    env = dict(os.environ)
    meas = run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                "tests/test_hardening_stream.py::"
                "test_hub_memory_stays_bounded_under_a_20_s_subscribe_flood",
                "tests/test_hardening_daemon.py::"
                "test_a_hung_recv_stops_the_watchdog_says_why_and_stop_is_bounded_with_a_valid_log"
                ],
               env, 900)
    if meas.returncode != 0:
        print(meas.stdout[-3000:], meas.stderr[-2000:])
        print("measurement tests FAILED: docs/reliability.md not written", file=sys.stderr)
        return 1
    floods = re.findall(r"subscribe flood .*$", meas.stdout, re.M)
    stops = re.findall(r"stop with a hung recv .*$", meas.stdout, re.M)

    total = sum(c.get("inputs", 0) for c in counts.values())
    rows = []
    for key, what in TARGETS.items():
        c = counts.get(key, {})
        lost = c.get("frames_lost")
        given = c.get("frames_given")
        frames = "-" if given is None else f"{lost} of {given:,}"
        rows.append(f"| {what} | {c.get('inputs', 0):,} | {c.get('faults_survived', 0):,} | "
                    f"{frames} |")
    lost_all = sum(c.get("frames_lost", 0) for c in counts.values())
    cpu = saved.get("cpu_s")
    text = PAGE.format(
        date=saved["date"],
        machine=f"{platform.machine()}, {os.cpu_count()} cores shared with other jobs (load "
                f"average {saved.get('load_average', 0):.0f}), Python "
                f"{platform.python_version()}",
        examples=saved["examples"], total=f"{total:,}",
        minutes=f"{saved['wall_s'] / 60:.1f}" + (f" ({cpu / 60:.1f} min of CPU)" if cpu
                                                 else ""),
        rows="\n".join(rows), lost=lost_all,
        exits="\n".join(f"| {k} | {v} |" for k, v in EXIT_STATUSES.items()),
        floods="\n".join(f"- {line}" for line in floods) or "- (not measured)",
        stops="\n".join(f"- {line}" for line in stops) or "- (not measured)")
    args.out.write_text(text)
    print(f"wrote {args.out}: {total:,} fuzz inputs, {lost_all} frames lost")
    return 0


PAGE = """\
# Reliability: errors, bounds, memory, watchdog, fuzzing

What airbrake-diag does with bad input, bad output paths, hostile clients and hung drivers
(issue 11), and the figures of the last long fuzz run. Regenerated by
`.venv/bin/python benchmarks/fuzz_suite.py` (last fuzz run {date}; {machine}; its counts are
in `docs/reliability-fuzz.json`).

## One error path: exit statuses

Every command turns an expected failure into **one line on stderr** that names the file and
the fix (`airbrake-diag COMMAND: error: ...`; C0/C1 control characters in it are escaped);
a traceback appears only for a real bug, followed by a line asking to report it.

| status | meaning |
|---|---|
{exits}

Input errors (2): a bad, empty or blank input file, a malformed row or line, a config that
does not load. Output errors (3): the output is a directory, in a missing or unwritable
directory, a device node or a FIFO (refused: never replaced or written into), or the disk is
full (or a quota or `ulimit -f` is hit). The statuses are also in `airbrake-diag --help`.

Outputs are complete-and-valid or absent: `replay`, `recover` and `report` write to a
temporary file beside the target and rename it over the target only when it is complete
(`airbrake_diag/outpath.py`); a failure, a full disk or Ctrl-C removes the temporary file and
leaves an existing target as it was. The live daemon's log (`run`) is the exception: on a
full disk it keeps what it flushed (once a second) and says
`airbrake-diag recover LOG FIXED.mcap` in its error line; `run` still prints its summary.
The disk-full cases are tested with a file-size limit (`RLIMIT_FSIZE`, SIGXFSZ ignored) in
`tests/test_hardening_cli.py`. An empty or blank input to `replay` is exit 2, not an empty
MCAP. `simulate --inputs` refuses a file spanning more than 24 h (a wrong time column).

## Frame and time bounds

`airbrake_diag/bounds.py`: a frame time is an integer number of ns from the Unix epoch to
2100-01-01; CAN CC frames carry 0..8 data bytes (CAN FD, 0..64, is not supported and is
rejected as such); identifiers fit 11 or 29 bits. The candump readers (compiled and text),
the MCAP reader, replay and the daemon's receive path count and reject what is outside
(`time_rejected`, `Rejects`, `frames_rejected`): a seconds field of thousands of digits, a time
of 2^64 ns, a NaN from a driver (not a bus error), a 1 MiB "frame" inside an MCAP. Nothing
outside the bounds reaches the pipeline or the log writer. The MCAP writer refuses a time it
cannot store before queueing it, and a failure while closing a chunk keeps every queued
message (`recover` after the failure gets them back: `tests/test_hardening_bounds.py`).

## Bounded memory: the alert stream

Per client: at most 256 messages and 1 MiB queued (past either the fan-out skips the client,
counted); the answer to a `subscribe` (a fresh `hello`) is at most one pending marker, so a
flood of subscribes coalesces instead of queueing a hello each; more than 20 client messages
at once or 5 a second after that closes the connection with **close code 1008** ("too many
messages", counted as `refused_flood`); a client whose queue stays full for 5 s is closed
with 1013. Hub memory (tracemalloc, the whole hub process side) under a flood by a client
that sends `subscribe` as fast as it can and reads nothing (40 active faults, so each hello
is large), `tests/test_hardening_stream.py`:

{floods}

Before these bounds the issue measured the server growing from 236 to 575 MiB RSS in 20 s.

## Watchdog truth

The daemon pings the systemd watchdog only while the receive path makes progress:
`Daemon.receive_problem()` is None. It says why otherwise, in STATUS: the bus is closed; a
thread ended; `recv` has not returned for 3 s (a hung driver); the pipeline has not come round
for 2 s; the writer has not come round for 5 s (a hung disk); the frame queue has been full
for 2 s. A stop with `recv` hung abandons the receive thread after 2 s, drains the rest and
closes the log valid (`tests/test_hardening_daemon.py`, a fake bus whose `recv` blocks
forever):

{stops}

## Fuzzing

`tests/test_fuzz_suite.py` (hypothesis). The default `pytest` run uses a short budget
(`AIRBRAKE_FUZZ_EXAMPLES=25`: ~2,500 inputs, under a minute here); the long run is this
page's command (`--examples {examples}`), or the same suite with
`AIRBRAKE_FUZZ_EXAMPLES={examples} .venv/bin/python -m pytest tests/test_fuzz_suite.py`.
Each target passes only if every input ends in a valid result or the documented error
(`CandumpLineError`, `LogFormatError`, `InputDataError`, `ConfigError`, a close code) and,
for frame input, every valid frame is in the output. "Faults survived": hostile inputs that
were refused or rejected cleanly; for the file reader and replay, counted per rejected line
or frame (an input holds several).

Last long run: **{total} generated inputs in {minutes} min, zero tracebacks, {lost} valid
frames lost.**

| target | inputs | faults survived | valid frames lost |
|---|---:|---:|---:|
{rows}

Found by the fuzz suite while it was written: replay passed an 11-bit identifier above 0x7FF
to the pipeline (the readers already rejected it); replay now rejects it too.
"""


if __name__ == "__main__":
    sys.exit(main())
