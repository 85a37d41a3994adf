"""Every CAN log format python-can reads and writes, as :class:`RawFrame` streams.

What CAN engineers record with (Vector CANalyzer/CANoe ASC and BLF, PEAK TRC, python-can CSV
and SQLite, ASAM MF4 when ``asammdf`` is installed, ``candump`` with or without ``-L``) is read
here; our own MCAP and candump ``-L`` readers stay the fast paths (:mod:`.mcap_log`,
:mod:`.candump`), and :func:`read_python_can` gives the same frames for the same file (ids,
data, flags; timestamps to 1 us, the resolution of a python-can float timestamp).

The format is told by content first (magic bytes, header lines, the shape of the first
frame lines), then by the file name's extension, so that a misnamed file still reads and a
file of no known format is refused with one line naming the accepted formats
(:func:`sniff_format`). Writing raw frames (``replay --out X.blf``) uses python-can's own
writers (:class:`FrameFileWriter`).

Plain ``candump`` output (no ``-L``) is read by :class:`CandumpOutputReader`: its timestamps
must be absolute or from zero (``-ta``, ``-tz``, ``-tA``); ``-td`` deltas are not told apart
from ``-tz`` and a file without timestamps is refused (it has no timing to replay).

Frames from python-can: ``t_ns`` is the message's float timestamp [s] rounded to whole
microseconds (as the daemon does, :func:`airbrake_diag.daemon.message_to_frame`); ASC and TRC
files hold times relative to their header's start, read as absolute times (the header's
date, in local time as the writers put it there).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from airbrake_diag.errors import LogFormatError
from airbrake_diag.io import mcap_log
from airbrake_diag.io.candump import (
    CandumpLineError,
    CandumpStats,
    CandumpWriter,
    parse_line,
    parse_timestamp_ns,
)
from airbrake_diag.records import RawFrame

#: Non-blank lines looked at when telling a text format by content.
SNIFF_LINES = 50
#: Bytes read from the start of a file to tell its format.
SNIFF_BYTES = 8192


@dataclass(frozen=True)
class LogFormat:
    """One readable log format: ``kind`` (FrameSource.kind), name, suffixes, binary magic."""

    kind: str
    name: str
    suffixes: tuple[str, ...]
    magic: bytes | None = None


#: Formats in the order they are tried by content (binary magics first).
FORMATS: tuple[LogFormat, ...] = (
    LogFormat("mcap", "MCAP (airbrake-diag)", (".mcap",), mcap_log.MAGIC),
    LogFormat("blf", "Vector BLF", (".blf",), b"LOGG"),
    LogFormat("mf4", "ASAM MF4 (needs asammdf)", (".mf4",), b"MDF     "),
    LogFormat("sqlite", "python-can SQLite", (".db",), b"SQLite format 3\x00"),
    LogFormat("candump", "candump -L/-l", (".log",)),
    LogFormat("candump_output", "candump output (-ta/-tz/-tA)", (".txt", ".candump")),
    LogFormat("asc", "Vector ASC", (".asc",)),
    LogFormat("trc", "PEAK TRC", (".trc",)),
    LogFormat("csv", "python-can CSV", (".csv",)),
)
_BY_KIND = {f.kind: f for f in FORMATS}
#: Suffixes ``replay --out`` writes raw frames to with python-can's writers.
RAW_WRITE_SUFFIXES = (".asc", ".blf", ".csv", ".log", ".trc")


def accepted_formats() -> str:
    """``"MCAP (airbrake-diag) (.mcap), Vector BLF (.blf), ..."`` for error messages."""
    return ", ".join(f"{f.name} ({'/'.join(f.suffixes)})" for f in FORMATS)


# candump without -L: [(timestamp)] iface [RX/TX flags] ID [DLC] data...
_OUTPUT_LINE = re.compile(
    r"^\s*(?:\((?P<ts>[^)]*)\)\s+)?(?P<ch>\S+)\s+(?:[RT]X\s+\S\s+\S\s+)?"
    r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})\s+\[(?P<dlc>\d{1,2})\]\s*(?P<rest>.*)$")
_ASC_HEADER = re.compile(r"^(date |base (hex|dec)|internal events|// version|begin triggerblock)",
                         re.IGNORECASE)
_CSV_HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data"
#: linux/can/error.h: the error-class bits of an error frame's id.
_CAN_ERR_FLAG = 0x20000000


def _text_lines(head: bytes) -> list[str] | None:
    """The first non-blank lines of ``head`` if it is text, else None."""
    if b"\x00" in head:
        return None
    text = head.decode("utf-8", errors="replace")
    if text.count("\ufffd") > 4:
        return None
    lines = text.splitlines()
    if len(head) == SNIFF_BYTES and lines:
        lines = lines[:-1]   # the last line may be cut
    return [line for line in lines if line.strip()][:SNIFF_LINES]


def _is_candump_l(lines: list[str]) -> bool:
    for line in lines:
        try:
            parse_line(line)
            return True
        except CandumpLineError:
            continue
    return False


def sniff_format(path: str | Path) -> str:
    """The ``kind`` of the log at ``path`` (a :data:`FORMATS` kind), by content, else by
    extension.

    Raises
    ------
    LogFormatError
        Unreadable, empty or of no accepted format (one line, no file content echoed).
    """
    try:
        with open(path, "rb") as f:
            head = f.read(SNIFF_BYTES)
    except OSError as exc:
        raise LogFormatError(f"cannot read {path}: {exc.strerror}") from exc
    for fmt in FORMATS:
        if fmt.magic is not None and head.startswith(fmt.magic):
            return fmt.kind
    lines = _text_lines(head)
    if lines is not None:
        if not lines:
            return "candump"   # an empty log: no frames, a clear summary
        first = lines[0].lstrip()
        if first.startswith(";$FILEVERSION") or first.startswith(";###"):
            return "trc"
        if first.replace(" ", "").lower().startswith(_CSV_HEADER):
            return "csv"
        if any(_ASC_HEADER.match(line.strip()) for line in lines[:10]):
            return "asc"
        if _is_candump_l(lines):
            return "candump"
        if any(_OUTPUT_LINE.match(line) for line in lines):
            return "candump_output"
    suffix = Path(path).suffix.lower()
    for fmt in FORMATS:
        if suffix in fmt.suffixes and fmt.magic is None and fmt.kind != "candump" \
                and lines is not None:
            return fmt.kind
    what = "binary data" if lines is None else "text"
    raise LogFormatError(f"{path}: not a candump log nor any other accepted CAN log ({what} "
                         f"of no known format); accepted: {accepted_formats()}")


# ------------------------------------------------------------------ python-can readers
def message_frame(msg: Any) -> RawFrame:
    """A python-can ``Message`` from a log file as a :class:`RawFrame` (``t_ns`` rounded to
    whole microseconds; a remote frame carries DLC zero bytes, as the candump reader's)."""
    channel = "" if msg.channel is None else str(msg.channel)
    t_ns = round(msg.timestamp * 1e6) * 1000
    if msg.is_remote_frame:
        return RawFrame(t_ns, msg.arbitration_id, bytes(msg.dlc), msg.is_extended_id,
                        False, True, channel)
    if msg.is_error_frame:
        return RawFrame(t_ns, msg.arbitration_id & ~_CAN_ERR_FLAG, bytes(msg.data), False,
                        True, False, channel)
    return RawFrame(t_ns, msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                    False, False, channel)


def _python_can_reader(path: str | Path, kind: str):
    from can.io import asc, blf, canutils, csv, sqlite, trc

    if kind == "asc":
        return asc.ASCReader(path, relative_timestamp=False)
    if kind == "blf":
        return blf.BLFReader(path)
    if kind == "trc":
        return trc.TRCReader(path)
    if kind == "csv":
        return csv.CSVReader(path)
    if kind == "sqlite":
        return sqlite.SqliteReader(path)
    if kind == "candump":
        return canutils.CanutilsLogReader(path)
    if kind == "mf4":
        try:
            from can.io import mf4
            return mf4.MF4Reader(path)
        except (ImportError, NotImplementedError) as exc:
            raise LogFormatError(f"{path}: an MF4 log needs asammdf "
                                 f"(pip install 'python-can[mf4]')") from exc
    raise LogFormatError(f"{path}: python-can has no reader for {kind!r}")


def read_python_can(path: str | Path, kind: str) -> Iterator[RawFrame]:
    """The frames of the log at ``path`` read with python-can's reader for ``kind``.

    CAN FD frames are skipped (the pipeline is classic CAN); a reader that fails part way
    raises :class:`LogFormatError` naming the file and how many frames were read.
    """
    try:
        reader = _python_can_reader(path, kind)
    except LogFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - python-can readers raise many kinds
        raise LogFormatError(f"{path}: cannot read as {_BY_KIND[kind].name}: "
                             f"{_one_line(exc)}") from exc
    n = 0
    try:
        with reader:
            for msg in reader:
                if msg.is_fd:
                    continue
                n += 1
                yield message_frame(msg)
    except LogFormatError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise LogFormatError(f"{path}: {_BY_KIND[kind].name} unreadable after {n} frame(s): "
                             f"{_one_line(exc)}") from exc


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())[:200]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ------------------------------------------------------------------ candump output
class CandumpOutputReader:
    """Frames of plain ``candump`` output (``candump -ta vcan0 > x.txt``); bad lines are
    counted in :attr:`stats` (a :class:`CandumpStats`), CAN FD lines rejected."""

    def __init__(self, path: str | Path) -> None:
        self.path = path
        self.stats = CandumpStats()

    def __iter__(self) -> Iterator[RawFrame]:
        stats = self.stats
        try:
            f = open(self.path, encoding="utf-8", errors="replace")  # noqa: SIM115
        except OSError as exc:
            raise LogFormatError(f"cannot read {self.path}: {exc.strerror}") from exc
        with f:
            for number, line in enumerate(f, start=1):
                stats.lines = number
                if not line.strip():
                    continue
                try:
                    frame = parse_output_line(line)
                except CandumpLineError as exc:
                    if exc.fd:
                        stats.fd_rejected += 1
                    else:
                        stats.malformed += 1
                    if len(stats.problems) < 20:
                        stats.problems.append((number, str(exc)))
                    if stats.frames == 0 and "no timestamp" in str(exc):
                        raise LogFormatError(f"{self.path}: line {number}: candump output "
                                             f"without timestamps cannot be replayed; record "
                                             f"with candump -L (or -ta)") from None
                    continue
                stats.frames += 1
                yield frame
        if stats.frames == 0 and stats.skipped:
            raise LogFormatError(f"{self.path}: not a candump output ({stats.summary()})")


