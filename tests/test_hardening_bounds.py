"""Issue 11, frame and time bounds: timestamps outside 1970..2100 (a seconds field of
thousands of digits, >= 2^64 ns, negative) and overlong frames (a 1 MiB "frame" inside an
MCAP) are counted and rejected by the candump and MCAP readers and by replay, never fed to the
writer; the writer refuses a time it cannot store without losing what it holds, and a failure
while closing a chunk keeps every accepted frame (``recover`` gets them back)."""

from __future__ import annotations

import io
import shutil

import pytest

from airbrake_diag.bounds import T_MAX_NS, Rejects
from airbrake_diag.cli.main import EXIT_ERROR, main
from airbrake_diag.io import mcap_log
from airbrake_diag.io.candump import CandumpReader, write_candump
from airbrake_diag.io.mcap_log import McapLog, read_frames, recover
from airbrake_diag.records import RawFrame
from airbrake_diag.replay import replay_file
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import load_vehicle


@pytest.fixture(scope="module")
def bench():
    return load_vehicle()


@pytest.fixture(scope="module")
def frames(bench):
    return simulate_frames(bench, build_scenario("snap_100", bench.model)).frames[:2000]


def key(f: RawFrame):
    return (f.t_ns, f.arbitration_id, f.data, f.is_extended)


BAD_TIMES = ["(" + "9" * 5000 + ".000001)", "(4102444801.000000)", "(99999999999.5)",
             "(18446744073.709551616)"]


@pytest.mark.parametrize("fast", [True, False], ids=["file-block-parser", "text-lines"])
def test_candump_times_outside_the_window_are_counted_and_skipped(tmp_path, frames, fast):
    good = tmp_path / "good.log"
    write_candump(good, frames[:50])
    lines = good.read_text().splitlines()
    for i, bad in enumerate(BAD_TIMES):
        lines.insert(5 + 7 * i, f"{bad} can0 18FF1121#7419FFFFFFFFFF09")
    text = "\n".join(lines) + "\n"
    path = tmp_path / "mixed.log"
    path.write_text(text)
    reader = CandumpReader(path if fast else io.StringIO(text))
    got = list(reader)
    assert [key(f) for f in got] == [key(f) for f in CandumpReader(good)]
    assert reader.stats.time_rejected == len(BAD_TIMES)
    assert reader.stats.malformed == 0
    assert "outside 1970..2100" in reader.stats.summary()


