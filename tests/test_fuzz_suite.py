"""Issue 11, the fuzz suite (hypothesis): hostile input to every reader and parser ends in the
documented error or a valid result, never another exception, and no valid frame is lost.

Targets: the candump reader (line parser, and the compiled block parser against the text
path), the MCAP reader and ``recover`` (mutated bytes of a committed replay log), replay of
hostile frame streams into an MCAP log (every valid frame still in the output), the codec and
pipeline (random ids and data), the CSV reader, the alert stream's client message parser, and
the vehicle config loader (random mutations of ``configs/vehicle_bench.toml``: a
``ConfigError`` or a valid config; last, as the loader is the youngest code).

Budget: ``AIRBRAKE_FUZZ_EXAMPLES`` examples for a unit-weight target (default 25: the whole
suite well under a minute here); targets are weighted by their cost (``WEIGHTS``). The long
run is ``benchmarks/fuzz_suite.py`` (>= 100,000 inputs), which sets ``AIRBRAKE_FUZZ_REPORT``
so that every target's counts (inputs tried, faults survived, frames lost) land in a JSON file
for ``docs/reliability.md``.
"""

from __future__ import annotations

import io
import json
import os
import random
import shutil
import tempfile
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from airbrake_diag.bounds import T_MAX_NS, Rejects, frame_problem
from airbrake_diag.errors import ConfigError, InputDataError, LogFormatError, OutputError
from airbrake_diag.io.candump import (
    CandumpLineError,
    CandumpReader,
    format_frame,
    parse_line,
)
from airbrake_diag.records import RawFrame

ROOT = Path(__file__).resolve().parents[1]
BASE_EXAMPLES = int(os.environ.get("AIRBRAKE_FUZZ_EXAMPLES", "25"))
#: Examples per target = BASE_EXAMPLES * weight (cheap targets get more).
WEIGHTS = {"candump_line": 40, "candump_block": 3, "mcap_reader": 0.5, "replay_frames": 1,
           "codec_pipeline": 12, "csv_reader": 4, "client_message": 40, "vehicle_config": 1}
#: Per target: inputs tried, faults survived (an input refused with the documented error or
#: counted as rejected), valid frames given and lost.
COUNTS: dict[str, Counter] = {k: Counter() for k in WEIGHTS}


def fuzz(target: str):
    return settings(max_examples=max(1, int(BASE_EXAMPLES * WEIGHTS[target])), deadline=None,
                    database=None, derandomize=os.environ.get("CI") == "true",
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    out = os.environ.get("AIRBRAKE_FUZZ_REPORT")
    if out:
        old = json.loads(Path(out).read_text()) if Path(out).exists() else {}
        for k, c in COUNTS.items():
            if c:
                old[k] = dict(c)
        Path(out).write_text(json.dumps(old, indent=1, sort_keys=True))


# ------------------------------------------------------------------ strategies
def frames_strategy(max_size: int = 40):
    """Valid CAN CC frames (times in the window, in order)."""
    one = st.builds(
        lambda ext, a, data, err, rtr, ch: RawFrame(
            0, (a & 0x1FFFFFFF) if ext or err else (a & 0x7FF),
            bytes(len(data)) if rtr else data, ext and not err, err, rtr and not err, ch),
        st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8),
        st.integers(0, 9).map(lambda k: k == 0), st.integers(0, 9).map(lambda k: k == 0),
        st.sampled_from(["can0", "vcan0", "can10"]))
    return st.tuples(st.integers(0, 4_000_000_000), st.lists(
        st.tuples(one, st.integers(0, 10 ** 8)), max_size=max_size)).map(_timed)


def _timed(args):
    t, items = args
    out = []
    for f, dt in items:
        t += dt
        out.append(RawFrame(t * 1000, f.arbitration_id, f.data, f.is_extended, f.is_error,
                            f.is_remote, f.channel))
    return out


GARBAGE_LINE = st.one_of(
    st.text(max_size=80),
    st.text(alphabet="()0123456789.#abcdefABCDEFRrx_ \tcanv", max_size=60),
    st.builds(lambda s, f: f"({s}.{f}) can0 18FF1121#00", st.text("0123456789", min_size=1,
              max_size=6000), st.text("0123456789", min_size=1, max_size=12)),
    st.builds(lambda n: f"(1.000000) can0 123#{'00' * n}", st.integers(0, 100)),
    st.builds(lambda i: f"(1.000000) can0 {i:X}#00", st.integers(0, 2 ** 70)),
    st.just("(1.5) can0 123##F00"),
)


