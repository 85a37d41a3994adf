"""The alert stream server on loopback with real WebSocket clients (websockets' sync client,
and a raw TCP socket for a client that never reads).

Every server message a client receives is validated against the shipped JSON Schema.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import secrets
import socket
import statistics
import threading
import time

import jsonschema
import pytest
from websockets.exceptions import ConnectionClosed, ConnectionClosedError, InvalidStatus
from websockets.sync.client import connect

from airbrake_diag.diagnostics.applications import Application
from airbrake_diag.diagnostics.estimator import Estimate
from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.errors import ConfigError
from airbrake_diag.records import ChamberEstimate, HealthEvent
from airbrake_diag.stream import MESSAGE_SCHEMA, StreamError, StreamHub
from airbrake_diag.stream.messages import subscribe_message

VALIDATOR = jsonschema.Draft202012Validator(MESSAGE_SCHEMA)
pytestmark = pytest.mark.timeout(60)


def edge(t_ns: int, raised: bool = True, code: str = "PUSHROD_OUT_OF_ADJUSTMENT",
         chamber: str | None = "front_left", detail: str = "") -> FaultEdge:
    return FaultEdge(t_ns, code, chamber, raised, "red", 520208, 7, "push rod out of adjustment",
                     detail)


def chamber(t_ns: int, chamber_id: str = "front_left") -> ChamberEstimate:
    return ChamberEstimate(t_ns, chamber_id, 500.0, 498.5, 1.5, 44.0, "apply", 2, 690.0, False)


def application(t_end_ns: int) -> Application:
    return Application("front_left", t_end_ns - 2_000_000_000, t_end_ns - 500_000_000, t_end_ns,
                       620.0, 800.0, 413.7, 0.31, 0.42, "pass", "pass", True, True, True)


def receive(ws, timeout: float = 5.0) -> dict:
    """The next message, validated."""
    value = json.loads(ws.recv(timeout=timeout))
    VALIDATOR.validate(value)
    return value


def receive_until(ws, kind: str, timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        msg = receive(ws, max(0.01, deadline - time.monotonic()))
        if msg["type"] == kind:
            return msg


def wait_for(condition, timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def open_client(url: str, **kw):
    return connect(url, proxy=None, open_timeout=5, close_timeout=1, **kw)


def subscribed(hub: StreamHub, ws, kinds: list[str]) -> dict:
    """Subscribe and wait for the server's answering hello."""
    ws.send(subscribe_message(kinds))
    while True:
        msg = receive(ws)
        if msg["type"] == "hello" and msg["kinds"] == [k for k in ("fault", "application",
                                                                    "sample") if k in kinds]:
            return msg


@pytest.fixture
def hub():
    h = StreamHub(port=0, chambers=("front_left", "front_right"), ping_interval_s=None)
    h.start()
    yield h
    assert h.stop()


# ------------------------------------------------------------------ messages arrive
def test_every_kind_arrives_and_validates(hub):
    with open_client(hub.url) as ws:
        hello = receive(ws)
        assert hello["type"] == "hello" and hello["version"] == 1
        assert hello["chambers"] == ["front_left", "front_right"]
        assert hello["kinds"] == ["fault", "application", "sample"]
        assert hello["sample_rate_hz"] == 25.0 and hello["active_faults"] == []
        wait_for(lambda: hub.stats()["clients"] == 1, what="the client to register")

        assert hub.publish(edge(12_345_000_000, detail="stroke 55.1 mm"))
        fault = receive(ws)
        assert (fault["type"], fault["edge"], fault["code"], fault["t_s"], fault["detail"]) == (
            "fault", "raised", "PUSHROD_OUT_OF_ADJUSTMENT", 12.345, "stroke 55.1 mm")

        assert hub.publish(application(14_000_000_000))
        app = receive(ws)
        assert app["type"] == "application" and app["t_s"] == 14.0 and app["evidence"] is None

        # an estimate rides along with its chamber's next due sample, once
        assert hub.publish(Estimate(14_000_500_000, "front_left", 499.0, 0.4, 0.2, 53.0, 1.1,
                                    0.98, 0.02, 1.5, 0.3, 7.5))
        assert hub.publish(chamber(14_001_000_000))
        first = receive(ws)
        assert first["type"] == "sample" and first["estimate"]["stroke_mm"] == 53.0
        assert not hub.publish(chamber(14_002_000_000))  # same 40 ms slot: decimated
        assert hub.publish(chamber(14_041_000_000))
        second = receive(ws)
        assert second["t_ns"] == 14_041_000_000 and second["estimate"] is None

        # other records are not stream records
        assert not hub.publish(HealthEvent(1, "stale", "front_left", ""))
        assert not hub.publish("nonsense")

        hub.publish(edge(15_000_000_000, raised=False))
        assert receive(ws)["edge"] == "cleared"
    stats = hub.stats()
    assert stats["published"] == {"fault": 2, "application": 1, "sample": 2}
    assert stats["encode_errors"] == 0 and stats["client_drops"] == 0


