"""Foxglove live view: pipeline and diagnostics records to a foxglove-sdk WebSocket server.

The same topics, JSON Schemas and message bytes as the MCAP log (``docs/mcap-topics.md``), so
one Foxglove layout (``deploy/foxglove/airbrake-layout.json``) works for the live view and for
recorded files; ``docs/foxglove.md`` says how to open either. Shaped like
:class:`~airbrake_diag.stream.hub.StreamHub`::

    pipeline thread --publish_many(records)--> ingress deque (bounded: full -> counted drop)
                     decimation by frame time happens here, before anything is queued
    [foxglove thread] encodes each record once (mcap_log / diag_log JSON), skips topics no
                     client subscribes to, and logs it on its foxglove channel with
                     log_time = the record's t_ns; foxglove-sdk's own server threads send it
                     (per client a bounded backlog, oldest data dropped when full)

:meth:`FoxgloveLive.publish` never blocks: a type check, for the 1 kHz records a decimation
check, a ``deque.append`` and, when the worker is not already awake, one ``Event.set``.

What is sent: every ``FaultEdge`` (``/diag/faults`` and ``/log``), application report
(``/diag/applications``), EKF update (``/diag/<id>/ekf``), health event (``/health/events``
and ``/log``) and health snapshot (``/health/status``); the 1 kHz records (``/chamber/<id>``,
``/signals/chamber/<id>``, ``/signals/treadle``, ``/signals/supply``) decimated per topic to
``sample_rate_hz`` of frame time (:class:`~airbrake_diag.stream.messages.SampleDecimator`).
Not sent: raw frames (``/can/frames``) and the DM1 active list (``/diag/active``), which do
not reach the stream as records. A client sees only what is logged after it subscribes
(Foxglove has no latched topics): a fault raised before it connected is in the MCAP log and
on the alert stream's ``hello``, not here.

Security: foxglove-sdk's server has no authentication and no TLS unless given a certificate;
anyone who can reach the port sees everything. It binds 127.0.0.1 unless told otherwise, and
any other address is refused (:class:`~airbrake_diag.errors.ConfigError`) unless
``allow_non_loopback=True``. To look from another machine, use an SSH tunnel
(``ssh -L 8766:127.0.0.1:8766 truck``).

foxglove-sdk (MIT) is an optional extra (``pip install 'airbrake-diag[foxglove]'``); it is
imported by :meth:`FoxgloveLive.start`, so this module imports without it.

What the sink survives: a record it cannot encode or log (counted, warned about at a bounded
rate), clients that come, go or stall (foxglove-sdk drops their oldest messages). What it does
not: failing to bind at :meth:`start` (:class:`~airbrake_diag.stream.messages.StreamError`).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

from airbrake_diag import __version__
from airbrake_diag.diagnostics.engine import ApplicationReport
from airbrake_diag.diagnostics.estimator import Estimate
from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.errors import ConfigError
from airbrake_diag.io import diag_log, mcap_log
from airbrake_diag.io.diag_log import (
    TOPIC_APPLICATIONS,
    TOPIC_FAULTS,
    application_dict,
    edge_dict,
    edge_log_json,
    ekf_topic,
    estimate_pairs,
)
from airbrake_diag.io.mcap_log import (
    EVENT_LOG_LEVEL,
    LOG_WARNING,
    TOPIC_EVENTS,
    TOPIC_LOG,
    TOPIC_STATUS,
    TOPIC_SUPPLY,
    TOPIC_TREADLE,
    chamber_signal_topic,
    chamber_topic,
    json_object,
    json_value,
)
from airbrake_diag.records import (
    ChamberEstimate,
    HealthEvent,
    HealthSnapshot,
    PressureSample,
    TreadleSample,
)
from airbrake_diag.stream.messages import SampleDecimator, StreamError, is_loopback

if TYPE_CHECKING:
    from airbrake_diag.vehicle import VehicleConfig

#: Default TCP port of the Foxglove live view (the alert stream has 8765, Foxglove's default).
DEFAULT_PORT = 8766
#: Decimated messages per second of frame time on each 1 kHz topic [Hz].
DEFAULT_SAMPLE_RATE_HZ = 50.0
#: Records publish() may queue ahead of the worker before it drops (counted).
DEFAULT_INGRESS_CAPACITY = 8192
#: Messages foxglove-sdk buffers per client before it drops the oldest (its default, 1024).
DEFAULT_MESSAGE_BACKLOG = 1024
#: Warnings of one kind at most this often [s] (all are counted).
WARNING_PERIOD_S = 5.0
#: The worker wakes at least this often [s] (to notice stop()).
WORKER_POLL_S = 0.1

#: Schema name of every topic kind the live view logs (all from mcap_log / diag_log SCHEMAS).
SCHEMA_OF_KIND = {
    "chamber": "airbrake_diag.ChamberEstimate",
    "chamber_signal": "airbrake_diag.ChamberSample",
    "treadle": "airbrake_diag.TreadleSample",
    "supply": "airbrake_diag.SupplySample",
    "events": "airbrake_diag.HealthEvent",
    "log": "foxglove.Log",
    "status": "airbrake_diag.HealthSnapshot",
    "ekf": "airbrake_diag.EkfEstimate",
    "applications": "airbrake_diag.Application",
    "faults": "airbrake_diag.FaultEdge",
}


def schema_json(name: str) -> bytes:
    """The JSON Schema ``name`` exactly as the MCAP log stores it (sorted keys, compact)."""
    if name in mcap_log.SCHEMAS:
        return mcap_log.schema_bytes(name)
    return json.dumps(diag_log.SCHEMAS[name], sort_keys=True, separators=(",", ":")).encode()


def live_topics(chamber_ids: Iterable[str]) -> dict[str, str]:
    """Topic -> schema name of everything the live view publishes for these chambers."""
    out = {TOPIC_TREADLE: SCHEMA_OF_KIND["treadle"], TOPIC_SUPPLY: SCHEMA_OF_KIND["supply"],
           TOPIC_EVENTS: SCHEMA_OF_KIND["events"], TOPIC_LOG: SCHEMA_OF_KIND["log"],
           TOPIC_STATUS: SCHEMA_OF_KIND["status"],
           TOPIC_APPLICATIONS: SCHEMA_OF_KIND["applications"],
           TOPIC_FAULTS: SCHEMA_OF_KIND["faults"]}
    for cid in chamber_ids:
        out[chamber_topic(cid)] = SCHEMA_OF_KIND["chamber"]
        out[chamber_signal_topic(cid)] = SCHEMA_OF_KIND["chamber_signal"]
        out[ekf_topic(cid)] = SCHEMA_OF_KIND["ekf"]
    return out


# ------------------------------------------------------------------ record -> MCAP bytes
# Each prints what McapLog / DiagLogWriter write for the same record (the test compares).
def estimate_json(e: ChamberEstimate) -> bytes:
    return json_object((
        ("t_ns", e.t_ns), ("chamber_id", e.chamber_id), ("measured_kpa", e.measured_kpa),
        ("predicted_kpa", e.predicted_kpa), ("residual_kpa", e.residual_kpa),
        ("pushrod_mm", e.pushrod_mm), ("valve_phase", e.valve_phase),
        ("chamber_phase", e.chamber_phase), ("supply_kpa", e.supply_kpa),
        ("resynced", bool(e.resynced))))


def treadle_json(s: TreadleSample) -> bytes:
    return json_object((("t_ns", s.t_ns), ("source_address", s.source_address),
                        ("pedal_force_n", s.pedal_force_n), ("plunger_mm", s.plunger_mm),
                        ("counter", s.counter)))


def pressure_json(s: PressureSample) -> bytes:
    if s.chamber_id is None:
        return json_object((("t_ns", s.t_ns), ("source_address", s.source_address),
                            ("pressure_kpa", s.pressure_kpa), ("counter", s.counter)))
    return json_object((("t_ns", s.t_ns), ("chamber_id", s.chamber_id),
                        ("source_address", s.source_address), ("pressure_kpa", s.pressure_kpa),
                        ("counter", s.counter)))


def event_json(ev: HealthEvent) -> bytes:
    return json_object((("t_ns", ev.t_ns), ("kind", ev.kind), ("source", ev.source),
                        ("detail", ev.detail)))


def event_log_json(ev: HealthEvent) -> bytes:
    """The ``/log`` (foxglove.Log) message of a health event."""
    sec, nsec = divmod(ev.t_ns, 1_000_000_000)
    rest = json_object((("level", EVENT_LOG_LEVEL.get(ev.kind, LOG_WARNING)),
                        ("message", f"{ev.kind}: {ev.detail}"), ("name", ev.source),
                        ("file", ""), ("line", 0)))
    return b'{"timestamp":{"sec":%d,"nsec":%d},' % (sec, nsec) + rest[1:]


def snapshot_json(s: HealthSnapshot) -> bytes:
    return json_object((("t_ns", s.t_ns), ("counters", s.counters), ("rates_hz", s.rates_hz),
                        ("stale", list(s.stale)), ("residual_rms_kpa", s.residual_rms_kpa)))


def record_messages(record: Any) -> list[tuple[str, bytes]]:
    """(topic, JSON bytes) of every message the MCAP log writes for ``record`` on a topic the
    live view publishes; [] for anything else."""
    kind = type(record)
    if kind is ChamberEstimate:
        return [(chamber_topic(record.chamber_id), estimate_json(record))]
    if kind is Estimate:
        return [(ekf_topic(record.chamber_id), json_object(estimate_pairs(record)))]
    if kind is PressureSample:
        topic = (TOPIC_SUPPLY if record.chamber_id is None
                 else chamber_signal_topic(record.chamber_id))
        return [(topic, pressure_json(record))]
    if kind is TreadleSample:
        return [(TOPIC_TREADLE, treadle_json(record))]
    if kind is FaultEdge:
        return [(TOPIC_FAULTS, json_value(edge_dict(record)).encode()),
                (TOPIC_LOG, edge_log_json(record))]
    if kind is ApplicationReport:
        return [(TOPIC_APPLICATIONS, json_value(application_dict(record)).encode())]
    if kind is HealthEvent:
        return [(TOPIC_EVENTS, event_json(record)), (TOPIC_LOG, event_log_json(record))]
    if kind is HealthSnapshot:
        return [(TOPIC_STATUS, snapshot_json(record))]
    return []


def _sample_topic(record: Any) -> str | None:
    """The decimation key (its topic) of a 1 kHz record, None for any other record."""
    kind = type(record)
    if kind is ChamberEstimate:
        return chamber_topic(record.chamber_id)
    if kind is PressureSample:
        return (TOPIC_SUPPLY if record.chamber_id is None
                else chamber_signal_topic(record.chamber_id))
    if kind is TreadleSample:
        return TOPIC_TREADLE
    return None


_ALWAYS = frozenset((Estimate, FaultEdge, ApplicationReport, HealthEvent, HealthSnapshot))


class FoxgloveLive:
    """The Foxglove live view: :meth:`publish_many` records from the pipeline thread.

    Parameters
    ----------
    host, port : where foxglove-sdk's WebSocket server listens. Default 127.0.0.1:8766; port 0
        picks a free port (:attr:`port` has it after :meth:`start`).
    vehicle : the vehicle config: its chambers' topics are advertised at start (others appear
        when their first record arrives) and its name is the server's name.
    chambers : chamber ids to advertise (default: the vehicle's).
    sample_rate_hz : decimated messages per second of frame time on each 1 kHz topic [Hz].
    allow_non_loopback : permit a host other than loopback (no authentication: see the
        module docstring).
    ingress_capacity : records publish() may queue ahead of the worker.
    message_backlog : messages foxglove-sdk buffers per client before dropping the oldest.
    warn : where warnings go (one line each, at most one per kind per
        :data:`WARNING_PERIOD_S`); default stderr.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 vehicle: VehicleConfig | None = None, chambers: Sequence[str] = (),
                 sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ,
                 allow_non_loopback: bool = False,
                 ingress_capacity: int = DEFAULT_INGRESS_CAPACITY,
                 message_backlog: int = DEFAULT_MESSAGE_BACKLOG,
                 warn: Callable[[str], None] | None = None) -> None:
        if not is_loopback(host) and not allow_non_loopback:
            raise ConfigError(
                f"the Foxglove live view would bind {host or 'all interfaces'!s}, which is not "
                "loopback; foxglove-sdk's server has no authentication, so anyone who can "
                "reach it sees the data. Use 127.0.0.1 (and an SSH tunnel), or allow it "
                "explicitly")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ConfigError(f"Foxglove port must be 0..65535, got {port!r}")
        for name, value in (("ingress_capacity", ingress_capacity),
                            ("message_backlog", message_backlog)):
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"Foxglove {name} must be an integer >= 1, got {value!r}")
        if not (isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz)
                and sample_rate_hz > 0):
            raise ConfigError(f"Foxglove sample rate must be a finite number > 0 Hz, got "
                              f"{sample_rate_hz!r}")
        self.host = host
        self.port = port
        self.sample_rate_hz = float(sample_rate_hz)
        if not chambers and vehicle is not None:
            chambers = [c.id for c in vehicle.chambers]
        self.chambers = tuple(str(c) for c in chambers)
        self.message_backlog = message_backlog
        self._server_name = (f"airbrake-diag {__version__}"
                             + (f" {vehicle.name}" if vehicle is not None else ""))
        self._warn_out = warn or (lambda text: print(text, file=sys.stderr, flush=True))

        # publisher side (one thread)
        self._decimator = SampleDecimator(self.sample_rate_hz)
        self._ingress: deque[Any] = deque()
        self._ingress_capacity = ingress_capacity
        self._wake = threading.Event()
        self._running = False
        self._queued = 0
        self._decimated = 0
        self._ingress_drops = 0

        # worker side
        self._fg: Any = None          # the foxglove module
        self._context: Any = None
        self._server: Any = None
        self._channels: dict[str, Any] = {}
        self._counters = {"records": 0, "logged": 0, "skipped_unsubscribed": 0,
                          "encode_errors": 0, "log_errors": 0}
        self._logged_per_topic: dict[str, int] = {}
        self._last_warning: dict[str, float] = {}
        self._thread: threading.Thread | None = None
        self._stop_flag = False

    # ------------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        """``ws://host:port`` for Foxglove's "Open connection" (after :meth:`start`)."""
        host = self.host if self.host else "0.0.0.0"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"ws://{host}:{self.port}"

    @property
    def running(self) -> bool:
        return self._running and self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start foxglove-sdk's server and the worker thread; returns once listening.

        Raises
        ------
        ConfigError
            foxglove-sdk is not installed.
        StreamError
            It cannot listen (address in use, not an address here) or was already started.
        """
        if self._thread is not None:
            raise StreamError("the Foxglove live view was already started")
        try:
            import foxglove
        except ImportError as exc:
            raise ConfigError("the Foxglove live view needs foxglove-sdk: pip install "
                              "'airbrake-diag[foxglove]' (or 'foxglove-sdk>=0.30')") from exc
        self._fg = foxglove
        self._context = foxglove.Context()
        for topic, schema_name in live_topics(self.chambers).items():
            self._channel(topic, schema_name)
        try:
            self._server = foxglove.start_server(
                name=self._server_name, host=self.host, port=self.port,
                context=self._context, message_backlog_size=self.message_backlog)
        except Exception as exc:  # noqa: BLE001 - the SDK raises RuntimeError and others
            self._close_channels()
            raise StreamError(f"cannot listen on {self.host}:{self.port}: {exc}") from exc
        self.port = self._server.port
        self._running = True
        self._thread = threading.Thread(target=self._worker, name="foxglove", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Stop taking records, let the worker log what is queued, stop the server (the port
        is free when this returns) and close the channels. Returns whether the worker ended
        within ``timeout_s``. Safe to call twice."""
        self._running = False
        thread = self._thread
        ended = True
        if thread is not None:
            self._stop_flag = True
            self._wake.set()
            thread.join(timeout_s)
            ended = not thread.is_alive()
        server, self._server = self._server, None
        if server is not None:
            server.stop()
            _wait_port_closed(self.host, self.port, timeout_s)
        self._close_channels()
        return ended

    def __enter__(self) -> FoxgloveLive:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ publisher side
    def publish(self, record: Any) -> bool:
        """Offer one record; never blocks. Call from one thread (the decimator is not locked).

        Fault edges, application reports, EKF updates, health events and snapshots are always
        queued; the 1 kHz records when due by frame time on their topic; anything else is
        ignored. Returns whether the record was queued (False: not a live-view record,
        decimated, not running, or the ingress full, which is counted and warned about).
        """
        if not self._running:
            return False
        if type(record) not in _ALWAYS:
            topic = _sample_topic(record)
            if topic is None:
                return False
            if not self._decimator.due(topic, record.t_ns):
                self._decimated += 1
                return False
        if len(self._ingress) >= self._ingress_capacity:
            self._ingress_drops += 1
            self._warn("ingress", f"foxglove live view: the worker is behind; "
                                  f"{self._ingress_drops} records dropped so far")
            return False
        self._ingress.append(record)
        self._queued += 1
        if not self._wake.is_set():
            self._wake.set()
        return True

    def publish_many(self, records: Iterable[Any]) -> int:
        """:meth:`publish` each of ``records`` (a pipeline step's list); returns how many
        were queued."""
        n = 0
        for r in records:
            if self.publish(r):
                n += 1
        return n

    def stats(self) -> dict[str, Any]:
        """Counters (a snapshot; safe from any thread): records queued, decimated away and
        dropped at the ingress; records the worker handled, messages logged (in total and per
        topic), skipped because no client subscribed, encode and log errors; the topics a
        client subscribes to now."""
        out: dict[str, Any] = dict(self._counters)
        out["queued"] = self._queued
        out["decimated"] = self._decimated
        out["ingress_drops"] = self._ingress_drops
        out["ingress_queued"] = len(self._ingress)
        out["logged_per_topic"] = dict(self._logged_per_topic)
        channels = dict(self._channels)
        subscribed = []
        if self._server is not None:
            for topic, ch in channels.items():
                try:
                    if ch.has_sinks():
                        subscribed.append(topic)
                except Exception:  # noqa: BLE001 - a closed channel
                    pass
        out["subscribed"] = sorted(subscribed)
        out["topics"] = sorted(channels)
        return out

    # ------------------------------------------------------------------ worker
    def _channel(self, topic: str, schema_name: str) -> Any:
        fg = self._fg
        ch = fg.Channel(topic, message_encoding="json", context=self._context,
                        schema=fg.Schema(name=schema_name, encoding="jsonschema",
                                         data=schema_json(schema_name)))
        self._channels[topic] = ch
        return ch

    def _close_channels(self) -> None:
        channels, self._channels = self._channels, {}
        for ch in channels.values():
            try:
                ch.close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass

    def _worker(self) -> None:
        ingress, wake = self._ingress, self._wake
        while True:
            wake.wait(WORKER_POLL_S)
            wake.clear()  # before draining: a record appended after this wakes us again
            while ingress:
                self._log(ingress.popleft())
            if self._stop_flag:
                return

    def _log(self, record: Any) -> None:
        self._counters["records"] += 1
        try:
            messages = record_messages(record)
        except (TypeError, ValueError, AttributeError, KeyError, OverflowError) as exc:
            self._counters["encode_errors"] += 1
            self._warn("encode", f"foxglove live view: cannot encode a "
                                 f"{type(record).__name__} ({self._counters['encode_errors']} "
                                 f"so far): {exc}")
            return
        t_ns = record.t_ns
        for topic, data in messages:
            ch = self._channels.get(topic)
            try:
                if ch is None:
                    ch = self._channel(topic, _schema_of_topic(topic))
                if not ch.has_sinks():
                    self._counters["skipped_unsubscribed"] += 1
                    continue
                ch.log(data, log_time=t_ns)
            except Exception as exc:  # noqa: BLE001 - the live view must not stop the daemon
                self._counters["log_errors"] += 1
                self._warn("log", f"foxglove live view: cannot log on {topic} "
                                  f"({self._counters['log_errors']} so far): {exc}")
                continue
            self._counters["logged"] += 1
            self._logged_per_topic[topic] = self._logged_per_topic.get(topic, 0) + 1

    def _warn(self, kind: str, text: str) -> None:
        now = time.monotonic()
        last = self._last_warning.get(kind)
        if last is None or now - last >= WARNING_PERIOD_S:
            self._last_warning[kind] = now
            try:
                self._warn_out(text)
            except Exception:  # noqa: BLE001 - a broken warning sink must not stop the view
                pass