# ------------------------------------------------------------------ candump
@fuzz("candump_line")
@given(line=GARBAGE_LINE)
def test_candump_line_parser_raises_only_its_own_error(line):
    c = COUNTS["candump_line"]
    c["inputs"] += 1
    try:
        frame = parse_line(line)
    except CandumpLineError:
        c["faults_survived"] += 1
        return
    assert frame_problem(frame) is None  # what parses is within bounds


@fuzz("candump_block")
@given(frames=frames_strategy(), garbage=st.lists(GARBAGE_LINE, max_size=12),
       seed=st.integers(0, 2 ** 32 - 1), crlf=st.booleans())
def test_candump_reader_keeps_every_valid_frame_and_fast_equals_text(frames, garbage, seed,
                                                                    crlf):
    c = COUNTS["candump_block"]
    c["inputs"] += 1
    lines = [f"({f.t_ns // 10 ** 9}.{f.t_ns // 1000 % 10 ** 6:06d}) {f.channel} "
             f"{format_frame(f)}" for f in frames]
    valid_at = list(range(len(lines)))
    rng = random.Random(seed)
    for g in garbage:
        g = g.replace("\n", " ").replace("\r", " ")
        k = rng.randint(0, len(lines))
        lines.insert(k, g)
        valid_at = [i + 1 if i >= k else i for i in valid_at]
    text = ("\r\n" if crlf else "\n").join(lines) + "\n"
    raw = text.encode("utf-8", "surrogatepass")
    fast = CandumpReader(io.BytesIO(raw))
    got_fast = list(fast._file_frames(io.BytesIO(raw)))  # the compiled block parser
    # the text path on the same bytes as the file reader decodes them
    slow = CandumpReader(io.StringIO(raw.decode("ascii", "replace"), newline=None))
    got_slow = list(slow)
    assert got_fast == got_slow
    assert fast.stats.skipped == slow.stats.skipped
    c["faults_survived"] += slow.stats.skipped
    # every valid frame is there, in order (garbage may add frames only where it parses)
    want = [(f.t_ns, f.arbitration_id, f.data, f.is_extended, f.is_error, f.is_remote)
            for f in frames]
    have = iter((f.t_ns, f.arbitration_id, f.data, f.is_extended, f.is_error, f.is_remote)
                for f in got_slow)
    c["frames_given"] += len(want)
    lost = sum(1 for w in want if not any(h == w for h in have))
    c["frames_lost"] += lost
    assert lost == 0


# ------------------------------------------------------------------ MCAP
@pytest.fixture(scope="module")
def committed_log() -> bytes:
    return (ROOT / "replay_logs" / "fault_free_60.mcap").read_bytes()


@fuzz("mcap_reader")
@given(data=st.data())
def test_mutated_mcap_is_read_or_refused_with_log_format_error(committed_log, data):
    from airbrake_diag.io.mcap_log import read_frames, read_metadata, recover

    c = COUNTS["mcap_reader"]
    c["inputs"] += 1
    buf = bytearray(committed_log)
    n = len(buf)
    for _ in range(data.draw(st.integers(1, 6), label="mutations")):
        kind = data.draw(st.sampled_from(["flip", "byte", "cut", "splice", "u64", "zero"]))
        at = data.draw(st.integers(0, len(buf) - 1))
        if kind == "flip":
            buf[at] ^= 1 << data.draw(st.integers(0, 7))
        elif kind == "byte":
            buf[at] = data.draw(st.integers(0, 255))
        elif kind == "cut":
            del buf[at:]
            if len(buf) < 16:
                buf = bytearray(committed_log[:16])
        elif kind == "splice":
            buf[at:at] = data.draw(st.binary(max_size=64))
        elif kind == "u64":  # a length or a time set to something absurd
            end = min(at + 8, len(buf))
            buf[at:end] = (data.draw(st.sampled_from([2 ** 64 - 1, 2 ** 63, 2 ** 40, 0]))
                           .to_bytes(8, "little")[:end - at])
        else:
            end = min(at + data.draw(st.integers(1, 4096)), len(buf))
            buf[at:end] = bytes(end - at)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "m.mcap"
        path.write_bytes(bytes(buf))
        refused = False
        for call in (lambda: sum(1 for _ in read_frames(path, allow_truncated=True,
                                                         rejects=Rejects())),
                     lambda: read_metadata(path, allow_truncated=True),
                     lambda: recover(path, Path(tmp) / "r.mcap")):
            try:
                call()
            except (LogFormatError, OutputError):
                refused = True
        fixed = Path(tmp) / "r.mcap"
        if fixed.exists():  # what recover writes is a complete file (footer, summary)
            try:
                sum(1 for _ in read_frames(fixed, rejects=Rejects()))
            except LogFormatError as exc:
                assert "incomplete" not in str(exc), exc
    c["faults_survived"] += 1
    c["refused"] += refused
    del n


