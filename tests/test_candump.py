"""candump log files: exact round trip, exact timestamps, bad lines counted, error frames.

Written files are also read by two independent parsers: can-utils' ``log2long`` (the
``parse_canframe`` of lib.c that ``canplayer`` uses; skipped where can-utils is not
installed) and python-can's ``CanutilsLogReader``.
"""

from __future__ import annotations

import io
import logging
import random
import re
import shutil
import subprocess

import pytest

from airbrake_diag.errors import LogFormatError
from airbrake_diag.io.candump import (
    MAX_REPORTED_PROBLEMS,
    CandumpReader,
    CandumpWriter,
    format_frame,
    parse_line,
    parse_timestamp_ns,
    read_candump,
    write_candump,
)
from airbrake_diag.records import RawFrame

#: A line as canplayer's parser needs it: 6-digit fraction, 3 or 8 upper-case hex digits.
CANPLAYER_LINE = re.compile(
    r"^\(\d+\.\d{6}\) \S+ ([0-9A-F]{3}|[0-9A-F]{8})#(([0-9A-F]{2}){0,8}|R[1-8]?)$")


def bus_frames(n: int = 300, seed: int = 1) -> list[RawFrame]:
    """A mixed bus on microsecond timestamps: 11/29-bit, 0..8 bytes, remote, error frames."""
    rng = random.Random(seed)
    t = 1_700_000_000_000_000_000
    frames = [
        RawFrame(t, 0x18FF1121, bytes.fromhex("7419FFFFFFFFFF09"), True, False, False, "vcan0"),
        RawFrame(t + 1000, 0x123, bytes(4), False, False, True, "vcan0"),  # remote, DLC 4
        RawFrame(t + 2000, 0x18FF1121, b"", True, False, True, "vcan0"),  # remote, DLC 0
        RawFrame(t + 3000, 0x040, bytes(8), False, True, False, "vcan0"),  # bus-off
        RawFrame(t + 4000, 0x7FF, b"", False, False, False, "can1"),
    ]
    for k in range(n):
        ext = rng.random() < 0.8
        frames.append(RawFrame(
            t + 10_000 + k * rng.randint(1, 2000) * 1000, rng.randrange(1 << (29 if ext else 11)),
            bytes(rng.randrange(256) for _ in range(rng.randint(0, 8))), ext, False, False,
            rng.choice(["vcan0", "can1"])))
    return sorted(frames, key=lambda f: f.t_ns)


def test_round_trip_is_exact(tmp_path):
    frames = bus_frames()
    path = tmp_path / "bus.log"
    writer = write_candump(path, frames)
    assert writer.frames == len(frames) and writer.truncated_ns == 0
    lines = path.read_text().splitlines()
    assert lines[0] == "(1700000000.000000) vcan0 18FF1121#7419FFFFFFFFFF09"
    assert lines[1:4] == ["(1700000000.000001) vcan0 123#R4",
                          "(1700000000.000002) vcan0 18FF1121#R",
                          "(1700000000.000003) vcan0 20000040#0000000000000000"]
    assert all(CANPLAYER_LINE.match(line) for line in lines), [
        line for line in lines if not CANPLAYER_LINE.match(line)]
    reader = CandumpReader(path)
    assert list(reader) == frames
    assert (reader.stats.frames, reader.stats.malformed, reader.stats.lines) == (
        len(frames), 0, len(frames))


def test_timestamps_are_exact_nanoseconds():
    assert parse_timestamp_ns("(1700000000.000100)") == 1_700_000_000_000_100_000
    assert parse_timestamp_ns("(1700000000.123457)") == 1_700_000_000_123_457_000
    # a float cannot hold this: 1700000000.123457 s is 1700000000123456954 ns as a double
    assert int(float("1700000000.123457") * 1e9) != 1_700_000_000_123_457_000
    assert parse_timestamp_ns("(0.5)") == 500_000_000
    assert parse_timestamp_ns("(12.123456789)") == 12_123_456_789
    for bad in ("1.5", "(1.5", "(1,5)", "(-1.5)", "(1.)", "(.5)", "(1.5e3)", "(1.1234567891)"):
        with pytest.raises(ValueError):
            parse_timestamp_ns(bad)


