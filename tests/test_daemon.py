"""The live daemon on python-can's in-process ``virtual`` bus.

A sender bus on the same channel plays simulator frames; the daemon receives them, runs the
pipeline and logs everything. The sender keeps the simulator's timestamps
(``preserve_timestamps=True``), as a real bus stamps frames when they arrive. Every test uses
its own channel name. Nothing here relies on a sleep for correctness: conditions are polled
with a deadline.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from airbrake_diag.cli.main import main
from airbrake_diag.daemon import (
    MAX_BATCH_FRAMES,
    Daemon,
    backoff_delay_s,
    message_to_frame,
    open_bus,
    socketcan_link_up,
)
from airbrake_diag.errors import ConfigError
from airbrake_diag.io.mcap_log import TOPIC_EVENTS, McapLog, iter_messages, read_frames
from airbrake_diag.records import ChamberEstimate, HealthEvent, RawFrame
from airbrake_diag.sdnotify import SystemdNotifier
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import load_vehicle

DEADLINE_S = 15.0


# ------------------------------------------------------------------ helpers
def wait_for(condition, what: str, timeout_s: float = DEADLINE_S):
    """Poll ``condition()`` until it is truthy; fail with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def bench():
    return load_vehicle()


@pytest.fixture(scope="module")
def snap_frames(bench):
    """The fault-free snap application on the bench: 3 s, 9003 frames."""
    return simulate_frames(bench, build_scenario("snap_100", bench.model)).frames


def on_channel(vehicle, channel: str, **bus):
    """``vehicle`` on python-can's virtual bus ``channel`` (other [bus] fields overridden)."""
    return dataclasses.replace(vehicle, bus=dataclasses.replace(
        vehicle.bus, interface="virtual", channel=channel, **bus))


def to_message(frame: RawFrame) -> can.Message:
    return can.Message(timestamp=frame.t_ns * 1e-9, arbitration_id=frame.arbitration_id,
                       data=frame.data, is_extended_id=frame.is_extended,
                       is_error_frame=frame.is_error, is_remote_frame=frame.is_remote)


def key(frame: RawFrame):
    """What a frame is, without the channel it came in on."""
    return (frame.t_ns, frame.arbitration_id, frame.data, frame.is_extended, frame.is_error,
            frame.is_remote)


class RecordingLog:
    """The real McapLog, and a copy of the records handed to it (for the test to read)."""

    def __init__(self, inner: McapLog) -> None:
        self.inner = inner
        self.records: list = []

    def write_frame(self, frame):
        self.inner.write_frame(frame)

    def write_records(self, records):
        self.records.extend(records)
        self.inner.write_records(records)

    def flush(self):
        self.inner.flush()

    def close(self):
        self.inner.close()

    def events(self, kind: str | None = None) -> list[HealthEvent]:
        return [r for r in list(self.records) if isinstance(r, HealthEvent)
                and (kind is None or r.kind == kind)]


class Harness:
    """A daemon on a fresh virtual channel, its log, a sender bus and its stderr text."""

    def __init__(self, tmp_path: Path, vehicle, **daemon_kwargs) -> None:
        self.channel = f"test-{uuid.uuid4().hex[:12]}"
        self.vehicle = on_channel(vehicle, self.channel, **daemon_kwargs.pop("bus", {}))
        self.path = tmp_path / f"{self.channel}.mcap"
        self.log: RecordingLog | None = None
        self.stderr = io.StringIO()
        daemon_kwargs.setdefault("notifier", SystemdNotifier(address=""))
        self.daemon = Daemon(self.vehicle, self._open_log, events=self.stderr, **daemon_kwargs)
        self.sender = can.Bus(interface="virtual", channel=self.channel,
                              preserve_timestamps=True)

    def _open_log(self) -> RecordingLog:
        self.log = RecordingLog(McapLog.open(self.path, self.vehicle, "test"))
        return self.log

    def start(self) -> Harness:
        self.daemon.start()
        # frames sent before the daemon's bus exists would not reach it
        wait_for(lambda: self.daemon.bus_open, "the daemon's bus to open")
        return self

    def send(self, frames) -> None:
        for f in frames:
            self.sender.send(to_message(f))

    def stop(self) -> None:
        self.daemon.request_stop("test")  # what the SIGTERM handler calls
        assert self.daemon.join(DEADLINE_S), "the daemon did not stop"

    def close(self) -> None:
        self.daemon.request_stop("teardown")
        self.daemon.join(DEADLINE_S)
        self.sender.shutdown()


@pytest.fixture
def harness(tmp_path, bench):
    made: list[Harness] = []

    def make(vehicle=None, **kwargs) -> Harness:
        h = Harness(tmp_path, vehicle or bench, **kwargs)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