@pytest.fixture(scope="module")
def bench():
    from airbrake_diag.vehicle import load_vehicle

    return load_vehicle()


HOSTILE = st.one_of(
    st.builds(lambda t: RawFrame(t, 0x18FF1121, bytes(8)),
              st.sampled_from([-1, -10 ** 18, T_MAX_NS + 1, 2 ** 63, 2 ** 64, 2 ** 64 + 5,
                               10 ** 4000])),
    st.builds(lambda n: RawFrame(1_000_000_000, 0x18FF1121, bytes(n)),
              st.sampled_from([9, 64, 65, 4096, 1 << 20])),
    st.builds(lambda a: RawFrame(1_000_000_000, a, bytes(8)),
              st.sampled_from([-1, 0x20000000, 2 ** 40])),
    st.builds(lambda a: RawFrame(1_000_000_000, a, bytes(8), is_extended=False),
              st.integers(0x800, 0x1FFFFFFF)),
)


@fuzz("replay_frames")
@given(frames=frames_strategy(30), hostile=st.lists(HOSTILE, max_size=6),
       seed=st.integers(0, 2 ** 32 - 1))
def test_replay_of_a_hostile_stream_logs_every_valid_frame(bench, frames, hostile, seed):
    from airbrake_diag.io.mcap_log import McapLog, read_frames
    from airbrake_diag.pipeline import Pipeline
    from airbrake_diag.replay import replay_frames

    c = COUNTS["replay_frames"]
    c["inputs"] += 1
    stream = list(frames)
    rng = random.Random(seed)
    for h in hostile:
        stream.insert(rng.randint(0, len(stream)), h)
    rejects = Rejects()
    out = io.BytesIO()
    log = McapLog(out, bench, "fuzz", compression="none")
    summary = replay_frames(stream, Pipeline(bench), log, rejects=rejects)
    log.close()
    assert rejects.total == len(hostile) and summary.frames == len(frames)
    c["faults_survived"] += rejects.total
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "out.mcap"
        path.write_bytes(out.getvalue())
        got = sorted((f.t_ns, f.arbitration_id, f.data, f.is_extended, f.is_error, f.is_remote)
                     for f in read_frames(path)) if frames else []
    want = sorted((f.t_ns, f.arbitration_id, f.data, f.is_extended, f.is_error, f.is_remote)
                  for f in frames)
    c["frames_given"] += len(want)
    c["frames_lost"] += len(want) - sum((Counter(want) & Counter(got)).values())
    assert got == want


# ------------------------------------------------------------------ codec and pipeline
@pytest.fixture(scope="module")
def pipeline(bench):
    from airbrake_diag.pipeline import Pipeline

    return Pipeline(bench)


@pytest.fixture(scope="module")
def codec(bench):
    from airbrake_diag.canbus.codec import FrameCodec

    return FrameCodec(bench)


@fuzz("codec_pipeline")
@given(a=st.one_of(st.integers(0, 0x1FFFFFFF),
                   st.sampled_from([0x18FF1011, 0x18FF1121, 0x18FF1212, 0x18FEAE30,
                                    0x0CFF1021, 0x18FF1100, 0x18FF10FE])),
       data=st.binary(max_size=8), ext=st.booleans(), err=st.booleans(),
       dt=st.integers(-10 ** 9, 10 ** 9))
def test_codec_and_pipeline_take_any_frame(codec, pipeline, a, data, ext, err, dt):
    c = COUNTS["codec_pipeline"]
    c["inputs"] += 1
    frame = RawFrame(max(0, 10 ** 12 + dt), a if ext or err else a & 0x7FF, data, ext and not err,
                     err)
    codec.decode(frame)
    records = pipeline.step(frame)
    assert isinstance(records, list)
    from airbrake_diag.records import HealthEvent

    c["faults_survived"] += any(isinstance(r, HealthEvent) for r in records)


# ------------------------------------------------------------------ CSV
CSV_CELL = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                     st.integers(-10 ** 30, 10 ** 30).map(str), st.text(max_size=8),
                     st.just(""), st.just("1e400"), st.just("9" * 5000))