def test_writer_floors_to_the_microsecond_and_counts_it():
    out = io.StringIO()
    w = CandumpWriter(out, default_channel="vcan0")
    w.write(RawFrame(1_000_000_999, 0x123, b"\x01", False))
    w.write(RawFrame(2_000_001_000, 0x123, b"\x01", False))
    assert out.getvalue() == ("(1.000000) vcan0 123#01\n"
                              "(2.000001) vcan0 123#01\n")
    assert w.truncated_ns == 1


def test_error_frames_carry_the_err_flag_in_the_id():
    line = "(1700000000.000100) vcan0 20000040#0000000000000000"
    frame = parse_line(line)
    assert frame == RawFrame(1_700_000_000_000_100_000, 0x40, bytes(8), False, True, False,
                             "vcan0")
    assert format_frame(frame) == "20000040#0000000000000000"
    # an error class with several bits, as the kernel reports a controller problem
    assert parse_line("(1.000000) can0 20000004#0010000000000000").arbitration_id == 0x04
    # an id with the error flag is never mistaken for a 29-bit data frame
    assert not parse_line(line).is_extended


def test_remote_and_standard_frames():
    assert parse_line("(1.000000) can0 123#R") == RawFrame(10**9, 0x123, b"", False, False,
                                                            True, "can0")
    assert parse_line("(1.000000) can0 123#R4").data == bytes(4)
    assert parse_line("(1.000000) can0 18FF1121#r").is_extended
    assert parse_line("(1.000000) can0 123#11.22.33").data == b"\x11\x22\x33"
    assert parse_line("(1.000000) can0 123#1122334455667788_C").data == bytes.fromhex(
        "1122334455667788")


def test_candump_variants_are_accepted():
    # candump right-aligns interface names; candump -x appends R (received) or T (sent)
    assert parse_line("(1.000000)  can0 123#01 R").channel == "can0"
    assert parse_line("(1.000000) vcan10 123#01 T\n").data == b"\x01"
    assert parse_line("(1.000000) vcan0 18ff1121#abcd").data == b"\xab\xcd"


BAD_LINES = {
    3: "garbage",
    4: "(1700000000.000300) vcan0",
    5: "(1700000000.000400) vcan0 18FF1121#74195",  # odd number of hex digits
    6: "(1700000000.000500) vcan0 18FF112#00",  # 7-digit id
    7: "(1700000000.000600) vcan0 18FF1121#001122334455667788",  # 9 bytes
    8: "1700000000.000700 vcan0 123#00",  # no parentheses
    9: "(1700000000.000800) vcan0 800#00",  # 11-bit id above 7FF
    10: "(1700000000.000900) vcan0 123#R9",
    11: "(1700000000.001000) vcan0 12G#00",
    12: "(1700000000.001100) vcan0 12G#00 R extra",
}


def test_malformed_lines_are_counted_with_line_numbers_and_skipped(tmp_path, caplog):
    good = ["(1700000000.000100) vcan0 18FF1121#7419FFFFFFFFFF09",
            "(1700000000.000200) vcan0 123#01"]
    text = [good[0], good[1]] + [BAD_LINES[n] for n in range(3, 13)] + [
        "", "(1700000000.002000) vcan0 123##1112233",  # CAN FD: rejected, counted apart
        "(1700000000.003000) vcan0 123#02"]
    path = tmp_path / "mixed.log"
    path.write_text("\n".join(text) + "\n")
    reader = CandumpReader(path)
    with caplog.at_level(logging.WARNING, logger="airbrake_diag.io.candump"):
        frames = list(reader)
    assert [f.t_ns for f in frames] == [1_700_000_000_000_100_000, 1_700_000_000_000_200_000,
                                        1_700_000_000_003_000_000]
    stats = reader.stats
    assert (stats.lines, stats.frames, stats.malformed, stats.fd_rejected) == (15, 3, 10, 1)
    assert [n for n, _ in stats.problems] == [*range(3, 13), 14]
    assert "CAN FD" in stats.problems[-1][1]
    assert "line 3" in stats.summary()
    assert len(caplog.records) == 11 and "mixed.log:5:" in caplog.records[2].getMessage()