# ------------------------------------------------------------------ the main path
def test_every_frame_sent_is_in_the_mcap_and_fault_free_residuals_are_small(harness,
                                                                             snap_frames):
    h = harness().start()
    h.send(snap_frames)
    wait_for(lambda: h.daemon.stats.frames_received == len(snap_frames), "every frame")
    # the bus is quiet now: ticks make the inputs stale without any frame arriving
    wait_for(lambda: h.log.events("stale"), "the stale event of a quiet bus")
    h.stop()

    logged = list(read_frames(h.path))
    assert [key(f) for f in logged] == [key(f) for f in snap_frames]
    assert {f.channel for f in logged} == {h.channel}
    s = h.daemon.summary()
    assert s["frames_dropped"] == 0
    assert s["frames_processed"] == s["frames_written"] == len(snap_frames)
    estimates = [r for r in h.log.records if isinstance(r, ChamberEstimate)]
    assert len(estimates) == 3001  # one per chamber frame
    # sensor-free simulator frames: the residual is encoding error only (0.1 kPa steps)
    assert s["residual_rms_kpa"]["front_left"] < 0.1
    assert "raised stale [treadle]" in h.stderr.getvalue()
    assert h.daemon.failure is None
    events = [json.loads(m.data) for m in iter_messages(h.path, [TOPIC_EVENTS])]
    kinds = [e["kind"] for e in events]
    assert kinds[:2] == ["bus_open", "resync"] and "stale" in kinds


def test_an_error_frame_and_bus_off_show_up_as_health_events(harness, snap_frames):
    h = harness().start()
    h.send(snap_frames[:30])
    t_ns = snap_frames[29].t_ns + 100_000
    h.send([RawFrame(t_ns, 0x40, bytes(8), is_extended=False, is_error=True),  # CAN_ERR_BUSOFF
            RawFrame(t_ns + 1000, 0x04, bytes([0, 0x10, 0, 0, 0, 0, 0, 0]),  # controller
                     is_extended=False, is_error=True)])
    wait_for(lambda: h.log is not None and h.log.events("error_frame"), "the error frame")
    h.stop()
    (bus_off,) = h.log.events("bus_off")
    assert bus_off.source == h.channel and bus_off.t_ns == t_ns
    counters = h.daemon.summary()["pipeline_counters"]
    assert counters["bus_off"] == 1 and counters["error_frames"] == 2
    assert "raised bus_off" in h.stderr.getvalue()
    logged = list(read_frames(h.path))
    assert [f.is_error for f in logged[-2:]] == [True, True]


# ------------------------------------------------------------------ overload
def test_a_full_queue_drops_and_counts_frames_and_never_blocks_receiving(harness, snap_frames):
    h = harness(queue_frames=5)
    gate = threading.Event()
    step = h.daemon.pipeline.step
    h.daemon.pipeline.step = lambda frame: (gate.wait(), step(frame))[1]  # a stalled model
    h.start()
    sent = snap_frames[:300]
    h.send(sent)
    # the receive thread keeps taking frames off the bus while the pipeline does not move
    wait_for(lambda: h.daemon.stats.frames_received == len(sent), "every frame received")
    stats = h.daemon.stats
    assert stats.frames_dropped >= len(sent) - 5 - MAX_BATCH_FRAMES
    assert stats.frames_dropped >= len(sent) - 5 - 6  # 5 queued + the first batch taken
    wait_for(lambda: "raised queue_overflow" in h.stderr.getvalue(), "the overflow warning")
    more = snap_frames[300:400]  # traffic goes on: the queue stays full
    h.send(more)
    sent += more
    wait_for(lambda: h.daemon.stats.frames_received == len(sent), "the frames that followed")
    # a stuck pipeline and a queue that stays full make the receive path unhealthy (no more
    # watchdog pings)
    wait_for(lambda: not h.daemon.receive_healthy(), "an unhealthy receive path")
    gate.set()
    h.stop()
    kept = list(read_frames(h.path))
    assert len(kept) == stats.frames_received - stats.frames_dropped == stats.frames_processed
    # what was kept is what was sent, in order, less the drops
    remaining = iter(key(f) for f in sent)
    assert all(k in remaining for k in (key(f) for f in kept))
    (overflow, *_) = h.log.events("queue_overflow")
    assert "dropped" in overflow.detail


# ------------------------------------------------------------------ bus trouble
class FailingRecvBus:
    """A bus that opened but whose first recv fails as a downed SocketCAN interface does."""

    def __init__(self) -> None:
        self.closed = False

    def recv(self, timeout=None):
        raise can.CanOperationError("Failed to receive: Network is down", 100)

    def shutdown(self):
        self.closed = True