def _output_time_ns(text: str) -> int:
    if "-" in text and " " in text:   # -tA: (2026-12-17 07:12:10.123456), local time
        day, _, frac = text.partition(".")
        try:
            whole = datetime.strptime(day, "%Y-%m-%d %H:%M:%S")
        except ValueError:
            raise CandumpLineError(f"timestamp ({text}) is not a candump -tA time") from None
        if not frac.isdigit() or len(frac) > 9:
            raise CandumpLineError(f"timestamp ({text}) is not a candump -tA time")
        return int(whole.timestamp()) * 1_000_000_000 + int(frac) * 10 ** (9 - len(frac))
    return parse_timestamp_ns(f"({text})")


def parse_output_line(line: str) -> RawFrame:
    """One line of plain candump output -> :class:`RawFrame`.

    ``(1700000000.000100)  vcan0  18FF1121   [8]  74 19 FF FF FF FF FF 09``; remote frames
    (``remote request``), error frames (CAN_ERR_FLAG in the id), optional ``-x`` RX/TX columns
    and ``-a`` ASCII are accepted; CAN FD (``[08]``..``[64]``) is rejected.
    """
    m = _OUTPUT_LINE.match(line.rstrip("\r\n"))
    if m is None:
        raise CandumpLineError("not a candump output line")
    if m["ts"] is None:
        raise CandumpLineError("no timestamp")
    t_ns = _output_time_ns(m["ts"].strip())
    if len(m["dlc"]) > 1:
        raise CandumpLineError("CAN FD frame", fd=True)
    dlc = int(m["dlc"])
    if dlc > 8:
        raise CandumpLineError(f"DLC {dlc} > 8")
    ident = int(m["id"], 16)
    extended = len(m["id"]) == 8
    rest = m["rest"]
    if rest.startswith("remote request"):
        return RawFrame(t_ns, ident, bytes(dlc), extended, False, True, m["ch"])
    fields = rest.split()
    if len(fields) < dlc or not all(len(x) == 2 for x in fields[:dlc]):
        raise CandumpLineError(f"{dlc} data bytes expected")
    try:
        data = bytes(int(x, 16) for x in fields[:dlc])
    except ValueError:
        raise CandumpLineError("data is not hex bytes") from None
    if extended and ident & _CAN_ERR_FLAG:
        return RawFrame(t_ns, ident & ~_CAN_ERR_FLAG, data, False, True, False, m["ch"])
    return RawFrame(t_ns, ident, data, extended, False, False, m["ch"])