def _near_valid(rows, spoil, cell):
    t = 0.0
    out = []
    for dt, f, x, p in rows:
        t += dt
        out.append([repr(t), repr(f), repr(x), repr(p)])
    if spoil < 4 * len(out):
        out[spoil // 4][spoil % 4] = cell
    return out


@fuzz("csv_reader")
@given(header=st.one_of(st.just("time_s,pedal_force_N,plunger_mm,supply_kPa"),
                        st.text(max_size=60)),
       rows=st.lists(st.lists(CSV_CELL, min_size=0, max_size=6), max_size=12),
       sep=st.sampled_from([",", ";", "\t"]),
       near_valid=st.one_of(st.none(), st.builds(
           _near_valid, st.lists(st.tuples(st.floats(1e-4, 10.0), st.floats(0, 2000),
                                           st.floats(0, 80), st.floats(0, 1000)),
                                 min_size=1, max_size=30),
           st.integers(0, 200), CSV_CELL)))
def test_csv_reader_gives_inputs_or_a_one_line_input_error(header, rows, sep, near_valid):
    from airbrake_diag.io.csvio import read_inputs_csv

    c = COUNTS["csv_reader"]
    c["inputs"] += 1
    if near_valid is not None:  # a good file with at most one cell spoilt
        header, sep = "time_s,pedal_force_N,plunger_mm,supply_kPa", ","
        rows = near_valid
    text = header + "\n" + "\n".join(sep.join(r) for r in rows) + "\n"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "in.csv"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            inputs = read_inputs_csv(path, 101_325.0)
        except InputDataError as exc:
            assert str(exc)
            c["faults_survived"] += 1
            return
    assert len(inputs.t_s) >= 1


# ------------------------------------------------------------------ stream client messages
JSONISH = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=10)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12)


@fuzz("client_message")
@given(msg=st.one_of(
    st.text(max_size=200), st.binary(max_size=64),
    JSONISH.map(json.dumps),
    st.builds(lambda kinds, extra: json.dumps({"type": "subscribe", "kinds": kinds, **extra}),
              st.lists(st.sampled_from(["fault", "application", "sample", "x", 1, None]),
                       max_size=5),
              st.dictionaries(st.sampled_from(["version", "token", "type"]), JSONISH,
                              max_size=2)),
    st.just("[" * 5000 + "]" * 5000)))
def test_client_message_parser_returns_kinds_or_a_close_code(msg):
    from airbrake_diag.stream.messages import KINDS, ClientMessageError, parse_client_message

    c = COUNTS["client_message"]
    c["inputs"] += 1
    try:
        kinds = parse_client_message(msg)
    except ClientMessageError as exc:
        assert exc.code in (1003, 1008)
        c["faults_survived"] += 1
        return
    assert kinds and kinds <= set(KINDS)


# ------------------------------------------------------------------ vehicle config (last)
@pytest.fixture(scope="module")
def config_copy():
    tmp = Path(tempfile.mkdtemp(prefix="fuzz-configs-"))
    shutil.copytree(ROOT / "configs", tmp / "configs")
    yield tmp / "configs"
    shutil.rmtree(tmp, ignore_errors=True)


TOML_VALUES = st.one_of(
    st.sampled_from(['"20"', "300", "-5", "4096", "inf", "nan", "-inf", "-1", "0", "1e308",
                     '"x"', "true", "[]", "{}", '"\\u001b[31m"', "0x21", "[1, 2]",
                     '"../../etc/passwd"', '"table1.toml"', "1979-05-27", "3.14"]),
    st.integers(-10 ** 20, 10 ** 20).map(str),
    st.floats(allow_nan=False).map(repr),
    st.text(alphabet="abc_=[]\"'.0123", max_size=10))


@fuzz("vehicle_config")
@given(data=st.data())
def test_vehicle_config_mutations_load_or_raise_config_error(config_copy, data):
    from airbrake_diag.vehicle import VehicleConfig, load_vehicle

    c = COUNTS["vehicle_config"]
    c["inputs"] += 1
    lines = (config_copy / "vehicle_bench.toml").read_text().splitlines()
    for _ in range(data.draw(st.integers(1, 4), label="mutations")):
        i = data.draw(st.integers(0, len(lines) - 1))
        kind = data.draw(st.sampled_from(["value", "delete", "duplicate", "key", "junk"]))
        line = lines[i]
        if kind == "value" and "=" in line:
            key = line.split("=", 1)[0]
            lines[i] = f"{key}= {data.draw(TOML_VALUES)}"
        elif kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, line)
        elif kind == "key" and "=" in line:
            lines[i] = data.draw(st.sampled_from(["long_strok", "sourceaddress", "id", "x.y",
                                                  '"quoted key"'])) + " =" + line.split("=", 1)[1]
        else:
            lines.insert(i, data.draw(st.sampled_from(["[chambers]", "[[chambers]]", "[bus",
                                                       "= 1", "[vehicle]", "x = ", "\x00"])))
        if not lines:
            lines = ["[vehicle]"]
    path = config_copy / "fuzz_vehicle.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    try:
        vehicle = load_vehicle(path)
    except ConfigError:
        c["faults_survived"] += 1
        return
    assert isinstance(vehicle, VehicleConfig)
    assert vehicle.chambers