def test_a_bus_whose_recv_raises_is_reopened_with_exponential_backoff(harness, snap_frames):
    opened: list = []

    def factory(bus_config):
        n = len(opened)
        if n == 0:
            opened.append(FailingRecvBus())
        elif n in (1, 2, 3):
            opened.append(OSError(19, "No such device"))
            raise opened[-1]
        else:
            opened.append(open_bus(bus_config))  # the real virtual bus
        return opened[-1]

    h = harness(bus={"reconnect_initial_s": 0.01, "reconnect_max_s": 0.03},
                bus_factory=factory).start()
    h.send(snap_frames[:100])
    wait_for(lambda: h.daemon.stats.frames_received == 100, "frames after the reconnect")
    h.stop()

    s = h.daemon.summary()
    assert (s["bus_errors"], s["open_failures"], s["reconnects"]) == (1, 3, 1)
    assert opened[0].closed  # the broken bus was closed before reopening
    kinds = [e.kind for e in h.log.events() if e.kind.startswith(("bus", "reconnect"))]
    assert kinds == ["bus_open", "bus_error", "bus_open_failed", "bus_open_failed",
                     "bus_open_failed", "reconnect"]
    delays = [float(re.search(r"in ([0-9.]+) s", e.detail).group(1))
              for e in h.log.events() if e.kind in ("bus_error", "bus_open_failed")]
    assert delays == [0.01, 0.02, 0.03, 0.03]  # doubling, capped at reconnect_max_s
    assert "Errno 19" in h.log.events("bus_open_failed")[0].detail
    assert [key(f) for f in read_frames(h.path)] == [key(f) for f in snap_frames[:100]]
    assert "cleared reconnect" in h.stderr.getvalue()


def test_backoff_resets_after_the_bus_worked():
    assert backoff_delay_s(None, 0.2, 5.0) == 0.2
    assert backoff_delay_s(0.2, 0.2, 5.0) == 0.4
    assert backoff_delay_s(4.0, 0.2, 5.0) == 5.0


