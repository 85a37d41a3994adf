"""Compiled inner loop of the candump reader (numba): a block of log lines parsed in one call.

Pure byte work, no I/O: :class:`airbrake_diag.io.candump.CandumpReader` hands in a block of
whole lines (ASCII, ``\\n``-terminated, no ``\\r``) and gets arrays back. Only the common line
is parsed here, exactly as :func:`~airbrake_diag.io.candump.parse_line` parses it::

    (SECONDS.FRACTION) IFACE ID#DATA

with 1..10 digits of seconds (at most :data:`T_MAX_S`: later times are the Python parser's to
reject), 1..9 of fraction, blanks (spaces) between the fields, an 11-bit
(3 hex digits, <= 7FF) or a 29-bit identifier (8 hex digits, no flag bits) and 0..8 data
bytes as hex pairs. Every other line (error or remote frames, dotted data, raw DLCs, candump
-x suffixes, tabs, anything malformed) is flagged for the Python parser, so both give the same
frames, the same counts and the same errors. Empty lines are flagged as blank.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)

#: The latest accepted time [s] (:data:`airbrake_diag.bounds.T_MAX_S`, 2100-01-01).
T_MAX_S = 4_102_444_800

#: Line kinds of :func:`parse_block`.
LINE_FRAME, LINE_BLANK, LINE_PYTHON = 0, 1, 2
#: Distinct interface names a block may have before the rest go through Python.
MAX_CHANNEL_NAMES = 16


@_jit
def _hex(c):
    if 48 <= c <= 57:
        return c - 48
    if 65 <= c <= 70:
        return c - 55
    if 97 <= c <= 102:
        return c - 87
    return -1


@_jit
def _parse_line(buf, at, end, out_t, out_id, out_ext, dbuf, dpos, out_dlen, out_c0, out_c1, i):
    """Parse the line ``buf[at:end]`` (without its newline) into row ``i``; returns the new
    ``dpos``, or -1 if the line is not the common form."""
    k = at
    if k >= end or buf[k] != 40:  # (
        return -1
    k += 1
    sec = np.uint64(0)
    s0 = k
    while k < end and 48 <= buf[k] <= 57:
        sec = sec * np.uint64(10) + np.uint64(buf[k] - 48)
        k += 1
    if k == s0 or k - s0 > 10 or k >= end or buf[k] != 46:  # .
        return -1
    if sec > np.uint64(T_MAX_S):
        return -1  # out of the time window: the Python parser rejects and counts it
    k += 1
    frac = np.uint64(0)
    f0 = k
    while k < end and 48 <= buf[k] <= 57:
        frac = frac * np.uint64(10) + np.uint64(buf[k] - 48)
        k += 1
    nf = k - f0
    if nf == 0 or nf > 9 or k >= end or buf[k] != 41:  # )
        return -1
    k += 1
    for _ in range(9 - nf):
        frac = frac * np.uint64(10)
    if k >= end or buf[k] != 32:
        return -1
    while k < end and buf[k] == 32:
        k += 1
    c0 = k
    while k < end and 33 <= buf[k] <= 126:
        k += 1
    c1 = k
    if c1 == c0 or k >= end or buf[k] != 32:
        return -1
    while k < end and buf[k] == 32:
        k += 1
    i0 = k
    arb = 0
    while k < end and _hex(buf[k]) >= 0:
        arb = arb * 16 + _hex(buf[k])
        k += 1
    n_id = k - i0
    if k >= end or buf[k] != 35:  # #
        return -1
    k += 1
    if n_id == 3:
        if arb > 0x7FF:
            return -1
        ext = False
    elif n_id == 8:
        if arb > 0x1FFFFFFF:
            return -1  # error frames and flag bits: the Python parser
        ext = True
    else:
        return -1
    h0 = k
    while k < end and _hex(buf[k]) >= 0:
        k += 1
    n_hex = k - h0
    if k != end or n_hex % 2 != 0 or n_hex > 16:
        return -1
    for j in range(n_hex // 2):
        dbuf[dpos + j] = _hex(buf[h0 + 2 * j]) * 16 + _hex(buf[h0 + 2 * j + 1])
    out_t[i] = sec * np.uint64(1_000_000_000) + frac
    out_id[i] = arb
    out_ext[i] = ext
    out_dlen[i] = n_hex // 2
    out_c0[i] = c0
    out_c1[i] = c1
    return dpos + n_hex // 2


@_jit
def _same_bytes(buf, a0, a1, b0, b1):
    if a1 - a0 != b1 - b0:
        return False
    for k in range(a1 - a0):
        if buf[a0 + k] != buf[b0 + k]:
            return False
    return True


@_jit
def parse_block(buf):
    """The lines of ``buf`` (uint8, whole ``\\n``-terminated lines; the last may lack it).

    Returns ``(kind, t, id, ext, dlen, dbuf, start, end, name, names)`` per line: ``kind`` is
    :data:`LINE_FRAME` (parsed: receive time [ns], arbitration id, 29-bit, data length; the
    data bytes of the parsed lines follow each other in ``dbuf``; ``name`` indexes ``names``,
    rows of ``(start, end)`` of an interface name in ``buf``, or is -1 with the name at
    ``buf[c0:c1]`` of the line), :data:`LINE_BLANK` or :data:`LINE_PYTHON` (``buf[start:end]``
    is the line without its newline, for the Python parser). ``dlen`` is 0 for lines not
    parsed.
    """
    size = buf.shape[0]
    cap = 1
    for k in range(size):
        if buf[k] == 10:
            cap += 1
    kind = np.empty(cap, np.uint8)
    out_t = np.empty(cap, np.uint64)
    out_id = np.empty(cap, np.int64)
    out_ext = np.empty(cap, np.bool_)
    out_dlen = np.zeros(cap, np.int64)
    out_c0 = np.empty(cap, np.int64)
    out_c1 = np.empty(cap, np.int64)
    start = np.empty(cap, np.int64)
    stop = np.empty(cap, np.int64)
    out_name = np.empty(cap, np.int64)
    names = np.empty((MAX_CHANNEL_NAMES, 2), np.int64)
    n_names = 0
    dbuf = np.empty(size, np.uint8)
    dpos = 0
    n = 0
    pos = 0
    while pos < size:
        e = pos
        while e < size and buf[e] != 10:
            e += 1
        start[n] = pos
        stop[n] = e
        if e == pos:
            kind[n] = LINE_BLANK
        else:
            d = _parse_line(buf, pos, e, out_t, out_id, out_ext, dbuf, dpos, out_dlen, out_c0,
                            out_c1, n)
            if d < 0:
                kind[n] = LINE_PYTHON
                out_dlen[n] = 0
            else:
                kind[n] = LINE_FRAME
                dpos = d
                c0 = out_c0[n]
                c1 = out_c1[n]
                out_name[n] = -1
                for j in range(n_names):
                    if _same_bytes(buf, c0, c1, names[j, 0], names[j, 1]):
                        out_name[n] = j
                        break
                if out_name[n] < 0 and n_names < MAX_CHANNEL_NAMES:
                    names[n_names, 0] = c0
                    names[n_names, 1] = c1
                    out_name[n] = n_names
                    n_names += 1
        n += 1
        pos = e + 1
    return (kind[:n], out_t[:n], out_id[:n], out_ext[:n], out_dlen[:n], dbuf[:dpos],
            start[:n], stop[:n], out_name[:n], names[:n_names], out_c0[:n], out_c1[:n])
