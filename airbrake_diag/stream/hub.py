"""The alert stream server: records in from the pipeline thread, WebSocket clients out.

The shell around :mod:`airbrake_diag.stream.messages`. One object, two sides::

    pipeline thread --publish(record)--> ingress deque (bounded: full -> counted drop)
                     decimation by frame time happens here, before anything is queued
    [stream thread]  its own asyncio loop (websockets): encodes each message once, fans the
                     text out to every subscribed client's queue (bounded: full -> the
                     message is skipped for that client and counted); one sender task per
                     client; a client whose queue stays full for ``stall_timeout_s`` is
                     disconnected (close code 1013)

Bounded memory per client (issue 11): a client's queue holds at most ``client_queue`` messages
and ``client_queue_bytes`` bytes of them (past either bound the fan-out skips it, counted);
the answer to a ``subscribe`` (a fresh ``hello``) is a marker in the queue, rendered when it
is sent, and at most one is pending: a client that floods ``subscribe`` replaces its pending
hello instead of queueing one per message. A client that sends more than
``client_message_burst`` messages at once, or more than ``client_messages_per_s`` a second
after that, is disconnected with close code 1008 ("too many messages", counted as
``refused_flood``). Incoming messages are bounded by websockets (``max_queue`` of 4, each at
most ``max_client_message_bytes``).

:meth:`StreamHub.publish` never blocks and never waits on a client: it is a type check, for
samples a decimation check, a ``deque.append`` and, when the stream thread is not already
awake, one ``call_soon_threadsafe``. A stalled client costs the publisher nothing: its TCP
window fills, its sender task waits on ``drain``, its queue fills, and the fan-out skips it.

The same port answers plain HTTP ``GET /`` (and ``/inspector``) with the live inspector page
(:mod:`airbrake_diag.stream.inspector`: static HTML and script, no external resource), which
opens the WebSocket back to ``/stream``; ``inspector=False`` turns it off (404).

Security: the server binds 127.0.0.1 unless told otherwise, and any other address needs a
token (:class:`~airbrake_diag.errors.ConfigError` without one). With a token, a client must
send it as ``Authorization: Bearer TOKEN`` (or ``?token=TOKEN`` for a browser, which cannot
set headers on a WebSocket); no token is refused with HTTP 401, a wrong one with 403 (the
page too: open it as ``http://HOST:PORT/?token=TOKEN``, and it passes the token on to the
WebSocket). The comparison is constant-time. Client messages longer than
``max_client_message_bytes`` are refused by websockets (close 1009), malformed ones by
:func:`parse_client_message` (1003 or 1008); both are counted.

What the hub survives: a record it cannot encode (counted, warned about at a bounded rate),
clients that vanish, stall or misbehave. What it does not: failing to bind at :meth:`start`
(:class:`StreamError`).
"""

from __future__ import annotations

import asyncio
import hmac
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from http import HTTPStatus
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from airbrake_diag import __version__
from airbrake_diag.diagnostics.applications import Application, TimingCriteria
from airbrake_diag.diagnostics.estimator import Estimate
from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.errors import ConfigError
from airbrake_diag.records import ChamberEstimate, HealthEvent
from airbrake_diag.stream.inspector import (
    PAGE_PATHS,
    baseline_description,
    inspector_config,
    inspector_page,
)
from airbrake_diag.stream.messages import (
    DEFAULT_SAMPLE_RATE_HZ,
    KINDS,
    MAX_CLIENT_MESSAGE_BYTES,
    STREAM_PATH,
    ChamberStatusTracker,
    ClientMessageError,
    SampleDecimator,
    StreamError,
    application_message,
    dropped_message,
    encode,
    fault_message,
    hello_message,
    is_loopback,
    parse_client_message,
    sample_message,
)

if TYPE_CHECKING:
    from airbrake_diag.vehicle import VehicleConfig

