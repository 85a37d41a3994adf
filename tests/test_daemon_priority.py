"""The daemon's diagnostics thread runs at a lower scheduling priority than its pipeline
thread, so that a whole vehicle's per-wheel fits (hundreds of ms of CPU at every release)
do not hold up the residuals on a shared core (benchmarks/bench_live.py --vehicle)."""

from __future__ import annotations

import dataclasses
import os
import sys
import threading
import time
from pathlib import Path

import pytest

from airbrake_diag.daemon import DIAG_THREAD_NICE, Daemon, _nice_this_thread
from airbrake_diag.io.mcap_log import McapLog
from airbrake_diag.sdnotify import SystemdNotifier
from airbrake_diag.vehicle import load_vehicle

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="per-thread nice values are Linux's")


def test_the_niceness_is_the_calling_threads_own():
    main_before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen = {}

    def worker():
        tid = threading.get_native_id()
        seen["before"] = os.getpriority(os.PRIO_PROCESS, tid)
        seen["ok"] = _nice_this_thread(DIAG_THREAD_NICE)
        seen["after"] = os.getpriority(os.PRIO_PROCESS, tid)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["ok"]
    assert seen["after"] == min(19, seen["before"] + DIAG_THREAD_NICE)
    # the rest of the process (the pipeline and receive threads) keeps its priority
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_before


def test_the_daemons_diagnostics_thread_is_niced(tmp_path):
    """A running daemon's diagnostics thread has the raised nice value, its pipeline thread
    not (read from /proc, the kernel's view)."""
    v = load_vehicle(None)
    v = dataclasses.replace(v, bus=dataclasses.replace(v.bus, interface="virtual",
                                                       channel="nice-test"))
    daemon = Daemon(v, lambda: McapLog.open(tmp_path / "x.mcap", v, None, {}),
                    events=None, notifier=SystemdNotifier(address=""))
    daemon.start()
    try:
        def nice_values() -> dict[str, int]:
            out = {}
            for th in threading.enumerate():
                if th.name in ("airbrake-diag", "airbrake-pipeline") and th.native_id:
                    stat = Path(f"/proc/self/task/{th.native_id}/stat").read_text()
                    out[th.name] = int(stat.rsplit(")", 1)[1].split()[16])   # field 19
            return out

        want = None
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:   # the thread lowers its own on starting
            nice = nice_values()
            if len(nice) == 2:
                want = min(19, nice["airbrake-pipeline"] + DIAG_THREAD_NICE)
                if nice["airbrake-diag"] == want:
                    break
            time.sleep(0.05)
        assert want is not None, "the daemon's threads did not start"
        assert nice["airbrake-diag"] == want, nice
    finally:
        daemon.request_stop("test over")
        daemon.join(30.0)