def test_warnings_are_rate_limited(tmp_path, caplog):
    path = tmp_path / "noise.log"
    path.write_text("(1.000000) can0 123#00\n" + "junk\n" * 1000)
    reader = CandumpReader(path)
    with caplog.at_level(logging.WARNING, logger="airbrake_diag.io.candump"):
        assert len(list(reader)) == 1
    assert reader.stats.malformed == 1000
    assert len(reader.stats.problems) == MAX_REPORTED_PROBLEMS
    assert len(caplog.records) == MAX_REPORTED_PROBLEMS + 1  # and one "N more" line
    assert "980 more" in caplog.records[-1].getMessage()


def test_unreadable_or_foreign_files_are_a_log_format_error(tmp_path):
    with pytest.raises(LogFormatError, match="cannot read"):
        read_candump(tmp_path / "missing.log")
    binary = tmp_path / "binary.log"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(LogFormatError, match="no candump frame"):
        read_candump(binary)
    empty = tmp_path / "empty.log"
    empty.write_text("")
    assert read_candump(empty) == []


def test_writer_refuses_what_candump_cannot_hold():
    w = CandumpWriter(io.StringIO())
    with pytest.raises(ValueError, match="CAN FD"):
        w.write(RawFrame(1, 0x123, bytes(12), False))
    with pytest.raises(ValueError, match="11-bit"):
        w.write(RawFrame(1, 0x800, b"", False))
    with pytest.raises(ValueError, match="blanks"):
        w.write(RawFrame(1, 0x123, b"", False, channel="my can"))
    assert w.frames == 0


