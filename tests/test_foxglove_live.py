"""The Foxglove live view (foxglove-sdk's WebSocket server) with a real protocol client.

A recorded fault log (replay_logs/pushrod_50mm.mcap) runs through Pipeline + Diagnostics
(``replay_frames``, which also writes the MCAP log of the same records); every record list goes
to :meth:`FoxgloveLive.publish_many`. A client speaking the Foxglove WebSocket protocol
(``websockets``; subprotocol ``foxglove.sdk.v1``, which foxglove-sdk 0.30 requires: it refuses
the older ``foxglove.websocket.v1`` with HTTP 400) subscribes to a few channels and decodes
the binary message-data frames: opcode 0x01, subscription id u32 LE, timestamp u64 LE, payload.
Everything it receives must be byte-identical to the MCAP log's message on the same topic at
the same log time, and the advertised schemas identical to the file's.
"""

from __future__ import annotations

import json
import socket
import struct
import time
from pathlib import Path

import jsonschema
import pytest

pytest.importorskip("foxglove")

from mcap.reader import make_reader  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from airbrake_diag.diagnostics.engine import Diagnostics  # noqa: E402
from airbrake_diag.errors import ConfigError  # noqa: E402
from airbrake_diag.foxglove_live import (  # noqa: E402
    DEFAULT_PORT,
    DEFAULT_SAMPLE_RATE_HZ,
    FanOut,
    FoxgloveLive,
    live_topics,
)
from airbrake_diag.io.mcap_log import McapLog  # noqa: E402
from airbrake_diag.pipeline import Pipeline  # noqa: E402
from airbrake_diag.records import ChamberEstimate, HealthEvent  # noqa: E402
from airbrake_diag.replay import open_frames, replay_frames, vehicle_from_metadata  # noqa: E402
from airbrake_diag.stream.messages import StreamError  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
PUSHROD_LOG = REPO / "replay_logs" / "pushrod_50mm.mcap"
LAYOUT = REPO / "deploy" / "foxglove" / "airbrake-layout.json"
SUBPROTOCOL = "foxglove.sdk.v1"
RATE_HZ = 20.0  # not the default: the rate is configurable
SUBSCRIBE = ("/chamber/front_left", "/diag/faults", "/diag/applications",
             "/diag/front_left/ekf", "/log")

pytestmark = pytest.mark.timeout(60)