#: Default TCP port of the stream.
DEFAULT_PORT = 8765
#: Shortest token accepted [characters] (``secrets.token_urlsafe(16)`` gives 22).
MIN_TOKEN_CHARS = 16
#: Messages queued per client before the fan-out skips it (about 10 s of 1 chamber's samples).
DEFAULT_CLIENT_QUEUE = 256
#: Items the pipeline may be ahead of the stream thread before publish() drops (counted).
DEFAULT_INGRESS_CAPACITY = 8192
#: Bytes of messages queued per client before the fan-out skips it (a hello with many active
#: faults, an application report: a few KiB each).
DEFAULT_CLIENT_QUEUE_BYTES = 1 << 20
#: Client messages (``subscribe``) accepted at once, and per second after that; more closes
#: the connection with 1008 (a legitimate client subscribes once or twice).
DEFAULT_CLIENT_MESSAGE_BURST = 20
DEFAULT_CLIENT_MESSAGES_PER_S = 5.0
#: A client whose queue has been full this long [s] is disconnected.
DEFAULT_STALL_TIMEOUT_S = 5.0
DEFAULT_MAX_CLIENTS = 32
#: Warnings of one kind at most this often [s] (all are counted).
WARNING_PERIOD_S = 5.0
#: The stream thread yields to its clients after this many ingress items in a row.
PUMP_BATCH = 32

_FAULT, _APPLICATION, _SAMPLE = "fault", "application", "sample"
#: ``status`` messages; ingress items: a chamber's first sample, an unconfigured source.
_STATUS, _HEARD, _UNCONFIGURED = "status", "heard", "unconfigured"
#: The queue marker of a pending hello (rendered when sent, so it says the latest kinds).
_HELLO = object()


class _Client:
    """One connection: its bounded queue, subscription and counters (stream thread only)."""

    __slots__ = ("ws", "queue", "capacity", "capacity_bytes", "queued_bytes", "hello_pending",
                 "kinds", "ready", "sent", "dropped", "pending_dropped", "full_since",
                 "closing", "peer", "tokens", "tokens_at")

    def __init__(self, ws: ServerConnection, capacity: int, capacity_bytes: int,
                 burst: int) -> None:
        self.ws = ws
        self.queue: deque = deque()   # message texts, and at most one _HELLO marker
        self.capacity = capacity
        self.capacity_bytes = capacity_bytes
        self.queued_bytes = 0         # of the texts in the queue
        self.hello_pending = False
        self.tokens = float(burst)    # client messages it may still send (token bucket)
        self.tokens_at = time.monotonic()
        self.kinds: frozenset[str] = frozenset(KINDS)
        self.ready = asyncio.Event()
        self.sent = 0
        self.dropped = 0
        self.pending_dropped = 0
        self.full_since: float | None = None
        self.closing = False
        self.peer = _peer(ws)


def _peer(ws: ServerConnection) -> str:
    try:
        addr = ws.remote_address
        return f"{addr[0]}:{addr[1]}"
    except (TypeError, IndexError, AttributeError):
        return "?"


