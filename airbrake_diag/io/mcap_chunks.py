"""Compiled inner loops of the MCAP log (numba): the ``/can/frames`` messages of a chunk read in
one call, and a chunk's message records assembled in one call.

Pure byte work, no I/O: :mod:`airbrake_diag.io.mcap_log` hands in the uncompressed chunk
and gets arrays back. Both exist because per-message Python costs ~1 us on the project
machines and a replay moves ~2.3 messages per frame each way.

Reading (:func:`scan_frame_chunk`): walks the records of an uncompressed chunk and parses every
message of one channel whose JSON is exactly the layout :meth:`McapLog.write_frame` prints
(the layout ``mcap_log._FRAME_RE`` matches). A message of that channel in any other layout is
flagged for the Python parser (``frame_from_json``), so both paths give the same frames and the
same errors. A chunk holding anything but message records (a schema or channel inside a chunk),
or malformed framing, returns a non-zero code: the caller then reads it the Python way, which
raises the documented errors.

Writing (:func:`assemble_chunk`): the message records of a chunk (header + JSON each, in
order), their sequence numbers per channel, and each channel's message index.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)

#: Return codes of :func:`scan_frame_chunk`.
SCAN_OK, SCAN_FALLBACK = 0, 1
#: Distinct channel names a chunk's frames may have before the rest go through Python.
MAX_CHANNEL_NAMES = 16

_P_T = np.frombuffer(b'{"t_ns":', np.uint8)
_P_ID = np.frombuffer(b',"id":', np.uint8)
_P_HEX = np.frombuffer(b',"id_hex":"', np.uint8)
_P_DLC = np.frombuffer(b'","dlc":', np.uint8)
_P_DATA = np.frombuffer(b',"data":"', np.uint8)
_P_EXT = np.frombuffer(b'","extended":', np.uint8)
_P_ERR = np.frombuffer(b',"error":', np.uint8)
_P_RTR = np.frombuffer(b',"remote":', np.uint8)
_P_CH = np.frombuffer(b',"channel":"', np.uint8)
_P_END = np.frombuffer(b'"}', np.uint8)
_TRUE = np.frombuffer(b"true", np.uint8)
_FALSE = np.frombuffer(b"false", np.uint8)


@_jit
def _lit(buf, at, end, lit):
    """Position after the literal ``lit`` at ``at``, -1 if it is not there."""
    n = lit.shape[0]
    if at + n > end:
        return -1
    for k in range(n):
        if buf[at + k] != lit[k]:
            return -1
    return at + n


@_jit
def _digits(buf, at, end):
    """(value, position after) of 1..19 ASCII digits at ``at``; position -1 if none or more."""
    v = np.uint64(0)
    k = at
    while k < end and 48 <= buf[k] <= 57:
        if k - at == 19:
            return v, -1
        v = v * np.uint64(10) + np.uint64(buf[k] - 48)
        k += 1
    if k == at:
        return v, -1
    return v, k


@_jit
def _boolean(buf, at, end):
    """(value, position after) of ``true`` or ``false`` at ``at``; position -1 if neither."""
    k = _lit(buf, at, end, _TRUE)
    if k >= 0:
        return True, k
    return False, _lit(buf, at, end, _FALSE)


@_jit
def _hex_digit(c):
    if 48 <= c <= 57:
        return c - 48
    if 97 <= c <= 102:
        return c - 87
    return -1


@_jit
def _parse_frame(buf, at, end, out_t, out_id, out_flags, out_dlen, dbuf, dpos, out_c0, out_c1,
                 i):
    """Parse the frame JSON ``buf[at:end]`` into row ``i``; its data bytes go to ``dbuf`` at
    ``dpos``. Returns the new ``dpos``, or -1 if the text is not exactly the written layout."""
    k = _lit(buf, at, end, _P_T)
    if k < 0:
        return -1
    t, k = _digits(buf, k, end)
    if k < 0:
        return -1
    k = _lit(buf, k, end, _P_ID)
    if k < 0:
        return -1
    a, k = _digits(buf, k, end)
    if k < 0:
        return -1
    k = _lit(buf, k, end, _P_HEX)
    if k < 0:
        return -1
    h = k
    while k < end and (48 <= buf[k] <= 57 or 65 <= buf[k] <= 70):
        k += 1
    if k == h:
        return -1
    k = _lit(buf, k, end, _P_DLC)
    if k < 0:
        return -1
    dlc, k = _digits(buf, k, end)
    if k < 0:
        return -1
    k = _lit(buf, k, end, _P_DATA)
    if k < 0:
        return -1
    h = k
    while k < end and _hex_digit(buf[k]) >= 0:
        k += 1
    n_hex = k - h
    if n_hex % 2 != 0 or np.uint64(n_hex // 2) != dlc:
        return -1  # the Python parser reports it
    for j in range(n_hex // 2):
        dbuf[dpos + j] = _hex_digit(buf[h + 2 * j]) * 16 + _hex_digit(buf[h + 2 * j + 1])
    k = _lit(buf, k, end, _P_EXT)
    if k < 0:
        return -1
    ext, k = _boolean(buf, k, end)
    if k < 0:
        return -1
    k = _lit(buf, k, end, _P_ERR)
    if k < 0:
        return -1
    err, k = _boolean(buf, k, end)
    if k < 0:
        return -1
    k = _lit(buf, k, end, _P_RTR)
    if k < 0:
        return -1
    rtr, k = _boolean(buf, k, end)
    if k < 0:
        return -1
    k = _lit(buf, k, end, _P_CH)
    if k < 0:
        return -1
    c0 = k
    # printable ASCII except space, '"' and '\' (the regex class [!#-\[\]-~])
    while k < end and (buf[k] == 33 or 35 <= buf[k] <= 91 or 93 <= buf[k] <= 126):
        k += 1
    c1 = k
    k = _lit(buf, k, end, _P_END)
    if k != end:
        return -1
    out_t[i] = t
    out_id[i] = a
    out_flags[i] = (1 if ext else 0) | (2 if err else 0) | (4 if rtr else 0)
    out_dlen[i] = n_hex // 2
    out_c0[i] = c0
    out_c1[i] = c1
    return dpos + n_hex // 2


@_jit
def _u64(buf, at):
    v = np.uint64(0)
    for k in range(7, -1, -1):
        v = (v << np.uint64(8)) | np.uint64(buf[at + k])
    return v


@_jit
def _same_bytes(buf, a0, a1, b0, b1):
    if a1 - a0 != b1 - b0:
        return False
    for k in range(a1 - a0):
        if buf[a0 + k] != buf[b0 + k]:
            return False
    return True


@_jit
def scan_frame_chunk(buf, cid):
    """The frames of channel ``cid`` in the uncompressed chunk ``buf`` (uint8).

    Returns ``(code, n, t, id, flags, dlen, dbuf, ok, c0, c1, name, names, in_order)``:
    ``code`` is :data:`SCAN_OK` or :data:`SCAN_FALLBACK` (read the chunk the Python way); rows
    ``[:n]`` are the channel's messages in file order: receive time [ns], arbitration id, flags
    (bit 0 extended, 1 error, 2 remote), data length; the data bytes of the parsed rows follow
    each other in ``dbuf``. ``ok[i]`` is false for a message in another layout, whose JSON is
    then ``buf[c0[i]:c1[i]]``; for a parsed row ``name[i]`` indexes ``names`` (rows of
    ``(start, end)`` of a channel name in ``buf``), or is -1 with the name at
    ``buf[c0[i]:c1[i]]``; ``dlen`` is 0 for the rows not parsed. ``in_order``: the parsed rows'
    times never decrease.
    """
    size = buf.shape[0]
    cap = size // 31 + 1
    out_t = np.empty(cap, np.uint64)
    out_id = np.empty(cap, np.uint64)
    out_flags = np.empty(cap, np.uint8)
    out_dlen = np.empty(cap, np.int64)
    out_c0 = np.empty(cap, np.int64)
    out_c1 = np.empty(cap, np.int64)
    out_name = np.empty(cap, np.int64)
    names = np.empty((MAX_CHANNEL_NAMES, 2), np.int64)
    n_names = 0
    ok = np.empty(cap, np.bool_)
    dbuf = np.empty(size, np.uint8)
    dpos = 0
    n = 0
    pos = 0
    in_order = True
    last_t = np.uint64(0)
    code = SCAN_OK
    while pos < size:
        if pos + 9 > size:
            code = SCAN_FALLBACK
            break
        op = buf[pos]
        length = _u64(buf, pos + 1)
        if length > np.uint64(size - pos - 9):
            code = SCAN_FALLBACK
            break
        body = pos + 9
        end = body + np.int64(length)
        if op == 5:
            if end - body < 22:
                code = SCAN_FALLBACK
                break
            if buf[body] | (np.int64(buf[body + 1]) << 8) == cid:
                at = body + 22
                d = _parse_frame(buf, at, end, out_t, out_id, out_flags, out_dlen, dbuf, dpos,
                                 out_c0, out_c1, n)
                if d < 0:
                    ok[n] = False
                    out_dlen[n] = 0
                    out_c0[n] = at
                    out_c1[n] = end
                else:
                    ok[n] = True
                    dpos = d
                    if out_t[n] < last_t:
                        in_order = False
                    last_t = out_t[n]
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
        elif op == 3 or op == 4:  # schema, channel: the Python reader handles them
            code = SCAN_FALLBACK
            break
        pos = end
    return (code, n, out_t[:n], out_id[:n], out_flags[:n], out_dlen[:n], dbuf[:dpos], ok[:n],
            out_c0[:n], out_c1[:n], out_name[:n], names[:n_names], in_order)


@_jit
def assemble_chunk(cids, times, pubs, seqs, lens, blob, counts):
    """The message records of one chunk, and their message indexes.

    Message ``i`` goes to channel ``cids[i]`` with log time ``times[i]``, publish time
    ``pubs[i]`` and the JSON ``blob[sum(lens[:i]):sum(lens[:i+1])]``. Its sequence number is
    ``seqs[i]`` if that is >= 0, else its rank on its channel counting on from ``counts``
    (messages before this chunk, per channel id; updated in place).

    Returns ``(records, index, first, number, t_min, t_max)``: the records (opcode 0x05,
    length, channel, sequence, log and publish time, data) back to back; per channel id ``c``
    its message index, ``index[2 * first[c]:2 * (first[c] + number[c])]`` as (log time,
    offset) pairs sorted by log time, ties in file order; the earliest and latest log time.
    """
    m = cids.shape[0]
    n_ch = counts.shape[0]
    total = 31 * m + blob.shape[0]
    out = np.empty(total, np.uint8)
    offsets = np.empty(m, np.int64)
    number = np.zeros(n_ch, np.int64)
    pos = 0
    at = 0
    t_min = times[0]
    t_max = times[0]
    for i in range(m):
        c = cids[i]
        number[c] += 1
        if seqs[i] >= 0:
            seq = seqs[i]
        else:
            seq = counts[c] + number[c]
        n = lens[i]
        offsets[i] = pos
        out[pos] = 5
        length = np.uint64(22 + n)
        for k in range(8):
            out[pos + 1 + k] = (length >> np.uint64(8 * k)) & np.uint64(0xFF)
        out[pos + 9] = c & 0xFF
        out[pos + 10] = (c >> 8) & 0xFF
        s = np.uint64(seq)
        for k in range(4):
            out[pos + 11 + k] = (s >> np.uint64(8 * k)) & np.uint64(0xFF)
        t = times[i]
        p = pubs[i]
        for k in range(8):
            out[pos + 15 + k] = (t >> np.uint64(8 * k)) & np.uint64(0xFF)
            out[pos + 23 + k] = (p >> np.uint64(8 * k)) & np.uint64(0xFF)
        out[pos + 31:pos + 31 + n] = blob[at:at + n]
        at += n
        pos += 31 + n
        if t < t_min:
            t_min = t
        if t > t_max:
            t_max = t
    counts += number
    first = np.zeros(n_ch, np.int64)
    for c in range(1, n_ch):
        first[c] = first[c - 1] + number[c - 1]
    fill = first.copy()
    order = np.empty(m, np.int64)  # messages grouped by channel, in file order
    for i in range(m):
        order[fill[cids[i]]] = i
        fill[cids[i]] += 1
    index = np.empty(2 * m, np.uint64)
    for c in range(n_ch):
        a = first[c]
        b = a + number[c]
        sorted_ = True
        for j in range(a + 1, b):
            if times[order[j]] < times[order[j - 1]]:
                sorted_ = False
                break
        group = order[a:b]
        if not sorted_:
            group = group[np.argsort(times[group], kind="mergesort")]
        for j in range(b - a):
            index[2 * (a + j)] = times[group[j]]
            index[2 * (a + j) + 1] = np.uint64(offsets[group[j]])
    return out, index, first, number, t_min, t_max


_ready = False


def warm_up() -> None:
    """Load (or, with nothing cached, compile: seconds) both compiled functions now, so that
    a log's first chunk is not held up by them. Cheap after the first call in a process;
    :class:`~airbrake_diag.io.mcap_log.McapLog` calls it when it opens."""
    global _ready
    if _ready:
        return
    message = b'{"t_ns":1}'
    one = np.ones(1, np.int64)
    records, _, _, _, _, _ = assemble_chunk(one, np.zeros(1, np.uint64), np.zeros(1, np.uint64),
                                            -one, np.array([len(message)], np.int64),
                                            np.frombuffer(message, np.uint8),
                                            np.zeros(2, np.int64))
    scan_frame_chunk(records, 1)
    _ready = True
