"""Sane bounds of a frame: its time and its data length (pure, no I/O).

Every path that takes frames from outside (the candump and MCAP readers, replay, the daemon's
receive path) rejects, and counts, a frame outside these bounds before it reaches the pipeline
or the log writer:

* time: an integer number of ns in ``[0, T_MAX_NS]``: from the Unix epoch to the start of
  the year 2100 (a receive time beyond that is a broken clock or a corrupt log; a value of
  2^64 ns or more would not fit the MCAP record's u64 either). A non-finite or non-integer
  time (a NaN from a driver) is rejected too, and is not a bus error;
* data length: 0..8 bytes (CAN CC, :data:`CAN_MAX_DLEN`); the project decodes CAN CC only,
  so a CAN FD frame (0..64, :data:`CANFD_MAX_DLEN`) is rejected as unsupported, and anything
  longer than 64 bytes as impossible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

#: 2100-01-01T00:00:00Z [s since the Unix epoch].
T_MAX_S = 4_102_444_800
#: The latest accepted frame time [ns].
T_MAX_NS = T_MAX_S * 1_000_000_000
#: The earliest accepted frame time [ns] (the epoch: a log's clock never starts before it).
T_MIN_NS = 0
#: Data bytes of a CAN CC frame, at most.
CAN_MAX_DLEN = 8
#: Data bytes of a CAN FD frame, at most.
CANFD_MAX_DLEN = 64
#: Largest 29-bit identifier (and error-class bits of an error frame); 11-bit ids <= 0x7FF.
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
#: Rejected frames reported one by one (the rest are only counted).
MAX_REPORTED = 20


def time_ok(t_ns: object) -> bool:
    """``t_ns`` is an int number of ns in ``[T_MIN_NS, T_MAX_NS]`` (bools are not times)."""
    return type(t_ns) is int and T_MIN_NS <= t_ns <= T_MAX_NS


def time_problem(t_ns: object) -> str | None:
    """Why ``t_ns`` is not a frame time, or None if it is one."""
    if time_ok(t_ns):
        return None
    if isinstance(t_ns, float) and not math.isfinite(t_ns):
        return f"timestamp {t_ns} is not a finite number"
    if type(t_ns) is not int:
        return f"timestamp {t_ns!r} is not an integer number of ns"
    if t_ns < T_MIN_NS:
        return f"timestamp {t_ns} ns is before 1970"
    return f"timestamp {_short(t_ns)} ns is after the year 2100"


def length_problem(n: int, fd: bool = False) -> str | None:
    """Why ``n`` data bytes cannot be a frame (of the kind ``fd``), or None."""
    if fd:
        if not 0 <= n <= CANFD_MAX_DLEN:
            return f"{n} data bytes: a CAN FD frame carries at most {CANFD_MAX_DLEN}"
        return "CAN FD frame: not supported (CAN CC only)"
    if not 0 <= n <= CAN_MAX_DLEN:
        return f"{n} data bytes: a CAN frame carries at most {CAN_MAX_DLEN}"
    return None


def frame_problem(frame) -> tuple[str, str] | None:
    """``(kind, why)`` if a :class:`~airbrake_diag.records.RawFrame` is out of bounds (kind
    ``"time"``, ``"length"`` or ``"id"``), else None."""
    t = frame.t_ns
    if not (type(t) is int and T_MIN_NS <= t <= T_MAX_NS):
        return "time", time_problem(t) or "timestamp out of range"
    n = len(frame.data)
    if n > CAN_MAX_DLEN:
        return "length", length_problem(n) or f"{n} data bytes"
    a = frame.arbitration_id
    if not (0 <= a <= CAN_EFF_MASK and (frame.is_extended or frame.is_error
                                        or a <= CAN_SFF_MASK)):
        return "id", f"identifier {_short(a) if type(a) is int else repr(a)} out of range"
    return None


@dataclass
class Rejects:
    """Frames rejected by the bounds, per kind, and the first few reasons.

    Attributes
    ----------
    time : frames whose time is outside 1970..2100 or not an integer.
    length : frames with more data bytes than their kind carries (or CAN FD).
    id : frames whose identifier does not fit 11/29 bits.
    problems : the first :data:`MAX_REPORTED` reasons (with a position where known).
    """

    time: int = 0
    length: int = 0
    id: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.time + self.length + self.id

    def add(self, kind: str, why: str, where: str = "") -> None:
        setattr(self, kind, getattr(self, kind) + 1)
        if len(self.problems) < MAX_REPORTED:
            self.problems.append(f"{where}: {why}" if where else why)

    def check(self, frame, where: str = "") -> bool:
        """True if ``frame`` is within bounds; else it is counted here and False."""
        problem = frame_problem(frame)
        if problem is None:
            return True
        self.add(*problem, where=where)
        return False

    def summary(self) -> str:
        """One line: counts per kind and the first reason."""
        parts = [f"{n} {label}" for n, label in (
            (self.time, "with a time outside 1970..2100"),
            (self.length, "too long for CAN"), (self.id, "with an impossible id")) if n]
        text = f"{self.total} frame(s) rejected ({', '.join(parts)})"
        if self.problems:
            text += f"; first: {self.problems[0]}"
        return text


def _short(value: int) -> str:
    text = str(value) if value.bit_length() < 4000 else f"~2^{value.bit_length() - 1}"
    return text if len(text) <= 40 else f"{text[:12]}...({len(text)} digits)"


__all__ = ["CANFD_MAX_DLEN", "CAN_MAX_DLEN", "Rejects", "T_MAX_NS", "T_MAX_S", "T_MIN_NS",
           "frame_problem", "length_problem", "time_ok", "time_problem"]
