#!/usr/bin/env python3
"""Benchmark: the live daemon on python-can's virtual bus at a saturated 500 kbit/s frame rate.

Run ``.venv/bin/python benchmarks/bench_live.py`` (``--sweep`` adds a sweep of rates, ``--json
FILE`` saves every figure, ``--help`` lists the options). The script exits 0 whether or not a
target is met: it is a benchmark, not a test (``tests/test_bench_pipeline_smoke.py`` checks that
it works, without timing asserts).

Targets (issue): at a saturated 500 kbit/s bus, no frame dropped, and the 99th percentile of the
frame-to-residual latency <= 5 ms. Issue 10: the same for a whole vehicle's contract at its own
rate, ``--vehicle configs/vehicle_tractor_trailer.toml`` (10 chambers on the packed contract,
100 Hz: 401 frames/s), with the diagnostics fitting every wheel at every application (one full
application every ``--period-s``, 3 s by default). ``--no-diagnostics`` leaves the
diagnostics thread out, to see what it costs.

Measured here (2 cores, pinned to one, 30 s): the tractor-trailer, 0 dropped, p99 3.1-3.3 ms
(max 6.9-7.7 ms) at 64-71 % of the core. Before the daemon's diagnostics thread ran niced
(``daemon.DIAG_THREAD_NICE``), the same run had p99 111-144 ms: the kernel shared the core
half and half between the pipeline thread and the fits (which release the GIL in compiled
code), so frames queued behind every release's fits; without the diagnostics p99 was 3.4 ms.

The setup
---------
* The daemon (:class:`airbrake_diag.daemon.Daemon`, its four threads, the real
  :class:`~airbrake_diag.io.mcap_log.McapLog` writing to a temporary file) on python-can's
  in-process ``virtual`` bus, with the interpreter's switch interval the ``run`` command sets
  (``airbrake_diag.cli.run.SWITCH_INTERVAL_S``, ``--switch-interval``).
* A sender thread **in the same process** sends the frames, paced to ``--rate`` frames/s
  (every ``SEND_TICK_S`` it sends the frames due by then, so they go out in bursts of a few).
  It shares the interpreter, and so the GIL, with the daemon's threads, and python-can's
  virtual bus deep-copies every message in ``send``: a pessimistic setup. On a vehicle the
  frames come from the kernel and no Python thread of ours spends time sending them.
* The default rate is a saturated 500 kbit/s bus: a CAN 2.0B frame with a 29-bit identifier
  and 8 data bytes is 131 bits without stuff bits (SOF 1, arbitration 32, control 6, data 64,
  CRC 16, ACK 2, EOF 7, interframe space 3), 500,000 / 131 = 3,817 frames/s; stuff bits only
  lower it. ``--sweep`` runs ``--sweep-rates`` too (default 1000, 3800, 6000, 10000 frames/s).
* The frames are the simulator's (``periodic_70``: treadle, supply and chamber frames of the
  bench vehicle's one chamber), a 6 s stretch of it repeated as often as needed, each copy
  shifted by its length (a multiple of 251 ms, so the J1939 counters run on without a jump,
  cut in a rest phase). The sender keeps their timestamps (``preserve_timestamps``), so the
  pipeline sees the 1 kHz frame clock of a real log and does the same model work per frame at
  every send rate; above 3,000 frames/s the log's time simply runs faster than the wall clock.
  All the frames are the pipeline's own (none is foreign traffic it could skip): pessimistic
  again.

What is measured
----------------
* frames sent, received, processed, dropped (the daemon's frame queue, the only place it
  drops; target zero) and written, and the frames found in the finished MCAP log;
* latency: the daemon's own measurement (``DaemonStats.latency``): from the monotonic time at
  which the receive thread's ``recv`` returned the frame to the return of ``Pipeline.step`` on
  it, i.e. until the frame's records (the residual of a chamber frame) exist. Its window is
  widened here to hold every frame of a run. p50, p95, p99 and max.
* the time a frame waited on the bus before that (from the sender's ``send`` call to the
  return of the daemon's ``recv``; not part of the daemon's figure; in production the kernel's
  socket queue): the daemon's bus is wrapped to note it (``--no-bus-delay`` to leave the bus
  unwrapped; the wrapper costs well under a microsecond per frame, on the receive thread);
* the process CPU time (every thread: the daemon's and the sender) over the wall time from the
  first send to the last frame processed: the share of one core the whole process needed.

The process is pinned to one core (the idlest at start, unless ``--cpu`` or ``--no-pin``), so
the daemon and the sender share it. JIT: the model's kernels are loaded (or compiled) by
:func:`airbrake_diag.daemon.warm_up` before anything is measured. The load average is printed
at the start and the end of every run: the machine may be running other jobs.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import os
import platform
import sys
import tempfile
import threading
import time
import uuid
from array import array
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can

from airbrake_diag import __version__
from airbrake_diag.cli.run import SWITCH_INTERVAL_S
from airbrake_diag.daemon import LATENCY_WINDOW_FRAMES, Daemon, LatencyWindow, open_bus, warm_up
from airbrake_diag.io import mcap_log
from airbrake_diag.io.mcap_log import McapLog
from airbrake_diag.records import RawFrame
from airbrake_diag.sdnotify import SystemdNotifier
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import periodic
from airbrake_diag.vehicle import VehicleConfig, load_vehicle

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchcore import (  # noqa: E402 - the benchmarks folder is not a package
    _verdict,
    bench_main,
    loadavg,
    pin_to_one_core,
    restore_affinity,
)

#: Bits of a CAN 2.0B data frame with a 29-bit identifier and 8 data bytes, no stuff bits.
EXT_FRAME_BITS = 131
BITRATE = 500_000
#: A saturated 500 kbit/s bus [frames/s] (3,817).
SATURATED_RATE = BITRATE / EXT_FRAME_BITS
DEFAULT_RATE = 3800.0
DEFAULT_SECONDS = 10.0
DEFAULT_SWEEP_RATES = (1000.0, 3800.0, 6000.0, 10000.0)
#: Targets.
TARGET_DROPPED = 0
TARGET_P99_MS = 5.0
#: The sender wakes this often [s] and sends the frames due by then.
SEND_TICK_S = 0.0005
#: J1939 message counters of the bench DBC count modulo this.
COUNTER_MODULO = 251
RATE_HZ = 1000.0
SUPPLY_PSIG = 70.0
#: --vehicle: one full application every this many seconds (a heavy stop-and-go duty: the
#: committed snap_cycles_100 logs have one every 3.7 s).
VEHICLE_PERIOD_S = 3.0
#: The longest a run waits for the daemon to open the bus, and to process the last frame [s].
OPEN_TIMEOUT_S = 10.0
DRAIN_TIMEOUT_S = 60.0


# --------------------------------------------------------------------------------- utilities


def percentile_us(values_ns: Sequence[int], q: float) -> float | None:
    """The ``q``-th percentile [us] by the rule of ``LatencyWindow.percentile_us`` (the value
    at rank ceil(q/100 n)); None without values."""
    n = len(values_ns)
    if n == 0:
        return None
    ordered = sorted(values_ns)
    return ordered[min(n - 1, max(0, math.ceil(q / 100.0 * n) - 1))] * 1e-3


# ---------------------------------------------------------------------------------- the frames
def base_frames(vehicle: VehicleConfig, cycles: int = 6) -> tuple[list[RawFrame], int]:
    """The simulator's ``periodic_70`` frames with ``cycles`` applications, cut at a whole
    number of counter periods (251 input samples) after the last release; (frames, the length
    of the stretch [ns])."""
    cycles = max(1, int(cycles))
    inputs = periodic(vehicle.model, SUPPLY_PSIG, RATE_HZ, cycles=cycles)
    # the last cycle's release ends at (cycles - 0.3) s: cut >= 0.1 s later, in the rest
    samples = math.ceil((cycles - 0.2) * RATE_HZ / COUNTER_MODULO) * COUNTER_MODULO
    if samples >= len(inputs):
        raise ValueError(f"{cycles} cycle(s) are too short to cut at {samples} samples")
    frames = simulate_frames(vehicle, inputs).frames
    t0 = frames[0].t_ns
    period_ns = int(round(samples * 1e9 / RATE_HZ))
    return [f for f in frames if f.t_ns - t0 < period_ns], period_ns


def tile_frames(base: list[RawFrame], period_ns: int, n: int) -> list[RawFrame]:
    """The first ``n`` frames of ``base`` repeated, copy k shifted by k ``period_ns``."""
    out: list[RawFrame] = []
    k = 0
    while len(out) < n:
        shift = k * period_ns
        out.extend(RawFrame(f.t_ns + shift, f.arbitration_id, f.data, f.is_extended)
                   for f in base[:n - len(out)])
        k += 1
    return out


class VehicleFrameSource:
    """A whole vehicle's frames (its own contract, e.g. the tractor-trailer's packed 100 Hz
    frames) for runs of any length: the vehicle simulator's full applications from
    :data:`SUPPLY_PSIG` every ``period_s`` [s], simulated as long as the run (no tiling: the
    relays' reservoirs and the counters run on as on a truck), with the sensor noise of
    ``bench_vehicle.py``. Every application is fitted on every wheel by the diagnostics, so
    the period sets their load."""

    def __init__(self, vehicle: VehicleConfig, period_s: float) -> None:
        self.vehicle = vehicle
        self.period_s = float(period_s)
        self._frames: list[RawFrame] = []
        self._cycles = 0
        self.simulate_s = 0.0

    def frames(self, n: int) -> list[RawFrame]:
        from airbrake_diag.sim.sensors import SensorSpec
        from airbrake_diag.sim.vehicle_sim import simulate_vehicle

        while len(self._frames) < n:
            # one application first (enough for rate()), then as many as the run needs
            cycles = (1 if not self._frames else
                      max(self._cycles + 1, math.ceil(n * self._cycles / len(self._frames)) + 1))
            t0 = time.perf_counter()
            inputs = periodic(self.vehicle.model, SUPPLY_PSIG, RATE_HZ,
                              period_s=self.period_s, cycles=cycles)
            self._frames = simulate_vehicle(self.vehicle, inputs, seed=7,
                                            sensor=SensorSpec(noise_std=0.5, quantum=0.1)
                                            ).bus.frames
            self._cycles = cycles
            self.simulate_s += time.perf_counter() - t0
        return self._frames[:n]

    def rate(self) -> float:
        """The contract's frame rate [frames/s], from one simulated application."""
        self.frames(2)
        f = self._frames
        return (len(f) - 1) / ((f[-1].t_ns - f[0].t_ns) * 1e-9)


class FrameSource:
    """Frames for runs of any length, from one simulated stretch (made on first use)."""

    def __init__(self, vehicle: VehicleConfig) -> None:
        self.vehicle = vehicle
        self._base: tuple[list[RawFrame], int] | None = None
        self.simulate_s = 0.0

    def frames(self, n: int) -> list[RawFrame]:
        if self._base is None or (len(self._base[0]) < n and self._cycles < 6):
            self._cycles = 6 if n > 3000 else 1  # a short run needs only a short stretch
            t0 = time.perf_counter()
            self._base = base_frames(self.vehicle, self._cycles)
            self.simulate_s += time.perf_counter() - t0
        return tile_frames(*self._base, n)


def to_messages(frames: list[RawFrame]) -> list[can.Message]:
    return [can.Message(timestamp=f.t_ns * 1e-9, arbitration_id=f.arbitration_id, data=f.data,
                        is_extended_id=f.is_extended) for f in frames]


# ---------------------------------------------------------------------------------- the run
class _StampedBus:
    """The daemon's bus, noting for every frame received how long it waited on the bus: from
    the sender's ``send`` call (``send_ns``, by index: one sender, a FIFO bus) to the return of
    ``recv``."""

    def __init__(self, bus: Any, send_ns: array, waits_ns: array) -> None:
        self._bus = bus
        self._send_ns = send_ns
        self._waits = waits_ns
        self._k = 0

    def recv(self, timeout: float | None = None) -> Any:
        msg = self._bus.recv(timeout)
        if msg is not None:
            k = self._k
            if k < len(self._send_ns):
                self._waits.append(time.monotonic_ns() - self._send_ns[k])
            self._k = k + 1
        return msg

    def shutdown(self) -> None:
        self._bus.shutdown()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


class Sender(threading.Thread):
    """Sends ``messages`` to ``bus`` at ``rate`` frames/s: every :data:`SEND_TICK_S` the
    frames due by then. Notes the monotonic time [ns] of each ``send`` call in ``send_ns``."""

    def __init__(self, bus: Any, messages: list[can.Message], rate: float,
                 send_ns: array) -> None:
        super().__init__(name="bench-sender", daemon=True)
        self.bus = bus
        self.messages = messages
        self.rate = float(rate)
        self.send_ns = send_ns
        self.sent = 0
        self.max_burst = 0
        self.elapsed_s = 0.0
        self.error: BaseException | None = None

    def run(self) -> None:
        send = self.bus.send
        msgs = self.messages
        n = len(msgs)
        stamps = self.send_ns
        rate = self.rate
        perf = time.perf_counter
        mono = time.monotonic_ns
        sleep = time.sleep
        i = 0
        max_burst = 0
        t0 = perf()
        try:
            while i < n:
                due = min(n, int((perf() - t0) * rate) + 1)
                if due - i > max_burst:
                    max_burst = due - i
                while i < due:
                    stamps[i] = mono()
                    send(msgs[i])
                    i += 1
                if i < n:
                    sleep(SEND_TICK_S)
        except BaseException as exc:  # noqa: BLE001 - reported by the run
            self.error = exc
        finally:
            self.elapsed_s = perf() - t0
            self.sent = i
            self.max_burst = max_burst


def run_live(vehicle: VehicleConfig, rate: float, seconds: float, *,
             source: FrameSource | None = None, switch_interval_s: float = SWITCH_INTERVAL_S,
             queue_frames: int | None = None, bus_delay: bool = True,
             directory: str | Path | None = None, diagnostics: bool = True) -> dict[str, Any]:
    """One run: the daemon fed ``rate`` frames/s for ``seconds`` s; every figure of it."""
    source = source or FrameSource(vehicle)
    n = max(1, int(round(rate * seconds)))
    messages = to_messages(source.frames(n))
    channel = f"bench-live-{uuid.uuid4().hex[:8]}"
    v = dataclasses.replace(vehicle, bus=dataclasses.replace(vehicle.bus, interface="virtual",
                                                             channel=channel))
    send_ns = array("q", bytes(8 * n))
    waits_ns = array("q")
    result: dict[str, Any] = {"rate_offered": float(rate), "seconds": float(seconds),
                              "frames": n, "switch_interval_s": switch_interval_s}
    with tempfile.TemporaryDirectory(prefix="bench-live-", dir=directory) as tmp:
        path = Path(tmp) / "live.mcap"

        def open_log() -> McapLog:
            return McapLog.open(path, v, None, {"source": "bench_live", "channel": channel})

        def factory(cfg: Any) -> Any:
            bus = open_bus(cfg)
            return _StampedBus(bus, send_ns, waits_ns) if bus_delay else bus

        daemon = Daemon(v, open_log, bus_factory=factory, events=None,
                        notifier=SystemdNotifier(address=""), queue_frames=queue_frames,
                        diagnostics=diagnostics)
        latency = LatencyWindow(max(n, LATENCY_WINDOW_FRAMES))
        daemon.stats.latency = latency  # every frame of the run, not only the last 65,536
        stats = daemon.stats
        tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True,
                     receive_own_messages=False)
        sender = Sender(tx, messages, rate, send_ns)
        switch = sys.getswitchinterval()
        sys.setswitchinterval(switch_interval_s)
        drained = False
        try:
            daemon.start()
            deadline = time.monotonic() + OPEN_TIMEOUT_S
            while not daemon.bus_open and time.monotonic() < deadline:
                time.sleep(0.005)
            if not daemon.bus_open:
                raise RuntimeError(f"the daemon did not open {channel} within "
                                   f"{OPEN_TIMEOUT_S:g} s ({daemon.failure})")
            gc.collect()
            result["loadavg_at_start"] = loadavg()
            c0, w0 = time.process_time(), time.perf_counter()
            sender.start()
            sender.join()
            deadline = time.monotonic() + DRAIN_TIMEOUT_S
            while time.monotonic() < deadline and daemon.failure is None:
                if stats.frames_processed + stats.frames_dropped >= sender.sent:
                    drained = True
                    break
                time.sleep(0.002)
            c1, w1 = time.process_time(), time.perf_counter()
            result["loadavg_at_end"] = loadavg()
        finally:
            daemon.request_stop("benchmark run over")
            finished = daemon.join(DRAIN_TIMEOUT_S)
            sys.setswitchinterval(switch)
            tx.shutdown()
        summary = daemon.summary()
        in_log = mcap_log.frame_count(path) if finished and daemon.failure is None else None
        log_bytes = path.stat().st_size if path.exists() else 0
    if sender.error is not None:
        raise RuntimeError(f"the sender failed: {sender.error!r}")
    wall = w1 - w0
    cpu = c1 - c0
    result.update({
        "sent": sender.sent, "send_s": sender.elapsed_s,
        "rate_achieved": sender.sent / sender.elapsed_s if sender.elapsed_s > 0 else math.inf,
        "sender_max_burst": sender.max_burst,
        "received": summary["frames_received"], "processed": summary["frames_processed"],
        "dropped": summary["frames_dropped"], "written": summary["frames_written"],
        "records_written": summary["records_written"], "frames_in_log": in_log,
        "log_bytes": log_bytes, "drained": drained, "finished": finished,
        "failure": daemon.failure, "pipeline_errors": summary["pipeline_errors"],
        "lost_counted_by_pipeline": summary["pipeline_counters"].get("lost", 0),
        "latency_frames": latency.count,
        **{f"latency_p{q}_us": latency.percentile_us(q) for q in (50, 95, 99)},
        "latency_max_us": latency.max_ns * 1e-3 if latency.count else None,
        "bus_delay_frames": len(waits_ns) if bus_delay else None,
        **{f"bus_delay_p{q}_us": percentile_us(waits_ns, q) if bus_delay else None
           for q in (50, 95, 99)},
        "bus_delay_max_us": (max(waits_ns) * 1e-3 if waits_ns else None) if bus_delay else None,
        "cpu_s": cpu, "wall_s": wall, "cpu_share": cpu / wall if wall > 0 else None,
        "cpu_us_per_frame": 1e6 * cpu / max(1, sender.sent),
        "residual_rms_kpa": summary["residual_rms_kpa"],
    })
    p99 = result["latency_p99_us"]
    result["pass_dropped"] = result["dropped"] <= TARGET_DROPPED and drained
    result["pass_p99"] = p99 is not None and p99 <= TARGET_P99_MS * 1e3
    return result