def test_samples_at_the_configured_rate_per_chamber(hub):
    """2 s of 1 kHz frames from two chambers give 25 samples per second each."""
    with open_client(hub.url) as ws:
        subscribed(hub, ws, ["sample"])
        taken = hub.publish_many(chamber(t * 1_000_000, c) for t in range(2000)
                                 for c in ("front_left", "front_right"))
        assert taken == 100
        got = [receive(ws) for _ in range(100)]
    per_chamber = {c: [m["t_ns"] for m in got if m["chamber_id"] == c]
                   for c in ("front_left", "front_right")}
    assert {c: len(v) for c, v in per_chamber.items()} == {"front_left": 50, "front_right": 50}
    assert per_chamber["front_left"] == sorted(per_chamber["front_left"])


def test_no_samples_are_queued_without_clients(hub):
    assert not hub.publish(chamber(1_000_000))
    assert hub.publish(edge(2_000_000))  # edges are always taken: they make the active set


def test_a_late_client_is_told_the_active_faults(hub):
    hub.publish(edge(1_000_000_000, code="PUSHROD_OUT_OF_ADJUSTMENT"))
    hub.publish(edge(2_000_000_000, code="LEAK", chamber="front_right"))
    hub.publish(edge(3_000_000_000, code="LEAK", chamber="front_right", raised=False))
    wait_for(lambda: hub.stats()["ingress_queued"] == 0, what="the hub to take the edges")
    time.sleep(0.05)
    with open_client(hub.url) as ws:
        hello = receive(ws)
    assert [(f["code"], f["chamber_id"], f["t_ns"]) for f in hello["active_faults"]] == [
        ("PUSHROD_OUT_OF_ADJUSTMENT", "front_left", 1_000_000_000)]


def test_subscribe_filters_kinds(hub):
    with open_client(hub.url) as only_faults, open_client(hub.url) as everything:
        assert subscribed(hub, only_faults, ["fault"])["kinds"] == ["fault"]
        receive(everything)
        wait_for(lambda: hub.stats()["clients"] == 2, what="two clients")
        hub.publish(application(5_000_000_000))
        hub.publish(chamber(5_000_000_000))
        hub.publish(edge(5_100_000_000))
        assert [receive(everything)["type"] for _ in range(3)] == ["application", "sample",
                                                                 "fault"]
        assert receive(only_faults)["type"] == "fault"  # the others were not sent to it


def test_many_clients_at_once(hub):
    with contextlib.ExitStack() as stack:
        clients = [stack.enter_context(open_client(hub.url)) for _ in range(12)]
        for ws in clients:
            receive(ws)
        wait_for(lambda: hub.stats()["clients"] == 12, what="12 clients")
        for i in range(20):
            hub.publish(edge(i * 1_000_000, raised=i % 2 == 0))
        for ws in clients:
            assert [receive(ws)["t_ns"] for _ in range(20)] == [i * 1_000_000 for i in range(20)]
    assert hub.stats()["client_drops"] == 0


def test_stop_closes_clients_going_away():
    hub = StreamHub(port=0)
    hub.start()
    with open_client(hub.url) as ws:
        receive(ws)
        assert hub.stop()
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=5)
        assert info.value.rcvd.code == 1001
    assert not hub.publish(edge(1))  # stopped: nothing is queued
    assert hub.stop()                # twice is fine


# ------------------------------------------------------------------ access
def test_off_loopback_needs_a_token():
    for host in ("0.0.0.0", "::", "", "192.168.7.2", "truck.local"):
        with pytest.raises(ConfigError, match="needs a token"):
            StreamHub(host=host, port=0)
    with pytest.raises(ConfigError, match="at least 16 characters"):
        StreamHub(host="0.0.0.0", port=0, token="short")
    StreamHub(host="0.0.0.0", port=0, token=secrets.token_urlsafe())  # accepted (not started)


