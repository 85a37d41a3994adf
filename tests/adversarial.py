"""Adversarial frame sequences for the pipeline's equivalence tests (not a test module).

:func:`adversarial_sequence` takes a clean simulated bus and mixes into it, deterministically
(``seed``), everything the receive path must survive: lost, duplicated and out-of-order frames,
the same counter with new data, error and bus-off frames, short and long frames, not-available
and out-of-range values, unknown source addresses, foreign PGNs, 11-bit and remote frames, AIR1,
stale gaps of one input, of all inputs and of a chamber, a small and a large clock jump back,
a jump forward, equal timestamps, and quiet-bus ticks. Items are frames or ``("tick", t_ns)``.
"""

from __future__ import annotations

import dataclasses
import random

from airbrake_diag.canbus import j1939
from airbrake_diag.records import RawFrame


def _pgn(frame: RawFrame) -> int | None:
    if not frame.is_extended or frame.is_error:
        return None
    return j1939.pgn_of(frame.arbitration_id)


def _mutate(frame: RawFrame, rng: random.Random, vehicle) -> list:
    """The frame and what the bus may add around it."""
    t = frame.t_ns
    r = rng.random()
    if r < 0.010:
        return []  # lost: the next counter jumps
    out: list = [frame]
    if r < 0.020:
        out.append(frame)  # duplicate
    elif r < 0.030:
        out.append(dataclasses.replace(frame, t_ns=t - rng.choice((1, 300_000, 900_000))))
    elif r < 0.034:
        out.append(RawFrame(t, rng.choice((0x40, 0x04, 0x44)), bytes(8), is_extended=False,
                            is_error=True, channel=rng.choice(("", "vcan0"))))
    elif r < 0.038:
        out.append(dataclasses.replace(frame, data=frame.data[:rng.randint(0, 7)]))
    elif r < 0.042:
        at = rng.choice((0, 2))
        data = frame.data[:at] + b"\xff" * 2 + frame.data[at + 2:]
        out.append(dataclasses.replace(frame, t_ns=t + 1, data=data))
    elif r < 0.046:
        sa = rng.choice((0x55, 0x13, 0x22, 0x12, 0x11, 0x21))
        out.append(dataclasses.replace(frame, arbitration_id=frame.arbitration_id & ~0xFF | sa))
    elif r < 0.050:
        out.append(RawFrame(t, j1939.make_id(0xFEF1, 0x00), bytes(range(8))))
    elif r < 0.053:
        out.append(RawFrame(t, 0x123, frame.data, is_extended=False))
    elif r < 0.055:
        out.append(RawFrame(t, frame.arbitration_id, bytes(frame.dlc), is_remote=True))
    elif r < 0.060:
        high = bytes((0x00, rng.choice((0xF0, 0xFA, 0x80)))) + frame.data[2:]
        out.append(dataclasses.replace(frame, t_ns=t + 2, data=high))
    elif r < 0.064:
        flipped = bytes((frame.data[0] ^ 0x01,)) + frame.data[1:]
        out.append(dataclasses.replace(frame, t_ns=t + 3, data=flipped))  # same counter
    elif r < 0.066:
        out.append(dataclasses.replace(frame, data=frame.data + b"\x00"))  # 9 bytes
    elif r < 0.068:
        sa = vehicle.inputs.supply_source_address
        out.append(RawFrame(t, j1939.make_id(j1939.PGN_AIR1, sa),
                            bytes((0xFF, 0xFF, 0x70, 0x71, 0xFF, 0xFF, 0xFF, 0xFF))))
    elif r < 0.072:
        out.append(dataclasses.replace(frame, arbitration_id=(frame.arbitration_id
                                                              & ~(7 << 26)) | (3 << 26)))
    elif r < 0.075:
        out.append(("tick", t + rng.choice((0, 5_000_000, 20_000_000))))
    elif r < 0.078:
        out.append(dataclasses.replace(frame, is_extended=False))
    return out


def adversarial_sequence(vehicle, frames: list[RawFrame], seed: int = 7) -> list:
    """A long sequence of bad input built from the clean ``frames`` (see module docstring)."""
    rng = random.Random(seed)
    n = len(frames)
    treadle = {i for i, f in enumerate(frames) if _pgn(f) == j1939.PGN_TREADLE}
    supply = {i for i, f in enumerate(frames) if _pgn(f) == j1939.PGN_SUPPLY}
    chamber = {i for i, f in enumerate(frames) if _pgn(f) == j1939.PGN_CHAMBER}
    drop: set[int] = set()
    # stale gaps: treadle 30 ms, supply 15 ms, a chamber 40 ms, everything 60 ms, a short 8 ms
    for start, length, which in ((n // 10, 90, treadle), (n // 5, 45, supply),
                                 (n // 4, 120, chamber), (n // 3, 180, None),
                                 (n // 2, 24, treadle)):
        for i in range(start, min(n, start + length)):
            if which is None or i in which:
                drop.add(i)
    out: list = []
    for i, f in enumerate(frames):
        if i in drop:
            continue
        out.extend(_mutate(f, rng, vehicle))
        if i == (2 * n) // 3:
            out.append(("tick", f.t_ns + 50_000_000))  # quiet bus: everything goes stale
    third = len(out) // 3
    # a small jump back (0.5 s: frames out of order, no restart), a large one (restart), and
    # a jump forward (5 s: everything stale at once)
    back = [dataclasses.replace(f, t_ns=f.t_ns - 500_000_000) if isinstance(f, RawFrame) else f
            for f in out[third:third + 200]]
    fwd = [dataclasses.replace(f, t_ns=f.t_ns + 5_000_000_000) for f in frames[-600:]]
    return out[:third] + back + out[third:2 * third] + out[:400] + out[2 * third:] + fwd


def drive(pipeline, items: list, step=None) -> list[list]:
    """The records of every item (``pipeline.step`` or ``step`` on frames, ``tick`` on ticks)."""
    step = step or pipeline.step
    return [pipeline.tick(item[1]) if isinstance(item, tuple) else step(item) for item in items]