# ---------------------------------------------------------------------------------- printing
def _ms(us: float | None) -> str:
    return "-" if us is None else f"{us * 1e-3:.2f}"


def print_run(r: dict[str, Any], out: Callable[[str], None]) -> None:
    out(f"\nThe daemon fed {r['rate_offered']:.0f} frames/s for {r['seconds']:g} s "
        f"({r['frames']} frames), switch interval {r['switch_interval_s'] * 1e3:g} ms")
    out(f"  sender: {r['sent']} frames in {r['send_s']:.2f} s = {r['rate_achieved']:.0f} "
        f"frames/s achieved (largest burst {r['sender_max_burst']} frames)")
    log = "-" if r["frames_in_log"] is None else str(r["frames_in_log"])
    out(f"  daemon: received {r['received']}, processed {r['processed']}, dropped "
        f"{r['dropped']}, written {r['written']} (+ {r['records_written']} records); frames in "
        f"the finished MCAP log: {log} ({r['log_bytes'] / 1e6:.2f} MB)"
        + ("" if r["drained"] else "; NOT DRAINED within the timeout")
        + (f"; FAILURE: {r['failure']}" if r["failure"] else ""))
    out(f"  latency, recv -> Pipeline.step done (the daemon's measurement, {r['latency_frames']} "
        f"frames): p50 {_ms(r['latency_p50_us'])} ms, p95 {_ms(r['latency_p95_us'])} ms, p99 "
        f"{_ms(r['latency_p99_us'])} ms, max {_ms(r['latency_max_us'])} ms")
    if r["bus_delay_frames"] is not None:
        out(f"  before that, waiting on the bus (send() -> recv returns; not in the daemon's "
            f"figure): p50 {_ms(r['bus_delay_p50_us'])} ms, p95 {_ms(r['bus_delay_p95_us'])} ms, "
            f"p99 {_ms(r['bus_delay_p99_us'])} ms, max {_ms(r['bus_delay_max_us'])} ms")
    out(f"  CPU: {r['cpu_s']:.2f} s of process CPU (daemon threads + sender) in {r['wall_s']:.2f}"
        f" s wall = {100 * (r['cpu_share'] or 0):.0f}% of one core, {r['cpu_us_per_frame']:.1f} "
        f"us per frame")
    la0, la1 = r.get("loadavg_at_start"), r.get("loadavg_at_end")
    if la0 and la1:
        out(f"  load average (1 min) {la0[0]:.2f} at the start, {la1[0]:.2f} at the end")


