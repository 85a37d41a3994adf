"""The MCAP log: topics and schemas, exact frame round trip, metadata, flush, determinism.

Every file written here is also checked by an independent implementation: the mcap package's
reader (messages, schemas) and ``pymcap-cli doctor`` (container structure, indexes, CRCs,
statistics), which must report no error and no warning.
"""

from __future__ import annotations

import io
import json
import math
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, make_reader

from airbrake_diag.errors import LogFormatError
from airbrake_diag.io.mcap_log import (
    SCHEMAS,
    TOPIC_EVENTS,
    TOPIC_FRAMES,
    TOPIC_LOG,
    TOPIC_STATUS,
    McapLog,
    iter_messages,
    json_object,
    read_frames,
    read_metadata,
)
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.records import (
    ChamberEstimate,
    HealthEvent,
    PressureSample,
    RawFrame,
    TreadleSample,
)
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import load_vehicle

PYMCAP_CLI = Path(sys.executable).with_name("pymcap-cli")


# ------------------------------------------------------------------ helpers (also used by
# test_replay.py and test_recover.py)
#: pymcap-cli's doctor command on several files in one process (its imports take seconds):
#: the function the ``pymcap-cli doctor`` command runs; its return value is the exit status.
_DOCTOR_BATCH = """
import sys
from pymcap_cli.cmd.doctor_cmd import doctor
for path in sys.argv[1:]:
    print("BEGIN", path, flush=True)
    print("EXIT", doctor(path, format="jsonl"), flush=True)
"""


def _check_doctor_report(path: str, lines: list[str], status: int, err: str) -> None:
    records = [json.loads(line) for line in lines if line.startswith("{")]
    bad = [r for r in records if r["type"] == "finding" and r["severity"] != "info"]
    summary = [r for r in records if r["type"] == "summary"]
    assert status == 0, f"doctor {path}: exit {status}\n{lines}\n{err}"
    assert not bad, f"doctor {path}: {bad}"
    assert len(summary) == 1 and summary[0]["errors"] == summary[0]["warnings"] == 0, lines


def doctor(*paths: Path) -> None:
    """Check MCAP files with pymcap-cli's doctor: exit status 0, no error, no warning.

    The first file goes through the installed ``pymcap-cli doctor --format jsonl FILE``
    command, the others through the same command function in one batch process (run in
    parallel with the first)."""
    if not PYMCAP_CLI.exists():
        pytest.skip("pymcap-cli (test extra) is not installed")
    pipe = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    cli = subprocess.Popen([str(PYMCAP_CLI), "doctor", "--format", "jsonl", str(paths[0])],
                           **pipe)
    batch = (subprocess.Popen([sys.executable, "-c", _DOCTOR_BATCH, *map(str, paths[1:])],
                              **pipe) if len(paths) > 1 else None)
    out, err = cli.communicate(timeout=300)
    _check_doctor_report(str(paths[0]), out.splitlines(), cli.returncode, err)
    if batch is None:
        return
    out, err = batch.communicate(timeout=300)
    assert batch.returncode == 0, err
    checked, current, lines = [], None, []
    for line in out.splitlines():
        if line.startswith("BEGIN "):
            current, lines = line[6:], []
        elif line.startswith("EXIT "):
            _check_doctor_report(current, lines, int(line[5:]), err)
            checked.append(current)
        else:
            lines.append(line)
    assert checked == [str(p) for p in paths[1:]], out


def library_messages(path: Path) -> list[tuple[str, int, int, int, bytes, str, bytes]]:
    """(topic, log_time, publish_time, sequence, data, schema name, schema) of every message,
    in file order, read by the mcap package."""
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data,
                 s.name if s else "", s.data if s else b"")
                for s, c, m in make_reader(f, validate_crcs=True).iter_messages(
                    log_time_order=False)]