# ------------------------------------------------------------------ systemd
@pytest.fixture
def notify_socket(tmp_path):
    """A datagram socket bound in a temp dir, as systemd's; yields (path, datagrams())."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)
    received: list[str] = []

    def datagrams() -> list[str]:
        while True:
            try:
                received.append(sock.recv(4096).decode())
            except BlockingIOError:
                return received

    yield path, datagrams
    sock.close()


def test_sd_notify_ready_then_watchdog_only_while_the_receive_path_is_healthy(
        harness, notify_socket):
    path, datagrams = notify_socket
    link = {"up": True}
    h = harness(bus={"reconnect_initial_s": 0.05, "reconnect_max_s": 0.1},
                notifier=SystemdNotifier(path), watchdog_s=0.1,
                link_check=lambda: link["up"]).start()
    wait_for(lambda: "READY=1" in "\n".join(datagrams()), "READY=1")
    ready = next(d for d in datagrams() if "READY=1" in d)
    assert "STATUS=receiving on virtual:" in ready
    wait_for(lambda: datagrams().count("WATCHDOG=1") >= 3, "watchdog pings")
    assert datagrams().index("WATCHDOG=1") > datagrams().index(ready)  # READY first

    link["up"] = False  # what a downed SocketCAN interface looks like: a quiet bus
    wait_for(lambda: any("STATUS=bus closed" in d for d in datagrams()), "the unhealthy STATUS")
    since = len(datagrams())
    m0 = h.daemon.monitor_iterations
    wait_for(lambda: h.daemon.monitor_iterations >= m0 + 20, "the monitor to look 20 times")
    assert not h.daemon.bus_open
    assert "WATCHDOG=1" not in datagrams()[since:]

    link["up"] = True
    wait_for(lambda: "WATCHDOG=1" in datagrams()[since:], "pings again after the reconnect")
    assert h.daemon.stats.reconnects == 1
    assert any("STATUS=receiving" in d for d in datagrams()[since:])
    h.stop()
    assert any(d.startswith("STOPPING=1") for d in datagrams())
    kinds = [e.kind for e in h.log.events()]
    assert "bus_error" in kinds and "reconnect" in kinds
    assert "went down" in h.log.events("bus_error")[0].detail


def test_sigterm_stops_the_installed_command_cleanly_with_a_valid_mcap(tmp_path, notify_socket):
    """The real console script and a real SIGTERM. The virtual bus is per process, so this
    checks a clean stop and a valid (empty) log, not frame delivery."""
    path, datagrams = notify_socket
    script = Path(sys.executable).with_name("airbrake-diag")
    log = tmp_path / "run.mcap"
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}
    proc = subprocess.Popen(
        [str(script), "run", "--interface", "virtual", "--channel",
         f"test-{uuid.uuid4().hex[:12]}", "--log", str(log)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: any("READY=1" in d for d in datagrams()) or proc.poll() is not None,
                 "READY=1 from the daemon", timeout_s=18.0)
        assert proc.poll() is None, proc.communicate()
        wait_for(lambda: "WATCHDOG=1" in datagrams(), "a watchdog ping")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "stopped (signal SIGTERM)" in out
    assert "0 received, 0 dropped" in out
    assert "Traceback" not in err
    assert any(d.startswith("STOPPING=1") for d in datagrams())
    assert list(read_frames(log)) == []  # a complete, readable MCAP with no frames


# ------------------------------------------------------------------ small parts
def test_a_message_becomes_a_raw_frame_with_its_flags_and_microsecond_time():
    msg = can.Message(timestamp=1_700_000_000.000123, arbitration_id=0x18FF1211,
                      data=b"\x01\x02", is_extended_id=True, channel="vcan0")
    assert message_to_frame(msg, "x") == RawFrame(1_700_000_000_000_123_000, 0x18FF1211,
                                                  b"\x01\x02", True, False, False, "vcan0")
    err = can.Message(timestamp=1.5, arbitration_id=0x40, is_error_frame=True,
                      is_extended_id=False)
    frame = message_to_frame(err, "can0")
    assert (frame.t_ns, frame.is_error, frame.is_extended, frame.channel) == (
        1_500_000_000, True, False, "can0")


def test_the_daemon_opens_no_udp_multicast(bench):
    vehicle = dataclasses.replace(bench, bus=dataclasses.replace(bench.bus,
                                                                 interface="udp_multicast"))
    with pytest.raises(ConfigError, match="not supported"):
        Daemon(vehicle, lambda: None)
    with pytest.raises(ConfigError, match="not supported"):
        open_bus(vehicle.bus)


def test_socketcan_link_state_from_sysfs(tmp_path):
    up = tmp_path / "vcan0"
    up.mkdir()
    (up / "flags").write_text("0xc1\n")
    (up / "operstate").write_text("unknown\n")  # vcan reports 'unknown' when up
    assert socketcan_link_up("vcan0", tmp_path) is True
    (up / "flags").write_text("0x80\n")
    assert socketcan_link_up("vcan0", tmp_path) is False
    (up / "flags").write_text("0x1\n")
    (up / "operstate").write_text("down\n")  # a controller that lost its carrier
    assert socketcan_link_up("vcan0", tmp_path) is False
    assert socketcan_link_up("can7", tmp_path) is False  # no such interface


# ------------------------------------------------------------------ the command line
def test_run_for_a_duration_logs_what_arrived_and_prints_the_summary(tmp_path, capsys,
                                                                     snap_frames):
    channel = f"test-{uuid.uuid4().hex[:12]}"
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    done = threading.Event()
    sent: list[RawFrame] = []

    def play():  # about 3000 frames/s, the bench's rate, until the command returns
        for i, frame in enumerate(snap_frames):
            if done.is_set():
                return
            sender.send(to_message(frame))
            sent.append(frame)
            if i % 3 == 2:
                time.sleep(0.001)

    player = threading.Thread(target=play)
    player.start()
    try:
        code = main(["run", "--interface", "virtual", "--channel", channel, "--log",
                     str(tmp_path / "bench-{time}.mcap"), "--duration", "1.5", "--quiet"])
    finally:
        done.set()
        player.join()
        sender.shutdown()
    out, err = capsys.readouterr()
    assert code == 0, err
    (path,) = tmp_path.glob("bench-*.mcap")
    assert re.fullmatch(r"bench-\d{8}T\d{6}Z\.mcap", path.name)
    logged = [key(f) for f in read_frames(path)]
    received = int(re.search(r"frames: (\d+) received, 0 dropped", out).group(1))
    assert len(logged) == received > 0
    # what was logged is one unbroken stretch of what was sent (from when the bus opened)
    sent_keys = [key(f) for f in sent]
    start = sent_keys.index(logged[0])
    assert sent_keys[start:start + len(logged)] == logged
    assert "stopped (--duration 1.5 s elapsed)" in out
    assert "residual RMS: front_left" in out
    assert err == ""  # --quiet


def test_run_refuses_to_overwrite_a_log(tmp_path, capsys):
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"precious")
    code = main(["run", "--interface", "virtual", "--channel", "x", "--log", str(existing),
                 "--duration", "1"])
    _, err = capsys.readouterr()
    assert code == 2
    assert err.strip().splitlines() == [
        f"airbrake-diag run: error: {existing} exists; pass --overwrite or put {{time}} in --log"]
    assert existing.read_bytes() == b"precious"


def test_run_rejects_interfaces_that_reach_the_network(capsys):
    assert main(["run", "--interface", "udp_multicast", "--duration", "1"]) == 2
    assert "'udp_multicast' is refused: it sends every frame to the LAN" in \
        capsys.readouterr().err
