"""The live daemon with its diagnostics stage on python-can's in-process ``virtual`` bus.

A recorded fault log (replay_logs/pushrod_50mm.mcap: a push rod at 50.8 mm, Type-20 limit
44.45 mm) is played onto the bus at SPEED x real time (``play_to_bus``, paced); the
daemon receives it, diagnoses it in its diagnostics thread and, with DM1 enabled, transmits
the active faults. A second virtual-bus listener receives what goes out; its frames are
decoded back by the can-j1939 stack. Conditions are polled with a deadline, never slept on.
"""

from __future__ import annotations

import dataclasses
import io
import json
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from airbrake_diag.canbus import j1939
from airbrake_diag.canbus.dm1 import Dtc, decode_dm1_payload
from airbrake_diag.daemon import Daemon
from airbrake_diag.diagnostics.faults import load_catalogue
from airbrake_diag.io.diag_log import TOPIC_ACTIVE, TOPIC_FAULTS
from airbrake_diag.io.mcap_log import McapLog, iter_messages
from airbrake_diag.replay import open_frames, play_to_bus
from airbrake_diag.sdnotify import SystemdNotifier
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import config_dir, load_vehicle

REPO = Path(__file__).resolve().parent.parent
PUSHROD_LOG = REPO / "replay_logs" / "pushrod_50mm.mcap"
DEADLINE_S = 20.0
#: Frame time played per second of wall time.
SPEED = 5.0
PUSHROD = load_catalogue(config_dir() / "faults.toml")["PUSHROD_OUT_OF_ADJUSTMENT"]
PUSHROD_LINE = (f"fault RAISED PUSHROD_OUT_OF_ADJUSTMENT front_left (red, SPN "
                f"{PUSHROD.spn_for(0)} FMI {PUSHROD.fmi})")


def wait_for(condition, what: str, timeout_s: float = DEADLINE_S):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