def validate(instance, schema: dict, where: str = "$") -> None:
    """The subset of JSON Schema our schemas use (type, properties, required,
    additionalProperties, items, oneOf/const, minimum, maximum); jsonschema too if present."""
    types = schema.get("type")
    if types is not None:
        names = types if isinstance(types, list) else [types]
        ok = {"object": isinstance(instance, dict), "array": isinstance(instance, list),
              "string": isinstance(instance, str), "boolean": isinstance(instance, bool),
              "null": instance is None,
              "integer": isinstance(instance, int) and not isinstance(instance, bool),
              "number": isinstance(instance, (int, float)) and not isinstance(instance, bool)}
        assert any(ok[n] for n in names), f"{where}: {instance!r} is not {names}"
    if "oneOf" in schema:
        assert sum(1 for s in schema["oneOf"] if s.get("const") == instance) == 1, where
    if "minimum" in schema:
        assert instance >= schema["minimum"], where
    if "maximum" in schema:
        assert instance <= schema["maximum"], where
    if isinstance(instance, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            assert key in instance, f"{where}: missing {key!r}"
        extra = schema.get("additionalProperties", True)
        for key, value in instance.items():
            if key in props:
                validate(value, props[key], f"{where}.{key}")
            else:
                assert extra is not False, f"{where}: unexpected {key!r}"
                if isinstance(extra, dict):
                    validate(value, extra, f"{where}.{key}")
    if isinstance(instance, list) and "items" in schema:
        for k, value in enumerate(instance):
            validate(value, schema["items"], f"{where}[{k}]")


def strict_json(data: bytes):
    """json.loads that rejects NaN and Infinity (not JSON)."""
    def reject(token):
        raise ValueError(f"{token} is not JSON")

    return json.loads(data, parse_constant=reject)


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def sim(vehicle):
    """snap_100 at 200 Hz: 601 samples, 1803 frames."""
    return simulate_frames(vehicle, build_scenario("snap_100", vehicle.model, rate_hz=200.0))


@pytest.fixture(scope="module")
def records(vehicle, sim):
    pipeline = Pipeline(vehicle)
    return [pipeline.step(f) for f in sim.frames]


def write_log(path: Path, vehicle, frames, steps=None, **kwargs) -> dict[str, int]:
    with McapLog.open(path, vehicle, "test-1.0", {"source": "test"}, **kwargs) as log:
        for k, frame in enumerate(frames):
            log.write_frame(frame)
            if steps is not None and steps[k]:
                log.write_records(steps[k])
    return log.counts


@pytest.fixture(scope="module")
def run_log(tmp_path_factory, vehicle, sim, records):
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    counts = write_log(path, vehicle, sim.frames, records)
    return path, counts


# ------------------------------------------------------------------ tests
def test_every_topic_has_a_json_schema_that_its_messages_satisfy(run_log, sim, records):
    path, counts = run_log
    messages = library_messages(path)
    topics = {m[0] for m in messages}
    assert topics == {TOPIC_FRAMES, "/signals/treadle", "/signals/supply", "/chamber/front_left",
                      "/signals/chamber/front_left", TOPIC_EVENTS, TOPIC_LOG, TOPIC_STATUS}
    flat = [r for step in records for r in step]
    assert counts[TOPIC_FRAMES] == len(sim.frames) == 1803
    assert counts["/chamber/front_left"] == sum(isinstance(r, ChamberEstimate) for r in flat)
    assert counts[TOPIC_EVENTS] == counts[TOPIC_LOG] == sum(isinstance(r, HealthEvent)
                                                             for r in flat) > 0
    assert counts[TOPIC_STATUS] >= 1
    try:
        import jsonschema
    except ImportError:
        jsonschema = None
    for topic, _, _, _, data, schema_name, schema_data in messages:
        schema = json.loads(schema_data)
        assert schema == SCHEMAS[schema_name], topic
        value = strict_json(data)
        validate(value, schema, topic)
        if jsonschema is not None:
            jsonschema.validate(value, schema)
    status = [strict_json(m[4]) for m in messages if m[0] == TOPIC_STATUS][-1]
    assert status["counters"]["frames"] > 0
    assert set(status["residual_rms_kpa"]) == {"front_left"}
    log = [strict_json(m[4]) for m in messages if m[0] == TOPIC_LOG][0]
    assert log["level"] == 2 and log["name"] == "front_left"  # the start-up resync: INFO
    assert log["timestamp"]["sec"] * 10**9 + log["timestamp"]["nsec"] == messages[
        [m[0] for m in messages].index(TOPIC_LOG)][1]


def test_times_and_sequences(run_log):
    path, _ = run_log
    per_channel: dict[str, list[int]] = {}
    for topic, log_time, publish_time, sequence, data, _, _ in library_messages(path):
        assert log_time == publish_time
        if topic != TOPIC_LOG:
            assert strict_json(data)["t_ns"] == log_time
        per_channel.setdefault(topic, []).append(sequence)
    for topic, seqs in per_channel.items():
        assert seqs == list(range(1, len(seqs) + 1)), topic


def special_frames() -> list[RawFrame]:
    """Every kind of frame a bus delivers: 0..8 data bytes, 11 and 29 bit, remote, error,
    odd interface names; times that are not multiples of a microsecond."""
    rng = random.Random(7)
    frames = [
        RawFrame(1, 0x000, b"", False, False, False, ""),
        RawFrame(2, 0x7FF, bytes(range(8)), False, False, False, "can0"),
        RawFrame(3, 0x1FFFFFFF, b"\xff" * 8, True, False, False, "vcan0"),
        RawFrame(4, 0x123, bytes(3), False, False, True, "vcan0"),  # remote, DLC 3
        RawFrame(5, 0x18FF1121, b"", True, False, True, ""),
        RawFrame(6, 0x40, bytes(8), False, True, False, "vcan0"),  # bus-off error frame
        RawFrame(7, 0x004, b"\x00\x10\x00\x00\x00\x00\x00\x00", True, True, False, ""),
        RawFrame(8, 0x18FEAE30, b"\x01\x02", True, False, False, 'we"ird\\ näme'),
    ]
    for k in range(200):
        n = rng.randint(0, 8)
        ext = rng.random() < 0.7
        frames.append(RawFrame(10_000 + 999 * k, rng.randrange(1 << (29 if ext else 11)),
                               bytes(rng.randrange(256) for _ in range(n)), ext, False,
                               False, rng.choice(["", "vcan0", "can1"])))
    frames.append(RawFrame(1_700_000_000_123_456_789, 0x0CF00400, b"\x12\x34", True, False,
                           False, "c"))
    return frames


def test_frames_round_trip_exactly(tmp_path, vehicle):
    frames = special_frames()
    path = tmp_path / "frames.mcap"
    write_log(path, vehicle, frames)
    assert list(read_frames(path)) == frames  # data bytes, flags, ids, times, channels
    # the mcap package sees the same: JSON that says the same thing
    lib = [strict_json(m[4]) for m in library_messages(path) if m[0] == TOPIC_FRAMES]
    assert [(d["t_ns"], d["id"], bytes.fromhex(d["data"]), d["dlc"], d["extended"],
             d["error"], d["remote"], d["channel"]) for d in lib] == [
        (f.t_ns, f.arbitration_id, f.data, f.dlc, f.is_extended, f.is_error, f.is_remote,
         f.channel) for f in frames]
    assert lib[1]["id_hex"] == "7FF" and lib[2]["id_hex"] == "1FFFFFFF"
    assert lib[5]["id_hex"] == "00000040"


def test_read_frames_yields_log_time_order(tmp_path, vehicle):
    """Frames that arrived out of order within a chunk come back sorted (ties in file
    order); chunks that do not overlap are streamed."""
    a, b, c = (RawFrame(t, 0x100 + k, bytes([k]), False) for k, t in enumerate((30, 10, 10)))
    path = tmp_path / "order.mcap"
    with McapLog.open(path, vehicle, "t") as log:
        for f in (a, b, c):
            log.write_frame(f)
        log.flush()
        log.write_frame(RawFrame(40, 0x200, b"", False))
    assert [f.arbitration_id for f in read_frames(path)] == [0x101, 0x102, 0x100, 0x200]


def test_metadata_records(run_log, vehicle):
    path, _ = run_log
    meta = read_metadata(path)
    assert meta["airbrake-diag"] == {"software_version": "test-1.0",
                                     "vehicle_name": vehicle.name,
                                     "vehicle_path": str(vehicle.path), "source": "test"}
    assert meta["vehicle_config"]["text"] == vehicle.text
    assert meta["model_config"]["text"] == vehicle.model_text
    assert meta["dbc"]["text"] == Path(vehicle.dbc_path).read_text()
    assert "[types.\"20\"]" in meta["chamber_types"]["text"]
    with open(path, "rb") as f:  # the mcap package finds them through the summary index
        names = [m.name for m in make_reader(f).iter_metadata()]
    assert names == ["airbrake-diag", "vehicle_config", "model_config", "dbc", "chamber_types"]


def test_extra_metadata_cannot_redefine_the_version(vehicle):
    with pytest.raises(ValueError, match="software_version"):
        McapLog(io.BytesIO(), vehicle, "1", {"software_version": "2"})


def test_same_records_give_identical_files(tmp_path, vehicle, sim, records, run_log):
    again = tmp_path / "again.mcap"
    write_log(again, vehicle, sim.frames, records)
    assert again.read_bytes() == run_log[0].read_bytes()


def test_flush_makes_everything_so_far_readable_before_close(tmp_path, vehicle, sim):
    path = tmp_path / "live.mcap"
    log = McapLog.open(path, vehicle, "t")
    for f in sim.frames[:500]:
        log.write_frame(f)
    log.flush()
    for f in sim.frames[500:600]:  # in the open chunk: not on disk yet
        log.write_frame(f)
    seen = []
    with open(path, "rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                seen.append((channel.topic, message.log_time))
        except Exception:  # noqa: BLE001 - the file has no end yet: the reader stops there
            pass
    assert seen == [(TOPIC_FRAMES, f.t_ns) for f in sim.frames[:500]]
    assert list(read_frames(path, allow_truncated=True)) == sim.frames[:500]
    with pytest.raises(LogFormatError, match="recover"):
        list(read_frames(path))  # without allow_truncated: a clear error, nothing yielded
    log.close()
    assert list(read_frames(path)) == sim.frames[:600]


def test_non_finite_numbers_are_written_as_null(tmp_path, vehicle):
    path = tmp_path / "nan.mcap"
    est = ChamberEstimate(5, "front_left", 1.0, math.nan, math.inf, 2.0, "apply", 3, 600.0,
                          False)
    ok = ChamberEstimate(6, "front_left", 1.0, 1.5, -0.5, 2.0, "apply", 3, 600.0, False)
    with McapLog.open(path, vehicle, "t") as log:
        log.write_records([est, ok, TreadleSample(7, 0x11, math.nan, 1.0, None),
                           PressureSample(8, 0x12, "supply", None, -math.inf, 3)])
    values = {m.topic: strict_json(m.data) for m in iter_messages(path)}
    bad = [strict_json(m.data) for m in iter_messages(path, ["/chamber/front_left"])][0]
    assert bad["predicted_kpa"] is None and bad["residual_kpa"] is None
    assert bad["measured_kpa"] == 1.0
    assert values["/signals/treadle"] == {"t_ns": 7, "source_address": 17, "pedal_force_n": None,
                                          "plunger_mm": 1.0, "counter": None}
    assert values["/signals/supply"]["pressure_kpa"] is None


def test_fast_and_general_encodings_agree(vehicle):
    """The per-record templates print exactly what the general encoder prints (same key
    order, same number format), so a record's bytes never depend on which path it took."""
    rng = random.Random(3)
    log = McapLog(io.BytesIO(), vehicle, "t", chunk_bytes=1 << 40)
    for _ in range(300):
        x = [rng.uniform(-1e4, 1e4) * 10 ** rng.randint(-8, 3) for _ in range(5)]
        e = ChamberEstimate(rng.randrange(1 << 62), "front_left", *x[:4], "lap",
                            rng.randint(0, 4), x[4], rng.random() < 0.5)
        fast = _encode(log, e)
        assert fast == json_object((
            ("t_ns", e.t_ns), ("chamber_id", e.chamber_id), ("measured_kpa", x[0]),
            ("predicted_kpa", x[1]), ("residual_kpa", x[2]), ("pushrod_mm", x[3]),
            ("valve_phase", "lap"), ("chamber_phase", e.chamber_phase), ("supply_kpa", x[4]),
            ("resynced", e.resynced)))
        assert strict_json(fast)["measured_kpa"] == float("%.9g" % x[0])
        s = TreadleSample(1, 0x11, x[0], x[1], rng.randint(0, 250))
        assert _encode(log, s) == json_object((
            ("t_ns", 1), ("source_address", 0x11), ("pedal_force_n", x[0]),
            ("plunger_mm", x[1]), ("counter", s.counter)))


def _encode(log: McapLog, record) -> bytes:
    """The bytes McapLog writes for one record (captured at its writer)."""
    captured = []
    inner = log._add
    log._add = lambda cid, t, data: captured.append(data)
    try:
        log.write_records([record])
    finally:
        log._add = inner
    return captured[0]


def test_an_unknown_record_type_is_logged_not_fatal(tmp_path, vehicle):
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Novel:
        t_ns: int
        score: float

    path = tmp_path / "novel.mcap"
    with McapLog.open(path, vehicle, "t") as log:
        log.write_records([Novel(5, 0.25)])
    (m,) = iter_messages(path)
    assert m.topic == "/other/Novel" and strict_json(m.data) == {"score": 0.25, "t_ns": 5}


@pytest.mark.parametrize("content", [b"", b"hello, not a log\n", b"\x89MCAP0\r\n" + b"\x00" * 3])
def test_bad_files_are_a_log_format_error(tmp_path, content):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(LogFormatError):
        list(read_frames(path))
    with pytest.raises(LogFormatError, match="cannot read"):
        list(read_frames(tmp_path / "missing.mcap"))


def test_an_mcap_without_frames_is_a_log_format_error(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/imu", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(LogFormatError, match="no /can/frames"):
        list(read_frames(path))


def test_pymcap_doctor_accepts_every_file(tmp_path, vehicle, sim, records, run_log):
    files = [run_log[0]]
    for compression in ("lz4", "none"):
        files.append(tmp_path / f"{compression}.mcap")
        write_log(files[-1], vehicle, sim.frames, records, compression=compression,
                  chunk_bytes=64 << 10)  # several chunks
    files.append(tmp_path / "special.mcap")
    write_log(files[-1], vehicle, special_frames())
    files.append(tmp_path / "empty.mcap")
    write_log(files[-1], vehicle, [])
    for path in files[1:3]:
        assert list(read_frames(path)) == sim.frames
    assert list(read_frames(files[-1])) == []
    assert os.path.getsize(files[1]) < os.path.getsize(files[2]) / 3  # lz4 compresses JSON
    doctor(*files)


def test_a_corrupt_chunk_is_an_error_not_a_silent_gap(tmp_path, vehicle, sim):
    path = tmp_path / "flipped.mcap"
    with McapLog.open(path, vehicle, "t") as log:
        for f in sim.frames:
            log.write_frame(f)
    data = bytearray(path.read_bytes())
    at = data.index(b"zstd") + 40  # inside the compressed records of the chunk
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(LogFormatError, match="corrupt"):
        list(read_frames(path))


# ------------------------------------------------------------------ the compiled frame reader
def _python_frames(path, monkeypatch, **kwargs):
    """read_frames with the compiled chunk reader switched off (the Python parser only)."""
    import airbrake_diag.io.mcap_log as mcap_log_module

    with monkeypatch.context() as m:
        m.setattr(mcap_log_module, "_frames_of_chunk", lambda raw, cid: None)
        return _frames_or_error(path, **kwargs)


def _frames_or_error(path, **kwargs):
    try:
        return list(read_frames(path, **kwargs))
    except LogFormatError as exc:
        return ("error", str(exc))


#: /can/frames messages that are valid frames in another layout than write_frame's, or
#: are not frames: the compiled reader hands them to the Python parser, and the results agree.
ODD_FRAME_MESSAGES = [
    b'{"t_ns": 5, "id": 1, "id_hex": "1", "dlc": 1, "data": "ab", "extended": false, '
    b'"error": false, "remote": false, "channel": "x"}',
    b'{"id":2,"t_ns":6,"id_hex":"2","dlc":0,"data":"","extended":false,"error":false,'
    b'"remote":false,"channel":""}',
    b'{"t_ns":7,"id":3,"id_hex":"3","dlc":1,"data":"AB","extended":false,"error":false,'
    b'"remote":false,"channel":"x"}',  # upper-case data: json path, bytes.fromhex
    b'{"t_ns":8,"id":4,"id_hex":"4","dlc":1,"data":"ab","extended":false,"error":false,'
    b'"remote":false,"channel":"a b"}',  # a blank in the name
    b'{"t_ns":12345678901234567890,"id":5,"id_hex":"5","dlc":0,"data":"","extended":false,'
    b'"error":false,"remote":false,"channel":""}',  # 20 digits
    b'{"t_ns":9,"id":6,"id_hex":"6","dlc":1,"data":"abc","extended":false,"error":false,'
    b'"remote":false,"channel":""}',  # odd hex: an error
    b'{"t_ns":9,"id":7,"id_hex":"7","dlc":2,"data":"ab","extended":false,"error":false,'
    b'"remote":false,"channel":""}',  # dlc mismatch: an error
    b'{"t_ns":9,"id":8,"id_hex":"8","dlc":1,"data":"ab","extended":1,"error":false,'
    b'"remote":false,"channel":""}',  # wrong type: an error
    b'not json',
]


def test_compiled_frame_reader_equals_the_python_parser(tmp_path, vehicle, monkeypatch):
    frames = special_frames()
    rng = random.Random(3)
    for extra in [[], *[[m] for m in ODD_FRAME_MESSAGES], ODD_FRAME_MESSAGES[:5]]:
        path = tmp_path / "odd.mcap"
        with McapLog.open(path, vehicle, "t") as log:
            other = log.add_topic("/other", "airbrake_diag.HealthEvent")
            for k, f in enumerate(frames):
                log.write_frame(f)
                if k % 7 == 0:
                    log.write_raw(other, f.t_ns, b'{"t_ns":1}')
                if k == 100:
                    for m in extra:
                        log.write_raw(log.topics[TOPIC_FRAMES], f.t_ns, m)
                if rng.random() < 0.05:
                    log.flush()  # chunk boundaries anywhere
        assert _frames_or_error(path) == _python_frames(path, monkeypatch), extra
    # a replay log (frames and records, many chunks) and a truncated file
    for path in sorted((Path(__file__).resolve().parent.parent / "replay_logs").glob("*.mcap")):
        fast = _frames_or_error(path)
        assert isinstance(fast, list) and fast == _python_frames(path, monkeypatch)
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[:len(data) * 2 // 3])
    assert _frames_or_error(cut, allow_truncated=True) == _python_frames(
        cut, monkeypatch, allow_truncated=True)
    assert _frames_or_error(cut)[0] == "error"


def test_compiled_frame_reader_on_random_json(tmp_path, vehicle, monkeypatch):
    """Frame messages with random single-byte damage: the same frames or the same error."""
    rng = random.Random(11)
    good = special_frames()[:40]
    for trial in range(30):
        path = tmp_path / f"fuzz{trial}.mcap"
        with McapLog.open(path, vehicle, "t") as log:
            cid = log.topics[TOPIC_FRAMES]
            for f in good:
                log.write_frame(f)
            buf = io.BytesIO()
            probe = McapLog(buf, vehicle, "t")
            probe.write_frame(good[rng.randrange(len(good))])
            text = bytearray(_last_message(probe))
            at = rng.randrange(len(text))
            text[at] = rng.choice(b'0129af"{},:-. \\tnx')
            log.write_raw(cid, 10**9, bytes(text))
        assert _frames_or_error(path) == _python_frames(path, monkeypatch), bytes(text)


def _last_message(log: McapLog) -> bytes:
    log.close()
    return [m for m in iter_messages_of(log)][-1]


def iter_messages_of(log: McapLog) -> list[bytes]:
    raw = log._w._stream.getvalue()
    return [m.data for _, _, m in make_reader(io.BytesIO(raw)).iter_messages()]


def test_message_indexes_and_sequences_of_assembled_chunks(tmp_path, vehicle):
    """Chunks assembled in one compiled call: per-channel sequence numbers count on across
    chunks, the message indexes (read by the mcap package's indexed reader) put messages in
    log-time order with ties in file order, and the statistics count every message."""
    rng = random.Random(5)
    path = tmp_path / "ix.mcap"
    written = []
    with McapLog.open(path, vehicle, "t", chunk_bytes=4096) as log:
        cids = [log.add_topic(f"/t{k}", "airbrake_diag.HealthEvent") for k in range(3)]
        for i in range(3000):
            cid = rng.choice(cids)
            t = 1_000 + i * 10 + rng.choice((0, 0, 0, -35, 7, -7))  # some out of order
            data = b'{"i":%d}' % i
            log.write_raw(cid, t, data)
            written.append((cid, t, data))
            if rng.random() < 0.01:
                log.flush()
        counts = log.counts
    with open(path, "rb") as f:
        reader = make_reader(f)
        got = [(ch.id, m.log_time, m.publish_time, m.sequence, m.data)
               for _, ch, m in reader.iter_messages(log_time_order=True)]
        stats = reader.get_summary().statistics
    seq: dict[int, int] = {}
    want = []
    for cid, t, data in written:
        seq[cid] = seq.get(cid, 0) + 1
        want.append((cid, t, t, seq[cid], data))
    assert sorted(got, key=lambda r: (r[1], r[4])) == sorted(want, key=lambda r: (r[1], r[4]))
    assert [r[1] for r in got] == sorted(r[1] for r in got)
    assert stats.message_count == len(written)
    assert counts == {**{t: 0 for t in counts}, **{f"/t{k}": seq[c] for k, c in enumerate(cids)}}
    doctor(path)