def print_sweep(rows: list[dict[str, Any]], out: Callable[[str], None]) -> None:
    out(f"\nSweep ({rows[0]['seconds']:g} s per rate; latency = the daemon's recv -> step "
        f"done; bus = send() -> recv)")
    out(f"  {'offered/s':>9s} {'achieved/s':>10s} {'frames':>7s} {'dropped':>7s} "
        f"{'p50 ms':>7s} {'p95 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'bus p99':>7s} "
        f"{'bus max':>7s} {'CPU':>5s} {'load':>5s}  drops  p99")
    for r in rows:
        la = r.get("loadavg_at_end")
        out(f"  {r['rate_offered']:9.0f} {r['rate_achieved']:10.0f} {r['sent']:7d} "
            f"{r['dropped']:7d} {_ms(r['latency_p50_us']):>7s} {_ms(r['latency_p95_us']):>7s} "
            f"{_ms(r['latency_p99_us']):>7s} {_ms(r['latency_max_us']):>7s} "
            f"{_ms(r['bus_delay_p99_us']):>7s} {_ms(r['bus_delay_max_us']):>7s} "
            f"{100 * (r['cpu_share'] or 0):4.0f}% {la[0] if la else float('nan'):5.2f}  "
            f"{_verdict(r['pass_dropped']):5s}  {_verdict(r['pass_p99'])}")