def test_a_missing_or_wrong_token_is_refused_at_the_handshake():
    token = secrets.token_urlsafe()
    hub = StreamHub(port=0, token=token, ping_interval_s=None)
    hub.start()
    try:
        with pytest.raises(InvalidStatus) as missing:
            open_client(hub.url)
        assert missing.value.response.status_code == 401
        assert missing.value.response.headers["WWW-Authenticate"].startswith("Bearer")
        for wrong in ({"Authorization": "Bearer " + token[:-1] + "x"},
                      {"Authorization": "Basic " + token}, {"Authorization": "Bearer " + token
                                                                             + "x"}):
            with pytest.raises(InvalidStatus) as refused:
                open_client(hub.url, additional_headers=wrong)
            assert refused.value.response.status_code in (401, 403)
        with pytest.raises(InvalidStatus) as forbidden:
            open_client(hub.url + "?token=nope")
        assert forbidden.value.response.status_code == 403
        with open_client(hub.url, additional_headers={"Authorization": f"Bearer {token}"}) as ws:
            assert receive(ws)["type"] == "hello"
        with open_client(f"{hub.url}?token={token}") as ws:  # a browser's way
            assert receive(ws)["type"] == "hello"
        stats = hub.stats()
        assert stats["refused_unauthorized"] == 2 and stats["refused_forbidden"] == 3
        assert stats["connections"] == 2
    finally:
        hub.stop()


def test_wrong_path_and_too_many_clients_are_refused():
    hub = StreamHub(port=0, max_clients=2, ping_interval_s=None)
    hub.start()
    try:
        with pytest.raises(InvalidStatus) as info:
            open_client(hub.url.replace("/stream", "/other"))
        assert info.value.response.status_code == 404
        with open_client(hub.url) as a, open_client(hub.url) as b:
            receive(a), receive(b)
            wait_for(lambda: hub.stats()["clients"] == 2, what="two clients")
            with pytest.raises(InvalidStatus) as busy:
                open_client(hub.url)
            assert busy.value.response.status_code == 503
    finally:
        hub.stop()


def test_a_port_in_use_is_a_clear_error(hub):
    other = StreamHub(port=hub.port)
    with pytest.raises(StreamError, match="cannot listen"):
        other.start()


# ------------------------------------------------------------------ bad clients
def test_oversized_and_malformed_client_messages_are_refused(hub):
    cases = [("x" * 5000, 1009), ('{"type":"subscribe","kinds":["all"]}', 1008),
             ("not json", 1008), (b"\x00\x01", 1003)]
    for message, code in cases:
        with open_client(hub.url) as ws:
            receive(ws)
            ws.send(message)
            with pytest.raises(ConnectionClosedError) as info:
                while True:
                    ws.recv(timeout=5)
            assert info.value.rcvd.code == code, message[:20]
    stats = hub.stats()
    assert stats["refused_oversized"] == 1 and stats["refused_malformed"] == 3
    # the hub still serves
    with open_client(hub.url) as ws:
        receive(ws)
        wait_for(lambda: hub.stats()["clients"] == 1, what="the client")
        hub.publish(edge(9))
        assert receive(ws)["t_ns"] == 9