def _wait_port_closed(host: str, port: int, timeout_s: float) -> None:
    """Wait until nothing accepts on (host, port): the SDK's server stops its listener
    asynchronously, and callers rely on the port being free when stop() returns."""
    import socket

    if not port:
        return
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            socket.create_connection((host, port), timeout=0.2).close()
        except OSError:
            return
        time.sleep(0.02)


class FanOut:
    """Several record sinks (e.g. the alert stream and the Foxglove live view) behind one
    ``publish_many``, for a caller that takes one (``Daemon(stream=...)``, ``on_records``).
    Every sink gets every list, even when one raises; the first error is raised after."""

    def __init__(self, *sinks: Any) -> None:
        self.sinks = tuple(s for s in sinks if s is not None)

    def publish_many(self, records: list) -> int:
        taken = 0
        error: Exception | None = None
        for sink in self.sinks:
            try:
                taken += sink.publish_many(records)
            except Exception as exc:  # noqa: BLE001 - the others still get the records
                error = error or exc
        if error is not None:
            raise error
        return taken


def _schema_of_topic(topic: str) -> str:
    """Schema name of a topic of a chamber not advertised at start."""
    if topic.startswith("/signals/chamber/"):
        return SCHEMA_OF_KIND["chamber_signal"]
    if topic.startswith("/chamber/"):
        return SCHEMA_OF_KIND["chamber"]
    if topic.startswith("/diag/") and topic.endswith("/ekf"):
        return SCHEMA_OF_KIND["ekf"]
    raise KeyError(topic)


__all__ = ["DEFAULT_PORT", "DEFAULT_SAMPLE_RATE_HZ", "FanOut", "FoxgloveLive", "live_topics",
           "record_messages", "schema_json"]
