"""Recovering a cut-off MCAP log: every message of every flushed chunk, a valid file.

The files are cut at chosen byte offsets (a flush point, inside a chunk, inside a record
header, before the summary) and by a writer process killed with SIGKILL; each recovered file
must pass ``pymcap-cli doctor`` and hold exactly the messages of the complete chunks.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_mcap_log import doctor, library_messages

from airbrake_diag.cli.main import main
from airbrake_diag.errors import LogFormatError
from airbrake_diag.io.mcap_log import McapLog, read_frames, read_metadata, recover
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import load_vehicle

FLUSH_EVERY_FRAMES = 400


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def written(tmp_path_factory, vehicle):
    """A log flushed every 400 frames; per flush: the file size and the messages so far."""
    sim = simulate_frames(vehicle, build_scenario("apply_exhaust_90", vehicle.model, 250.0))
    path = tmp_path_factory.mktemp("recover") / "full.mcap"
    pipeline = Pipeline(vehicle)
    flushes = []  # (file size after the flush, messages written so far)
    with McapLog.open(path, vehicle, "t", chunk_bytes=1 << 40) as log:
        for k, frame in enumerate(sim.frames, start=1):
            log.write_frame(frame)
            log.write_records(pipeline.step(frame))
            if k % FLUSH_EVERY_FRAMES == 0:
                log.flush()
                flushes.append((path.stat().st_size, sum(log.counts.values())))
    return path, flushes, library_messages(path)


def cut(src: Path, dst: Path, size: int) -> Path:
    dst.write_bytes(src.read_bytes()[:size])
    return dst


def test_cut_files_recover_every_flushed_chunk(tmp_path, written):
    path, flushes, messages = written
    assert len(flushes) >= 4
    (size1, n1), (size2, n2), (size3, n3) = flushes[:3]
    data = path.read_bytes()
    full = len(data)
    summary_start = struct.unpack_from("<Q", data, full - 8 - 20)[0]  # from the footer
    cases = {  # cut at -> messages that must come back
        "at_a_flush": (size2, n2),
        "inside_a_chunk": (size2 + 100, n2),
        # a chunk is followed by its (uncompressed) message indexes: a cut in them loses no
        # message, the chunk itself is complete
        "inside_a_message_index": (size3 - 1, n3),
        "inside_a_record_header": (size1 + 4, n1),
        "at_the_last_flush": (flushes[-1][0], flushes[-1][1]),
        "at_the_summary": (summary_start, len(messages)),  # data end written, no summary
        "one_byte_short": (full - 1, len(messages)),
    }
    outs = {}
    for name, (at, expected) in cases.items():
        damaged = cut(path, tmp_path / f"{name}.mcap", at)
        with pytest.raises(LogFormatError, match="recover"):
            list(read_frames(damaged))  # what recover is for
        out = tmp_path / f"{name}-recovered.mcap"
        report = recover(damaged, out)
        got = library_messages(out)
        assert [m[:5] for m in got] == [m[:5] for m in messages[:expected]], name
        assert report.messages == expected and report.truncated, name
        assert report.good_bytes <= at and report.input_bytes == at
        assert report.data_complete == (expected == len(messages)), name
        assert report.lost_bytes == (0 if report.data_complete else at - report.good_bytes)
        assert report.per_topic["/can/frames"] == sum(m[0] == "/can/frames" for m in got)
        meta = read_metadata(out)
        assert meta["vehicle_config"] == read_metadata(path)["vehicle_config"]
        assert meta["airbrake-diag.recovery"]["truncated"] == "true"
        outs[name] = out
    assert list(read_frames(outs["at_a_flush"])) == list(read_frames(path))[
        :FLUSH_EVERY_FRAMES * 2]
    # the independent checker on a cut inside a chunk, inside an index and at the summary
    doctor(outs["inside_a_chunk"], outs["inside_a_message_index"], outs["at_the_summary"])


def test_a_complete_file_is_copied_whole(tmp_path, written):
    path, _, messages = written
    report = recover(path, tmp_path / "copy.mcap")
    assert not report.truncated and report.lost_bytes == 0 and report.stop_reason == ""
    assert library_messages(tmp_path / "copy.mcap") == messages
    assert report.metadata == 5


def test_a_corrupt_chunk_is_skipped_and_the_rest_recovered(tmp_path, written):
    path, flushes, messages = written
    data = bytearray(path.read_bytes())
    data[flushes[0][0] + 100] ^= 0xFF  # inside the second chunk's compressed records
    damaged = tmp_path / "flipped.mcap"
    damaged.write_bytes(bytes(data))
    report = recover(damaged, tmp_path / "out.mcap")
    assert report.skipped_chunks == 1 and not report.truncated
    n1, n2 = flushes[0][1], flushes[1][1]
    assert report.messages == len(messages) - (n2 - n1)
    got = library_messages(tmp_path / "out.mcap")
    assert [m[:5] for m in got] == [m[:5] for m in messages[:n1] + messages[n2:]]


WRITER = textwrap.dedent("""
    import sys
    from airbrake_diag.io.mcap_log import McapLog
    from airbrake_diag.pipeline import Pipeline
    from airbrake_diag.sim.frames import simulate_frames
    from airbrake_diag.sim.scenarios import build_scenario
    from airbrake_diag.vehicle import load_vehicle

    vehicle = load_vehicle()
    frames = simulate_frames(vehicle, build_scenario("apply_exhaust_90", vehicle.model,
                                                     250.0)).frames
    log = McapLog.open(sys.argv[1], vehicle, "t", chunk_bytes=16 << 10)
    pipeline = Pipeline(vehicle)
    for k, frame in enumerate(frames, start=1):
        log.write_frame(frame)
        log.write_records(pipeline.step(frame))
        if k == 1000:
            log.flush()
            print("FLUSHED", sum(log.counts.values()), flush=True)
        if k == 1500:
            print("WRITING", flush=True)  # chunks closed since are in the buffered stream
            sys.stdin.readline()  # killed here
    """)


def test_a_writer_killed_with_sigkill_loses_at_most_what_was_not_flushed(tmp_path, written):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        flushed = int(proc.stdout.readline().split()[1])
        assert proc.stdout.readline().strip() == "WRITING"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    report = recover(path, tmp_path / "recovered.mcap")
    assert report.truncated
    got = library_messages(tmp_path / "recovered.mcap")
    # the same frames and records as the reference log of the same run, in order
    reference = written[2]
    # chunks closed after the flush (16 kB each) went through the stream's buffer to the
    # file too, so more than the flushed messages come back, never a partial chunk
    assert flushed < len(got) < len(reference)
    assert [m[:5] for m in got] == [m[:5] for m in reference[:len(got)]]
    doctor(tmp_path / "recovered.mcap")


def test_recover_command(tmp_path, written, capsys):
    path, flushes, _ = written
    damaged = cut(path, tmp_path / "cut.mcap", flushes[1][0] + 100)
    code = main(["recover", str(damaged), str(tmp_path / "fixed.mcap")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "truncated" in out and f"{flushes[1][1]} messages" in out
    assert "wrote" in out and (tmp_path / "fixed.mcap").exists()
    (tmp_path / "junk.mcap").write_text("not an mcap file at all")
    code = main(["recover", str(tmp_path / "junk.mcap"), str(tmp_path / "x.mcap")])
    _, err = capsys.readouterr()
    assert code == 2 and err.startswith("airbrake-diag recover: error: ")
    assert "not an MCAP file" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.mcap").exists()
    code = main(["recover", str(damaged), str(damaged)])
    _, err = capsys.readouterr()
    assert code == 2 and "onto itself" in err


def test_damage_anywhere_gives_a_clear_error_or_a_recovery_never_a_traceback(tmp_path,
                                                                               written):
    """Cuts and flipped bytes at random places: reading either works or raises
    LogFormatError; recovery always writes a file the mcap package reads, holding a prefix
    (cuts) or a subset (flips) of the messages."""
    import random

    path, _, messages = written
    data = path.read_bytes()
    rng = random.Random(11)
    keys = [m[1:4] for m in messages]  # times and sequence (a flip in a top-level channel
    # record, which has no CRC of its own, may rename a topic)
    for k in range(40):
        damaged = bytearray(data)
        if k % 2:
            damaged = damaged[:rng.randrange(len(data))]
        else:
            damaged[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        src = tmp_path / f"d{k}.mcap"
        src.write_bytes(bytes(damaged))
        try:
            list(read_frames(src))
        except LogFormatError:
            pass
        try:
            recover(src, tmp_path / f"r{k}.mcap")
        except LogFormatError as exc:
            assert "not an MCAP file" in str(exc)  # only a damaged magic is unrecoverable
            continue
        got = [m[1:4] for m in library_messages(tmp_path / f"r{k}.mcap")]
        if k % 2:
            assert got == keys[:len(got)]
        else:
            assert set(got) <= set(keys)