def stalled_client(port: int) -> socket.socket:
    """A client that completes the handshake request and then never reads a byte (a small
    receive buffer, so its TCP window closes early)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
               f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
               "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    return s


def test_a_stalled_client_does_not_block_publish_and_is_dropped():
    """One client never reads. publish() keeps its pace, the fast client gets every message,
    the stalled one's skipped messages are counted and it is disconnected."""
    hub = StreamHub(port=0, client_queue=64, stall_timeout_s=0.5, ping_interval_s=None,
                    warn=lambda text: None)
    hub.start()
    slow = stalled_client(hub.port)
    got: list[dict] = []
    try:
        wait_for(lambda: hub.stats()["clients"] == 1, what="the stalled client")
        with open_client(hub.url) as fast:
            receive(fast)
            wait_for(lambda: hub.stats()["clients"] == 2, what="the fast client")

            def read() -> None:
                try:
                    while True:
                        msg = json.loads(fast.recv(timeout=10))
                        if msg.get("code") == "END":
                            return
                        got.append(msg)
                except (TimeoutError, ConnectionClosed):
                    pass

            reader = threading.Thread(target=read)
            reader.start()
            detail = "d" * 8000  # 8 kB messages fill the stalled client's buffers sooner
            durations_ns = []
            rate_per_s, published, after_drop = 4000.0, 0, None
            t0 = time.perf_counter()
            while published < 40_000 and (after_drop is None or published < after_drop + 1000):
                a = time.perf_counter_ns()
                assert hub.publish(edge(published * 1000, raised=published % 2 == 0,
                                        detail=detail))
                durations_ns.append(time.perf_counter_ns() - a)
                published += 1
                if after_drop is None and hub.stats()["clients_dropped_slow"]:
                    after_drop = published
                if published % 40 == 0:  # pace: 4000 per second
                    ahead = t0 + published / rate_per_s - time.perf_counter()
                    if ahead > 0:
                        time.sleep(ahead)
            elapsed = time.perf_counter() - t0
            hub.publish(edge(published * 1000, code="END"))
            reader.join(15)
        stats = hub.stats()
    finally:
        slow.close()
        hub.stop()
    assert after_drop is not None, "the stalled client was never dropped"
    assert stats["client_drops"] > 0 and stats["clients_dropped_slow"] == 1
    assert stats["ingress_drops"] == 0
    # the fast client got every message, in order
    assert len(got) == published
    assert [m["t_ns"] for m in got] == [i * 1000 for i in range(published)]
    for m in got[:: max(1, published // 50)]:
        VALIDATOR.validate(m)
    # publish never waited on the stalled client: the schedule was kept, and no call took
    # anywhere near the stall timeout (a few ms is the interpreter's thread switch interval)
    assert elapsed < published / rate_per_s + 1.0
    assert max(durations_ns) < 100e6
    assert statistics.median(durations_ns) < 100e3


def test_a_slow_reader_is_told_what_it_missed():
    """A client that reads late gets a ``dropped`` notice with the count it lost."""
    hub = StreamHub(port=0, client_queue=8, stall_timeout_s=60, ping_interval_s=None,
                    warn=lambda text: None)
    hub.start()
    try:
        with open_client(hub.url, max_queue=1) as ws:
            receive(ws)
            wait_for(lambda: hub.stats()["clients"] == 1, what="the client")
            big = "d" * 60_000
            n = 400  # ~24 MB: more than the kernel buffers on loopback hold
            for i in range(n):
                hub.publish(edge(i, detail=big))
            wait_for(lambda: hub.stats()["client_drops"] > 0, what="drops", timeout=20)
            seen, dropped = 0, 0
            deadline = time.monotonic() + 20
            while seen + dropped < n and time.monotonic() < deadline:
                msg = receive(ws)
                if msg["type"] == "dropped":
                    dropped += msg["count"]
                else:
                    seen += 1
        stats = hub.stats()
    finally:
        hub.stop()
    assert dropped > 0 and seen + dropped == n
    assert stats["client_drops"] == dropped


def test_the_diagnostics_application_report_goes_out_with_its_evidence(hub):
    """The diagnostics engine's ApplicationReport (an Application plus the estimates after
    it) is streamed as an ``application`` message with ``evidence``."""
    from airbrake_diag.diagnostics.engine import ApplicationReport

    report = ApplicationReport(application(20_000_000_000), stroke_mm=55.2, stroke_sigma_mm=1.1,
                               flow_scale=0.97, flow_sigma=0.02, leak_psi_min=0.4,
                               leak_sigma_psi_min=0.3, stroke_limit_mm=50.8)
    with open_client(hub.url) as ws:
        receive(ws)
        wait_for(lambda: hub.stats()["clients"] == 1, what="the client")
        assert hub.publish(report)
        msg = receive(ws)
    assert msg["type"] == "application" and msg["t_s"] == 20.0
    assert msg["evidence"] == {"stroke_mm": 55.2, "stroke_sigma_mm": 1.1,
                               "stroke_limit_mm": 50.8, "flow_scale": 0.97, "flow_sigma": 0.02,
                               "leak_psi_min": 0.4, "leak_sigma_psi_min": 0.3,
                               "fit_stroke_mm": None, "fit_rms_kpa": None,
                               "fit_accepted": None, "leak_observed_psi_min": None}