def test_python_can_reads_what_we_write_and_we_read_what_it_writes(tmp_path):
    import can

    frames = [f for f in bus_frames(100, seed=2) if not f.is_error]
    path = tmp_path / "ours.log"
    write_candump(path, frames)
    theirs = list(can.CanutilsLogReader(path))
    assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, m.channel)
            for m in theirs] == [(f.arbitration_id, f.is_extended, f.is_remote, f.dlc,
                                  f.channel) for f in frames]
    assert [bytes(m.data) for m in theirs if not m.is_remote_frame] == [
        f.data for f in frames if not f.is_remote]
    assert [round(m.timestamp * 1e6) for m in theirs] == [f.t_ns // 1000 for f in frames]
    path2 = tmp_path / "theirs.log"
    with can.CanutilsLogWriter(path2, channel="vcan0") as w:
        for m in theirs:
            w.on_message_received(m)
    back = read_candump(path2)
    assert [(f.arbitration_id, f.data, f.is_extended, f.is_remote, f.channel) for f in back] \
        == [(f.arbitration_id, f.data if not f.is_remote else b"", f.is_extended, f.is_remote,
             f.channel) for f in frames]


@pytest.mark.skipif(shutil.which("log2long") is None, reason="can-utils is not installed")
def test_can_utils_parses_what_we_write(tmp_path):
    """``log2long`` uses the parser of ``canplayer`` (can-utils lib.c): it must accept every
    line and see the same id, length, data and kind."""
    frames = bus_frames(200, seed=3)
    path = tmp_path / "bus.log"
    write_candump(path, frames)
    with open(path) as f:
        out = subprocess.run(["log2long"], stdin=f, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == len(frames)
    for line, frame in zip(lines, frames, strict=True):
        fields = line.split()
        assert fields[0] == "(%d.%06d)" % divmod(frame.t_ns // 1000, 1_000_000)
        assert fields[1] == frame.channel
        want_id = ("%08X" % (frame.arbitration_id | 0x20000000) if frame.is_error
                   else "%08X" % frame.arbitration_id if frame.is_extended
                   else "%03X" % frame.arbitration_id)
        assert fields[2] == want_id
        assert fields[3] == f"[{frame.dlc}]"
        if frame.is_remote:
            assert "remote request" in line
        elif frame.is_error:
            assert "ERRORFRAME" in line
        else:
            assert fields[4:4 + frame.dlc] == [f"{b:02X}" for b in frame.data]


# ------------------------------------------------------------------ the compiled line parser
ODD_LINES = [
    "(1700000000.000100) vcan0 18FF1121#7419FFFFFFFFFF09",
    "(1700000000.000100)   vcan0 123#",  # right-aligned name
    "(1700000000.000100) vcan0 123#R", "(1700000000.000100) vcan0 123#R4",
    "(1700000000.000100) vcan0 20000040#0000000000000000",  # bus-off error frame
    "(1700000000.000100) vcan0 A0000040#00", "(1700000000.000100) vcan0 1FFFFFFF#aabb",
    "(1700000000.000100) vcan0 800#00", "(1700000000.000100) vcan0 7ff#0011",
    "(1700000000.000100) vcan0 18FF1121#74.19.FF", "(1700000000.000100) vcan0 18FF1121#74_9",
    "(1700000000.000100) vcan0 18FF1121#7419FFFFFFFFFF09_A",
    "(1700000000.000100) vcan0 18FF1121#7419FFFFFFFFFF0900", "(1700000000.000100) vcan0 1#00",
    "(1700000000.000100) vcan0 18FF1121#741", "(1700000000.000100) vcan0 18FF1121##0112",
    "(1700000000.000100) vcan0 18FF1121#0011 R", "(1700000000.000100) vcan0 18FF1121#0011 T",
    "(1700000000.000100)\tvcan0\t123#00", "  (1700000000.000100) vcan0 123#00  ",
    "(1700000000.1) c 123#00", "(1700000000.123456789) c 123#00",
    "(1700000000.1234567891) c 123#00", "(17000000001.5) c 123#00", "(9999999999.999999999) c 1#",
    "(99999999999.5) c 123#00", "(.5) c 123#00", "(1.) c 123#00", "(1,5) c 123#00",
    "(1.5 c 123#00", "1.5) c 123#00", "(1.5) c", "(1.5) c 123#00 x y", "", "   ", "\t",
    "garbage", "(1.5) v\x01can 123#00", "(1.5) " + "x" * 40 + " 123#00",
    "(1700000000.000100) can0 18FF1121#7419ffffffffff09",
]


def _python_read(path):
    with open(path, encoding="ascii", errors="replace") as f:  # text lines: the reference
        reader = CandumpReader(f)
        return list(reader), reader.stats


@pytest.mark.parametrize("block", [1 << 20, 64, 7])
def test_compiled_line_parser_equals_the_text_reader(tmp_path, monkeypatch, block):
    import airbrake_diag.io.candump as candump_module

    monkeypatch.setattr(candump_module, "READ_BLOCK_BYTES", block)
    rng = random.Random(block)
    good = [f"({1_700_000_000 + k // 1000}.{k % 1000:06d}) {rng.choice(['vcan0', 'can1'])} "
            f"{format_frame(f)}" for k, f in enumerate(bus_frames(200, seed=block))]
    variants = {
        "plain": "\n".join(good + ODD_LINES) + "\n",
        "no final newline": "\n".join(ODD_LINES + good),
        "crlf": "\r\n".join(good[:50] + ODD_LINES) + "\r\n",
        "cr": "\r".join(ODD_LINES[:10] + good[:20]),
        "mixed": "\n".join(rng.sample(good + ODD_LINES, len(good) + len(ODD_LINES))),
    }
    for name, text in variants.items():
        path = tmp_path / f"{name}.log"
        path.write_bytes(text.encode("ascii"))
        reader = CandumpReader(path)
        assert (list(reader), reader.stats) == _python_read(path), name
    binary = tmp_path / "binary.log"
    binary.write_bytes(("\n".join(good[:30]) + "\n").encode() + bytes(range(256)) + b"\n"
                       + ("\n".join(good[30:60])).encode() + b"\xff\xfe\n")
    reader = CandumpReader(binary)
    assert (list(reader), reader.stats) == _python_read(binary)
