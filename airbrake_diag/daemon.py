"""The live daemon: CAN frames in, the lockstep pipeline, every frame and record into a log.

The thin shell around :class:`~airbrake_diag.pipeline.Pipeline`: threads, the bus, the log
file and systemd live here; the pipeline stays pure (time arrives with the frames, and with
:meth:`Pipeline.tick` on a quiet bus).

Threads, each owning one thing::

    bus --recv()--> [receive]  --(rx time, RawFrame)-->  frame queue  (bounded: full -> drop)
                    supervisor: open, recv, on trouble close + back off + reopen
    frame queue --> [pipeline] step() each frame, tick() on a quiet bus
                               --(frames + records, batches)--> writer queue (bounded: blocks)
               diagnostics (EKF, applications, faults) on the same records, in the same thread
    writer queue -> [writer]   owns the log (McapLog): writes everything, flush() every 1 s
    DM1 queue ---> [dm1]       (only with [diagnostics] dm1_broadcast) sends DM1, BAM paced;
    BSA queue --->             and BSA (PGN 64881, only with bsa_broadcast: run --bsa);
                               the J1939-81 node: address claim, Requests (their frames come
                               straight from the receive thread)
                    [monitor]  receive-path health -> sd_notify READY / WATCHDOG / STATUS;
                               queue-overflow warnings
    main thread:   signals -> Daemon.request_stop(); waits; prints the summary (CLI)

Inside the daemon the frame queue is the only place a frame can be lost: when the pipeline
falls behind, the receive thread drops the newest frame and counts it (it never blocks on the
queue, so the kernel socket does not back up behind a slow model). The writer queue blocks
instead, so a slow disk backs up into the frame queue, where drops are counted, and everything
the pipeline saw is in the log. Before the daemon, the kernel drops frames when the socket's
receive buffer is full (not counted here; the pipeline's ``lost`` counter sees the J1939
counter jump): the daemon asks for a larger buffer (:data:`SOCKET_RCVBUF_BYTES`).

What the daemon survives, and how (it never dies on bus trouble):

* ``can.CanError`` / ``OSError`` from ``recv`` (interface went away: ENODEV, ENETDOWN, a
  closed bus) and failures to open (missing interface: Errno 19): the receive thread closes
  the bus and reopens it with exponential backoff from ``reconnect_initial_s`` up to
  ``reconnect_max_s``; each is a :class:`HealthEvent` (``bus_error``, ``bus_open_failed``,
  ``reconnect``) in the log and on stderr;
* a downed SocketCAN interface makes ``recv`` fail once (ENETDOWN) and then return None like
  a quiet bus, so on a quiet bus the link state is also read from sysfs once a second; a link
  that is down counts as a bus error, and a reopen is refused (``bus_open_failed``) until the
  link is up again (checked on vcan in a VM: down/up and delete/re-add both reconnect);
* an exception from ``Pipeline.step`` on one frame (a bug, or input nobody foresaw): counted,
  reported at a bounded rate (``pipeline_error``); the raw frame is still logged;
* a full frame queue: counted, warned about once a second (``queue_overflow``);
* a frame out of bounds (:mod:`airbrake_diag.bounds`: a NaN, negative or absurd receive
  time, more than 8 data bytes, CAN FD): counted (``frames_rejected``), reported at a bounded
  rate (``frame_rejected``), neither processed nor logged; not a bus error;
* a receive path that makes no progress: a ``recv`` that has not returned for
  :data:`RECV_STALL_S`, a pipeline or writer that has not come round its loop: the watchdog
  pings stop and STATUS says which (:meth:`Daemon.receive_problem`); at a stop, a receive
  thread stuck in ``recv`` is abandoned after :data:`RX_ABANDON_S` so that the log is still
  closed valid.

A failure to write the log is not survived: the daemon stops (:attr:`Daemon.failure`) and the
CLI exits non-zero, so that systemd restarts it into a new file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import queue
import sys
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TextIO

from airbrake_diag import __version__
from airbrake_diag.bounds import CAN_MAX_DLEN, T_MAX_S
from airbrake_diag.canbus import bsa
from airbrake_diag.canbus.dm1 import dm1_frames
from airbrake_diag.canbus.j1939_node import J1939Node, is_node_frame, load_node_config
from airbrake_diag.diagnostics.dm1_broadcast import (
    BAM_PACKET_SPACING_S,
    Dm1Broadcaster,
    Dm1Message,
)
from airbrake_diag.diagnostics.dragging import DragDetector
from airbrake_diag.diagnostics.engine import Diagnostics
from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.errors import ConfigError
from airbrake_diag.pipeline import BACKWARD_JUMP_S, Pipeline
from airbrake_diag.records import ChamberEstimate, HealthEvent, RawFrame
from airbrake_diag.sdnotify import SystemdNotifier, watchdog_period_s
from airbrake_diag.vehicle import BusConfig, VehicleConfig

#: Interfaces the daemon opens with settings of its own: SocketCAN (error frames on, a larger
#: receive buffer, link checks) and python-can's in-process ``virtual`` bus (tests). Any other
#: python-can interface (``can.VALID_INTERFACES``) is opened with the config's bitrate and
#: the caller's options, except these (it sends every frame to the LAN).
SUPPORTED_INTERFACES = ("socketcan", "virtual")
REFUSED_INTERFACES = {"udp_multicast": "it sends every frame to the LAN"}
#: Longest a ``recv`` blocks [s]: how soon the receive thread sees a stop request.
RECV_TIMEOUT_S = 0.1
#: On a quiet bus the pipeline is ticked this often [s] so that timeouts fire.
TICK_PERIOD_S = 0.1
#: ``t_ns`` of a daemon event emitted before the first frame (no frame clock yet): the
#: pipeline thread stamps it with the first frame's time (:meth:`Daemon._stamp_events`).
UNSTAMPED = -1
#: The log is flushed this often [s]: at most this much is lost on kill -9.
FLUSH_PERIOD_S = 1.0
#: How often a quiet SocketCAN bus has its link state checked [s].
LINK_CHECK_PERIOD_S = 1.0
#: A frame queue that has rejected every frame for this long [s] makes the receive path
#: unhealthy (no more watchdog pings).
QUEUE_FULL_UNHEALTHY_S = 2.0
#: A pipeline thread that has not come round its loop for this long [s] (stuck in a step,
#: or waiting on a stuck writer) makes the receive path unhealthy.
PIPELINE_STALL_S = 2.0
#: A receive thread whose ``recv`` has not returned for this long [s] (a driver that hangs;
#: ``recv`` is called with a 0.1 s timeout) makes the receive path unhealthy.
RECV_STALL_S = 3.0
#: A writer thread that has not come round its loop for this long [s] (stuck in a write to a
#: hung disk; it comes round at least once a second) makes the receive path unhealthy.
WRITER_STALL_S = 5.0
#: After a stop request, a receive thread still stuck in ``recv`` after this long [s] is
#: abandoned (it is a daemon thread): the rest drains and the log is closed, so a stop takes
#: at most about this long plus the drain, never the CLI's 60 s.
RX_ABANDON_S = 2.0
#: Out-of-bounds frames (:mod:`airbrake_diag.bounds`) are reported at most this often [s].
REJECT_REPORT_PERIOD_S = 5.0
#: Frame-queue overflow is warned about at most this often [s].
OVERFLOW_WARNING_PERIOD_S = 1.0
#: STATUS= is refreshed this often [s] (and at every change of health).
STATUS_PERIOD_S = 5.0
#: At most this many frames are taken from the queue per batch.
MAX_BATCH_FRAMES = 512
#: Record batches (one per pipeline batch, up to MAX_BATCH_FRAMES frames) the diagnostics
#: thread may lag behind before the pipeline skips diagnosing a batch (counted as
#: diagnostics_dropped; everything is still logged).
DIAG_QUEUE_BATCHES = 1 << 16   # >= 20 s of frames even at one frame per batch
#: Batches the writer may lag behind before the pipeline waits for it.
WRITER_QUEUE_BATCHES = 256
#: Latencies kept for percentiles: the most recent this many frames.
LATENCY_WINDOW_FRAMES = 1 << 16
#: Pipeline exceptions reported at most this often [s] (all are counted).
PIPELINE_ERROR_REPORT_PERIOD_S = 5.0

#: Health event kinds the daemon itself produces (the pipeline adds its own, such as
#: ``stale``, ``fresh``, ``bus_off`` and ``error_frame``).
DAEMON_EVENT_KINDS = {
    "bus_open": "the bus was opened for the first time",
    "bus_open_failed": "opening the bus failed; retried with backoff",
    "bus_error": "recv failed or the link went down; the bus is closed and reopened",
    "reconnect": "the bus is open again after a bus error",
    "queue_overflow": "the frame queue was full and frames were dropped",
    "pipeline_error": "Pipeline.step raised on a frame (counted; the frame is still logged)",
    "diagnostics_error": "the diagnostics stage raised on a record batch (counted)",
    "dm1_send_failed": "sending a DM1 frame failed (counted)",
    "frame_rejected": "a received frame was out of bounds (time outside 1970..2100 or not a "
                      "number, more than 8 data bytes, CAN FD): counted, neither processed "
                      "nor logged",
    "address_claimed": "the J1939 node holds its source address (250 ms unopposed)",
    "address_lost": "a node with a lower NAME claimed our address; we claim another",
    "cannot_claim": "no address left: Cannot Claim sent, DM1 no longer transmitted",
    "commissioned": "run --commission: the baseline was learnt and saved; diagnosing against it",
    "commissioning_refused": "run --commission: the applications cannot commission a baseline "
                             "(faults, a poor fit); still uncommissioned",
}

#: Events printed to stderr, with whether they raise or clear a condition.
NOTEWORTHY = {
    "stale": "raised", "fresh": "cleared",
    "bus_off": "raised", "error_frame": "event",
    "bus_error": "raised", "bus_open_failed": "raised", "reconnect": "cleared",
    "bus_open": "event", "queue_overflow": "raised", "time_jump_back": "event",
    "pipeline_error": "raised", "diagnostics_error": "raised", "dm1_send_failed": "raised",
    "frame_rejected": "event",
    "address_claimed": "event", "address_lost": "raised", "cannot_claim": "raised",
    "commissioned": "event", "commissioning_refused": "raised",
}

#: Address Claimed / Request frames the pipeline may queue for the J1939 node.
NODE_QUEUE_FRAMES = 256
#: The DM1 thread looks at the node's input at least this often [s].
NODE_POLL_S = 0.01
#: BSA: the wheels' codes are evaluated at most this often [s of frame time] (and after every
#: fault edge); the broadcast goes every 1 s and on change.
BSA_EVAL_PERIOD_S = 0.1
BSA_EVAL_PERIOD_NS = int(BSA_EVAL_PERIOD_S * 1e9)
#: A BSA frame, any priority and source address: ``arbitration_id & MASK == BITS``.
BSA_ID_MASK = 0x03FFFF00
BSA_ID_BITS = bsa.PGN << 8
#: Kernel receive buffer asked for on a SocketCAN socket [bytes] (capped by rmem_max).
SOCKET_RCVBUF_BYTES = 4 << 20
#: ``IFF_UP`` in /sys/class/net/*/flags (linux/if.h).
IFF_UP = 0x1


class FrameLog(Protocol):
    """What the writer thread needs of a log (:class:`airbrake_diag.io.mcap_log.McapLog`)."""

    def write_frame(self, frame: RawFrame) -> None: ...
    def write_records(self, records: list) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


class _DiagBatch(list):
    """Diagnostics records in a writer batch (written on the /diag topics)."""


@dataclass(frozen=True)
class _ActiveItem:
    """The DM1 content at a broadcast, for /diag/active."""

    message: Dm1Message


class BusDown(Exception):
    """The link of the bus is down (raised inside the receive thread, never out of it)."""


# ------------------------------------------------------------------ the bus
def open_bus(bus: BusConfig, options: dict[str, Any] | None = None) -> Any:
    """A python-can bus for ``bus``: any python-can interface, ``options`` passed to
    ``can.Bus`` as keyword arguments (they win over the defaults here).

    SocketCAN takes its bitrate from ``ip link`` (not from here); error frames are enabled
    so that bus-off reaches the pipeline. Other interfaces get ``bitrate`` from the config.
    Raises ``OSError`` (missing interface: Errno 19, no CAN in the kernel: Errno 97) or
    ``can.CanError`` (:func:`explain_open_error` says what to do); :class:`ConfigError` for a
    name python-can does not know.
    """
    import can  # python-can is imported only where a bus is opened

    options = dict(options or {})
    if bus.interface in REFUSED_INTERFACES:
        raise ConfigError(f"interface {bus.interface!r} is not supported by the daemon: "
                          f"{REFUSED_INTERFACES[bus.interface]}")
    if bus.interface == "socketcan":
        kwargs = {"receive_own_messages": False, "local_loopback": True, "fd": False,
                  "ignore_rx_error_frames": False, **options}
        sock_bus = can.Bus(interface="socketcan", channel=bus.channel, **kwargs)
        _enlarge_receive_buffer(sock_bus)
        return sock_bus
    if bus.interface == "virtual":
        return can.Bus(interface="virtual", channel=bus.channel,
                       **{"receive_own_messages": False, **options})
    if bus.interface not in can.VALID_INTERFACES:
        raise ConfigError(f"interface {bus.interface!r} is not a python-can interface; use "
                          f"one of {', '.join(sorted(can.VALID_INTERFACES))}")
    return can.Bus(interface=bus.interface, channel=bus.channel,
                   **{"bitrate": bus.bitrate, **options})


def explain_open_error(bus: BusConfig, exc: BaseException) -> str:
    """One line saying why ``bus`` did not open and the commands that fix it."""
    import errno

    ch = bus.channel
    where = f"{bus.interface}:{ch}"
    code = getattr(exc, "errno", None)
    if code is None and isinstance(exc.__cause__, OSError):
        code = exc.__cause__.errno
    if bus.interface == "socketcan":
        if code in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return (f"cannot open {where}: this kernel has no SocketCAN (errno {code}); load "
                    f"it with `sudo modprobe can-raw` (and `sudo modprobe vcan` for a virtual "
                    f"bus), or use --interface virtual for an in-process test bus")
        if code == errno.ENODEV or not (Path("/sys/class/net") / ch).exists():
            return (f"cannot open {where}: there is no network interface {ch}; create a "
                    f"virtual one with `sudo modprobe vcan`, `sudo ip link add dev {ch} type "
                    f"vcan`, `sudo ip link set up {ch}` (an adapter: `sudo ip link set {ch} "
                    f"up type can bitrate {bus.bitrate}`)")
        if isinstance(exc, BusDown) or code == errno.ENETDOWN or socketcan_link_up(ch) is False:
            return (f"cannot open {where}: {ch} is down; bring it up with `sudo ip link set "
                    f"up {ch}` (an adapter: `sudo ip link set {ch} up type can bitrate "
                    f"{bus.bitrate}`)")
    text = " ".join(str(exc).split()) or type(exc).__name__
    hint = ""
    if type(exc).__name__ == "CanInterfaceNotImplementedError":
        hint = "; its driver or Python package is missing (see python-can's interface docs)"
    return f"cannot open {where}: {text}{hint}"


def _enlarge_receive_buffer(bus: Any) -> None:
    """Ask for a kernel receive buffer of :data:`SOCKET_RCVBUF_BYTES` on a SocketCAN bus.

    Frames the kernel cannot queue for the socket are lost before the daemon sees them (only
    the pipeline's ``lost`` counter, from J1939 counter jumps, shows them). The default buffer
    (``net.core.rmem_default``, about 200 KiB) holds only a few hundred frames, a fraction of a
    second at full bus load if the receive thread waits for the GIL; the kernel caps the
    request at ``net.core.rmem_max``, which the deployment may raise."""
    import socket as socket_module

    sock = getattr(bus, "socket", None)
    if sock is None:
        return
    try:
        sock.setsockopt(socket_module.SOL_SOCKET, socket_module.SO_RCVBUF, SOCKET_RCVBUF_BYTES)
    except OSError:
        pass  # keep the default buffer: the bus still works


def socketcan_link_up(channel: str, sysfs: Path = Path("/sys/class/net")) -> bool | None:
    """True if the network interface ``channel`` exists and is up, False if it is missing or
    down, None if its state cannot be read (then the receive path assumes it is up)."""
    base = sysfs / channel
    try:
        flags = int((base / "flags").read_text().strip(), 16)
    except FileNotFoundError:
        return False
    except (OSError, ValueError):
        return None
    if not flags & IFF_UP:
        return False
    try:
        # a real controller that went bus-off (no automatic restart) loses its carrier
        return (base / "operstate").read_text().strip() != "down"
    except OSError:
        return True


def default_link_check(bus: BusConfig) -> Callable[[], bool | None]:
    """The link-state check for ``bus``: sysfs for SocketCAN, none for the others."""
    if bus.interface == "socketcan":
        return lambda: socketcan_link_up(bus.channel)
    return lambda: None


def message_to_frame(msg: Any, default_channel: str) -> RawFrame:
    """A python-can Message as a :class:`RawFrame`.

    ``t_ns`` is the message's receive timestamp (the kernel's on SocketCAN) rounded to whole
    microseconds: a float of epoch seconds resolves only about 0.24 us, so finer digits are
    noise, and whole microseconds give the same ``t_ns`` as the frame had when it was sent
    through a bus that keeps timestamps.
    """
    channel = msg.channel
    # positional: a frozen dataclass takes keywords measurably slower, once per frame
    return RawFrame(round(msg.timestamp * 1e6) * 1000, msg.arbitration_id, bytes(msg.data),
                    msg.is_extended_id, msg.is_error_frame, msg.is_remote_frame,
                    default_channel if channel is None or channel == "" else str(channel))


def warm_up(vehicle: VehicleConfig, samples: int = 40, with_diagnostics: bool = True,
            on_records: Callable[[list], None] | None = None) -> None:
    """Run a throwaway pipeline (and diagnostics: the EKF's kernels) over ``samples`` periods
    of synthetic frames of the vehicle's own contract (rest, then a full application), and
    load the MCAP chunk code: numba loads, or on a new CPU compiles, the kernels now rather
    than at the first frame from the bus, which would otherwise wait behind them (seconds when
    nothing is cached). Bench contract: treadle, supply and one frame per chamber each 1 ms;
    packed: ABD_TreadleSupply and one ABD_ChamberPack per pressure module each packed period
    (every chamber in its slot), so the packed decoding and the whole-vehicle path are what
    warm up. ``on_records`` (tests) sees the records of each frame."""
    from airbrake_diag.canbus.codec import contract_of, slot_of

    pipeline = Pipeline(vehicle)
    diagnostics = Diagnostics(vehicle) if with_diagnostics else None
    codec = pipeline.codec
    supply_kpa = 0.5 * sum(vehicle.timing.out_of_range_kpa)
    air1 = vehicle.inputs.supply == "air1"
    packed = contract_of(vehicle) == "packed"
    modules: dict[int, list] = {}
    for c in vehicle.chambers:
        modules.setdefault(c.source_address, []).append(c)
    period_ns = (int(round(1e9 / float(vehicle.timing.packed_rate_hz))) if packed
                 else 1_000_000)
    for i in range(samples):
        t_ns = i * period_ns
        force_n = 0.0 if i < samples // 2 else 0.5 * vehicle.timing.max_pedal_force_n
        plunger_mm = 0.0 if i < samples // 2 else 0.25 * vehicle.timing.max_plunger_mm
        frames = []
        if air1:
            frames.append(codec.encode_air1(supply_kpa, supply_kpa, supply_kpa))
        if packed:
            frames.append(codec.encode_treadle_supply(force_n, plunger_mm,
                                                      None if air1 else supply_kpa, i % 251))
            for sa, chambers in sorted(modules.items()):
                slots: list[float | None] = [None] * 4
                for c in chambers:
                    slots[slot_of(c)] = 0.0
                frames.append(codec.encode_chamber_pack(slots, i % 251, sa))
        else:
            frames.append(codec.encode_treadle(force_n, plunger_mm, i % 251))
            if not air1:
                frames.append(codec.encode_supply(supply_kpa, i % 251))
            frames += [codec.encode_chamber(0.0, i % 251, c.source_address)
                       for c in vehicle.chambers]
        for k, (arbitration_id, data) in enumerate(frames):
            records = pipeline.step(RawFrame(t_ns + 10_000 * k, arbitration_id, data))
            if on_records is not None:
                on_records(records)
            if diagnostics is not None:
                diagnostics.consume(records)
    from airbrake_diag.io import mcap_chunks

    mcap_chunks.warm_up()   # the MCAP writer's and reader's compiled chunk code


def backoff_delay_s(previous_s: float | None, initial_s: float, max_s: float) -> float:
    """The next reconnect delay [s]: ``initial_s``, then doubling, at most ``max_s``."""
    if previous_s is None:
        return min(initial_s, max_s)
    return min(previous_s * 2.0, max_s)


# ------------------------------------------------------------------ stats
class LatencyWindow:
    """Receive-to-record latencies [ns] of the most recent frames, for percentiles."""

    def __init__(self, size: int = LATENCY_WINDOW_FRAMES) -> None:
        self._values = array("q", bytes(8 * size))
        self._size = size
        self.count = 0
        self.max_ns = 0

    def add(self, latency_ns: int) -> None:
        self._values[self.count % self._size] = latency_ns
        self.count += 1
        if latency_ns > self.max_ns:
            self.max_ns = latency_ns

    def percentile_us(self, q: float) -> float | None:
        """The ``q``-th percentile (0..100) [us] of the window; None before any frame."""
        n = min(self.count, self._size)
        if n == 0:
            return None
        values = sorted(self._values[:n])
        k = min(n - 1, max(0, math.ceil(q / 100.0 * n) - 1))
        return values[k] * 1e-3


@dataclass
class DaemonStats:
    """Counters of the shell (each written by one thread only). Latency is measured in the
    shell with the monotonic clock: from the return of ``recv`` to the return of
    ``Pipeline.step`` for that frame."""

    frames_received: int = 0
    frames_dropped: int = 0
    frames_rejected: int = 0
    frames_processed: int = 0
    frames_written: int = 0
    records_written: int = 0
    ticks: int = 0
    bus_opens: int = 0
    open_failures: int = 0
    bus_errors: int = 0
    reconnects: int = 0
    pipeline_errors: int = 0
    diagnostics_errors: int = 0
    diagnostics_dropped: int = 0
    fault_edges: int = 0
    dm1_frames_sent: int = 0
    dm1_not_sent: int = 0
    bsa_frames_sent: int = 0
    bsa_not_sent: int = 0
    bsa_received: int = 0
    j1939_frames_sent: int = 0
    node_frames_dropped: int = 0
    stream_errors: int = 0
    watchdog_pings: int = 0
    latency: LatencyWindow = field(default_factory=LatencyWindow)

    def as_dict(self) -> dict[str, float | int | None]:
        out: dict[str, float | int | None] = {
            k: v for k, v in self.__dict__.items() if isinstance(v, int)}
        out["latency_p50_us"] = self.latency.percentile_us(50)
        out["latency_p99_us"] = self.latency.percentile_us(99)
        out["latency_max_us"] = self.latency.max_ns * 1e-3 if self.latency.count else None
        return out


# ------------------------------------------------------------------ stderr
class EventPrinter:
    """Noteworthy events to a text stream, at most ``rate_per_s`` lines a second on average
    (bursts of ``burst``); what is held back is counted and said with the next line."""

    def __init__(self, stream: TextIO | None, rate_per_s: float = 5.0, burst: int = 20,
                 prog: str = "airbrake-diag") -> None:
        self.stream = stream
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.prog = prog
        self.printed = 0
        self.suppressed = 0
        self._tokens = float(burst)
        self._t_mono = time.monotonic()
        self._held = 0
        self._lock = threading.Lock()

    def event(self, ev: HealthEvent) -> None:
        label = NOTEWORTHY.get(ev.kind)
        if label is not None:
            self.line(f"{label} {ev.kind} [{ev.source}] {ev.detail}")

    def line(self, text: str) -> None:
        if self.stream is None:
            return
        with self._lock:
            now = time.monotonic()
            self._tokens = min(self.burst, self._tokens + (now - self._t_mono) * self.rate_per_s)
            self._t_mono = now
            if self._tokens < 1.0:
                self._held += 1
                self.suppressed += 1
                return
            self._tokens -= 1.0
            if self._held:
                text += f" ({self._held} earlier event line(s) not shown)"
                self._held = 0
            try:
                print(f"{self.prog}: {text}", file=self.stream, flush=True)
            except (OSError, ValueError):  # stderr closed: keep running, keep logging
                return
            self.printed += 1


# ------------------------------------------------------------------ the daemon
_STOP = object()


class Daemon:
    """The live receive path for one vehicle (see the module docstring for the threads).

    Parameters
    ----------
    vehicle : VehicleConfig
        The vehicle; ``vehicle.bus`` says which bus and the queue size and backoff.
    open_log : callable
        Returns the :class:`FrameLog` to write to; called in the writer thread, which is
        the only one to touch the log.
    bus_factory : callable, optional
        ``bus_factory(bus_config)`` opens a python-can bus (default :func:`open_bus`).
    link_check : callable, optional
        ``link_check()`` -> True/False/None, the link state on a quiet bus (default: sysfs
        for SocketCAN, nothing otherwise).
    notifier : SystemdNotifier, optional
        Default: from ``$NOTIFY_SOCKET`` (a no-op outside systemd).
    watchdog_s : float, optional
        systemd's watchdog timeout [s] (default from ``$WATCHDOG_USEC``); pings are sent at
        half of it while the receive path is healthy.
    events : text stream, optional
        Where noteworthy events are printed (default stderr; None: nowhere). Fault edges
        are printed there too as they happen.
    diagnostics : Diagnostics or bool
        The diagnostics stage (True: a default one for the vehicle; False: none).
    dm1_broadcast : bool, optional
        Send DM1 (default: the vehicle config's ``[diagnostics] dm1_broadcast``, off).
    bsa_broadcast : bool
        Send J1939 BSA (PGN 64881, :mod:`airbrake_diag.canbus.bsa`) every 1 s and on change,
        after the address claim (default off: it transmits). BSA frames of other stroke
        monitors are always read and logged on ``/j1939/bsa``.
    stream : StreamHub, optional
        The alert stream (:class:`airbrake_diag.stream.StreamHub`, started and stopped by the
        caller): every record list goes to its non-blocking ``publish_many``, from one thread
        (the diagnostics thread, or the pipeline thread without diagnostics).
    """

    def __init__(self, vehicle: VehicleConfig, open_log: Callable[[], FrameLog], *,
                 bus_factory: Callable[[BusConfig], Any] | None = None,
                 link_check: Callable[[], bool | None] | None = None,
                 notifier: SystemdNotifier | None = None,
                 watchdog_s: float | None = None,
                 events: TextIO | None | str = "stderr",
                 queue_frames: int | None = None,
                 diagnostics: Diagnostics | bool = True,
                 dm1_broadcast: bool | None = None,
                 bsa_broadcast: bool = False,
                 stream: Any = None,
                 commissioner: Any = None,
                 on_baseline: Callable[[Any], None] | None = None) -> None:
        self.vehicle = vehicle
        self.bus_config = vehicle.bus
        if self.bus_config.interface in REFUSED_INTERFACES:
            raise ConfigError(f"interface {self.bus_config.interface!r} is not supported by "
                              f"the daemon: {REFUSED_INTERFACES[self.bus_config.interface]}")
        if bus_factory is None and self.bus_config.interface not in SUPPORTED_INTERFACES:
            import can

            if self.bus_config.interface not in can.VALID_INTERFACES:
                raise ConfigError(f"interface {self.bus_config.interface!r} is not a python-can "
                                  f"interface; use one of "
                                  f"{', '.join(sorted(can.VALID_INTERFACES))}")
        self.pipeline = Pipeline(vehicle)
        #: ``run --commission``: an OnlineCommissioner that learns the baseline from the
        #: first full applications (the diagnostics run uncommissioned and keep the
        #: transients until then); ``on_baseline(baseline)`` persists it (the shell's).
        self.commissioner = commissioner
        self._on_baseline = on_baseline
        if commissioner is not None and diagnostics is True:
            diagnostics = Diagnostics(vehicle, baseline=None, capture_transients=True)
        self.diagnostics = (Diagnostics(vehicle) if diagnostics is True
                            else diagnostics or None)
        send_dm1 = (vehicle.diagnostics.dm1_broadcast if dm1_broadcast is None
                    else dm1_broadcast)
        if send_dm1 and self.diagnostics is None:
            raise ConfigError("DM1 broadcast needs the diagnostics stage")
        if bsa_broadcast and self.diagnostics is None:
            raise ConfigError("BSA broadcast needs the diagnostics stage")
        self._dm1 = (Dm1Broadcaster(vehicle.diagnostics.dm1_source_address)
                     if send_dm1 else None)
        #: BRAKE_DRAGGING beside the engine's faults (diagnostics/dragging.py): its edges are
        #: logged, printed and streamed as the engine's, its faults go out in DM1 and BSA.
        self.dragging = (DragDetector((c.id for c in vehicle.chambers),
                                      catalogue=self.diagnostics.catalogue)
                         if self.diagnostics is not None else None)
        #: BSA (PGN 64881): the wheel of each chamber, the schedule, the latest message.
        self.wheels = bsa.wheel_positions(vehicle.chambers)
        self._bsa = (bsa.BsaBroadcaster(vehicle.diagnostics.dm1_source_address)
                     if bsa_broadcast else None)
        self._bsa_queue: queue.Queue = queue.Queue(maxsize=4)
        self._bsa_eval_ns: int | None = None
        #: BSA frames of other stroke monitors on the bus (the pipeline thread's).
        self.bsa_tracker = bsa.BsaTracker()
        #: The J1939-81 node that claims our address before any DM1 or BSA (None without).
        self.node = (J1939Node(load_node_config(), vehicle.diagnostics.dm1_source_address,
                               dm1_frames=self._current_dm1_frames if send_dm1 else None,
                               answers=({bsa.PGN: self._current_bsa_frames}
                                        if bsa_broadcast else None))
                     if send_dm1 or bsa_broadcast else None)
        self._node_in: queue.Queue = queue.Queue(maxsize=NODE_QUEUE_FRAMES)
        self._last_dm1: Dm1Message | None = None
        self._last_bsa: bsa.BsaMessage | None = None
        self._dm1_queue: queue.Queue = queue.Queue(maxsize=4)
        self._diag_in: queue.Queue = queue.Queue(maxsize=DIAG_QUEUE_BATCHES)
        self._bus: Any = None
        self.stream = stream
        self.stats = DaemonStats()
        self.printer = EventPrinter(sys.stderr if events == "stderr" else events)
        self.notifier = notifier if notifier is not None else SystemdNotifier()
        self.watchdog_s = watchdog_s if watchdog_s is not None else watchdog_period_s()
        self.queue_frames = queue_frames or self.bus_config.receive_queue_frames
        self.failure: str | None = None
        #: The OSError that stopped the writer (a full disk), None if the log was written.
        self.write_error: OSError | None = None
        self.stop_reason: str | None = None
        self.bus_open = False
        self.ready_sent = False
        self.monitor_iterations = 0
        #: Model estimates (not resynchronised) per chamber id: the residual RMS is over these.
        self.estimates: dict[str, int] = {}
        self._open_log = open_log
        self._bus_factory = bus_factory or open_bus
        self._link_check = link_check or default_link_check(self.bus_config)
        self._frames: queue.Queue = queue.Queue(maxsize=self.queue_frames)
        self._to_write: queue.Queue = queue.Queue(maxsize=WRITER_QUEUE_BATCHES)
        self._events: deque[HealthEvent] = deque()
        self._stop_requested = False
        self._rx_done = False
        self._writer_done = False
        self._full_since_ns: int | None = None
        self._pipeline_beat_ns = time.monotonic_ns()
        self._rx_beat_ns = time.monotonic_ns()   # the receive thread came round its loop
        self._rx_in_recv = False                 # ... and is inside bus.recv now
        self._writer_beat_ns = time.monotonic_ns()
        self._stop_at_ns: int | None = None      # monotonic time of the stop request
        self._rx_thread: threading.Thread | None = None
        self._last_reject_report = -math.inf
        self._clock_ref: tuple[int, int] | None = None  # (frame t_ns, monotonic ns) of last
        self._threads: list[threading.Thread] = []
        self._started = False
        self._last_diag_error = -math.inf
        self._last_dm1_error = -math.inf

    # ------------------------------------------------------------ control
    def start(self) -> None:
        """Start the threads (READY=1 follows when the bus is open). Warms the model's
        compiled kernels first (:func:`warm_up`), so the first frames are not held up."""
        if self._started:
            raise RuntimeError("the daemon was already started")
        self._started = True
        warm_up(self.vehicle, with_diagnostics=self.diagnostics is not None)
        threads = [("airbrake-writer", self._writer_loop),
                   ("airbrake-pipeline", self._pipeline_loop),
                   *([("airbrake-diag", self._diagnostics_loop)]
                     if self.diagnostics is not None else []),
                   ("airbrake-rx", self._receive_loop),
                   ("airbrake-monitor", self._monitor_loop)]
        if self.node is not None:
            threads.append(("airbrake-dm1", self._dm1_loop))
        for name, target in threads:
            t = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(t)
            if target == self._receive_loop:
                self._rx_thread = t
            t.start()

    def request_stop(self, reason: str = "stop requested") -> None:
        """Begin a clean stop: stop receiving, drain the queue, finish the log.

        Safe to call from a signal handler (it only sets a flag that the threads poll at
        least every :data:`RECV_TIMEOUT_S`)."""
        if not self._stop_requested:
            self.stop_reason = reason
            self._stop_at_ns = time.monotonic_ns()
            self._stop_requested = True

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    @property
    def started(self) -> bool:
        return self._started

    @property
    def finished(self) -> bool:
        """True when every thread has ended (the log is closed); a receive thread stuck in
        ``recv`` that was abandoned at the stop (:data:`RX_ABANDON_S`) does not count."""
        return self._started and not any(
            t.is_alive() for t in self._threads
            if not (t is self._rx_thread and self.rx_abandoned))

    @property
    def rx_abandoned(self) -> bool:
        """The stop was requested :data:`RX_ABANDON_S` ago and the receive thread has not
        ended: it is stuck in ``recv`` (a hung driver) and is left behind."""
        at = self._stop_at_ns
        return (at is not None and not self._rx_done
                and time.monotonic_ns() - at >= RX_ABANDON_S * 1e9)

    def _rx_finished(self) -> bool:
        return self._rx_done or self.rx_abandoned

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for the threads to end; True if they all did within ``timeout_s`` (a
        receive thread abandoned in a hung ``recv`` is not waited for)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for t in self._threads:
            if t is self._rx_thread:
                continue
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        rx = self._rx_thread
        if rx is not None and not self.rx_abandoned:
            rx.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return self.finished

    def stop(self, timeout_s: float | None = 30.0) -> bool:
        """:meth:`request_stop` and :meth:`join`."""
        self.request_stop()
        return self.join(timeout_s)

    def receive_healthy(self) -> bool:
        """The receive path works (:meth:`receive_problem` finds nothing wrong)."""
        return self.receive_problem() is None

    def receive_problem(self) -> str | None:
        """What stops the receive path from making progress, None if nothing: the bus is
        closed; a thread has ended; ``recv`` has not returned for :data:`RECV_STALL_S` (a hung
        driver); the pipeline thread has not come round its loop for :data:`PIPELINE_STALL_S`
        (stuck in a step, or waiting on a stuck writer); the writer has not come round for
        :data:`WRITER_STALL_S` (a hung disk); the frame queue has been full and rejecting
        frames for :data:`QUEUE_FULL_UNHEALTHY_S`. The watchdog is pinged only while None."""
        if not self._threads:
            return "not started"
        if not self.bus_open:
            return "bus closed, reconnecting"
        if not all(t.is_alive() for t in self._threads):
            return "degraded (a thread has ended)"
        now = time.monotonic_ns()
        rx_idle_s = (now - self._rx_beat_ns) * 1e-9
        if rx_idle_s > RECV_STALL_S:
            where = "recv has not returned" if self._rx_in_recv else "receive thread stuck"
            return f"receive stalled ({where} for {rx_idle_s:.0f} s: driver hung?)"
        if now - self._pipeline_beat_ns > PIPELINE_STALL_S * 1e9:
            return (f"pipeline stalled (no progress for "
                    f"{(now - self._pipeline_beat_ns) * 1e-9:.0f} s)")
        if now - self._writer_beat_ns > WRITER_STALL_S * 1e9:
            return (f"writer stalled (stuck writing the log for "
                    f"{(now - self._writer_beat_ns) * 1e-9:.0f} s: disk hung?)")
        full_since = self._full_since_ns
        if not (full_since is None or not self._frames.full()
                or now - full_since < QUEUE_FULL_UNHEALTHY_S * 1e9):
            return "frame queue full (pipeline behind)"
        return None

    def summary(self) -> dict:
        """Counters, latency and residual RMS per chamber [kPa] (call after :meth:`join`)."""
        ref = self._clock_ref
        snap = self.pipeline.snapshot(ref[0] if ref else 0)
        return {**self.stats.as_dict(), "residual_rms_kpa": snap.residual_rms_kpa,
                "estimates": {cid: self.estimates.get(cid, 0) for cid in snap.residual_rms_kpa},
                "pipeline_counters": snap.counters, "stale": snap.stale,
                "events_not_printed": self.printer.suppressed}

    # ------------------------------------------------------------ events
    def _frame_clock_ns(self) -> int:
        """Now on the frame clock: the last frame's time plus the monotonic time since it was
        received (the wall clock before any frame). Frames may carry a clock other than this
        machine's (a replayed log, a bus that keeps the sender's timestamps)."""
        ref = self._clock_ref
        if ref is None:
            return time.time_ns()
        return ref[0] + (time.monotonic_ns() - ref[1])

    def _emit(self, kind: str, source: str, detail: str) -> None:
        """A daemon health event: printed now, logged by the pipeline thread. Stamped on the
        frame clock like every record, so that the log's times stay monotone when the frames
        carry a clock other than this machine's (a replayed log: the demo's MCAP spanned
        1127 days); ``wall_ns`` keeps the wall clock. Before the first frame there is no frame
        clock yet: the event is :data:`UNSTAMPED` and the pipeline thread logs it with the
        first frame's time (or, when no frame ever comes, its wall time) in
        :meth:`_stamp_events`."""
        ref = self._clock_ref
        t_ns = UNSTAMPED if ref is None else ref[0] + (time.monotonic_ns() - ref[1])
        ev = HealthEvent(t_ns, kind, source, detail, time.time_ns())
        self._events.append(ev)
        self.printer.event(ev)

    def _stamp_events(self, batch: list, first_frame_ns: int | None, finished: bool) -> None:
        """Move the daemon's pending events into ``batch``, each on the frame clock and no
        later than ``first_frame_ns`` (they happened before the frames now taken were
        received). Unstamped ones (emitted before any frame) wait for the first frame,
        unless the run is ``finished`` without one: then the wall clock is the log's only
        clock."""
        ref = self._clock_ref
        if first_frame_ns is None and ref is None and not finished:
            return
        while self._events:
            ev = self._events.popleft()
            if ev.t_ns == UNSTAMPED:
                ev.t_ns = (first_frame_ns if first_frame_ns is not None
                           else self._frame_clock_ns() if ref is not None else ev.wall_ns)
            elif first_frame_ns is not None and ev.t_ns > first_frame_ns:
                ev.t_ns = first_frame_ns
            batch.append([ev])

    def _fail(self, what: str, exc: BaseException) -> None:
        if self.failure is None:
            self.failure = f"{what}: {_describe(exc)}"
        self.printer.line(f"error: {what}: {_describe(exc)}")
        self.request_stop(self.failure)

    # ------------------------------------------------------------ receive thread
    def _sleep(self, seconds: float) -> None:
        """Sleep in short slices, returning early on a stop request."""
        end = time.monotonic() + seconds
        while not self._stop_requested:
            left = end - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(left, RECV_TIMEOUT_S))

    def _open(self) -> Any:
        bus = self._bus_factory(self.bus_config)
        if self._link_check() is False:
            _close_bus(bus)
            raise BusDown(f"{self.bus_config.channel} is down")
        return bus

    def _receive_loop(self) -> None:
        """Supervisor: open, receive, on trouble close, back off and reopen; until stopped."""
        cfg = self.bus_config
        where = f"{cfg.interface}:{cfg.channel}"
        delay: float | None = None
        attempts = 0
        lost = False  # the bus was open and failed: the next open is a reconnect
        try:
            while not self._stop_requested:
                try:
                    bus = self._open()
                except Exception as exc:  # noqa: BLE001 - never die on bus trouble
                    attempts += 1
                    self.stats.open_failures += 1
                    delay = backoff_delay_s(delay, cfg.reconnect_initial_s, cfg.reconnect_max_s)
                    self._emit("bus_open_failed", where,
                               f"{_describe(exc)}; attempt {attempts}, retry in {delay:g} s")
                    self._sleep(delay)
                    continue
                self.stats.bus_opens += 1
                if lost:
                    self.stats.reconnects += 1
                    self._emit("reconnect", where,
                               f"bus open again (reconnect {self.stats.reconnects})")
                else:
                    self._emit("bus_open", where, "bus open"
                               + (f" after {attempts} failed attempt(s)" if attempts else ""))
                attempts = 0
                opened_ns = time.monotonic_ns()
                received_before = self.stats.frames_received
                self._rx_beat_ns = time.monotonic_ns()
                self.bus_open = True
                self._bus = bus
                error: BaseException | None = None
                try:
                    self._receive_from(bus)
                except Exception as exc:  # noqa: BLE001
                    error = exc
                finally:
                    self.bus_open = False
                    self._bus = None
                    _close_bus(bus)
                if error is None:  # stop requested
                    break
                lost = True
                self.stats.bus_errors += 1
                # a bus that worked for a while starts the backoff again from the beginning
                if (self.stats.frames_received > received_before
                        or time.monotonic_ns() - opened_ns >= cfg.reconnect_max_s * 1e9):
                    delay = None
                delay = backoff_delay_s(delay, cfg.reconnect_initial_s, cfg.reconnect_max_s)
                self._emit("bus_error", where,
                           f"{_describe(error)}; bus closed, reopening in {delay:g} s")
                self._sleep(delay)
        except BaseException as exc:  # a bug in the shell itself: stop cleanly, say why
            self._fail("receive thread", exc)
        finally:
            self.bus_open = False
            self._rx_done = True

    def _receive_from(self, bus: Any) -> None:
        """Receive until a stop request (returns) or bus trouble (raises)."""
        recv = bus.recv
        put = self._frames.put_nowait
        stats = self.stats
        channel = self.bus_config.channel
        monotonic_ns = time.monotonic_ns
        next_link_check = monotonic_ns() + int(LINK_CHECK_PERIOD_S * 1e9)
        t_max_s = T_MAX_S
        node_watch = self.node is not None
        while not self._stop_requested:
            self._rx_beat_ns = monotonic_ns()
            self._rx_in_recv = True
            msg = recv(RECV_TIMEOUT_S)
            self._rx_in_recv = False
            now = monotonic_ns()
            self._rx_beat_ns = now
            if msg is None:
                if now >= next_link_check:
                    next_link_check = now + int(LINK_CHECK_PERIOD_S * 1e9)
                    if self._link_check() is False:
                        raise BusDown(f"{channel} went down")
                continue
            stats.frames_received += 1
            ts = msg.timestamp
            # a NaN, negative or absurd time or an overlong frame is counted and goes nowhere
            # (not a bus error; never to the pipeline or the log writer)
            if not (0.0 <= ts <= t_max_s) or msg.is_fd or len(msg.data) > CAN_MAX_DLEN:
                self._reject(msg)
                continue
            frame = message_to_frame(msg, channel)
            if node_watch and frame.is_extended and is_node_frame(frame.arbitration_id):
                # to the J1939 node at once, not behind the pipeline's backlog: a contending
                # address claim is answered even while the model is seconds behind
                self._node_put(frame)
            try:
                put((now, frame))
            except queue.Full:
                stats.frames_dropped += 1
                if self._full_since_ns is None:
                    self._full_since_ns = now
            else:
                self._full_since_ns = None

    def _reject(self, msg: Any) -> None:
        """Count an out-of-bounds frame; report it at most every
        :data:`REJECT_REPORT_PERIOD_S`."""
        self.stats.frames_rejected += 1
        now = time.monotonic()
        if now - self._last_reject_report >= REJECT_REPORT_PERIOD_S:
            self._last_reject_report = now
            if getattr(msg, "is_fd", False):
                why = f"CAN FD frame ({len(msg.data)} bytes): not supported"
            elif len(msg.data) > CAN_MAX_DLEN:
                why = f"{len(msg.data)} data bytes: a CAN frame carries at most {CAN_MAX_DLEN}"
            else:
                why = f"timestamp {msg.timestamp!r} s outside 1970..2100"
            self._emit("frame_rejected", "receive",
                       f"id 0x{msg.arbitration_id:X}: {why} "
                       f"({self.stats.frames_rejected} rejected so far)")

    # ------------------------------------------------------------ pipeline thread
    def _pipeline_loop(self) -> None:
        frames = self._frames
        diagnose = self.diagnostics is not None
        step = self.pipeline.step
        stats = self.stats
        latency = stats.latency
        monotonic_ns = time.monotonic_ns
        tick_ns = int(TICK_PERIOD_S * 1e9)
        last_frame_mono = last_tick_mono = monotonic_ns()
        last_error_report = -math.inf
        try:
            while True:
                self._pipeline_beat_ns = monotonic_ns()
                batch: list = []
                diag_records: list | None = [] if diagnose else None
                try:
                    items = [frames.get(timeout=TICK_PERIOD_S)]
                except queue.Empty:
                    items = []
                    finished = self._rx_finished() and frames.empty()
                else:
                    finished = False
                    for _ in range(MAX_BATCH_FRAMES - 1):
                        try:
                            items.append(frames.get_nowait())
                        except queue.Empty:
                            break
                # events happened before the frames now taken were received
                if self._events:
                    self._stamp_events(batch, items[0][1].t_ns if items else None, finished)
                for rx_ns, frame in items:
                    try:
                        records = step(frame)
                    except Exception as exc:  # noqa: BLE001 - one bad frame must not stop us
                        records = []
                        stats.pipeline_errors += 1
                        if time.monotonic() - last_error_report >= PIPELINE_ERROR_REPORT_PERIOD_S:
                            last_error_report = time.monotonic()
                            self._emit("pipeline_error", "pipeline",
                                       f"{_describe(exc)} on frame 0x{frame.arbitration_id:X}"
                                       f" ({stats.pipeline_errors} so far)")
                    latency.add(monotonic_ns() - rx_ns)
                    batch.append(frame)
                    if frame.arbitration_id & BSA_ID_MASK == BSA_ID_BITS:
                        self._bsa_received(frame, batch)
                    if records:
                        batch.append(records)
                        self._print_noteworthy(records)
                        if diag_records is not None:
                            diag_records.extend(records)
                        elif self.stream is not None:
                            self._publish(records)
                if items:
                    stats.frames_processed += len(items)
                    rx_ns, frame = items[-1]
                    self._clock_ref = (frame.t_ns, rx_ns)
                    last_frame_mono = last_tick_mono = monotonic_ns()
                elif self._clock_ref is not None:
                    now = monotonic_ns()
                    if now - last_frame_mono >= tick_ns and now - last_tick_mono >= tick_ns:
                        last_tick_mono = now
                        stats.ticks += 1
                        records = self.pipeline.tick(self._frame_clock_ns())
                        if records:
                            batch.append(records)
                            self._print_noteworthy(records)
                            if diag_records is not None:
                                diag_records.extend(records)
                            elif self.stream is not None:
                                self._publish(records)
                if diag_records:
                    self._diag_put(diag_records)
                if batch:
                    self._to_writer(batch)
                if finished:
                    break
        except BaseException as exc:
            self._fail("pipeline thread", exc)
        finally:
            if self.diagnostics is not None:
                self._diag_in.put(_STOP)    # the diagnostics thread stops the writer
            else:
                self._to_writer(_STOP)

    def _diag_put(self, records: list) -> None:
        """Hand a batch's records to the diagnostics thread; never blocks the pipeline (a
        full queue loses diagnosis, counted, never log data)."""
        try:
            self._diag_in.put_nowait(records)
        except queue.Full:
            self.stats.diagnostics_dropped += 1

    # ------------------------------------------------------------ diagnostics thread
    def _diagnostics_loop(self) -> None:
        """EKF, applications, faults and DM1 scheduling on the pipeline's records, apart from
        the pipeline so that a transient fit (tens of ms, once per application) never delays
        the residuals."""
        get = self._diag_in.get
        diag_now = 0
        _nice_this_thread(DIAG_THREAD_NICE)
        try:
            while True:
                try:
                    records = get(timeout=TICK_PERIOD_S)
                except queue.Empty:
                    records = None
                if records is _STOP:
                    break
                batch: list = []
                if records:
                    if self.stream is not None:
                        self._publish(records)
                    self._diagnose(records, batch)
                    now_ns = self.diagnostics.last_t_ns
                elif self._clock_ref is not None:
                    # a quiet bus: time-evidence faults (a silent sensor) and DM1 go on by
                    # the frame clock
                    now_ns = max(self._frame_clock_ns(), self.diagnostics.last_t_ns or 0)
                    self._diagnose_tick(now_ns, batch)
                else:
                    now_ns = None
                if now_ns is not None:
                    # never backwards (a record after a quiet-bus tick may be a little
                    # older), unless the frame clock really jumped back
                    if now_ns >= diag_now - int(BACKWARD_JUMP_S * 1e9):
                        now_ns = max(now_ns, diag_now)
                    diag_now = now_ns
                if self._dm1 is not None and now_ns is not None:
                    self._dm1_due(now_ns, batch)
                if self._bsa is not None and now_ns is not None:
                    self._bsa_due(now_ns, batch)
                if batch:
                    self._to_writer(batch)
            if self._clock_ref is not None:
                batch = []
                self._diagnose_end(batch)
                if batch:
                    self._to_writer(batch)
        except BaseException as exc:
            self._fail("diagnostics thread", exc)
        finally:
            self._to_writer(_STOP)

    def _diagnose(self, records: list, batch: list) -> None:
        """The diagnostics stage on one record list; its records join the batch."""
        self._run_diagnostics(self.diagnostics.consume, records, batch)
        if self.dragging is not None:
            self._run_diagnostics(self._drag_consume, records, batch)
        if self.commissioner is not None and not self.commissioner.done:
            self._commission_step()

    def _commission_step(self) -> None:
        """``run --commission``: once every chamber has its applications, fit the baseline,
        hand it to the shell to persist and diagnose against it from now on."""
        from airbrake_diag.errors import AirbrakeDiagError
        from airbrake_diag.io.baseline_file import created_now

        try:
            baseline = self.commissioner.poll(self.diagnostics, created_at=created_now(),
                                              software_version=__version__)
        except AirbrakeDiagError as exc:
            self._emit("commissioning_refused", "commissioning", str(exc))
            return
        if baseline is None:
            return
        detail = "baseline learnt"
        if self._on_baseline is not None:
            try:
                detail = f"baseline saved to {self._on_baseline(baseline)}"
            except Exception as exc:  # noqa: BLE001 - a full state disk must not stop us
                detail = f"baseline learnt but not saved: {_describe(exc)}"
        self.vehicle = dataclasses.replace(self.vehicle, baseline=baseline)
        self.diagnostics = Diagnostics(self.vehicle, baseline=baseline)
        for sink in getattr(self.stream, "sinks", (self.stream,)):   # a FanOut: each one
            if sink is not None and hasattr(sink, "set_baseline"):
                sink.set_baseline(baseline.describe())   # the page, MQTT name the new one
        self._emit("commissioned", "commissioning", detail)

    def _drag_consume(self, records: list) -> list:
        """The dragging detector on the records, chambers with a sensor fault left out."""
        faults = self.diagnostics.faults
        return self.dragging.consume(
            records, lambda cid: faults.any_active(cid, bsa.SENSOR_CODES))

    def _active_faults(self) -> list:
        """The engine's active faults and the dragging detector's (DM1)."""
        active = self.diagnostics.faults.active()
        if self.dragging is not None:
            active = active + self.dragging.active()
        return active

    def _diagnose_tick(self, t_ns: int, batch: list) -> None:
        """Time-evidence faults on a quiet bus."""
        self._run_diagnostics(self.diagnostics.tick, t_ns, batch)

    def _diagnose_end(self, batch: list) -> None:
        """Close the open applications at the stop."""
        self._run_diagnostics(self.diagnostics.finish, self._clock_ref[0], batch)

    def _run_diagnostics(self, call: Callable[[Any], list], arg: Any, batch: list) -> None:
        """``call(arg)`` of the diagnostics; its records join the batch, are printed (fault
        edges) and streamed. An exception is counted and reported at a bounded rate."""
        try:
            extra = call(arg)
        except Exception as exc:  # noqa: BLE001 - a diagnostics bug must not stop logging
            self.stats.diagnostics_errors += 1
            now = time.monotonic()
            if now - self._last_diag_error >= PIPELINE_ERROR_REPORT_PERIOD_S:
                self._last_diag_error = now
                self._emit("diagnostics_error", "diagnostics",
                           f"{_describe(exc)} ({self.stats.diagnostics_errors} so far)")
            return
        if extra:
            batch.append(_DiagBatch(extra))
            self._print_edges(extra)
            if self.stream is not None:
                self._publish(extra)

    def _publish(self, records: list) -> None:
        """Records to the alert stream; its trouble is counted, never raised."""
        try:
            self.stream.publish_many(records)
        except Exception as exc:  # noqa: BLE001 - the stream must not stop the daemon
            self.stats.stream_errors += 1
            if self.stats.stream_errors == 1:
                self.printer.line(f"error: alert stream: {_describe(exc)} (counted from now)")

    def _print_edges(self, records: list) -> None:
        for r in records:
            if type(r) is FaultEdge:
                self.stats.fault_edges += 1
                self.printer.line(edge_line(r))

    def _dm1_due(self, t_ns: int, batch: list) -> None:
        """DM1 due at diagnostics time ``t_ns`` (the time of the records just diagnosed, so
        that /diag/active never precedes the edges that made it)."""
        msg = self._dm1.due(t_ns, self._active_faults())
        if msg is None:
            return
        batch.append(_ActiveItem(msg))
        try:
            self._dm1_queue.put_nowait(msg)
        except queue.Full:   # the sender is behind (bus trouble): the newest state wins
            try:
                self._dm1_queue.get_nowait()
            except queue.Empty:
                pass
            self._dm1_queue.put_nowait(msg)

    def _bsa_due(self, t_ns: int, batch: list) -> None:
        """BSA due at diagnostics time ``t_ns``: the wheels' codes are evaluated at most every
        :data:`BSA_EVAL_PERIOD_S` of frame time and after every fault edge."""
        edge = any(type(r) is FaultEdge for item in batch if type(item) is _DiagBatch
                   for r in item)
        if (not edge and self._bsa_eval_ns is not None
                and self._bsa_eval_ns <= t_ns < self._bsa_eval_ns + BSA_EVAL_PERIOD_NS):
            return
        self._bsa_eval_ns = t_ns
        codes = bsa.vehicle_codes(self.wheels, self.diagnostics.estimates(),
                                  self.dragging.active_by_chamber() if self.dragging else None)
        msg = self._bsa.due(t_ns, codes)
        if msg is None:
            return
        try:
            self._bsa_queue.put_nowait(msg)
        except queue.Full:   # the sender is behind (bus trouble): the newest state wins
            try:
                self._bsa_queue.get_nowait()
            except queue.Empty:
                pass
            self._bsa_queue.put_nowait(msg)

    def _bsa_received(self, frame: RawFrame, batch: list) -> None:
        """A BSA frame from the bus (another stroke monitor): logged on ``/j1939/bsa``."""
        rec = self.bsa_tracker.observe(frame.t_ns, frame.arbitration_id, frame.data,
                                       frame.is_extended)
        if rec is not None:
            self.stats.bsa_received += 1
            batch.append([rec])

    # ------------------------------------------------------------ DM1 thread
    def _dm1_loop(self) -> None:
        """The J1939 node and the DM1 sender: claim the address once the bus is open (again
        after a reconnect), answer Address Claimed and Request frames handed over by the
        receive thread, and send each due DM1 (a BAM's TP.DT packets 50 ms apart) only while
        the address is ours: a DM1 due during the 250 ms claim goes out when it holds; after
        Cannot Claim nothing more is sent (counted as dm1_not_sent)."""
        node = self.node
        bus_seen = None
        pending: Dm1Message | None = None
        pending_bsa: bsa.BsaMessage | None = None
        while not (self._stop_requested and self._rx_finished()):
            now = time.monotonic_ns()
            bus = self._bus
            if bus is not None and bus is not bus_seen and not self._stop_requested:
                bus_seen = bus   # a new open: claim (again: a reconnected node re-claims)
                self._node_send(node.reclaim(now) if node.state != "idle"
                                else node.start(now))
            while True:
                try:
                    t_mono, aid, data = self._node_in.get_nowait()
                except queue.Empty:
                    break
                self._node_send(node.on_frame(t_mono, aid, data))
            self._node_send(node.poll(time.monotonic_ns()))
            self._node_events()
            try:
                msg = self._dm1_queue.get(timeout=NODE_POLL_S)
            except queue.Empty:
                msg = None
            if msg is not None:
                self._last_dm1 = msg
                pending = msg
            try:
                pending_bsa = self._bsa_queue.get_nowait()
            except queue.Empty:
                pass
            if pending_bsa is not None:
                if node.state == "cannot_claim":
                    self.stats.bsa_not_sent += 1
                    pending_bsa = None
                elif node.can_transmit:
                    self._last_bsa = pending_bsa
                    frames, pending_bsa = node.readdress([pending_bsa.frame]), None
                    self._send_frames(frames, dm1=False, bsa=True)
            if pending is None:
                continue
            if node.state == "cannot_claim":
                self.stats.dm1_not_sent += len(pending.frames)
                pending = None
            elif node.can_transmit:
                frames, pending = node.readdress(pending.frames), None
                self._send_frames(frames, dm1=True)

    def _node_send(self, frames: list) -> None:
        """Address Claimed / NACK / DM1-on-request frames of the node, sent now."""
        if frames:
            self._send_frames(frames, dm1=False)

    def _node_events(self) -> None:
        node = self.node
        while node.events:
            ev = node.events.pop(0)
            self._emit(ev.kind, "j1939", ev.detail)

    def _send_frames(self, frames: list, dm1: bool, bsa: bool = False) -> None:
        """Send ``frames`` in order, a TP.DT packet 50 ms after the frame before it (counted
        as DM1, BSA or other J1939 frames)."""
        import can

        for k, (arbitration_id, data) in enumerate(frames):
            if k > 0 and (arbitration_id >> 16) & 0xFF == 0xEB:
                self._sleep(BAM_PACKET_SPACING_S)
            if self._stop_requested:
                break   # stopping: the bus is closing; nothing more goes out
            bus = self._bus
            if bus is None:   # between a bus error and the reconnect
                if dm1:
                    self.stats.dm1_not_sent += 1
                elif bsa:
                    self.stats.bsa_not_sent += 1
                continue
            try:
                bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                     is_extended_id=True), timeout=0.1)
                if dm1:
                    self.stats.dm1_frames_sent += 1
                elif bsa:
                    self.stats.bsa_frames_sent += 1
                else:
                    self.stats.j1939_frames_sent += 1
            except Exception as exc:  # noqa: BLE001 - never die on bus trouble
                if dm1:
                    self.stats.dm1_not_sent += 1
                elif bsa:
                    self.stats.bsa_not_sent += 1
                now = time.monotonic()
                if now - self._last_dm1_error >= PIPELINE_ERROR_REPORT_PERIOD_S:
                    self._last_dm1_error = now
                    self._emit("dm1_send_failed", "dm1", _describe(exc))

    def _node_put(self, frame: RawFrame) -> None:
        """An Address Claimed or Request frame to the node (never blocks the receiver)."""
        try:
            self._node_in.put_nowait((time.monotonic_ns(), frame.arbitration_id, frame.data))
        except queue.Full:
            self.stats.node_frames_dropped += 1

    def _current_dm1_frames(self) -> list:
        """What a Request for DM1 is answered with: the last DM1, else one with no fault."""
        msg = self._last_dm1
        if msg is not None:
            return msg.frames
        return dm1_frames([], self.node.address, amber=False, red=False)

    def _current_bsa_frames(self) -> list:
        """What a Request for BSA (PGN 64881) is answered with: the last BSA sent, else one
        with every wheel "not available" (the diagnostics have not judged any yet)."""
        msg = self._last_bsa
        if msg is not None:
            return [msg.frame]
        return [(bsa.frame_id(self.node.address), bsa.encode({}))]

    def _print_noteworthy(self, records: list) -> None:
        """Print the noteworthy events among ``records``; count the model estimates."""
        for r in records:
            kind = type(r)
            if kind is ChamberEstimate:
                if not r.resynced:
                    self.estimates[r.chamber_id] = self.estimates.get(r.chamber_id, 0) + 1
            elif kind is HealthEvent and r.kind in NOTEWORTHY:
                self.printer.event(r)

    def _to_writer(self, batch: Any) -> None:
        """Hand a batch to the writer, waiting while it is behind (unless it has ended)."""
        while True:
            try:
                self._to_write.put(batch, timeout=0.5)
                return
            except queue.Full:
                if self._writer_done:
                    return

    # ------------------------------------------------------------ writer thread
    def _writer_loop(self) -> None:
        get = self._to_write.get
        stats = self.stats
        log: FrameLog | None = None
        try:
            log = self._open_log()
            diag_log = None
            if self.diagnostics is not None and hasattr(log, "add_topic"):
                from airbrake_diag.io.diag_log import DiagLogWriter

                diag_log = DiagLogWriter(log, [c.id for c in self.vehicle.chambers])
            next_flush = time.monotonic() + FLUSH_PERIOD_S
            while True:
                self._writer_beat_ns = time.monotonic_ns()
                try:
                    batch = get(timeout=max(0.0, next_flush - time.monotonic()))
                except queue.Empty:
                    batch = None
                if batch is _STOP:
                    break
                if batch:
                    for item in batch:
                        kind = type(item)
                        if kind is RawFrame:
                            log.write_frame(item)
                            stats.frames_written += 1
                        elif kind is _DiagBatch:
                            if diag_log is not None:
                                diag_log.write(item)
                            else:
                                log.write_records(item)
                            stats.records_written += len(item)
                        elif kind is _ActiveItem:
                            m = item.message
                            if diag_log is not None:
                                diag_log.write_active(m.t_ns, m.active, m.amber, m.red)
                        else:
                            log.write_records(item)
                            stats.records_written += len(item)
                if time.monotonic() >= next_flush:
                    log.flush()
                    next_flush = time.monotonic() + FLUSH_PERIOD_S
            closing, log = log, None
            closing.close()
        except BaseException as exc:
            if isinstance(exc, OSError):
                self.write_error = exc
            self._fail("writing the log", exc)
            if log is not None:
                try:
                    log.close()
                except Exception:  # noqa: BLE001 - already failing; the first error counts
                    pass
        finally:
            self._writer_done = True
            # the pipeline may still hand over batches: take them so that it never waits
            while True:
                try:
                    self._to_write.get_nowait()
                except queue.Empty:
                    break

    # ------------------------------------------------------------ monitor thread
    def _status_text(self, healthy: bool) -> str:
        s = self.stats
        cfg = self.bus_config
        state = "receiving" if healthy else (self.receive_problem() or "recovering")
        return (f"{state} on {cfg.interface}:{cfg.channel}: {s.frames_received} frames, "
                f"{s.frames_dropped} dropped, {s.reconnects} reconnects")

    def _monitor_loop(self) -> None:
        notifier = self.notifier
        watchdog_s = self.watchdog_s
        period_s = 0.25 if watchdog_s is None else max(0.005, min(0.25, watchdog_s / 4.0))
        next_ping = 0.0
        next_status = time.monotonic() + STATUS_PERIOD_S
        next_overflow = time.monotonic() + OVERFLOW_WARNING_PERIOD_S
        dropped_seen = 0
        was_healthy: bool | None = None
        try:
            while not self._stop_requested:
                now = time.monotonic()
                healthy = self.receive_healthy()
                if healthy and not self.ready_sent:
                    self.ready_sent = True
                    notifier.ready(self._status_text(True))
                    was_healthy = True
                    next_status = now + STATUS_PERIOD_S
                elif self.ready_sent and (healthy != was_healthy or now >= next_status):
                    notifier.status(self._status_text(healthy))
                    was_healthy = healthy
                    next_status = now + STATUS_PERIOD_S
                if healthy and watchdog_s is not None and now >= next_ping:
                    if notifier.watchdog():
                        self.stats.watchdog_pings += 1
                    next_ping = now + watchdog_s / 2.0
                if now >= next_overflow:
                    next_overflow = now + OVERFLOW_WARNING_PERIOD_S
                    dropped = self.stats.frames_dropped
                    if dropped > dropped_seen:
                        self._emit("queue_overflow", "frame_queue",
                                   f"{dropped - dropped_seen} frame(s) dropped "
                                   f"(queue of {self.queue_frames} full; {dropped} in all)")
                        dropped_seen = dropped
                self.monitor_iterations += 1
                time.sleep(period_s)
            notifier.stopping(f"stopping ({self.stop_reason}): draining "
                              f"{self._frames.qsize()} queued frames")
        except BaseException as exc:
            self._fail("monitor thread", exc)


def _close_bus(bus: Any) -> None:
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - closing a broken bus may fail too; it is gone anyway
        pass


def edge_line(edge: FaultEdge) -> str:
    """A fault edge as the daemon prints it."""
    from airbrake_diag.io.diag_log import edge_text

    return "fault " + edge_text(edge)


#: Niceness added to the diagnostics thread (Linux schedules threads apart): a whole vehicle's
#: per-wheel fits, hundreds of ms of CPU at every release, then yield the core to the
#: pipeline thread whose frames wait, instead of sharing it half and half.
DIAG_THREAD_NICE = 10


def _nice_this_thread(increment: int) -> bool:
    """Lower the calling thread's scheduling priority by ``increment`` (Linux: a thread's
    nice value is its own). False where the platform does not allow it (then nothing
    changes: the daemon runs as before)."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid)
                                                 + int(increment)))
    except (AttributeError, OSError):
        return False
    return True


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


__all__ = [
    "DAEMON_EVENT_KINDS", "Daemon", "DaemonStats", "EventPrinter", "FrameLog", "LatencyWindow",
    "NOTEWORTHY", "SUPPORTED_INTERFACES", "backoff_delay_s", "default_link_check",
    "explain_open_error",
    "message_to_frame", "open_bus", "socketcan_link_up", "warm_up",
]
