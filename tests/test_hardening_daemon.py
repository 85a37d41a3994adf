"""Issue 11, the daemon's receive path: watchdog truth (a hung ``recv`` or a stuck writer stops
the pings and says why; stop completes in a bound with a valid log) and frame bounds (NaN,
negative or absurd times, overlong and CAN FD frames counted and rejected, never a bus error,
never in the log)."""

from __future__ import annotations

import math
import threading
import time

import can
import pytest

from airbrake_diag.daemon import RX_ABANDON_S, Daemon
from airbrake_diag.io.mcap_log import McapLog, read_frames
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import load_vehicle

DEADLINE_S = 30.0


def wait_for(condition, what: str, timeout_s: float = DEADLINE_S):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


class FakeNotifier:
    """Records what the daemon tells systemd."""

    def __init__(self) -> None:
        self.pings = 0
        self.statuses: list[str] = []

    def ready(self, status=None) -> bool:
        self.statuses.append(f"READY {status}")
        return True

    def status(self, text) -> bool:
        self.statuses.append(text)
        return True

    def watchdog(self) -> bool:
        self.pings += 1
        return True

    def stopping(self, text=None) -> bool:
        self.statuses.append(f"STOPPING {text}")
        return True


class ScriptedBus:
    """A python-can bus whose ``recv`` returns the given messages, then either None (a quiet
    bus) or blocks forever (a hung driver) until ``release`` is set."""

    def __init__(self, messages, hang: bool) -> None:
        self.messages = list(messages)
        self.hang = hang
        self.release = threading.Event()
        self.in_hang = threading.Event()
        self.channel_info = "scripted"

    def recv(self, timeout=None):
        if self.messages:
            return self.messages.pop(0)
        if self.hang:
            self.in_hang.set()
            self.release.wait()  # forever, as far as the daemon is concerned
            return None
        time.sleep(timeout or 0.0)
        return None

    def shutdown(self) -> None:
        pass


@pytest.fixture(scope="module")
def bench():
    return load_vehicle()


@pytest.fixture(scope="module")
def frames(bench):
    return simulate_frames(bench, build_scenario("snap_100", bench.model)).frames[:3000]


def message(frame, **override) -> can.Message:
    fields = dict(timestamp=frame.t_ns * 1e-9, arbitration_id=frame.arbitration_id,
                  data=frame.data, is_extended_id=frame.is_extended)
    fields.update(override)
    return can.Message(**fields)


def make_daemon(tmp_path, bench, bus, **kwargs):
    notifier = FakeNotifier()
    daemon = Daemon(bench, lambda: McapLog.open(tmp_path / "live.mcap", bench, "test"),
                    bus_factory=lambda cfg: bus, link_check=lambda: None, notifier=notifier,
                    watchdog_s=0.2, events=None, diagnostics=False, **kwargs)
    return daemon, notifier


def test_a_hung_recv_stops_the_watchdog_says_why_and_stop_is_bounded_with_a_valid_log(
        tmp_path, bench, frames):
    bus = ScriptedBus([message(f) for f in frames], hang=True)
    daemon, notifier = make_daemon(tmp_path, bench, bus)
    daemon.start()
    try:
        wait_for(lambda: notifier.pings >= 3, "watchdog pings while frames arrive")
        wait_for(bus.in_hang.is_set, "recv to hang")
        wait_for(lambda: any("receive stalled" in s for s in notifier.statuses),
                 "a STATUS saying the receive path stalled")
        assert not daemon.receive_healthy()
        assert "recv has not returned" in daemon.receive_problem()
        pings = notifier.pings
        m0 = daemon.monitor_iterations
        wait_for(lambda: daemon.monitor_iterations >= m0 + 20, "the monitor to look 20 times")
        assert notifier.pings == pings  # no ping while recv hangs

        t0 = time.monotonic()
        daemon.request_stop("test")
        assert daemon.join(RX_ABANDON_S + 20.0), "the daemon did not stop"
        stop_s = time.monotonic() - t0
        print(f"stop with a hung recv took {stop_s:.2f} s (receive thread abandoned after "
              f"{RX_ABANDON_S} s)")
        assert daemon.rx_abandoned
    finally:
        bus.release.set()
    got = list(read_frames(tmp_path / "live.mcap"))  # complete: no allow_truncated
    assert [(f.t_ns, f.arbitration_id, f.data) for f in got] == \
        [(f.t_ns, f.arbitration_id, f.data) for f in frames]
    assert daemon.failure is None


def test_a_stuck_writer_stops_the_watchdog_and_says_so(tmp_path, bench, frames):
    release = threading.Event()
    stuck = threading.Event()

    class StuckFlushLog:
        def __init__(self) -> None:
            self.inner = McapLog.open(tmp_path / "stuck.mcap", bench, "test")

        def write_frame(self, frame):
            self.inner.write_frame(frame)

        def write_records(self, records):
            self.inner.write_records(records)

        def flush(self):
            stuck.set()
            release.wait()  # a disk that hangs
            self.inner.flush()

        def close(self):
            self.inner.close()

    bus = ScriptedBus([message(f) for f in frames], hang=False)
    notifier = FakeNotifier()
    daemon = Daemon(bench, StuckFlushLog, bus_factory=lambda cfg: bus,
                    link_check=lambda: None, notifier=notifier, watchdog_s=0.2, events=None,
                    diagnostics=False)
    daemon.start()
    try:
        wait_for(stuck.is_set, "the writer to get stuck")
        wait_for(lambda: any("writer stalled" in s for s in notifier.statuses),
                 "a STATUS saying the writer stalled")
        pings = notifier.pings
        m0 = daemon.monitor_iterations
        wait_for(lambda: daemon.monitor_iterations >= m0 + 20, "the monitor to look 20 times")
        assert notifier.pings == pings
    finally:
        release.set()
    wait_for(daemon.receive_healthy, "healthy again once the disk answers")
    daemon.request_stop("test")
    assert daemon.join(DEADLINE_S)
    assert len(list(read_frames(tmp_path / "stuck.mcap"))) == len(frames)


def test_out_of_bounds_frames_are_counted_and_rejected_not_bus_errors_not_logged(
        tmp_path, bench, frames):
    good = frames[:200]
    bad = [message(good[0], timestamp=math.nan), message(good[0], timestamp=-5.0),
           message(good[0], timestamp=1e300), message(good[0], timestamp=math.inf),
           message(good[0], timestamp=2.0 ** 64 * 1e-9 * 10),
           message(good[0], is_fd=True, data=bytes(64)),
           message(good[0], data=bytes(8), dlc=8)]
    bad[-1].data = bytearray(1 << 20)  # a 1 MiB "frame" from a broken driver
    msgs = []
    for i, f in enumerate(good):
        msgs.append(message(f))
        if i % 25 == 0:
            msgs.append(bad[(i // 25) % len(bad)])
    n_bad = len(msgs) - len(good)
    bus = ScriptedBus(msgs, hang=False)
    daemon, _ = make_daemon(tmp_path, bench, bus)
    daemon.start()
    wait_for(lambda: daemon.stats.frames_processed >= len(good), "the good frames")
    daemon.request_stop("test")
    assert daemon.join(DEADLINE_S)
    assert daemon.failure is None
    assert daemon.stats.frames_rejected == n_bad
    assert daemon.stats.bus_errors == 0  # a NaN time is not a bus error
    got = list(read_frames(tmp_path / "live.mcap"))
    assert [(f.t_ns, f.data) for f in got] == [(f.t_ns, f.data) for f in good]