def test_replay_and_report_of_a_candump_with_absurd_times_keep_every_valid_frame(
        tmp_path, frames, capsys):
    src = tmp_path / "in.log"
    write_candump(src, frames)
    lines = src.read_text().splitlines()
    lines.insert(100, "(" + "1" * 4500 + ".0) can0 18FF1121#7419FFFFFFFFFF09")
    src.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.mcap"
    assert main(["replay", str(src), "--out", str(out), "--no-diagnostics",
                 "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "1 with a time outside 1970..2100" in err
    assert [key(f) for f in read_frames(out)] == [key(f) for f in frames]


def _hostile_mcap(path, bench, good):
    """An MCAP (written as an attacker could) with out-of-bounds frames among good ones."""
    bad = [RawFrame(good[0].t_ns, 0x18FF1121, bytes(1 << 20)),         # a 1 MiB "frame"
           RawFrame(T_MAX_NS + 1, 0x18FF1121, bytes(8)),               # after 2100
           RawFrame((1 << 64) - 1, 0x18FF1121, bytes(8)),              # u64 max
           RawFrame(good[0].t_ns, 1 << 40, bytes(8)),                  # no such id
           RawFrame(good[0].t_ns, 0x7FF + 1, bytes(8), is_extended=False)]
    with McapLog.open(path, bench, "test") as log:
        for i, f in enumerate(good):
            log.write_frame(f)
            if i % 300 == 150:
                log.write_frame(bad[(i // 300) % len(bad)])
        for b in bad:
            log.write_frame(b)
    return len(bad) + sum(1 for i in range(len(good)) if i % 300 == 150)


def test_the_mcap_reader_rejects_and_counts_out_of_bounds_frames(tmp_path, bench, frames):
    path = tmp_path / "hostile.mcap"
    n_bad = _hostile_mcap(path, bench, frames)
    rejects = Rejects()
    got = list(read_frames(path, rejects=rejects))
    assert [key(f) for f in got] == [key(f) for f in frames]
    assert rejects.total == n_bad
    assert rejects.length >= 1 and rejects.time >= 2 and rejects.id >= 2
    assert "1048576 data bytes" in " ".join(rejects.problems)


def test_replay_of_a_hostile_mcap_keeps_every_valid_frame(tmp_path, bench, frames, capsys):
    src = tmp_path / "hostile.mcap"
    n_bad = _hostile_mcap(src, bench, frames)
    out = tmp_path / "out.mcap"
    summary, source, _ = replay_file(src, out)
    assert summary.frames == len(frames)
    assert source.rejects.total == n_bad
    assert [key(f) for f in read_frames(out)] == [key(f) for f in frames]
    assert main(["replay", str(src), "--out", str(tmp_path / "o2.mcap"), "--no-progress",
                 "--no-diagnostics"]) == 0
    assert f"{n_bad} frame(s) rejected" in capsys.readouterr().err


def test_replay_frames_rejects_what_an_api_caller_hands_it(bench, frames):
    from airbrake_diag.pipeline import Pipeline
    from airbrake_diag.replay import replay_frames

    hostile = [*frames[:100], RawFrame(-1, 0x18FF1121, bytes(8)),
               RawFrame(1 << 64, 0x18FF1121, bytes(8)), *frames[100:200]]
    rejects = Rejects()
    summary = replay_frames(hostile, Pipeline(bench), rejects=rejects)
    assert summary.frames == 200 and summary.rejected == 2 and rejects.time == 2


def test_the_writer_refuses_a_time_it_cannot_store_and_recover_gets_every_accepted_frame(
        tmp_path, bench, frames):
    path = tmp_path / "live.mcap"
    log = McapLog.open(path, bench, "test")
    for f in frames[:1000]:
        log.write_frame(f)
    for t in (1 << 64, -1):
        with pytest.raises(ValueError, match="outside"):
            log.write_frame(RawFrame(t, 0x18FF1121, bytes(8)))
    log.flush()  # the chunk holding the 1000 frames closes without trouble
    for f in frames[1000:]:
        log.write_frame(f)
    log.flush()
    # the process dies here (kill -9): no close
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)
    report = recover(cut, tmp_path / "fixed.mcap")
    assert report.per_topic[mcap_log.TOPIC_FRAMES] == len(frames)
    assert [key(f) for f in read_frames(tmp_path / "fixed.mcap")] == [key(f) for f in frames]
    log.close()


def test_a_failure_while_closing_a_chunk_keeps_the_accepted_frames(tmp_path, bench, frames,
                                                                  monkeypatch):
    path = tmp_path / "log.mcap"
    log = McapLog.open(path, bench, "test")
    for f in frames:
        log.write_frame(f)
    w = log._w
    real = w._compress
    calls = []

    def failing_once(data):
        calls.append(1)
        if len(calls) == 1:
            raise MemoryError("compressor out of memory")
        return real(data)

    monkeypatch.setattr(w, "_compress", failing_once)
    with pytest.raises(MemoryError):
        log.flush()
    log.flush()  # the same chunk, now closed
    shutil.copy(path, tmp_path / "cut.mcap")
    recover(tmp_path / "cut.mcap", tmp_path / "fixed.mcap")
    assert [key(f) for f in read_frames(tmp_path / "fixed.mcap")] == [key(f) for f in frames]
    log.close()
    assert [key(f) for f in read_frames(path)] == [key(f) for f in frames]


def test_simulate_inputs_spanning_more_than_24_h_is_a_clear_error(tmp_path, capsys):
    src = tmp_path / "in.csv"
    src.write_text("time_s,pedal_force_N,plunger_mm,supply_kPa\n0,0,0,700\n1e9,0,0,700\n")
    code = main(["simulate", "--inputs", str(src), "--out", str(tmp_path / "out.csv")])
    err = capsys.readouterr().err
    assert code == EXIT_ERROR
    assert "row 3, column time_s" in err and "24 h" in err
    assert not (tmp_path / "out.csv").exists()