class Listener:
    """Another node on the channel: keeps every frame it receives (with its arrival time)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.messages: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.messages.append(m)

    def from_address(self, sa: int) -> list[can.Message]:
        return [m for m in list(self.messages) if (m.arbitration_id & 0xFF) == sa]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


def dm1_broadcasts(messages: list[can.Message]) -> list[tuple[int, bytes, float]]:
    """Every DM1 (single frame or BAM) the can-j1939 stack reassembles from ``messages``:
    (source address, payload, arrival time of its last frame)."""
    j1939_pkg = pytest.importorskip("j1939")
    ecu = j1939_pkg.ElectronicControlUnit()
    got: list = []

    def on_message(priority, pgn, sa, timestamp, data):
        if pgn == j1939.PGN_DM1:
            got.append((sa, bytes(data), timestamp))

    ecu.subscribe(on_message)
    for m in messages:
        ecu.notify(m.arbitration_id, bytearray(m.data), m.timestamp)
    return got


class Run:
    """A daemon with diagnostics on a fresh virtual channel, logging to a real McapLog."""

    def __init__(self, tmp_path: Path, vehicle, **kwargs) -> None:
        self.channel = f"diag-{uuid.uuid4().hex[:12]}"
        # room for a whole log played at full speed (never a dropped frame)
        self.vehicle = dataclasses.replace(vehicle, bus=dataclasses.replace(
            vehicle.bus, interface="virtual", channel=self.channel,
            receive_queue_frames=200_000))
        self.path = tmp_path / f"{self.channel}.mcap"
        self.stderr = io.StringIO()
        self.listener = Listener(self.channel)
        self.daemon = Daemon(self.vehicle, lambda: McapLog.open(self.path, self.vehicle, "t"),
                             events=self.stderr, notifier=SystemdNotifier(address=""),
                             **kwargs)
        self.sender = can.Bus(interface="virtual", channel=self.channel,
                              preserve_timestamps=True)
        self.sent = 0

    def start(self) -> Run:
        self.daemon.start()
        wait_for(lambda: self.daemon.bus_open, "the daemon's bus to open")
        return self

    def play(self, frames) -> None:
        # paced at SPEED x real time: unpaced, 22,500 frames in a burst only measure whether
        # the 20,000-frame receive queue holds them (bench_live.py measures the daemon's rate)
        self.sent += play_to_bus(frames, self.sender, realtime=True,
                                 clock=lambda: time.monotonic() * SPEED,
                                 sleep=lambda s: time.sleep(s / SPEED))
        wait_for(lambda: self.daemon.stats.frames_processed >= self.sent, "every frame")

    def stop(self) -> None:
        self.daemon.request_stop("test")
        assert self.daemon.join(DEADLINE_S), "the daemon did not stop"

    def close(self) -> None:
        self.daemon.request_stop("teardown")
        self.daemon.join(DEADLINE_S)
        self.sender.shutdown()
        self.listener.close()

    def topic(self, name: str) -> list[dict]:
        return [json.loads(m.data) for m in iter_messages(self.path, [name])]


@pytest.fixture(scope="module")
def bench():
    return load_vehicle()


@pytest.fixture(scope="module")
def pushrod_frames():
    """The log's frames up to 7.5 s: the fault is raised at the end of its second
    application (about 6.5 s)."""
    frames = list(open_frames(PUSHROD_LOG).frames)
    t0 = frames[0].t_ns
    return [f for f in frames if f.t_ns - t0 <= 7_500_000_000]


@pytest.fixture
def run(tmp_path, bench):
    made: list[Run] = []

    def make(**kwargs) -> Run:
        r = Run(tmp_path, bench, **kwargs)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


# ------------------------------------------------------------------ DM1 on
def test_a_pushrod_fault_is_printed_logged_and_broadcast_as_dm1(run, pushrod_frames, bench):
    r = run(dm1_broadcast=True).start()
    r.play(pushrod_frames)
    wait_for(lambda: PUSHROD_LINE in r.stderr.getvalue(), "the fault edge on the events stream")
    sa = bench.diagnostics.dm1_source_address

    def pushrod_dm1():
        return [b for b in dm1_broadcasts(r.listener.from_address(sa))
                if Dtc(520193, 7, 1) in decode_dm1_payload(b[1])[1]]

    wait_for(pushrod_dm1, "a DM1 carrying the push-rod DTC on the bus")
    r.stop()
    assert r.daemon.failure is None
    s = r.daemon.summary()
    assert s["frames_dropped"] == 0 and s["diagnostics_dropped"] == 0
    assert s["diagnostics_errors"] == 0 and s["dm1_not_sent"] == 0
    assert s["dm1_frames_sent"] + s["j1939_frames_sent"] == len(r.listener.from_address(sa))
    assert s["dm1_frames_sent"] > 0 and s["j1939_frames_sent"] == 1

    # the J1939-81 address claim first, then only DM1 or its transport, from our address
    ours = r.listener.from_address(sa)
    assert j1939.parse_id(ours[0].arbitration_id).pgn == 0xEE00
    ours = ours[1:]
    assert {j1939.parse_id(m.arbitration_id).pgn for m in ours} <= {
        j1939.PGN_DM1, j1939.PGN_TP_CM, j1939.PGN_TP_DT}
    assert all(m.is_extended_id for m in ours)
    broadcasts = dm1_broadcasts(ours)
    assert broadcasts and all(b[0] == sa for b in broadcasts)
    lamps, dtcs = decode_dm1_payload(pushrod_dm1()[0][1])
    assert lamps["red"] == 1                       # PUSHROD is a red (stop lamp) fault
    (first_with_fault,) = [k for k, b in enumerate(broadcasts)
                           if decode_dm1_payload(b[1])[1]][:1]
    # before the fault: "no active faults" DM1s, lamps off
    for b in broadcasts[:first_with_fault]:
        lamps_before, dtcs_before = decode_dm1_payload(b[1])
        assert dtcs_before == [] and lamps_before["red"] == lamps_before["amber"] == 0
    assert first_with_fault >= 1

    # the MCAP holds the edge and the active list
    (edge,) = [e for e in r.topic(TOPIC_FAULTS) if e["code"] == "PUSHROD_OUT_OF_ADJUSTMENT"]
    assert (edge["edge"], edge["chamber"], edge["spn"], edge["fmi"], edge["severity"]) == (
        "raised", "front_left", 520193, 7, "red")
    active = r.topic(TOPIC_ACTIVE)
    assert active and active[0]["faults"] == []
    with_fault = [a for a in active if any(f["code"] == "PUSHROD_OUT_OF_ADJUSTMENT"
                                           for f in a["faults"])]
    assert with_fault and with_fault[0]["red"] is True
    (f,) = [f for f in with_fault[0]["faults"] if f["code"] == "PUSHROD_OUT_OF_ADJUSTMENT"]
    assert (f["chamber"], f["spn"], f["fmi"], f["occurrences"]) == ("front_left", 520193, 7, 1)


# ------------------------------------------------------------------ DM1 off
def test_with_dm1_broadcast_off_nothing_is_transmitted(run, pushrod_frames, bench):
    assert bench.diagnostics.dm1_broadcast is False      # the default: off
    r = run().start()
    r.play(pushrod_frames)
    wait_for(lambda: PUSHROD_LINE in r.stderr.getvalue(), "the fault edge on the events stream")
    r.stop()
    assert r.daemon.failure is None
    # the fault was found and logged ...
    assert any(e["code"] == "PUSHROD_OUT_OF_ADJUSTMENT" for e in r.topic(TOPIC_FAULTS))
    # ... and nothing but the sender's own frames was on the bus
    assert r.daemon.stats.dm1_frames_sent == 0
    assert r.listener.from_address(bench.diagnostics.dm1_source_address) == []
    wait_for(lambda: len(r.listener.messages) >= r.sent, "the listener to see every frame")
    assert len(r.listener.messages) == r.sent


# ------------------------------------------------------------------ a bus that goes quiet
@pytest.fixture(scope="module")
def quiet_bus(tmp_path_factory, bench):
    """DM1 on; 0.3 s of fault-free frames, then nothing: the sensors went silent. Waits
    (without failing) up to 4 s for three DM1 broadcasts after SENSOR_STALE is raised."""
    frames = simulate_frames(bench, build_scenario("snap_100", bench.model)).frames[:900]
    r = Run(tmp_path_factory.mktemp("quiet"), bench, dm1_broadcast=True).start()
    try:
        r.play(frames)
        wait_for(lambda: "fault RAISED SENSOR_STALE front_left" in r.stderr.getvalue(),
                 "SENSOR_STALE on a quiet bus")
        t_raised = time.time()
        sa = bench.diagnostics.dm1_source_address

        def after():
            return [b for b in dm1_broadcasts(r.listener.from_address(sa))
                    if b[2] >= t_raised - 0.5]

        deadline = time.monotonic() + 4.0
        while len(after()) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        r.stop()
        yield r, after()
    finally:
        r.close()


def test_a_quiet_bus_raises_sensor_stale_and_broadcasts_it(quiet_bus):
    r, after = quiet_bus
    assert after, "no DM1 after SENSOR_STALE was raised"
    lamps, dtcs = decode_dm1_payload(after[0][1])
    assert Dtc(520197, 9, 1) in dtcs and lamps["amber"] == 1


def test_dm1_keeps_its_1_hz_when_the_bus_goes_quiet(quiet_bus):
    _, after = quiet_bus
    assert len(after) >= 3


def test_the_active_list_never_precedes_the_edges_that_made_it(quiet_bus):
    r, _ = quiet_bus
    raised = {}
    for e in r.topic(TOPIC_FAULTS):
        if e["edge"] == "raised":
            raised.setdefault((e["code"], e["chamber"]), e["t_ns"])
    active = r.topic(TOPIC_ACTIVE)
    assert any(a["faults"] for a in active)
    for a in active:
        for f in a["faults"]:
            assert raised[(f["code"], f["chamber"])] <= a["t_ns"], (f, a["t_ns"])
