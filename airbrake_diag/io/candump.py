"""candump log files (``candump -L`` / ``candump -l``, read by ``canplayer``), read and written.

One frame per line::

    (1700000000.000100) vcan0 18FF1121#7419FFFFFFFFFF09

* timestamp: seconds and a decimal fraction, parsed as a decimal string into integer ns
  (never through a float); candump writes 6 digits (us), up to 9 are read;
* interface name (candump right-aligns it to the longest name: any run of blanks separates);
* ``ID#DATA``: 3 hex digits for an 11-bit id, 8 for a 29-bit id; DATA is 0..8 bytes as hex
  pairs, optionally separated by dots, optionally followed by ``_X`` (a raw DLC 9..F, ignored);
* error frames have CAN_ERR_FLAG (0x20000000) in the 8-digit id, as candump prints them; they
  become ``RawFrame(is_error=True, arbitration_id=<error class bits>, is_extended=False)``, as
  python-can's SocketCAN backend reports them;
* remote frames: ``ID#R`` with an optional DLC digit (``123#R4``); the frame gets DLC zero bytes;
* CAN FD (``ID##F...``) and CAN XL lines are rejected (counted separately), as is anything else
  that does not parse: counted, the first few reported with their line numbers, skipped;
* a time outside 1970..2100 (:mod:`airbrake_diag.bounds`: more than 10 digits of seconds, or
  past the start of 2100) is rejected and counted apart (``time_rejected``): never a frame;
* an optional trailing ``R``/``T`` token (``candump -x``: received/transmitted) is accepted.

Written files use candump's layout (6-digit fraction, upper-case hex), so ``canplayer`` replays
them: its parser reads the fraction as microseconds, so a writer must print exactly 6 digits
(times are floored to the microsecond; :attr:`CandumpWriter.truncated_ns` counts frames whose
time had sub-microsecond digits).
"""

from __future__ import annotations

import io
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, TextIO

import numpy as np

from airbrake_diag.bounds import T_MAX_NS, T_MAX_S
from airbrake_diag.errors import LogFormatError
from airbrake_diag.records import RawFrame

log = logging.getLogger(__name__)

#: linux/can.h
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_MAX_DLEN = 8
#: Problems reported one by one; the rest are only counted.
MAX_REPORTED_PROBLEMS = 20
#: A log file is read in blocks of about this many bytes (whole lines).
READ_BLOCK_BYTES = 1 << 20

_HEX = frozenset("0123456789abcdefABCDEF")


class CandumpLineError(ValueError):
    """One line is not a candump frame; ``fd`` is true for a CAN FD / XL line, ``time`` for a
    time outside the sane window (:mod:`airbrake_diag.bounds`)."""

    def __init__(self, reason: str, fd: bool = False, time: bool = False) -> None:
        super().__init__(reason)
        self.fd = fd
        self.time = time


#: Digits of the seconds of the latest accepted time (2100-01-01: 4102444800 s).
_MAX_SECONDS_DIGITS = len(str(T_MAX_S))


def parse_timestamp_ns(text: str) -> int:
    """``"(1700000000.000100)"`` -> 1700000000000100000 [ns], exactly."""
    if len(text) < 4 or text[0] != "(" or text[-1] != ")":
        raise CandumpLineError(f"timestamp {_clip(text)} is not (SECONDS.FRACTION)")
    sec, dot, frac = text[1:-1].partition(".")
    if not (dot and sec.isdigit() and frac.isdigit() and sec.isascii() and frac.isascii()):
        raise CandumpLineError(f"timestamp {_clip(text)} is not (SECONDS.FRACTION)")
    if len(frac) > 9:
        raise CandumpLineError(f"timestamp {_clip(text)} has more than 9 decimals")
    digits = sec.lstrip("0")
    if len(digits) > _MAX_SECONDS_DIGITS:  # before int(): thousands of digits would raise
        raise CandumpLineError(f"timestamp of {len(digits)} digits of seconds is after the "
                               f"year 2100", time=True)
    t_ns = int(sec) * 1_000_000_000 + int(frac) * 10 ** (9 - len(frac))
    if t_ns > T_MAX_NS:
        raise CandumpLineError(f"timestamp {_clip(text)} is after the year 2100", time=True)
    return t_ns


def _clip(text: str, n: int = 40) -> str:
    return repr(text) if len(text) <= n else f"{text[:n]!r}... ({len(text)} characters)"


