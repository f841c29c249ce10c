"""The block scan: a decompressed chunk's records found by one numba kernel, and each
run of one channel's messages handed out as arrays (log times, payloads) with no Python
object per message. :meth:`imupipe.formats.mcap_read.McapScan.iter_blocks` drives it;
this module knows nothing of channels, warnings or damage."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from imupipe.formats.mcap_records import MSG_FIXED

#: the array scan of a chunk needs ~4 bytes of index per byte of chunk: bigger chunks
#: (rare, or hostile) are read message by message
BLOCKS_MAX_CHUNK = 16 << 20


def scan_records(data, op, body, end, cid, log):  # pragma: no cover - numba
    """Record boundaries of decompressed chunk ``data`` (uint8): per record its opcode,
    body start and end, and for a Message its channel id and log time. Stops at a
    record that runs past the end. Returns (records, bytes consumed)."""
    n = data.shape[0]
    off = 0
    k = 0
    while off + 9 <= n:
        ln = np.uint64(0)
        for b in range(8):
            ln |= np.uint64(data[off + 1 + b]) << np.uint64(8 * b)
        if ln > np.uint64(n - off - 9):
            break
        e = off + 9 + np.int64(ln)
        o = data[off]
        op[k] = o
        body[k] = off + 9
        end[k] = e
        if o == 5 and ln >= np.uint64(22):
            cid[k] = np.int64(data[off + 9]) | (np.int64(data[off + 10]) << 8)
            t = np.uint64(0)
            for b in range(8):
                t |= np.uint64(data[off + 15 + b]) << np.uint64(8 * b)
            log[k] = t
        else:
            cid[k] = -1
        off = e
        k += 1
    return k, off


class ChunkRecords(NamedTuple):
    """Where the records of one decompressed chunk are (the first ``count`` entries)."""

    buf: np.ndarray  # the chunk as uint8
    op: np.ndarray
    body: np.ndarray
    end: np.ndarray
    cid: np.ndarray  # channel id of a Message, -1 for any other record
    log: np.ndarray  # log time of a Message
    count: int
    consumed: int  # bytes up to the end of the last complete record


def scan_chunk(data: bytes) -> ChunkRecords:
    """The records of decompressed chunk ``data``, by the numba kernel."""
    from imupipe._jit import jit_kernel

    buf = np.frombuffer(data, np.uint8)
    most = len(data) // 9 + 1
    op = np.empty(most, np.uint8)
    body = np.empty(most, np.int64)
    end = np.empty(most, np.int64)
    cid = np.empty(most, np.int64)
    log = np.empty(most, np.uint64)
    k, off = jit_kernel(scan_records)(buf, op, body, end, cid, log)
    return ChunkRecords(buf, op, body, end, cid, log, int(k), int(off))


def runs(recs: ChunkRecords) -> Iterator[tuple[int, int]]:
    """``(a, b)`` index ranges of consecutive Messages of one channel; every other
    record is a run of its own."""
    k = recs.count
    if not k:
        return iter(())
    cid = recs.cid[:k]
    key = np.where(cid >= 0, cid, -1 - np.arange(k))
    cuts = [0, *(np.flatnonzero(key[1:] != key[:-1]) + 1).tolist(), k]
    return itertools.pairwise(cuts)


def payloads(recs: ChunkRecords, data: bytes, a: int, b: int) -> np.ndarray | list[bytes]:
    """The payloads of Messages ``a:b``: one (n, size) array if their sizes are equal (a
    gather, no object per message), else a list of bytes."""
    start = recs.body[a:b] + MSG_FIXED
    end = recs.end[a:b]
    size = end - start
    if not (size == size[0]).all():
        return [data[x:y] for x, y in zip(start.tolist(), end.tolist(), strict=True)]
    n, width = b - a, int(size[0])
    step = np.diff(start)
    if n > 1 and (step == step[0]).all() and step[0] > 0:
        # evenly spaced records (the usual chunk of one channel): one strided copy
        view = np.lib.stride_tricks.as_strided(
            recs.buf[int(start[0]) :], (n, width), (int(step[0]), 1), writeable=False
        )
        return np.ascontiguousarray(view)
    return recs.buf[start[:, None] + np.arange(width)]