def wait_for(condition, what: str, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol, as much as a viewer needs."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}      # topic -> advertised channel
        self.subscriptions: dict[int, str] = {}  # subscription id -> topic
        self.messages: list[tuple[str, int, bytes]] = []
        self.subprotocol = self.ws.subprotocol

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, bytes):
            assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
            sub_id, t_ns = struct.unpack_from("<IQ", frame, 1)
            self.messages.append((self.subscriptions[sub_id], t_ns, bytes(frame[13:])))
            return
        msg = json.loads(frame)
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    def pump(self, timeout_s: float) -> bool:
        """Handle one server frame; False if none arrived within ``timeout_s``."""
        try:
            frame = self.ws.recv(timeout=timeout_s)
        except TimeoutError:
            return False
        self._handle(frame)
        return True

    def wait_advertised(self, topics) -> None:
        deadline = time.monotonic() + 5.0
        while not set(topics) <= set(self.channels):
            missing = set(topics) - set(self.channels)
            assert time.monotonic() < deadline, f"not advertised: {missing}"
            self.pump(0.1)

    def subscribe(self, topics) -> None:
        subs = []
        for i, topic in enumerate(topics, start=1):
            self.subscriptions[i] = topic
            subs.append({"id": i, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def drain(self, quiet_s: float = 0.5) -> None:
        while self.pump(quiet_s):
            pass

    def received(self, topic: str) -> list[tuple[int, bytes]]:
        return [(t, d) for tp, t, d in self.messages if tp == topic]



def open_client(url: str):
    return connect(url, subprotocols=[SUBPROTOCOL], proxy=None, open_timeout=5,
                   close_timeout=1, max_size=None, max_queue=None)


def mcap_contents(path: Path) -> tuple[dict, dict]:
    """((topic, log_time) -> [data]) and topic -> (schema name, schema text) of a file, read
    with the mcap package's reader."""
    by_key: dict[tuple[str, int], list[bytes]] = {}
    schemas: dict[str, tuple[str, str]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            by_key.setdefault((channel.topic, message.log_time), []).append(message.data)
            if schema is not None:
                schemas[channel.topic] = (schema.name, schema.data.decode())
    return by_key, schemas


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """The fault log through Pipeline + Diagnostics, to the live view and an MCAP log."""
    source = open_frames(PUSHROD_LOG)
    vehicle = vehicle_from_metadata(source.metadata, str(PUSHROD_LOG))[0]
    out = tmp_path_factory.mktemp("foxglove") / "replayed.mcap"
    live = FoxgloveLive("127.0.0.1", 0, vehicle=vehicle, sample_rate_hz=RATE_HZ,
                        message_backlog=16384)
    live.start()
    try:
        with open_client(live.url) as ws:
            client = FoxgloveClient(ws)
            client.wait_advertised(SUBSCRIBE)
            client.subscribe(SUBSCRIBE)
            wait_for(lambda: set(SUBSCRIBE) <= set(live.stats()["subscribed"]),
                     "the subscriptions to reach the server")
            log = McapLog.open(out, vehicle)
            try:
                summary = replay_frames(source.frames, Pipeline(vehicle), log,
                                        diagnostics=Diagnostics(vehicle),
                                        on_records=live.publish_many)
            finally:
                log.close()
            wait_for(lambda: (st := live.stats())["records"] == st["queued"],
                     "the worker to catch up")
            client.drain()
            stats = live.stats()
    finally:
        live.stop()
    by_key, schemas = mcap_contents(out)
    return {"client": client, "stats": stats, "summary": summary, "mcap": by_key,
            "schemas": schemas, "vehicle": vehicle}


def test_client_gets_the_pushrod_fault_edge(live_run):
    client = live_run["client"]
    assert client.subprotocol == SUBPROTOCOL
    assert client.server_info["name"].startswith("airbrake-diag ")
    faults = client.received("/diag/faults")
    assert len(faults) == 1, faults
    t_ns, data = faults[0]
    edge = json.loads(data)
    assert (edge["code"], edge["chamber"], edge["edge"], edge["severity"]) == (
        "PUSHROD_OUT_OF_ADJUSTMENT", "front_left", "raised", "red")
    assert edge["t_ns"] == t_ns  # the message timestamp is the frame time of the edge
    # and the same edge on /log, as an ERROR (foxglove.LogLevel 4)
    logs = [json.loads(d) for t, d in client.received("/log") if t == t_ns]
    assert [(m["level"], m["name"]) for m in logs] == [(4, "front_left")]
    assert logs[0]["message"].startswith("RAISED PUSHROD_OUT_OF_ADJUSTMENT front_left")
    # all three applications of the inspection sequence
    assert len(client.received("/diag/applications")) == 3


def test_chamber_messages_are_decimated_by_frame_time(live_run):
    client, summary = live_run["client"], live_run["summary"]
    times = [t for t, _ in client.received("/chamber/front_left")]
    span_s = (summary.last_t_ns - summary.first_t_ns) * 1e-9
    assert span_s > 10.0
    # the replay runs faster than real time: the rate is by frame time, not wall time
    rate_hz = len(times) / span_s
    assert abs(rate_hz - RATE_HZ) <= 0.05 * RATE_HZ, (len(times), span_s)
    gaps = [b - a for a, b in zip(times[:-1], times[1:], strict=True)]
    assert min(gaps) > 0
    assert max(gaps) < 2e9 / RATE_HZ
    # nothing dropped on the way: every due record was logged and arrived
    stats = live_run["stats"]
    assert stats["ingress_drops"] == 0 and stats["log_errors"] == 0
    assert stats["encode_errors"] == 0
    assert stats["logged_per_topic"]["/chamber/front_left"] == len(times)
    # topics nobody subscribed to cost no encoding on the wire
    assert stats["skipped_unsubscribed"] > 0
    assert "/signals/treadle" not in stats["logged_per_topic"]


def test_ekf_estimates_are_not_decimated(live_run):
    client, mcap = live_run["client"], live_run["mcap"]
    in_log = sum(len(v) for (topic, _), v in mcap.items() if topic == "/diag/front_left/ekf")
    assert in_log > 500
    assert len(client.received("/diag/front_left/ekf")) == in_log


def test_live_messages_and_schemas_are_the_mcap_logs(live_run):
    """One layout for both: same topics, schemas and bytes as the recorded file."""
    client, mcap, schemas = live_run["client"], live_run["mcap"], live_run["schemas"]
    assert len(client.messages) > 1000
    for topic, t_ns, data in client.messages:
        assert data in mcap.get((topic, t_ns), []), (topic, t_ns, data[:120])
    for topic in SUBSCRIBE:
        ch = client.channels[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert (ch["schemaName"], ch["schema"]) == schemas[topic], topic
    # everything the view advertises at start is a topic the log has, with the same schema
    for topic in live_topics(c.id for c in live_run["vehicle"].chambers):
        ch = client.channels[topic]
        if topic in schemas:
            assert (ch["schemaName"], ch["schema"]) == schemas[topic], topic
        else:  # a topic this log never wrote (no health event of that kind): still valid
            assert topic in ("/health/events",), topic
    # payloads validate against the advertised schema
    chamber_schema = json.loads(client.channels["/chamber/front_left"]["schema"])
    for _, data in client.received("/chamber/front_left")[:50]:
        jsonschema.validate(json.loads(data), chamber_schema)


def _panel_ids(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panel_ids(node["first"]) + _panel_ids(node["second"])


def _layout_topic_paths(layout: dict) -> list[str]:
    paths = []
    for panel_id, config in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "Plot":
            paths += [p["value"] for p in config["paths"]]
        elif kind == "RawMessages":
            paths.append(config["topicPath"])
        elif kind == "Log":
            paths.append(config["topicToRender"])
        else:
            raise AssertionError(f"unexpected panel {panel_id}")
    return paths


def test_shipped_layout_references_only_published_topics_and_fields(live_run):
    layout = json.loads(LAYOUT.read_text())
    assert set(_panel_ids(layout["layout"])) == set(layout["configById"])
    kinds = sorted(p.split("!")[0] for p in layout["configById"])
    assert kinds == ["Log", "Plot", "Plot", "Plot", "RawMessages", "RawMessages"]
    published = live_topics(c.id for c in live_run["vehicle"].chambers)
    in_file = {topic for topic, _ in live_run["mcap"]}
    client = live_run["client"]
    paths = _layout_topic_paths(layout)
    assert {"/chamber/front_left.measured_kpa", "/chamber/front_left.predicted_kpa",
            "/chamber/front_left.residual_kpa", "/diag/front_left/ekf.stroke_mm",
            "/diag/front_left/ekf.flow_scale", "/log", "/diag/faults",
            "/diag/applications"} <= set(paths)
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in published, path
        assert topic in in_file, path
        if field:
            props = json.loads(client.channels[topic]["schema"])["properties"]
            assert field in props, path


def test_shipped_layout_uses_foxglove_config_keys():
    """The panel config keys are the ones foxglove-sdk's layout model knows (no typos)."""
    import foxglove.layouts as fl

    def keys(obj) -> set[str]:
        return set(obj._to_dict())

    allowed = {"Plot": keys(fl.PlotConfig()), "RawMessages": keys(fl.RawMessagesConfig()),
               "Log": keys(fl.LogConfig())}
    series_keys = keys(fl.PlotSeries())
    axis_keys = keys(fl.PlotSecondaryAxis(id="x"))
    layout = json.loads(LAYOUT.read_text())
    for panel_id, config in layout["configById"].items():
        kind = panel_id.split("!")[0]
        assert set(config) - {"foxglovePanelTitle"} <= allowed[kind], panel_id
        for series in config.get("paths", []):
            assert set(series) <= series_keys, series
        for axis in config.get("secondaryAxes", []):
            assert set(axis) <= axis_keys, axis
        ids = {a["id"] for a in config.get("secondaryAxes", [])}
        assert {s["yAxisId"] for s in config.get("paths", []) if "yAxisId" in s} <= ids


@pytest.mark.parametrize("host", ["0.0.0.0", "", "::", "192.168.1.10", "truck.example"])
def test_non_loopback_host_is_refused(host):
    with pytest.raises(ConfigError, match="no authentication"):
        FoxgloveLive(host, 0)
    FoxgloveLive(host, 0, allow_non_loopback=True)  # explicit: allowed (not started here)


def test_defaults():
    live = FoxgloveLive()
    assert (live.host, live.port, live.sample_rate_hz) == ("127.0.0.1", DEFAULT_PORT, 50.0)
    assert DEFAULT_SAMPLE_RATE_HZ == 50.0
    for bad in ({"sample_rate_hz": 0}, {"sample_rate_hz": float("nan")}, {"port": 70000}):
        with pytest.raises(ConfigError):
            FoxgloveLive(**bad)


def _estimate(t_ns: int) -> ChamberEstimate:
    return ChamberEstimate(t_ns, "front_left", 500.0, 498.5, 1.5, 44.0, "apply", 2, 690.0,
                           False)


def test_publish_decimates_1khz_records_to_the_default_rate():
    live = FoxgloveLive("127.0.0.1", 0)
    assert live.publish_many([_estimate(1_000_000)]) == 0  # not started: nothing taken
    live.start()
    try:
        t0 = 1_700_000_000_000_000_000
        taken = live.publish_many(_estimate(t0 + i * 1_000_000) for i in range(2000))
        assert taken == 100  # 2 s of frame time at 50 Hz
        assert live.publish_many([HealthEvent(t0, "stale", "supply", "no frames"),
                                  object(), "not a record"]) == 1
        wait_for(lambda: live.stats()["records"] == 101, "the worker")
        stats = live.stats()
        assert stats["decimated"] == 1900
        assert stats["logged"] == 0  # no client: nothing encoded onto the wire
    finally:
        assert live.stop()


def test_stop_releases_the_port():
    live = FoxgloveLive("127.0.0.1", 0)
    live.start()
    port = live.port
    assert port != 0
    with socket.create_connection(("127.0.0.1", port), timeout=2):
        pass
    assert live.stop()
    assert live.stop()  # twice is fine
    with pytest.raises(ConnectionRefusedError):  # nobody listens any more
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    with socket.socket() as s:
        # SO_REUSEADDR as any server sets it: the connection above left a TIME_WAIT entry
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()
    again = FoxgloveLive("127.0.0.1", port)
    again.start()
    try:
        assert again.port == port
    finally:
        again.stop()


def test_port_in_use_is_a_stream_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        live = FoxgloveLive("127.0.0.1", s.getsockname()[1])
        with pytest.raises(StreamError, match="cannot listen"):
            live.start()
        live.stop()


def test_fan_out_gives_every_sink_every_list():
    class Sink:
        def __init__(self, fail: bool = False) -> None:
            self.lists, self.fail = [], fail

        def publish_many(self, records):
            self.lists.append(records)
            if self.fail:
                raise RuntimeError("broken sink")
            return len(records)

    bad, good = Sink(fail=True), Sink()
    fan = FanOut(None, bad, good)
    assert FanOut(good).publish_many([1, 2]) == 2
    with pytest.raises(RuntimeError, match="broken sink"):
        fan.publish_many([3])
    assert good.lists == [[1, 2], [3]] and bad.lists == [[3]]