def parse_frame(text: str, t_ns: int = 0, channel: str = "") -> RawFrame:
    """``"18FF1121#7419FFFFFFFFFF09"`` (can-utils' ASCII frame) -> :class:`RawFrame`."""
    id_text, sep, rest = text.partition("#")
    if not sep:
        raise CandumpLineError(f"frame {text!r} has no '#'")
    if rest.startswith("#"):
        raise CandumpLineError("CAN FD frame (##) not supported", fd=True)
    n = len(id_text)
    if n not in (3, 8) or not _HEX.issuperset(id_text):
        raise CandumpLineError(f"identifier {id_text!r} is not 3 or 8 hex digits")
    can_id = int(id_text, 16)
    is_error = False
    if n == 3:
        extended = False
        if can_id > CAN_SFF_MASK:
            raise CandumpLineError(f"11-bit identifier {id_text} is above 7FF")
    else:
        if can_id & CAN_ERR_FLAG:
            if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG):
                raise CandumpLineError(f"error frame id {id_text} has EFF/RTR bits")
            is_error = True
            extended = False
            can_id &= CAN_EFF_MASK & ~CAN_ERR_FLAG
        elif can_id & ~CAN_EFF_MASK:
            raise CandumpLineError(f"29-bit identifier {id_text} has flag bits set")
        else:
            extended = True
    if rest[:1] in ("R", "r"):
        if is_error:
            raise CandumpLineError("an error frame cannot be a remote frame")
        dlc_text = rest[1:]
        if dlc_text == "":
            dlc = 0
        elif len(dlc_text) == 1 and dlc_text in "012345678":
            dlc = int(dlc_text)
        elif len(dlc_text) == 3 and dlc_text[0] == "8" and dlc_text[1] == "_":
            dlc = 8  # 8 with a raw DLC 9..F: ignored
        else:
            raise CandumpLineError(f"remote frame DLC {dlc_text!r} is not 0..8")
        return RawFrame(t_ns, can_id, bytes(dlc), extended, False, True, channel)
    data_text, us, raw_dlc = rest.partition("_")
    if "." in data_text:
        data_text = data_text.replace(".", "")
    if len(data_text) % 2 or not _HEX.issuperset(data_text):
        raise CandumpLineError(f"data {rest!r} is not hex byte pairs")
    if len(data_text) > 2 * CAN_MAX_DLEN:
        raise CandumpLineError(f"{len(data_text) // 2} data bytes: CAN CC carries at most 8")
    if us and (len(data_text) != 16 or len(raw_dlc) != 1 or raw_dlc not in "9abcdefABCDEF"):
        raise CandumpLineError(f"raw DLC {rest!r}: only 8 bytes may have a raw DLC 9..F")
    return RawFrame(t_ns, can_id, bytes.fromhex(data_text), extended, is_error, False, channel)


def parse_line(line: str) -> RawFrame:
    """One candump log line -> :class:`RawFrame`; raises :class:`CandumpLineError`."""
    parts = line.split()
    if len(parts) == 4 and parts[3] in ("R", "T"):
        parts = parts[:3]
    if len(parts) != 3:
        if len(parts) >= 3 and "##" in parts[2]:
            raise CandumpLineError("CAN FD frame (##) not supported", fd=True)
        raise CandumpLineError(f"expected '(TIME) INTERFACE ID#DATA', got {len(parts)} fields")
    return parse_frame(parts[2], parse_timestamp_ns(parts[0]), parts[1])


def format_frame(frame: RawFrame) -> str:
    """The can-utils ASCII form of a frame: ``18FF1121#7419FFFFFFFFFF09``."""
    n = len(frame.data)
    if n > CAN_MAX_DLEN:
        raise ValueError(f"a {n}-byte frame is CAN FD: the candump CC format carries 8")
    if frame.is_error:
        return "%08X#%s" % ((frame.arbitration_id & CAN_EFF_MASK) | CAN_ERR_FLAG,
                            frame.data.hex().upper())
    if frame.is_extended:
        if not 0 <= frame.arbitration_id <= CAN_EFF_MASK:
            raise ValueError(f"29-bit id 0x{frame.arbitration_id:X} out of range")
        head = "%08X#" % frame.arbitration_id
    else:
        if not 0 <= frame.arbitration_id <= CAN_SFF_MASK:
            raise ValueError(f"11-bit id 0x{frame.arbitration_id:X} out of range")
        head = "%03X#" % frame.arbitration_id
    if frame.is_remote:
        return head + ("R%d" % n if n else "R")
    return head + frame.data.hex().upper()