# ---------------------------------------------------------------------------------- main
def _rates(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="bench_live.py", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The daemon on python-can's virtual bus at a saturated 500 kbit/s frame "
                    "rate: drops and frame-to-residual latency percentiles.")
    ap.add_argument("--rate", type=float, default=None,
                    help=f"frames per second sent (default {DEFAULT_RATE:g}: a saturated "
                         f"500 kbit/s bus carries {SATURATED_RATE:.0f} extended 8-byte frames/s)")
    ap.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                    help="how long the sender sends [s]")
    ap.add_argument("--sweep", action="store_true", help="also run every rate of --sweep-rates")
    ap.add_argument("--sweep-rates", type=_rates, default=list(DEFAULT_SWEEP_RATES),
                    help="rates of the sweep, frames/s, comma-separated")
    ap.add_argument("--sweep-seconds", type=float, default=None,
                    help="how long each rate of the sweep is sent [s] (default --seconds)")
    ap.add_argument("--switch-interval", type=float, default=SWITCH_INTERVAL_S,
                    help=f"sys.setswitchinterval during a run [s] (default {SWITCH_INTERVAL_S:g},"
                         f" as `airbrake-diag run`)")
    ap.add_argument("--vehicle", type=Path, default=None,
                    help="a whole-vehicle config (e.g. configs/vehicle_tractor_trailer.toml): "
                         "its own contract's frames at its own rate (--rate ignored unless "
                         "given), full applications every --period-s")
    ap.add_argument("--period-s", type=float, default=VEHICLE_PERIOD_S,
                    help=f"with --vehicle: one full application every this many seconds "
                         f"(default {VEHICLE_PERIOD_S:g})")
    ap.add_argument("--no-diagnostics", action="store_true",
                    help="run the daemon without its diagnostics thread (the pipeline, the "
                         "residuals and the log only): what the diagnostics cost the latency")
    ap.add_argument("--queue-frames", type=int, default=None,
                    help="the daemon's frame queue (default from the vehicle config)")
    ap.add_argument("--no-bus-delay", action="store_true",
                    help="do not wrap the daemon's bus to measure the wait before recv")
    ap.add_argument("--cpu", type=int, default=None,
                    help="core to pin to (default: the idlest at start)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    ap.add_argument("--quick", action="store_true",
                    help="a tiny run for smoke tests (500 frames/s for 1 s; a sweep of 1 s per "
                         "rate)")
    ap.add_argument("--json", metavar="FILE", help="also write every figure to FILE")
    return ap


