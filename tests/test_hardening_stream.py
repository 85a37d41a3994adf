"""Issue 11, bounded memory in the alert stream: a client flooding ``subscribe`` cannot grow
the server (pending hellos coalesce, the per-client queue is bounded in messages and bytes)
and is disconnected with close code 1008; total hub memory measured under a 20 s flood."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
import tracemalloc

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.stream import StreamHub
from airbrake_diag.stream.messages import subscribe_message

FLOOD_S = 20.0


def edge(t_ns: int, chamber: str = "front_left") -> FaultEdge:
    return FaultEdge(t_ns=t_ns, code="PUSHROD_OUT_OF_ADJUSTMENT", chamber_id=chamber,
                     raised=True, severity="amber", spn=520192, fmi=7,
                     description="push rod out of adjustment",
                     detail=f"stroke 50.8 mm on {chamber}, limit 44.5 mm " * 4)


def test_a_subscribe_flood_is_disconnected_with_1008_and_queues_at_most_one_hello():
    hub = StreamHub(port=0, chambers=("front_left",), ping_interval_s=None)
    hub.start()
    try:
        closed = None
        with connect(hub.url, max_queue=1, open_timeout=10) as ws:
            try:
                for _ in range(2000):
                    ws.send(subscribe_message(["fault"]))
                    queued = [c["queued"] for c in hub.stats()["per_client"]]
                    assert all(q <= 2 for q in queued), queued  # one hello pending at most
                ws.recv(timeout=10)
                for _ in range(1000):
                    ws.recv(timeout=10)
            except ConnectionClosed as exc:
                closed = exc
        assert closed is not None and closed.rcvd is not None
        assert closed.rcvd.code == 1008 and "too many messages" in closed.rcvd.reason
        stats = hub.stats()
        assert stats["refused_flood"] == 1
        assert stats["clients"] == 0
    finally:
        hub.stop()


def test_a_well_behaved_client_resubscribing_gets_its_new_kinds():
    hub = StreamHub(port=0, chambers=("front_left",), ping_interval_s=None)
    hub.start()
    try:
        with connect(hub.url, open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "hello"
            for kinds in (["sample"], ["application"], ["fault"]):
                ws.send(subscribe_message(kinds))
            hello = None
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                m = json.loads(ws.recv(timeout=10))
                if m["type"] == "hello":
                    hello = m
                    if m["kinds"] == ["fault"]:
                        break
            assert hello is not None and hello["kinds"] == ["fault"]
            hub.publish(edge(1_000_000_000))
            m = json.loads(ws.recv(timeout=10))
            assert m["type"] == "fault"
    finally:
        hub.stop()


FLOODER = textwrap.dedent("""
    import sys, time
    from websockets.sync.client import connect
    url, seconds, msg = sys.argv[1], float(sys.argv[2]), sys.argv[3]
    end = time.monotonic() + seconds
    sent = conns = 0
    while time.monotonic() < end:
        try:
            # max_queue=1: it reads nothing, so the server's sends back up
            with connect(url, max_queue=1, open_timeout=10, close_timeout=1) as ws:
                conns += 1
                while time.monotonic() < end:
                    ws.send(msg)
                    sent += 1
        except Exception:
            time.sleep(0.01)
    print(sent, conns)
""")


@pytest.mark.parametrize("rate_limited, seconds", [(False, FLOOD_S), (True, 5.0)],
                         ids=["no-rate-limit-20s", "defaults-5s"])
def test_hub_memory_stays_bounded_under_a_20_s_subscribe_flood(rate_limited, seconds):
    """Without the rate limit (the worst case: the flood goes on for 20 s on one connection)
    and with the defaults (the flooder is disconnected and reconnects, again and again)."""
    kwargs = {} if rate_limited else {"client_message_burst": 10 ** 9}
    # many active faults make each hello large (~10 KiB), as the measurement had
    chambers = tuple(f"chamber_{i:02d}" for i in range(40))
    tracemalloc.start()
    hub = StreamHub(port=0, chambers=chambers, ping_interval_s=None, **kwargs)
    hub.start()
    try:
        for i, c in enumerate(chambers):
            hub.publish(edge(1_000_000_000 + i, c))
        time.sleep(0.5)
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        proc = subprocess.Popen([sys.executable, "-c", FLOODER, hub.url, str(seconds),
                                 subscribe_message(["fault", "application"])],
                                stdout=subprocess.PIPE, text=True)
        out, _ = proc.communicate(timeout=seconds + 120)
        sent, conns = (int(x) for x in out.split())
        now, peak = tracemalloc.get_traced_memory()
        stats = hub.stats()
    finally:
        hub.stop()
        tracemalloc.stop()
    growth_mib = (peak - base) / 2 ** 20
    print(f"subscribe flood {seconds:g} s ({'defaults' if rate_limited else 'no rate limit'}):"
          f" {sent} messages on {conns} connection(s); hub memory +{growth_mib:.2f} MiB at "
          f"peak (traced, {base / 2 ** 20:.1f} MiB before), hellos coalesced "
          f"{stats['hellos_coalesced']}, flood disconnects {stats['refused_flood']}")
    assert sent > 1000  # it was a flood
    assert growth_mib < 32.0  # was +339 MiB RSS in 20 s before the bounds
    if rate_limited:
        assert stats["refused_flood"] >= 1
    else:
        assert stats["hellos_coalesced"] > 500