@dataclass
class CandumpStats:
    """What reading a candump log found.

    Attributes
    ----------
    lines : lines read (blank lines included).
    frames : frames yielded.
    malformed : lines skipped because they do not parse (CAN FD lines not included).
    fd_rejected : CAN FD / XL lines skipped.
    time_rejected : lines skipped because their time is outside 1970..2100.
    problems : (line number, reason) of the first :data:`MAX_REPORTED_PROBLEMS` skipped lines.
    """

    lines: int = 0
    frames: int = 0
    malformed: int = 0
    fd_rejected: int = 0
    time_rejected: int = 0
    problems: list[tuple[int, str]] = field(default_factory=list)

    @property
    def skipped(self) -> int:
        return self.malformed + self.fd_rejected + self.time_rejected

    def summary(self) -> str:
        """One line: counts and the first problem."""
        text = f"{self.frames} frames from {self.lines} lines"
        if self.skipped:
            text += (f"; skipped {self.malformed} malformed and {self.fd_rejected} CAN FD "
                     f"line(s)")
            if self.time_rejected:
                text += f" and {self.time_rejected} with a time outside 1970..2100"
            if self.problems:
                line, reason = self.problems[0]
                text += f" (first: line {line}: {reason})"
        return text


class CandumpReader:
    """Iterate the frames of a candump log; bad lines are counted in :attr:`stats`, never fatal.

    Parameters
    ----------
    source : path or text stream
    max_reported : the first this many problems are logged (``logging`` warnings) and kept in
        ``stats.problems``; later ones are only counted (rate limit).
    """

    def __init__(self, source: str | Path | TextIO, max_reported: int = MAX_REPORTED_PROBLEMS):
        self.source = source
        self.name = str(source) if isinstance(source, (str, Path)) else getattr(
            source, "name", "<stream>")
        self.max_reported = max_reported
        self.stats = CandumpStats()

    def __iter__(self) -> Iterator[RawFrame]:
        if isinstance(self.source, (str, Path)):
            try:
                f = open(self.source, "rb")  # noqa: SIM115
            except OSError as exc:
                raise LogFormatError(f"cannot read {self.source}: {exc.strerror}") from exc
            with f:
                yield from self._file_frames(f)
        else:
            yield from self._frames(self.source)
        if self.stats.skipped > len(self.stats.problems):
            log.warning("%s: %d more bad line(s) not reported one by one", self.name,
                        self.stats.skipped - len(self.stats.problems))

    def _frames(self, lines: Iterable[str]) -> Iterator[RawFrame]:
        stats = self.stats
        for number, line in enumerate(lines, start=stats.lines + 1):
            stats.lines = number
            frame = self._line(number, line)
            if frame is not None:
                yield frame

    def _line(self, number: int, line: str) -> RawFrame | None:
        """The frame of line ``number`` (counted in :attr:`stats`), None for a blank or a
        bad line (counted, the first few reported)."""
        stats = self.stats
        if not line.strip():
            return None
        try:
            frame = parse_line(line)
        except CandumpLineError as exc:
            if exc.fd:
                stats.fd_rejected += 1
            elif exc.time:
                stats.time_rejected += 1
            else:
                stats.malformed += 1
            if len(stats.problems) < self.max_reported:
                stats.problems.append((number, str(exc)))
                log.warning("%s:%d: skipped: %s", self.name, number, exc)
            return None
        stats.frames += 1
        return frame

    def _file_frames(self, f: BinaryIO) -> Iterator[RawFrame]:
        """The frames of a file opened in binary mode, read in blocks of whole lines.

        The same frames, counts and reports as reading it as ASCII text (undecodable bytes
        replaced, universal newlines) line by line: a block of plain ASCII without carriage
        returns goes through the compiled parser (:mod:`airbrake_diag.io.candump_lines`),
        whose uncommon lines come back here; any other block is decoded and read as text.
        ``stats`` is updated a block at a time.
        """
        rest = b""
        while True:
            chunk = f.read(READ_BLOCK_BYTES)
            block = rest + chunk
            if not chunk:
                rest = b""
            else:
                cut = block.rfind(b"\n") + 1
                if cut == 0:
                    rest = block
                    continue
                block, rest = block[:cut], block[cut:]
            if block:
                yield from self._block_frames(block)
            if not chunk:
                return

    def _block_frames(self, block: bytes) -> Iterator[RawFrame]:
        stats = self.stats
        raw = np.frombuffer(block, np.uint8)
        if b"\r" in block or raw.max() >= 0x80:
            yield from self._frames(io.StringIO(block.decode("ascii", errors="replace"),
                                                newline=None))
            return
        from airbrake_diag.io.candump_lines import LINE_FRAME, LINE_PYTHON, parse_block

        kind, t, a, ext, dlen, dbuf, start, stop, name, names, c0, c1 = parse_block(raw)
        data = dbuf.tobytes()
        ends = np.cumsum(dlen).tolist()
        chans = [block[i:j].decode("ascii") for i, j in names.tolist()]
        base = stats.lines
        n = len(kind)
        if n and (kind == LINE_FRAME).all() and name.min() >= 0:
            frames = [RawFrame(ti, ai, data[e - d:e], x, False, False, chans[k])
                      for ti, ai, e, d, x, k in zip(t.tolist(), a.tolist(), ends,
                                                    dlen.tolist(), ext.tolist(),
                                                    name.tolist(), strict=True)]
            stats.lines = base + n
            stats.frames += n
            yield from frames
            return
        kind_l, t_l, a_l, x_l, d_l = (kind.tolist(), t.tolist(), a.tolist(), ext.tolist(),
                                      dlen.tolist())
        name_l, c0_l, c1_l, s_l, e_l = (name.tolist(), c0.tolist(), c1.tolist(), start.tolist(),
                                        stop.tolist())
        for i in range(n):
            stats.lines = base + i + 1
            k = kind_l[i]
            if k == LINE_FRAME:
                j = name_l[i]
                ch = chans[j] if j >= 0 else block[c0_l[i]:c1_l[i]].decode("ascii")
                stats.frames += 1
                yield RawFrame(t_l[i], a_l[i], data[ends[i] - d_l[i]:ends[i]], x_l[i], False,
                               False, ch)
            elif k == LINE_PYTHON:
                frame = self._line(base + i + 1, block[s_l[i]:e_l[i]].decode("ascii"))
                if frame is not None:
                    yield frame