class StreamHub:
    """The WebSocket alert stream: :meth:`publish` records from the pipeline thread.

    Parameters
    ----------
    host, port : where to listen. Default 127.0.0.1:8765; port 0 picks a free port
        (:attr:`port` has it after :meth:`start`). Any non-loopback host needs ``token``.
    token : the shared secret clients must present (at least :data:`MIN_TOKEN_CHARS`
        characters), or None (loopback only).
    chambers : the vehicle's chamber ids, told to clients in ``hello``.
    sample_rate_hz : decimated samples per chamber per second of frame time [Hz].
    client_queue : messages queued per client before it is skipped.
    client_queue_bytes : bytes of messages queued per client before it is skipped.
    client_message_burst, client_messages_per_s : client messages accepted at once and per
        second after that; more closes the connection with 1008 (a flood).
    ingress_capacity : records publish() may queue ahead of the stream thread.
    max_clients : connections at once; more are refused with HTTP 503.
    max_client_message_bytes : longest client message [bytes]; longer closes with 1009.
    stall_timeout_s : a client whose queue has been full this long [s] is disconnected.
    ping_interval_s : WebSocket keepalive ping period [s] (a dead peer is closed after two).
    warn : where warnings go (one line each, at most one per kind per
        :data:`WARNING_PERIOD_S`); default stderr.
    vehicle : the vehicle config; the inspector page shows its name, chambers, types and
        stroke limits, and ``chambers`` defaults to its chamber ids.
    inspector : serve the inspector page at ``GET /`` (and ``/inspector``).
    timing : the FMVSS 121 limits the page shows (default: the built-in 0.45 s / 0.55 s;
        the daemon passes its diagnostics config's ``criteria``).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 token: str | None = None, chambers: Sequence[str] = (),
                 sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ,
                 client_queue: int = DEFAULT_CLIENT_QUEUE,
                 client_queue_bytes: int = DEFAULT_CLIENT_QUEUE_BYTES,
                 client_message_burst: int = DEFAULT_CLIENT_MESSAGE_BURST,
                 client_messages_per_s: float = DEFAULT_CLIENT_MESSAGES_PER_S,
                 ingress_capacity: int = DEFAULT_INGRESS_CAPACITY,
                 max_clients: int = DEFAULT_MAX_CLIENTS,
                 max_client_message_bytes: int = MAX_CLIENT_MESSAGE_BYTES,
                 stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S,
                 ping_interval_s: float | None = 20.0,
                 warn: Callable[[str], None] | None = None,
                 vehicle: VehicleConfig | None = None, inspector: bool = True,
                 timing: TimingCriteria | None = None) -> None:
        if token is not None and (not isinstance(token, str) or len(token) < MIN_TOKEN_CHARS):
            raise ConfigError(f"stream token must be at least {MIN_TOKEN_CHARS} characters "
                              "(e.g. python -c 'import secrets; print(secrets.token_urlsafe())')")
        if token is None and not is_loopback(host):
            raise ConfigError(f"the alert stream binds {host or 'all interfaces'!s}, which is not "
                              "loopback: that needs a token (clients without it are refused)")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ConfigError(f"stream port must be 0..65535, got {port!r}")
        for name, value in (("client_queue", client_queue), ("ingress_capacity", ingress_capacity),
                            ("client_queue_bytes", client_queue_bytes),
                            ("client_message_burst", client_message_burst),
                            ("max_clients", max_clients),
                            ("max_client_message_bytes", max_client_message_bytes)):
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"stream {name} must be an integer >= 1, got {value!r}")
        if not (isinstance(client_messages_per_s, int | float)
                and math.isfinite(client_messages_per_s) and client_messages_per_s > 0):
            raise ConfigError(f"stream client_messages_per_s must be > 0, got "
                              f"{client_messages_per_s!r}")
        if not (math.isfinite(stall_timeout_s) and stall_timeout_s > 0):
            raise ConfigError(f"stream stall_timeout_s must be > 0, got {stall_timeout_s!r}")
        try:
            self._decimator = SampleDecimator(sample_rate_hz)
        except ValueError as exc:
            raise ConfigError(f"stream {exc}") from None
        self.host = host
        self.port = port
        self._token = token
        if not chambers and vehicle is not None:
            chambers = [c.id for c in vehicle.chambers]
        self.chambers = tuple(str(c) for c in chambers)
        #: The inspector page (UTF-8), None when not served.
        self._page: bytes | None = None
        if inspector:
            self._page = inspector_page(inspector_config(
                vehicle, self.chambers, timing=timing or TimingCriteria())).encode("utf-8")
        #: Which baseline the diagnostics judge against (hello.baseline), None: not known.
        self._baseline = baseline_description(vehicle) if vehicle is not None else None
        addresses = {c.id: c.source_address for c in vehicle.chambers} if vehicle else {}
        # every configured chamber's state (hello.status, status messages): stream thread
        self._status = ChamberStatusTracker([(c, addresses.get(c)) for c in self.chambers])
        self._heard: set[str] = set()  # chambers whose first sample was queued: publisher
        self.sample_rate_hz = float(sample_rate_hz)
        self.client_queue = client_queue
        self.client_queue_bytes = client_queue_bytes
        self.client_message_burst = client_message_burst
        self.client_messages_per_s = float(client_messages_per_s)
        self.max_clients = max_clients
        self.max_client_message_bytes = max_client_message_bytes
        self.stall_timeout_s = float(stall_timeout_s)
        self.ping_interval_s = ping_interval_s
        self._warn_out = warn or (lambda text: print(text, file=sys.stderr, flush=True))
        self._server_name = f"airbrake-diag {__version__}"

        # publisher side (the pipeline thread)
        self._ingress: deque[tuple[str, Any, Any]] = deque()
        self._ingress_capacity = ingress_capacity
        self._estimates: dict[str, Estimate] = {}
        self._wake_pending = False
        self._n_clients = 0          # written by the stream thread, read by publish()
        self._published = {k: 0 for k in KINDS}
        self._ingress_drops = 0

        # stream thread side
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wakeup: asyncio.Event | None = None
        self._stopping: asyncio.Event | None = None
        self._clients: set[_Client] = set()
        self._active: dict[tuple[str, str | None], dict] = {}
        self._counters = {
            "connections": 0, "sent": 0, "client_drops": 0, "clients_dropped_slow": 0,
            "refused_unauthorized": 0, "refused_forbidden": 0, "refused_not_found": 0,
            "refused_busy": 0, "refused_malformed": 0, "refused_oversized": 0,
            "refused_flood": 0, "hellos_coalesced": 0,
            "encode_errors": 0, "pages_served": 0,
        }
        self._last_warning: dict[str, float] = {}
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None

    # ------------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        """``ws://host:port/stream`` (after :meth:`start`, with the real port)."""
        host = self.host if self.host else "0.0.0.0"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"ws://{host}:{self.port}{STREAM_PATH}"

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and self._loop is not None

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the stream thread and listen; returns once bound. Raises
        :class:`StreamError` if it cannot listen (address in use, not an address here)."""
        if self._thread is not None:
            raise StreamError("the stream hub was already started")
        self._thread = threading.Thread(target=self._thread_main, name="stream", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise StreamError(f"the stream did not start listening within {timeout_s} s")
        if self._start_error is not None:
            raise StreamError(f"cannot listen on {self.host}:{self.port}: "
                              f"{self._start_error}") from self._start_error

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Close every connection (code 1001, going away) and end the stream thread.
        Returns whether it ended within ``timeout_s``. Safe to call twice."""
        loop, stopping, thread = self._loop, self._stopping, self._thread
        self._loop = None  # publish() stops queueing now
        if loop is not None and stopping is not None:
            try:
                loop.call_soon_threadsafe(stopping.set)
            except RuntimeError:  # the loop has already closed
                pass
        if thread is not None:
            thread.join(timeout_s)
            return not thread.is_alive()
        return True

    def __enter__(self) -> StreamHub:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ publisher side
    def publish(self, record: Any) -> bool:
        """Offer one record to the stream; never blocks. Call from one thread (the
        pipeline's): the decimator's state is not locked.

        ``FaultEdge`` and ``Application`` are always queued (and an application report:
        any record whose ``application`` attribute is an ``Application``, such as the
        diagnostics engine's ``ApplicationReport``, sent with its evidence); a
        ``ChamberEstimate`` when it is due by frame time and a client is connected; an
        ``Estimate`` is kept and sent with its chamber's next sample; a chamber's first
        ``ChamberEstimate`` and an ``unconfigured_source`` ``HealthEvent`` update the chamber
        states (``status`` messages, ``hello.status``). Anything else is ignored. Returns
        whether the record was taken (False: not a stream record, decimated, nobody
        listening, the hub not running, or the ingress full, which is counted and warned
        about).
        """
        kind = type(record)
        if kind is ChamberEstimate:
            if record.chamber_id not in self._heard:  # its first sample: its status changes
                self._heard.add(record.chamber_id)
                self._enqueue((_HEARD, record.chamber_id, record.t_ns))
            if not self._n_clients or not self._decimator.due(record.chamber_id, record.t_ns):
                return False
            item = (_SAMPLE, record, self._estimates.pop(record.chamber_id, None))
        elif kind is FaultEdge:
            item = (_FAULT, record, None)
        elif kind is Application:
            item = (_APPLICATION, record, None)
        elif kind is Estimate:
            self._estimates[record.chamber_id] = record
            return True
        elif type(getattr(record, "application", None)) is Application:
            item = (_APPLICATION, record.application, record)  # an application report
        elif kind is HealthEvent and record.kind == "unconfigured_source":
            item = (_UNCONFIGURED, record, None)
        else:
            return False
        return self._enqueue(item)

    def _enqueue(self, item: tuple[str, Any, Any]) -> bool:
        loop = self._loop
        if loop is None:
            return False
        if len(self._ingress) >= self._ingress_capacity:
            self._ingress_drops += 1
            self._warn("ingress", f"alert stream: the stream thread is behind; "
                                  f"{self._ingress_drops} records dropped so far")
            return False
        self._ingress.append(item)
        if item[0] in self._published:
            self._published[item[0]] += 1
        if not self._wake_pending:
            self._wake_pending = True
            try:
                loop.call_soon_threadsafe(self._on_wake)
            except RuntimeError:  # stopped between the check and here
                return False
        return True

    def set_baseline(self, baseline: dict | None) -> None:
        """Say another baseline from now on (``Baseline.describe()``, e.g. after ``run
        --commission`` has learned one; or the ``uncommissioned`` note): the next ``hello``
        carries it. Safe from any thread (one attribute assignment)."""
        self._baseline = None if baseline is None else dict(baseline)

    def publish_many(self, records: Iterable[Any]) -> int:
        """:meth:`publish` each of ``records`` (a pipeline step's list); returns how many
        were taken."""
        return sum(1 for r in records if self.publish(r))

    def stats(self) -> dict[str, Any]:
        """Counters (a snapshot; safe from any thread): published per kind, ingress drops,
        connections, messages sent and skipped, refusals by reason, current clients with
        their own sent/dropped counts."""
        out: dict[str, Any] = dict(self._counters)
        out["published"] = dict(self._published)
        out["ingress_drops"] = self._ingress_drops
        out["ingress_queued"] = len(self._ingress)
        clients = list(self._clients)
        out["clients"] = len(clients)
        out["per_client"] = [{"peer": c.peer, "sent": c.sent, "dropped": c.dropped,
                              "queued": len(c.queue), "queued_bytes": c.queued_bytes,
                              "kinds": sorted(c.kinds)}
                             for c in clients]
        return out

    def _warn(self, kind: str, text: str) -> None:
        now = time.monotonic()
        last = self._last_warning.get(kind)
        if last is None or now - last >= WARNING_PERIOD_S:
            self._last_warning[kind] = now
            try:
                self._warn_out(text)
            except Exception:  # noqa: BLE001 - a broken warning sink must not stop the stream
                pass

    # ------------------------------------------------------------------ stream thread
    def _thread_main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # noqa: BLE001 - reported to start() or as a warning
            if not self._ready.is_set():
                self._start_error = exc
                self._ready.set()
            else:
                self._warn("thread", f"alert stream: the stream thread ended: {exc!r}")
        finally:
            self._loop = None

    async def _serve(self) -> None:
        self._wakeup = asyncio.Event()
        self._stopping = asyncio.Event()
        try:
            server = await serve(
                self._handle, self.host or None, self.port,
                process_request=self._process_request,
                max_size=self.max_client_message_bytes, max_queue=4,
                compression=None,       # per-connection deflate would cost CPU per client
                ping_interval=self.ping_interval_s, ping_timeout=self.ping_interval_s,
                close_timeout=1.0, server_header=self._server_name)
        except OSError as exc:
            self._start_error = exc
            self._ready.set()
            return
        sockets = list(server.sockets)
        if sockets:
            self.port = sockets[0].getsockname()[1]
        self._loop = asyncio.get_running_loop()
        self._ready.set()
        pump = asyncio.create_task(self._pump())
        try:
            await self._stopping.wait()
        finally:
            self._loop = None
            server.close(close_connections=True)
            await server.wait_closed()
            pump.cancel()

    def _on_wake(self) -> None:
        # cleared before the pump drains: a record appended after this line wakes it again
        self._wake_pending = False
        self._wakeup.set()

    async def _pump(self) -> None:
        ingress = self._ingress
        while True:
            await self._wakeup.wait()
            self._wakeup.clear()
            n = 0
            while ingress:
                self._dispatch(*ingress.popleft())
                n += 1
                if n % PUMP_BATCH == 0:
                    await asyncio.sleep(0)  # let the senders run

    def _dispatch(self, kind: str, record: Any, extra: Any) -> None:
        if kind is _HEARD:
            self._status_changed(self._status.on_heard(record, extra))
            return
        if kind is _UNCONFIGURED:
            self._status_changed(self._status.on_unconfigured(record.source, record.detail,
                                                              record.t_ns))
            return
        try:
            if kind is _SAMPLE:
                message = sample_message(record, extra)
            elif kind is _FAULT:
                message = fault_message(record)
                key = (message["code"], message["chamber_id"])
                if record.raised:
                    self._active[key] = message
                else:
                    self._active.pop(key, None)
            else:
                message = application_message(record, extra)
            text = encode(message)
        except (TypeError, ValueError, AttributeError, OverflowError) as exc:
            self._counters["encode_errors"] += 1
            self._warn("encode", f"alert stream: cannot encode a {kind} record "
                                 f"({self._counters['encode_errors']} so far): {exc}")
            return
        if self._clients:
            self._fan_out(kind, text)
        if kind is _FAULT:
            self._status_changed(self._status.on_fault(message))
        elif kind is _APPLICATION:
            self._status_changed(self._status.on_application(message))

    def _status_changed(self, changed: bool) -> None:
        """A chamber's state (or the unconfigured sources) changed: a ``status`` message to
        the clients that subscribed to it."""
        if changed and any(_STATUS in c.kinds for c in self._clients):
            self._fan_out(_STATUS, encode(self._status.message()))

    def _fan_out(self, kind: str, text: str) -> None:
        now = time.monotonic()
        for client in tuple(self._clients):
            if kind not in client.kinds or client.closing:
                continue
            self._offer(client, text, now)

    def _offer(self, client: _Client, text: str, now: float) -> None:
        if (len(client.queue) >= client.capacity
                or client.queued_bytes + len(text) > client.capacity_bytes):
            client.dropped += 1
            client.pending_dropped += 1
            self._counters["client_drops"] += 1
            if client.full_since is None:
                client.full_since = now
            elif now - client.full_since >= self.stall_timeout_s:
                self._drop_slow(client)
            return
        client.queue.append(text)
        client.queued_bytes += len(text)
        client.ready.set()

    def _queue_hello(self, client: _Client) -> None:
        """Queue the answer to a subscribe: a hello, after what was queued before it. At most
        one is pending: a newer subscribe moves it to the end (and it says the newest kinds
        when it is sent), so a flood of subscribes cannot grow the queue."""
        if client.hello_pending:
            client.queue.remove(_HELLO)
            self._counters["hellos_coalesced"] += 1
        client.queue.append(_HELLO)
        client.hello_pending = True
        client.ready.set()

    def _flooding(self, client: _Client) -> bool:
        """Take a token for one client message; True if the client has none left."""
        now = time.monotonic()
        client.tokens = min(float(self.client_message_burst),
                            client.tokens + (now - client.tokens_at) * self.client_messages_per_s)
        client.tokens_at = now
        if client.tokens < 1.0:
            return True
        client.tokens -= 1.0
        return False

    def _drop_slow(self, client: _Client) -> None:
        client.closing = True
        self._counters["clients_dropped_slow"] += 1
        self._warn("slow", f"alert stream: disconnected {client.peer}: no progress for "
                           f"{self.stall_timeout_s:g} s, {client.dropped} messages skipped")
        self._forget(client)
        asyncio.get_running_loop().create_task(
            client.ws.close(CloseCode.TRY_AGAIN_LATER, "too slow: messages were skipped"))

    def _forget(self, client: _Client) -> None:
        self._clients.discard(client)
        self._n_clients = len(self._clients)
        if not self._clients:
            self._decimator.reset()

    async def _send_loop(self, client: _Client) -> None:
        ws, queue = client.ws, client.queue
        try:
            while True:
                if not queue:
                    client.ready.clear()
                    await client.ready.wait()
                    continue
                item = queue.popleft()
                if item is _HELLO:
                    client.hello_pending = False
                    item = self._hello(client)
                else:
                    client.queued_bytes -= len(item)
                await ws.send(item)
                client.sent += 1
                self._counters["sent"] += 1
                client.full_since = None  # it makes progress
                if client.pending_dropped and len(queue) <= client.capacity // 2:
                    n, client.pending_dropped = client.pending_dropped, 0
                    await ws.send(encode(dropped_message(n)))
        except ConnectionClosed:
            return

    def _hello(self, client: _Client) -> str:
        return encode(hello_message(self._server_name, self.chambers, self.sample_rate_hz,
                                    client.kinds, list(self._active.values()),
                                    baseline=self._baseline, status=self._status.body()))

    async def _handle(self, ws: ServerConnection) -> None:
        client = _Client(ws, self.client_queue, self.client_queue_bytes,
                         self.client_message_burst)
        self._counters["connections"] += 1
        self._clients.add(client)
        self._n_clients = len(self._clients)
        self._queue_hello(client)
        sender = asyncio.get_running_loop().create_task(self._send_loop(client))
        try:
            async for message in ws:
                if self._flooding(client):
                    self._counters["refused_flood"] += 1
                    self._warn("flood", f"alert stream: disconnected {client.peer}: more than "
                                        f"{self.client_message_burst} messages at once or "
                                        f"{self.client_messages_per_s:g}/s; "
                                        f"{self._counters['refused_flood']} so far")
                    self._forget(client)
                    await ws.close(CloseCode.POLICY_VIOLATION, "too many messages")
                    break
                try:
                    client.kinds = parse_client_message(message)
                except ClientMessageError as exc:
                    self._counters["refused_malformed"] += 1
                    self._warn("malformed", f"alert stream: refused a message from "
                                            f"{client.peer} ({exc.reason}); "
                                            f"{self._counters['refused_malformed']} so far")
                    self._forget(client)
                    await ws.close(exc.code, exc.reason)
                    break
                # the answer to a subscribe: a fresh hello, after what was queued before it
                # (from this hello on, the client gets exactly its new kinds)
                self._queue_hello(client)
        except ConnectionClosed as exc:
            if exc.sent is not None and exc.sent.code == CloseCode.MESSAGE_TOO_BIG:
                self._counters["refused_oversized"] += 1
                self._warn("oversized", f"alert stream: refused an oversized message from "
                                        f"{client.peer} (> {self.max_client_message_bytes} "
                                        f"bytes); {self._counters['refused_oversized']} so far")
        finally:
            self._forget(client)
            sender.cancel()

    def _process_request(self, connection: ServerConnection, request: Any) -> Any:
        """The handshake: token, path, capacity. None lets it through."""
        url = urlsplit(request.path)
        if self._token is not None:
            supplied = _supplied_token(request.headers.get("Authorization"), url.query)
            if supplied is None:
                self._counters["refused_unauthorized"] += 1
                response = connection.respond(
                    HTTPStatus.UNAUTHORIZED,
                    "a token is required: send 'Authorization: Bearer TOKEN'\n")
                response.headers["WWW-Authenticate"] = 'Bearer realm="airbrake-diag"'
                return response
            if not hmac.compare_digest(supplied.encode(), self._token.encode()):
                self._counters["refused_forbidden"] += 1
                return connection.respond(HTTPStatus.FORBIDDEN, "wrong token\n")
        if (self._page is not None and url.path in PAGE_PATHS
                and request.headers.get("Upgrade", "").lower() != "websocket"):
            self._counters["pages_served"] += 1
            return self._page_response(connection)
        if url.path != STREAM_PATH:
            self._counters["refused_not_found"] += 1
            return connection.respond(
                HTTPStatus.NOT_FOUND, f"the alert stream is at {STREAM_PATH}"
                + (", the inspector page at /" if self._page is not None else "") + "\n")
        if len(self._clients) >= self.max_clients:
            self._counters["refused_busy"] += 1
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"{self.max_clients} clients already connected\n")
        return None


    def _page_response(self, connection: ServerConnection) -> Any:
        response = connection.respond(HTTPStatus.OK, "")
        response.body = self._page
        headers = response.headers
        for name in ("Content-Length", "Content-Type"):
            del headers[name]
        headers["Content-Length"] = str(len(self._page))
        headers["Content-Type"] = "text/html; charset=utf-8"
        headers["Cache-Control"] = "no-store"
        # the token may be in the URL: never send it on as a Referer
        headers["Referrer-Policy"] = "no-referrer"
        headers["X-Content-Type-Options"] = "nosniff"
        headers["Content-Security-Policy"] = (
            "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
            "img-src 'self' data:; connect-src 'self'; base-uri 'none'; "
            "form-action 'none'; frame-ancestors 'none'")
        return response


def _supplied_token(authorization: str | None, query: str) -> str | None:
    """The token of an ``Authorization: Bearer`` header, else of ``?token=``, else None."""
    if authorization:
        scheme, _, value = authorization.strip().partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    values = parse_qs(query).get("token")
    return values[0] if values else None