def run(args: argparse.Namespace, out: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the benchmark; prints as it goes and returns every figure."""
    if args.quick:
        args.seconds = args.sweep_seconds = 1.0
        if args.vehicle is None:
            args.rate = 500.0
    sweep_seconds = args.sweep_seconds if args.sweep_seconds is not None else args.seconds
    report: dict[str, Any] = {"options": vars(args).copy()}
    core, before = (None, None) if args.no_pin else pin_to_one_core(args.cpu)
    try:
        vehicle = load_vehicle(args.vehicle)
        whole = args.vehicle is not None
        source = VehicleFrameSource(vehicle, args.period_s) if whole else FrameSource(vehicle)
        if args.rate is None:
            args.rate = source.rate() if whole else DEFAULT_RATE
        load0 = loadavg()
        report["meta"] = {
            "python": platform.python_version(), "python_can": can.__version__,
            "airbrake_diag": __version__, "machine": platform.machine(),
            "cpus": os.cpu_count(), "pinned_core": core, "loadavg_at_start": load0,
            "vehicle": vehicle.name, "chambers": [c.id for c in vehicle.chambers],
            "saturated_rate": SATURATED_RATE, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        out("airbrake-diag live benchmark (daemon on python-can's virtual bus)")
        out(f"  python {platform.python_version()}, python-can {can.__version__}, airbrake-diag "
            f"{__version__}; {os.cpu_count()} CPUs, "
            + (f"pinned to core {core} (daemon and sender share it)" if core is not None
               else "not pinned")
            + (f"; load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} at start"
               if load0 else ""))
        out(f"  a saturated {BITRATE // 1000} kbit/s bus: {SATURATED_RATE:.0f} extended 8-byte "
            f"frames/s ({EXT_FRAME_BITS} bits each without stuff bits)")
        out("  the sender is a thread of this process: it shares the interpreter (the GIL) "
            "with the daemon, a pessimistic setup")
        out(f"  targets: {TARGET_DROPPED} frames dropped, p99 latency <= {TARGET_P99_MS:g} ms")
        t0 = time.perf_counter()
        warm_up(vehicle)
        report["jit_s"] = time.perf_counter() - t0
        opts = {"source": source, "switch_interval_s": args.switch_interval,
                "queue_frames": args.queue_frames, "bus_delay": not args.no_bus_delay,
                "diagnostics": not args.no_diagnostics}
        out(f"  warm-up (excluded): model kernels {report['jit_s']:.2f} s wall")

        main_run = run_live(vehicle, args.rate, args.seconds, **opts)
        report["run"] = main_run
        if whole:
            out(f"  frames: the vehicle simulator's {len(vehicle.chambers)} chambers on its "
                f"{vehicle.contract} contract at {args.rate:.0f} frames/s, a full application "
                f"from {SUPPLY_PSIG:g} psig every {args.period_s:g} s (simulated in "
                f"{source.simulate_s:.1f} s, excluded)")
        else:
            out(f"  frames: simulator periodic_{SUPPLY_PSIG:g} stretch, repeated "
                f"(simulated in {source.simulate_s:.1f} s, excluded)")
        print_run(main_run, out)

        if args.sweep:
            rows = []
            for rate in args.sweep_rates:
                if rate == args.rate and sweep_seconds == args.seconds:
                    rows.append(main_run)
                else:
                    rows.append(run_live(vehicle, rate, sweep_seconds, **opts))
            report["sweep"] = rows
            print_sweep(rows, out)

        out("\nVerdicts")
        r = main_run
        out(f"  drops at {r['rate_offered']:.0f} frames/s: {r['dropped']} of {r['sent']}"
            + ("" if r["drained"] else " (not drained)")
            + f"; target {TARGET_DROPPED}: {_verdict(r['pass_dropped'])}")
        out(f"  p99 latency at {r['rate_offered']:.0f} frames/s: {_ms(r['latency_p99_us'])} ms; "
            f"target <= {TARGET_P99_MS:g} ms: {_verdict(r['pass_p99'])}")
        report["verdicts"] = {"dropped": r["pass_dropped"], "p99": r["pass_p99"]}
        if args.sweep:
            ok = [row["rate_offered"] for row in report["sweep"]
                  if row["pass_dropped"] and row["pass_p99"]]
            out("  sweep: both targets met at " + (", ".join(f"{x:.0f}" for x in ok) or "none")
                + " frames/s")
            report["verdicts"]["sweep_pass_rates"] = ok
        load1 = loadavg()
        report["meta"]["loadavg_at_end"] = load1
        if load1:
            out(f"  load average {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} at the end")
    finally:
        restore_affinity(before)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(build_parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