def read_candump(source: str | Path | TextIO) -> list[RawFrame]:
    """All frames of a candump log (bad lines skipped; use :class:`CandumpReader` for the
    counts). Raises :class:`LogFormatError` if the file cannot be opened or holds no frame
    but does hold lines."""
    reader = CandumpReader(source)
    frames = list(reader)
    if not frames and reader.stats.skipped:
        raise LogFormatError(f"{reader.name}: no candump frame in {reader.stats.lines} lines "
                             f"({reader.stats.summary()})")
    return frames


class CandumpWriter:
    """Write frames as candump ``-L`` log lines.

    ``default_channel`` names the interface of frames whose ``channel`` is empty. Times are
    floored to the microsecond (see module docstring); ``truncated_ns`` counts frames that
    lost sub-microsecond digits.
    """

    def __init__(self, stream: TextIO, default_channel: str = "can0") -> None:
        if not default_channel or any(c.isspace() for c in default_channel):
            raise ValueError(f"interface name {default_channel!r} is empty or has blanks")
        self.stream = stream
        self.default_channel = default_channel
        self.frames = 0
        self.truncated_ns = 0
        self._checked: set[str] = {default_channel}

    def write(self, frame: RawFrame) -> None:
        t = frame.t_ns
        if t < 0:
            raise ValueError(f"negative timestamp {t} ns")
        us, rest = divmod(t, 1000)
        if rest:
            self.truncated_ns += 1
        sec, usec = divmod(us, 1_000_000)
        channel = frame.channel or self.default_channel
        if channel not in self._checked:
            if any(c.isspace() for c in channel):
                raise ValueError(f"interface name {channel!r} has blanks")
            self._checked.add(channel)
        self.stream.write("(%d.%06d) %s %s\n" % (sec, usec, channel, format_frame(frame)))
        self.frames += 1

    def write_all(self, frames: Iterable[RawFrame]) -> int:
        for f in frames:
            self.write(f)
        return self.frames


def write_candump(path: str | Path, frames: Iterable[RawFrame],
                  default_channel: str = "can0") -> CandumpWriter:
    """Write ``frames`` to the candump log ``path``; returns the writer (counts)."""
    with open(path, "w", encoding="ascii", newline="\n") as f:
        writer = CandumpWriter(f, default_channel)
        writer.write_all(frames)
    return writer


__all__ = [
    "CAN_ERR_FLAG", "CandumpLineError", "CandumpReader", "CandumpStats", "CandumpWriter",
    "format_frame", "parse_frame", "parse_line", "parse_timestamp_ns", "read_candump",
    "write_candump",
]