# ------------------------------------------------------------------ writing
class FrameFileWriter:
    """Raw frames into a log file by its suffix: ASC, BLF, CSV and TRC with python-can's
    writers (as ``can.Logger`` chooses them), candump ``.log`` with our
    :class:`~airbrake_diag.io.candump.CandumpWriter` (python-can's drops a remote frame's
    DLC; ours keeps it and writes what ``canplayer`` reads). python-can's TRC writer drops
    remote frames (it warns). The file is complete after :meth:`close`.
    """

    def __init__(self, path: str | Path, suffix: str | None = None) -> None:
        suffix = (suffix or Path(path).suffix).lower()
        if suffix not in RAW_WRITE_SUFFIXES:
            raise LogFormatError(f"{path}: raw frames are written as "
                                 f"{', '.join(RAW_WRITE_SUFFIXES)} only")
        self._candump = self._writer = self._file = None
        try:
            if suffix == ".log":
                self._file = open(path, "w", encoding="ascii", newline="\n")  # noqa: SIM115
                self._candump = CandumpWriter(self._file, "vcan0")
            else:   # python-can's writer class for the suffix (the path may be a .part)
                from can.io.logger import MESSAGE_WRITERS

                self._writer = MESSAGE_WRITERS[suffix](str(path))
        except OSError as exc:
            raise LogFormatError(f"cannot create {path}: {exc.strerror or exc}") from exc
        self.path = str(path)
        self.frames = 0

    def write_frame(self, frame: RawFrame) -> None:
        if self._candump is not None:
            self._candump.write(frame)
            self.frames += 1
            return
        import can

        if frame.is_remote:
            msg = can.Message(timestamp=frame.t_ns * 1e-9, arbitration_id=frame.arbitration_id,
                              is_extended_id=frame.is_extended, is_remote_frame=True,
                              dlc=len(frame.data), channel=frame.channel or None)
        else:
            msg = can.Message(timestamp=frame.t_ns * 1e-9, arbitration_id=frame.arbitration_id,
                              data=frame.data, is_extended_id=frame.is_extended,
                              is_error_frame=frame.is_error, channel=frame.channel or None)
        self._writer.on_message_received(msg)
        self.frames += 1

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        else:
            self._writer.stop()


def is_raw_output(path: str | Path) -> bool:
    """True if ``replay --out path`` means raw frames (by suffix), not an MCAP log."""
    return Path(path).suffix.lower() in RAW_WRITE_SUFFIXES


__all__ = [
    "FORMATS", "RAW_WRITE_SUFFIXES", "CandumpOutputReader", "FrameFileWriter", "LogFormat",
    "accepted_formats", "is_raw_output", "message_frame", "parse_output_line",
    "read_python_can", "sniff_format",
]
