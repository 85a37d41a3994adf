#!/usr/bin/env python3
"""Benchmark: the alert stream's delivered message rate and its fault-edge latency.

Run ``.venv/bin/python benchmarks/bench_stream.py`` (``--clients``, ``--seconds``, ``--json
FILE``; ``--help``). It exits 0 whether or not a target is met: it is a benchmark, not a test
(``tests/test_stream_bench.py`` checks that it works, without timing asserts).

Targets (issue 5): samples at >= 20 Hz per chamber reach every client, and a fault edge
reaches a client soon after the pipeline publishes it (here: p99 <= 50 ms on loopback with
the daemon-like load of phase 2).

The setup
---------
A :class:`~airbrake_diag.stream.hub.StreamHub` on 127.0.0.1 (its own thread and asyncio
loop), ``--clients`` WebSocket clients (websockets' asyncio client, all in one more thread
with its own loop), and the publisher in the main thread, all **in one process**: the
publisher, the hub and the clients share the interpreter and its GIL, a pessimistic setup
(in production the clients are other processes or machines). Latency is measured with one
clock: the publisher writes ``time.perf_counter_ns()`` into the fault edge's ``detail`` just
before ``publish()``, the client reads the clock when the message has arrived and been
parsed. So it is publish() -> queue -> encode -> fan-out -> WebSocket frame -> loopback TCP
-> client parse.

Two phases in the same run:

1. **daemon-like load** (``--seconds``): 4 chambers of 1 kHz ``ChamberEstimate`` records
   published in wall time (every millisecond, the frames due by then), decimated by the hub
   to 25 Hz per chamber (100 samples/s), plus a fault edge every 10 ms (100/s, far more than
   a vehicle raises). Reported: samples per chamber per second at each client, fault-edge
   latency p50/p99/max, the cost of one ``publish()`` call (p50/p99, in the publisher).
2. **saturation** (``--seconds``): publish as fast as the hub takes (the publisher backs off
   while more than :data:`SATURATION_BACKLOG` records wait in the hub's ingress, so nothing
   is dropped), every record a new decimation slot, one in 100 a fault edge. Reported:
   messages delivered per second (each client and all together) and the fault-edge latency
   under that load, which is mostly the time to work through the backlog ahead of the edge.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from websockets.asyncio.client import connect

from airbrake_diag import __version__
from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.records import ChamberEstimate
from airbrake_diag.stream.hub import StreamHub

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchcore import _verdict, bench_main, loadavg  # noqa: E402 - benchmarks is no package

CHAMBERS = ("front_left", "front_right", "rear_left", "rear_right")
#: Target: p99 of publish() -> client arrival of a fault edge under the daemon-like load [ms].
TARGET_EDGE_P99_MS = 50.0
#: Target: decimated samples per chamber per second at every client [Hz].
TARGET_SAMPLE_HZ = 20.0
DEFAULT_SECONDS = 4.0
#: Saturation: the publisher backs off while this many records wait in the hub's ingress.
SATURATION_BACKLOG = 200
DEFAULT_CLIENTS = 4


class Clients:
    """``n`` WebSocket clients in one thread; they count messages and time fault edges."""

    def __init__(self, url: str, n: int) -> None:
        self.url, self.n = url, n
        self.counts = [0] * n
        self.samples = [{c: 0 for c in CHAMBERS} for _ in range(n)]
        self.latencies_ns: list[list[int]] = [[] for _ in range(n)]
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def start(self) -> None:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("clients did not connect")

    def reset(self) -> None:
        """Start counting afresh (between phases; the clients stay connected)."""
        self.counts = [0] * self.n
        self.samples = [{c: 0 for c in CHAMBERS} for _ in range(self.n)]
        self.latencies_ns = [[] for _ in range(self.n)]

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        conns = [await connect(self.url, proxy=None, compression=None, max_queue=None)
                 for _ in range(self.n)]
        for ws in conns:
            await ws.recv()  # hello
        tasks = [asyncio.create_task(self._read(i, ws)) for i, ws in enumerate(conns)]
        self._ready.set()
        await self._stop.wait()
        for t in tasks:
            t.cancel()
        for ws in conns:
            await ws.close()

    async def _read(self, i: int, ws: Any) -> None:
        clock = time.perf_counter_ns
        async for text in ws:
            msg = json.loads(text)
            kind = msg["type"]
            if kind == "fault":
                self.latencies_ns[i].append(clock() - int(msg["detail"]))
            elif kind == "sample":
                self.samples[i][msg["chamber_id"]] += 1
            self.counts[i] += 1


def _sample(t_ns: int, chamber_id: str) -> ChamberEstimate:
    return ChamberEstimate(t_ns, chamber_id, 500.0, 498.5, 1.5, 44.0, "apply", 2, 690.0, False)


def _edge(t_ns: int, raised: bool) -> FaultEdge:
    return FaultEdge(t_ns, "PUSHROD_OUT_OF_ADJUSTMENT", "front_left", raised, "red", 520208, 7,
                     "push rod out of adjustment", str(time.perf_counter_ns()))


def _pct(values_ns: list[int], q: float) -> float | None:
    if not values_ns:
        return None
    s = sorted(values_ns)
    return s[min(len(s) - 1, int(q / 100.0 * len(s)))] / 1e6


def _latency(clients: Clients) -> dict[str, Any]:
    flat = [x for per in clients.latencies_ns for x in per]
    return {"edges_received": len(flat), "p50_ms": _pct(flat, 50), "p99_ms": _pct(flat, 99),
            "max_ms": max(flat) / 1e6 if flat else None}


def _taken(hub: StreamHub) -> int:
    """Records the hub has taken so far (its counters run on across the phases)."""
    published = hub.stats()["published"]
    return published["sample"] + published["fault"]


def _drain(clients: Clients, expected: int, timeout_s: float = 10.0) -> None:
    """Wait until every client has the ``expected`` messages (or the timeout)."""
    deadline = time.monotonic() + timeout_s
    while min(clients.counts) < expected and time.monotonic() < deadline:
        time.sleep(0.01)


def daemon_like(hub: StreamHub, clients: Clients, seconds: float) -> dict[str, Any]:
    clients.reset()
    base = _taken(hub)
    publish_ns: list[int] = []
    clock = time.perf_counter_ns
    t0 = time.perf_counter()
    frame = 0          # 1 kHz frame index = frame time [ms]
    edges = 0
    while True:
        now = time.perf_counter() - t0
        if now >= seconds:
            break
        due = int(now * 1000.0)
        while frame <= due:
            t_ns = frame * 1_000_000
            for c in CHAMBERS:
                a = clock()
                hub.publish(_sample(t_ns, c))
                publish_ns.append(clock() - a)
            if frame % 10 == 0:
                a = clock()
                hub.publish(_edge(t_ns, edges % 2 == 0))
                publish_ns.append(clock() - a)
                edges += 1
            frame += 1
        time.sleep(0.001)
    wall = time.perf_counter() - t0
    _drain(clients, _taken(hub) - base)
    frame_s = frame / 1000.0
    per_chamber_hz = [{c: n / frame_s for c, n in per.items()} for per in clients.samples]
    return {"seconds_wall": wall, "frame_time_s": frame_s, "records_offered": frame * 4 + edges,
            "edges_published": edges, "samples_per_chamber_hz_min": min(
                min(per.values()) for per in per_chamber_hz),
            "publish_call_us_p50": statistics.median(publish_ns) / 1e3,
            "publish_call_us_p99": sorted(publish_ns)[int(0.99 * len(publish_ns))] / 1e3,
            "latency": _latency(clients)}


def saturation(hub: StreamHub, clients: Clients, seconds: float) -> dict[str, Any]:
    clients.reset()
    base = _taken(hub)
    t0 = time.perf_counter()
    i = 0
    backoffs = 0
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            t_ns = 10**12 + i * 40_000_000  # each sample in a new 40 ms slot: none decimated
            if i % 100 == 0:
                hub.publish(_edge(t_ns, (i // 100) % 2 == 0))
            else:
                hub.publish(_sample(t_ns, CHAMBERS[i % 4]))
            i += 1
        while hub.stats()["ingress_queued"] > SATURATION_BACKLOG:
            backoffs += 1
            time.sleep(0.0005)
    published = _taken(hub) - base
    _drain(clients, published)
    wall = time.perf_counter() - t0
    per_client = [n / wall for n in clients.counts]
    return {"seconds_wall": wall, "published": published, "backoffs": backoffs,
            "delivered_per_client": list(clients.counts),
            "delivered_per_s_per_client_min": min(per_client),
            "delivered_per_s_total": sum(clients.counts) / wall,
            "latency": _latency(clients)}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=DEFAULT_CLIENTS,
                    help=f"WebSocket clients (default {DEFAULT_CLIENTS})")
    ap.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                    help=f"length of each phase [s] (default {DEFAULT_SECONDS:g})")
    ap.add_argument("--json", metavar="FILE", help="also write every figure to FILE")
    return ap


def run(args: argparse.Namespace, out=print) -> dict[str, Any]:
    load0 = loadavg()
    out(f"bench_stream: airbrake-diag {__version__}, {args.clients} clients, "
        f"{args.seconds:g} s per phase; load average "
        + (" ".join(f"{x:.2f}" for x in load0) if load0 else "?"))
    hub = StreamHub(port=0, chambers=CHAMBERS, client_queue=8192, ingress_capacity=65536,
                    ping_interval_s=None)
    hub.start()
    clients = Clients(hub.url, args.clients)
    clients.start()
    try:
        live = daemon_like(hub, clients, args.seconds)
        sat = saturation(hub, clients, args.seconds)
        stats = hub.stats()
    finally:
        clients.stop()
        hub.stop()
    lat, slat = live["latency"], sat["latency"]

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f} ms"

    out("\n1. daemon-like load: 4 chambers x 1 kHz frames decimated to 25 Hz, a fault edge "
        "every 10 ms")
    out(f"  samples per chamber per second at the slowest client: "
        f"{live['samples_per_chamber_hz_min']:.1f} Hz")
    out(f"  publish() call: p50 {live['publish_call_us_p50']:.2f} us, "
        f"p99 {live['publish_call_us_p99']:.2f} us")
    out(f"  fault edge publish() -> client: p50 {ms(lat['p50_ms'])}, p99 {ms(lat['p99_ms'])}, "
        f"max {ms(lat['max_ms'])} ({lat['edges_received']} arrivals)")
    out("\n2. saturation: as fast as the hub takes it")
    out(f"  delivered: {sat['delivered_per_s_total']:.0f} messages/s over all "
        f"{args.clients} clients ({sat['delivered_per_s_per_client_min']:.0f}/s the slowest "
        f"client; {sat['published']} published in {sat['seconds_wall']:.1f} s)")
    out(f"  fault edge publish() -> client under saturation: p50 {ms(slat['p50_ms'])}, "
        f"p99 {ms(slat['p99_ms'])}, max {ms(slat['max_ms'])}")
    out(f"  hub counters: ingress drops {stats['ingress_drops']}, client drops "
        f"{stats['client_drops']}, encode errors {stats['encode_errors']}")

    ok_rate = live["samples_per_chamber_hz_min"] >= TARGET_SAMPLE_HZ
    ok_lat = lat["p99_ms"] is not None and lat["p99_ms"] <= TARGET_EDGE_P99_MS
    out("\nVerdicts")
    out(f"  samples >= {TARGET_SAMPLE_HZ:g} Hz per chamber at every client: {_verdict(ok_rate)}")
    out(f"  fault edge p99 <= {TARGET_EDGE_P99_MS:g} ms (daemon-like load): {_verdict(ok_lat)}")
    load1 = loadavg()
    if load1:
        out(f"  load average {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} at the end")
    return {"meta": {"version": __version__, "clients": args.clients, "seconds": args.seconds,
                     "loadavg_at_start": load0, "loadavg_at_end": load1},
            "daemon_like": live, "saturation": sat,
            "hub": {k: v for k, v in stats.items() if k != "per_client"},
            "verdicts": {"sample_rate": ok_rate, "edge_latency": ok_lat}}


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(build_parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
