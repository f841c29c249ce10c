"""ROS 1 ``.bag`` files and ROS 2 bag folders (sqlite3 or mcap storage) via rosbags.

Same topics and types as the MCAP layout (``ros_codec.TOPICS``, interfaces.md §5).

Reading (:func:`iter_messages`, :func:`iter_batches`) yields messages in log-time
order, in bounded memory. ROS 2 bags go through rosbags' ``rosbag2.Reader`` (sqlite3
streams rows; mcap merges the chunks that overlap in time). ROS 1 bags go through
:class:`Ros1BagReader`, a streaming chunk-merging reader (rosbags' ROS 1 reader
re-decompresses a chunk per message when topics sit in different chunks: 10k msg/s, and
it keeps the whole message index in memory). Payloads stay raw (ROS 1 serialisation for
``.bag``, CDR for ROS 2); :func:`iter_batches` groups them per topic and decodes them
with the vectorised codec. A connection is decoded only if its type hash (ROS 1 md5 /
ROS 2 RIHS01), when the bag has one, matches imupipe's definition of the type.

Writing (:class:`BagWriter`) registers connections with imupipe's message definitions
(ROS 1: definition text with dependencies + md5sum; ROS 2: ``ros2msg`` text + RIHS01
hash) and writes raw serialized bytes. Output is atomic: a ``.bag`` is written as a
fresh temporary file ``.<name>.<random>.part`` and a ROS 2 bag inside a fresh
temporary folder of that name (:mod:`imupipe.outputs`: never an existing name, never
through a symlink, a crash's leftover kept), and renamed on :meth:`BagWriter.close`;
a ROS 2 bag is only complete once ``metadata.yaml`` exists.
"""

from __future__ import annotations

import bz2
import os
import shutil
import sqlite3
import struct
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal, NamedTuple

import lz4.frame as lz4_frame
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys.msg import normalize_msgtype

from imupipe import outputs
from imupipe.formats import msgs
from imupipe.formats import ros_codec as rc

__all__ = [
    "BagBatch",
    "BagMessage",
    "BagTopic",
    "BagWriter",
    "Ros1BagReader",
    "bag_kind",
    "bag_topics",
    "iter_batches",
    "iter_messages",
]

BagKind = Literal["ros1", "ros2"]


def bag_kind(path: str | os.PathLike[str]) -> BagKind:
    """``"ros1"`` for a ``.bag`` file, ``"ros2"`` for a ROS 2 bag folder (or its
    ``.db3``/``.mcap`` storage file); ``ValueError`` otherwise."""
    p = Path(path)
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return "ros2"
        raise ValueError(f"{p} is a folder without metadata.yaml, not a ROS 2 bag")
    if p.suffix == ".bag":
        return "ros1"
    if p.suffix in (".db3", ".mcap"):
        return "ros2"
    if not p.exists():
        raise FileNotFoundError(f"{p} does not exist")
    with open(p, "rb") as f:
        head = f.read(13)
    if head == b"#ROSBAG V2.0\n":
        return "ros1"
    raise ValueError(f"{p} is neither a ROS 1 .bag file nor a ROS 2 bag folder")


def _open_reader(path: Path) -> Ros1BagReader | Reader2:
    if bag_kind(path) == "ros1":
        return Ros1BagReader(path)
    return Reader2(path)


# ------------------------------------------------------------- ROS 1 bag reading


class Ros1Connection(NamedTuple):
    id: int
    topic: str
    msgtype: str  # normalised, e.g. sensor_msgs/msg/Imu
    digest: str  # md5sum
    msgdef: str
    msgcount: int


class _ChunkInfo(NamedTuple):
    pos: int
    start: int
    end: int
    counts: dict[int, int]


_U32 = struct.Struct("<I")
_TIME = struct.Struct("<II")


def _header_fields(buf: bytes | memoryview, pos: int, end: int) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    while pos + 4 <= end:
        (flen,) = _U32.unpack_from(buf, pos)
        pos += 4
        if pos + flen > end:
            raise ValueError("record header field runs past its header")
        name, sep, value = bytes(buf[pos : pos + flen]).partition(b"=")
        if not sep:
            raise ValueError("record header field without '='")
        out[name.decode()] = value
        pos += flen
    return out


def _time_ns(value: bytes) -> int:
    sec, nsec = _TIME.unpack(value)
    return sec * 1_000_000_000 + nsec


#: a ROS 1 bag record (or a chunk's uncompressed size) claiming more is damage (rosbag
#: writes 768 KiB chunks; the cap keeps a hostile file within bounded memory)
MAX_BAG_RECORD = 64 << 20


class Ros1BagReader:
    """Streaming reader for ROS 1 bags (format 2.0), in log-time order.

    Why not rosbags' ``rosbag1.Reader``: it holds one decompressed chunk, so merging
    topics whose messages sit in different chunks (what any per-topic batch writer,
    rosbags' included, produces) re-reads and decompresses a chunk per message
    (measured 10k msg/s), and it refuses unindexed bags. This reader merges at chunk
    granularity: it loads chunks in start-time order and emits every message older
    than the next chunk's start, so memory is bounded by the chunks that overlap in
    time. Unindexed bags (a crashed ``rosbag record``) are scanned linearly, and a
    truncated last chunk yields its complete messages.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._f: BinaryIO | None = None
        self.connections: list[Ros1Connection] = []
        self._conns: dict[int, Ros1Connection] = {}
        self._chunks: list[_ChunkInfo] = []
        self.indexed = False
        #: the file ends early (a crashed or copied-while-recording bag): where the last
        #: complete record ends, and why
        self.truncated = False
        self.truncated_at: int | None = None
        self.truncation = ""
        self.file_size = 0
        #: chunks whose messages could not be read: (start, end, connection ids, reason)
        self.lost: list[tuple[int, int, tuple[int, ...], str]] = []

    def __enter__(self) -> Ros1BagReader:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    # -- records

    def _read_record(
        self, pos: int, partial_chunk: bool = False
    ) -> tuple[dict[str, bytes], bytes, int] | None:
        """(header fields, data, next position), or None if cut short. With
        ``partial_chunk``, a cut uncompressed chunk returns the data there is."""
        f = self._f
        assert f is not None
        f.seek(pos)
        head = f.read(4)
        if len(head) < 4:
            return None
        (hlen,) = _U32.unpack(head)
        left = (self.file_size or os.fstat(f.fileno()).st_size) - pos - 4
        if hlen + 4 > min(left, MAX_BAG_RECORD):  # a damaged length: never allocate it
            return None
        hdr = f.read(hlen + 4)
        if len(hdr) < hlen + 4:
            return None
        (dlen,) = _U32.unpack_from(hdr, hlen)
        if dlen > MAX_BAG_RECORD:
            return None
        data = f.read(min(dlen, max(left - hlen - 4, 0)))
        fields = _header_fields(hdr, 0, hlen)
        if len(data) < dlen:
            if (
                partial_chunk
                and fields.get("op") == b"\x05"
                and fields.get("compression") == b"none"
            ):
                self._cut(pos, "cut inside a chunk")
                return fields, data, pos + 8 + hlen + len(data)
            return None
        return fields, data, pos + 8 + hlen + dlen

    def _add_connection(self, fields: dict[str, bytes], data: bytes) -> None:
        cid = _U32.unpack(fields["conn"])[0]
        if cid in self._conns:
            return
        info = _header_fields(data, 0, len(data))
        conn = Ros1Connection(
            cid,
            fields["topic"].decode(),
            normalize_msgtype(info["type"].decode()),
            info.get("md5sum", b"").decode(),
            info.get("message_definition", b"").decode(),
            0,
        )
        self._conns[cid] = conn

    def open(self) -> None:
        self._f = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        if self._f.read(13) != b"#ROSBAG V2.0\n":
            self.close()
            raise ValueError(f"{self.path} is not a ROS 1 bag (format 2.0)")
        rec = self._read_record(13)
        if rec is None or rec[0].get("op") != b"\x03":
            self.close()
            raise ValueError(f"{self.path}: missing bag header record")
        fields, _data, first = rec
        index_pos = struct.unpack("<Q", fields["index_pos"])[0]
        chunk_count = _U32.unpack(fields["chunk_count"])[0]
        size = self.file_size = self.path.stat().st_size
        if 0 < index_pos < size and chunk_count:
            self.indexed = self._read_index(index_pos, chunk_count)
        if not self.indexed:
            self._conns.clear()
            self._chunks.clear()
            self._scan(first)
        counts: dict[int, int] = {}
        for ch in self._chunks:
            for cid, k in ch.counts.items():
                counts[cid] = counts.get(cid, 0) + k
        self.connections = [
            c._replace(msgcount=counts.get(c.id, 0)) for c in sorted(self._conns.values())
        ]
        self._conns = {c.id: c for c in self.connections}

    def _read_index(self, pos: int, chunk_count: int) -> bool:
        chunks: list[_ChunkInfo] = []
        try:
            while (rec := self._read_record(pos)) is not None:
                fields, data, pos = rec
                op = fields.get("op")
                if op == b"\x07":
                    self._add_connection(fields, data)
                elif op == b"\x06":
                    counts = {
                        _U32.unpack_from(data, i)[0]: _U32.unpack_from(data, i + 4)[0]
                        for i in range(0, len(data) - 7, 8)
                    }
                    chunks.append(
                        _ChunkInfo(
                            struct.unpack("<Q", fields["chunk_pos"])[0],
                            _time_ns(fields["start_time"]),
                            _time_ns(fields["end_time"]),
                            counts,
                        )
                    )
        except (KeyError, ValueError, struct.error):
            return False
        if len(chunks) != chunk_count:
            return False
        self._chunks = chunks
        return True

    def _cut(self, pos: int, why: str) -> None:
        if not self.truncated:
            self.truncated, self.truncated_at, self.truncation = True, pos, why

    def _scan(self, pos: int) -> None:
        """Unindexed bag: find the chunks (and their connections, times) linearly."""
        while True:
            try:
                rec = self._read_record(pos, partial_chunk=True)
            except (ValueError, struct.error, KeyError):
                self._cut(pos, "a damaged record")
                return
            if rec is None:
                if pos < self.file_size:
                    self._cut(pos, "cut inside a record")
                else:
                    self._cut(pos, "no index (the recorder did not finish)")
                return
            fields, data, nxt = rec
            op = fields.get("op")
            if op == b"\x05":
                try:
                    t, c, _o, _l, _buf = self._parse_chunk(fields, data)
                except (KeyError, ValueError, struct.error, OSError, EOFError):
                    self._cut(pos, "a damaged chunk")
                    return
                if len(t):
                    cids, k = np.unique(c, return_counts=True)
                    counts = dict(zip(cids.tolist(), k.tolist(), strict=True))
                    self._chunks.append(_ChunkInfo(pos, int(t.min()), int(t.max()), counts))
            elif op == b"\x07":
                self._add_connection(fields, data)
            pos = nxt

    def _parse_chunk(self, fields: dict[str, bytes], data: bytes):
        comp = fields["compression"].decode()
        size = _U32.unpack(fields["size"])[0] if "size" in fields else MAX_BAG_RECORD
        if size > MAX_BAG_RECORD:
            raise ValueError(f"a chunk claims {size:,} bytes (the limit is {MAX_BAG_RECORD:,})")
        if comp == "none":
            buf = data
        elif comp == "lz4":  # bounded by the size the chunk claims: no decompression bomb
            buf = lz4_frame.LZ4FrameDecompressor().decompress(data, max_length=size)
        elif comp == "bz2":
            buf = bz2.BZ2Decompressor().decompress(data, max_length=size)
        else:
            raise ValueError(f"unsupported chunk compression {comp!r}")
        ts: list[int] = []
        cs: list[int] = []
        offs: list[int] = []
        lens: list[int] = []
        n = len(buf)
        pos = 0
        unpack = _U32.unpack_from
        while pos + 4 <= n:
            (hlen,) = unpack(buf, pos)
            hend = pos + 4 + hlen
            if hend + 4 > n:
                break
            (dlen,) = unpack(buf, hend)
            dstart = hend + 4
            if dstart + dlen > n:
                break
            f = _header_fields(buf, pos + 4, hend)
            op = f.get("op")
            if op == b"\x02":
                ts.append(_time_ns(f["time"]))
                cs.append(unpack(f["conn"])[0])
                offs.append(dstart)
                lens.append(dlen)
            elif op == b"\x07":
                self._add_connection(f, buf[dstart : dstart + dlen])
            pos = dstart + dlen
        return (
            np.asarray(ts, dtype=np.int64),
            np.asarray(cs, dtype=np.int64),
            np.asarray(offs, dtype=np.int64),
            np.asarray(lens, dtype=np.int64),
            buf,
        )

    # -- messages

    def messages(
        self,
        connections: Iterable[Ros1Connection] = (),
        start: int | None = None,
        stop: int | None = None,
    ) -> Iterator[tuple[Ros1Connection, int, bytes]]:
        """(connection, log time ns, raw bytes) in log-time order (ties: file order)."""
        if self._f is None:
            raise ValueError("reader is not open")
        want = {c.id for c in connections} or set(self._conns)
        lo = -(2**63) if start is None else start
        hi = 2**63 - 1 if stop is None else stop
        chunks = sorted(
            (
                c
                for c in self._chunks
                if any(k in want for k in c.counts) and c.end >= lo and c.start < hi
            ),
            key=lambda c: (c.start, c.pos),
        )
        want_arr = np.fromiter(want, dtype=np.int64)
        active: list[list] = []  # [t, conn, off, len, buf, cursor]
        i = 0
        while True:
            limit = chunks[i].start if i < len(chunks) else None
            yield from self._emit(active, limit)
            if i >= len(chunks):
                return
            info = chunks[i]
            try:
                rec = self._read_record(info.pos, partial_chunk=True)
            except (ValueError, struct.error, KeyError):
                rec = None
            i += 1
            if rec is None:
                self.lost.append((info.start, info.end, tuple(info.counts), "unreadable chunk"))
                continue
            try:
                t, c, o, ln, buf = self._parse_chunk(rec[0], rec[1])
            except (KeyError, ValueError, struct.error, OSError, EOFError) as exc:
                reason = f"chunk does not decompress ({' '.join(str(exc).split())})"
                self.lost.append((info.start, info.end, tuple(info.counts), reason))
                continue
            keep = np.isin(c, want_arr) & (t >= lo) & (t < hi)
            order = np.flatnonzero(keep)
            order = order[np.argsort(t[order], kind="stable")]
            if len(order):
                active.append([t[order], c[order], o[order], ln[order], buf, 0])

    def _emit(self, active: list[list], limit: int | None):
        conns = self._conns
        ends = [
            len(a[0]) if limit is None else int(np.searchsorted(a[0], limit, "left"))
            for a in active
        ]
        live = [(a, e) for a, e in zip(active, ends, strict=True) if e > a[5]]
        if len(live) == 1:
            a, e = live[0]
            t, c, o, ln, buf, k = a
            for j in range(k, e):
                off = int(o[j])
                yield conns[int(c[j])], int(t[j]), buf[off : off + int(ln[j])]
            a[5] = e
        elif live:
            ts = np.concatenate([a[0][a[5] : e] for a, e in live])
            src = np.concatenate(
                [np.full(e - a[5], n, dtype=np.int64) for n, (a, e) in enumerate(live)]
            )
            idx = np.concatenate([np.arange(a[5], e) for a, e in live])
            for j in np.argsort(ts, kind="stable").tolist():
                a = live[int(src[j])][0]
                k = int(idx[j])
                off = int(a[2][k])
                yield conns[int(a[1][k])], int(a[0][k]), a[4][off : off + int(a[3][k])]
            for a, e in live:
                a[5] = e
        active[:] = [a for a in active if a[5] < len(a[0])]


# ------------------------------------------------------------------------ reading


class BagMessage(NamedTuple):
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


@dataclass(frozen=True)
class BagTopic:
    topic: str
    msgtype: str
    count: int
    #: whether imupipe's codec decodes this topic (known type, matching definition)
    decodable: bool


def _codec_ok(conn, ros_version: int) -> bool:
    if conn.msgtype not in rc.SUPPORTED_MSGTYPES:
        return False
    if not conn.digest:
        return True
    _text, digest = msgs.definition(conn.msgtype, ros_version)
    return conn.digest == digest


def _ros_version(reader: Ros1BagReader | Reader2) -> int:
    return 1 if isinstance(reader, Ros1BagReader) else 2


def bag_topics(path: str | os.PathLike[str]) -> dict[str, BagTopic]:
    """The topics of a bag: type, message count, decodability."""
    with _open_reader(Path(path)) as reader:
        v = _ros_version(reader)
        out: dict[str, BagTopic] = {}
        for conn in reader.connections:
            have = out.get(conn.topic)
            count = conn.msgcount + (have.count if have else 0)
            ok = _codec_ok(conn, v) and (have is None or have.decodable)
            out[conn.topic] = BagTopic(conn.topic, conn.msgtype, count, ok)
        return out


def _select(reader, topics: Iterable[str] | None) -> list:
    if topics is None:
        return list(reader.connections)
    want = set(topics)
    return [c for c in reader.connections if c.topic in want]


def iter_messages(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    *,
    start_ns: int | None = None,
    stop_ns: int | None = None,
    report: dict[str, Any] | None = None,
) -> Iterator[BagMessage]:
    """Raw messages (topic, msgtype, log time, serialized bytes) in log-time order.

    ``start_ns`` is inclusive, ``stop_ns`` exclusive. Payloads are ROS 1 serialized for
    ``.bag`` files and CDR for ROS 2 bags. With ``report`` (a dict), a cut or damaged
    bag ends the messages instead of raising, and ``report`` says so at the end:
    ``messages`` (count), ``truncated``/``where``, ``lost`` (ROS 1 chunks that could
    not be read: start, end, topics, reason), ``ros1``.
    """
    with _open_reader(Path(path)) as reader:
        conns = _select(reader, topics)
        if not conns:
            return
        names = {c.id: c.topic for c in conns} if isinstance(reader, Ros1BagReader) else {}
        lost_in: list = getattr(reader, "lost", [])
        lost_out: list = report.setdefault("lost", []) if report is not None else []
        n = 0
        try:
            for conn, t, data in reader.messages(
                connections=conns, start=start_ns, stop=stop_ns
            ):
                while len(lost_out) < len(lost_in):  # said before the messages after it
                    a, b, cids, why = lost_in[len(lost_out)]
                    lost_out.append((a, b, sorted({names[c] for c in cids if c in names}), why))
                n += 1
                yield BagMessage(conn.topic, conn.msgtype, t, data)
        except (sqlite3.DatabaseError, OSError, ValueError, EOFError) as exc:
            # a ROS 2 bag cut or damaged (sqlite: "database disk image is malformed")
            if report is None:
                raise
            report["truncated"] = True
            report["where"] = f"reading stopped at a damaged part ({' '.join(str(exc).split())})"
        finally:
            if report is not None:
                report["messages"] = n
                if isinstance(reader, Ros1BagReader):
                    report["ros1"] = True
                    if reader.truncated:
                        report["truncated"] = True
                        report["where"] = (
                            f"the file ends at byte {reader.file_size} ({reader.truncation}; "
                            f"the last complete record ends at byte {reader.truncated_at})"
                        )
                    for a, b, cids, why in lost_in[len(lost_out) :]:
                        lost_out.append((a, b, sorted({names[c] for c in cids if c in names}), why))


@dataclass
class BagBatch:
    """Consecutive messages of one topic, with their decoded fields when possible."""

    topic: str
    msgtype: str
    log_time_ns: np.ndarray
    payloads: list[bytes]
    ros_version: int
    #: the decoded fields (``ros_codec.decode``), or None for a type imupipe cannot decode
    decoded: rc.Decoded | None

    def __len__(self) -> int:
        return len(self.payloads)


def iter_batches(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    *,
    batch_size: int = 4096,
    start_ns: int | None = None,
    stop_ns: int | None = None,
    decode: bool = True,
) -> Iterator[BagBatch]:
    """Messages in per-topic batches of up to ``batch_size``, decoded vectorised.

    Within a topic, batches are in log-time order; a topic's batch is emitted when it
    is full (and all at the end), so topics interleave with a lag of at most one batch.
    """
    if batch_size < 1:
        raise ValueError("batch_size must be at least 1")
    with _open_reader(Path(path)) as reader:
        v = _ros_version(reader)
        conns = _select(reader, topics)
        if not conns:
            return
        decodable = {c.topic: _codec_ok(c, v) for c in conns}
        for c in conns:  # a topic with mixed connections decodes only if all match
            decodable[c.topic] = decodable[c.topic] and _codec_ok(c, v)
        pending: dict[str, tuple[str, list[int], list[bytes]]] = {}

        def emit(topic: str) -> BagBatch:
            msgtype, times, datas = pending.pop(topic)
            dec = None
            if decode and decodable[topic]:
                dec = rc.decode(topic, datas, ros_version=v, msgtype=msgtype)
            return BagBatch(topic, msgtype, np.asarray(times, dtype=np.int64), datas, v, dec)

        for conn, t, data in reader.messages(connections=conns, start=start_ns, stop=stop_ns):
            entry = pending.get(conn.topic)
            if entry is None or entry[0] != conn.msgtype:
                if entry is not None:
                    yield emit(conn.topic)
                entry = pending[conn.topic] = (conn.msgtype, [], [])
            entry[1].append(t)
            entry[2].append(data)
            if len(entry[1]) >= batch_size:
                yield emit(conn.topic)
        for topic in list(pending):
            yield emit(topic)


# ------------------------------------------------------------------------ writing


def _is_ros2_bag_dir(p: Path) -> bool:
    if not p.is_dir() or not (p / "metadata.yaml").exists():
        return False
    return all(
        c.is_file() and (c.name == "metadata.yaml" or c.suffix in (".db3", ".mcap", ".zstd"))
        for c in p.iterdir()
    )


class BagWriter:
    """Write a ROS 1 ``.bag`` or a ROS 2 bag folder with the imupipe topics.

    Example::

        with BagWriter("flight.bag") as w:              # ROS 1 (from the suffix)
            w.write_fields("/imu/data_raw", t_ns, {"accel": a, "gyro": g}, units)
        with BagWriter("flight_bag", storage="mcap") as w:   # ROS 2 folder
            w.write_batch("/imupipe/raw", log_time_ns, cdr_payloads)

    Args:
        path: ``*.bag`` (ROS 1) or a folder (ROS 2), unless ``kind`` says otherwise.
        kind: ``"ros1"`` or ``"ros2"`` (default: from the path suffix).
        storage: ROS 2 storage plugin, ``"sqlite3"`` (default) or ``"mcap"``.
        compression: ROS 1: ``None``, ``"lz4"`` or ``"bz2"`` chunks. ROS 2 mcap:
            ``"zstd"`` (default, zstd chunks) or ``None``; ROS 2 sqlite3: ``None``
            (default) or ``"zstd"`` (per message, rosbag2 ``compression_mode:
            message``).
        version: ROS 2 bag metadata version (8 or 9); default from ``distro``.
        distro: ROS 2 distro to write for (``ros2_meta.metadata_version``): None (the
            default) writes version 8, which Humble, Iron and Jazzy all read.
        chunk_size: ROS 1 only: uncompressed bytes per chunk (rosbags' default 1 MiB).
            A crash loses the open chunk, so a live recording may want it smaller.
        overwrite: replace an existing ``.bag`` file or ROS 2 bag folder (a folder is
            only removed if it holds nothing but bag files).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        kind: BagKind | None = None,
        storage: Literal["sqlite3", "mcap"] = "sqlite3",
        compression: str | None = "default",
        version: Literal[8, 9] | None = None,
        distro: str | None = None,
        overwrite: bool = False,
        chunk_size: int = 1 << 20,
    ) -> None:
        self.path = Path(path)
        self.kind: BagKind = kind or ("ros1" if self.path.suffix == ".bag" else "ros2")
        if self.kind not in ("ros1", "ros2"):
            raise ValueError(f"kind must be 'ros1' or 'ros2', not {self.kind!r}")
        self.ros_version = 1 if self.kind == "ros1" else 2
        if storage not in ("sqlite3", "mcap"):
            raise ValueError(f"storage must be 'sqlite3' or 'mcap', not {storage!r}")
        self.storage = storage
        if compression == "default":
            compression = "zstd" if (self.kind == "ros2" and storage == "mcap") else None
        self.compression = compression
        from imupipe.formats.ros2_meta import metadata_version

        self.version = metadata_version(distro) if version is None else version
        self.overwrite = overwrite
        self.chunk_size = int(chunk_size)
        self._temp: Path | None = None  # created by open()
        self._out: Path | None = None
        self._writer: Writer1 | Writer2 | None = None
        self._conns: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self._closed = False

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> BagWriter:
        if self._writer is not None:
            return self
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        if self.path.exists() and not self.overwrite:
            raise FileExistsError(f"{self.path} exists already")
        outputs.warn_leftovers(self.path)
        # a fresh temporary folder: rosbags creates the file (ROS 1: exclusively) or the
        # bag folder inside it, so nothing outside can be followed or overwritten
        self._temp = outputs.create_temp_dir(self.path)
        self._out = self._temp / self.path.name
        if self.kind == "ros1":
            w1 = Writer1(self._out)
            w1.chunk_threshold = self.chunk_size
            if self.compression:
                fmt = {"lz4": Writer1.CompressionFormat.LZ4, "bz2": Writer1.CompressionFormat.BZ2}
                if self.compression not in fmt:
                    raise ValueError(f"ROS 1 bag compression {self.compression!r}: lz4 or bz2")
                w1.set_compression(fmt[self.compression])
            self._writer = w1
        else:
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            w2 = Writer2(self._out, version=self.version, storage_plugin=plugin)
            if self.compression:
                if self.compression != "zstd":
                    raise ValueError(f"ROS 2 bag compression {self.compression!r}: zstd")
                mode = (
                    CompressionMode.STORAGE if self.storage == "mcap" else CompressionMode.MESSAGE
                )
                w2.set_compression(mode, CompressionFormat.ZSTD)
            self._writer = w2
        self._writer.open()
        return self

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        # rosbags keeps everything consistent between write() calls, so an exception
        # (Ctrl-C) still gives a complete bag with the messages written so far.
        self.close()

    def close(self) -> Path:
        """Finish the bag (index / metadata.yaml) and move it to ``path``."""
        if self._closed:
            return self.path
        self.open()
        assert self._writer is not None
        self._writer.close()
        self._writer = None
        self._closed = True
        if self.path.exists():
            if self.path.is_dir():
                if not _is_ros2_bag_dir(self.path):
                    raise FileExistsError(f"{self.path} is a folder that is not a ROS 2 bag")
                shutil.rmtree(self.path)
            elif self.kind == "ros2":
                raise FileExistsError(f"{self.path} exists and is not a folder")
        assert self._out is not None and self._temp is not None
        outputs.commit(self._out, self.path)
        self._temp.rmdir()
        return self.path

    def abort(self, *, keep: bool = True) -> None:
        """Stop without finishing; the partial output stays in the temporary folder
        (``temp_path``) unless ``keep`` is False."""
        if self._writer is not None:
            self._writer.abort()
            self._writer = None
        self._closed = True
        if not keep and self._temp is not None:
            outputs.discard(self._temp)

    @property
    def temp_path(self) -> Path | None:
        """Where the bag is being written (inside a fresh temporary folder)."""
        return self._out

    def set_custom_data(self, key: str, value: str) -> None:
        """ROS 2: a ``custom_data`` entry of ``metadata.yaml``; ROS 1 bags have none
        (ignored)."""
        if self.kind != "ros2":
            return
        self.open()
        assert isinstance(self._writer, Writer2)
        self._writer.set_custom_data(key, value)

    # ----------------------------------------------------------------- connections

    def add_topic(
        self,
        topic: str,
        msgtype: str | None = None,
        *,
        msgdef: str | None = None,
        digest: str | None = None,
        qos: list | None = None,
    ):
        """Register ``topic`` (type from ``TOPICS`` by default); returns the connection.

        ``msgdef``/``digest`` (ROS 1 md5sum, ROS 2 RIHS01) default to imupipe's
        definition of the type; ``qos`` (ROS 2: rosbags ``Qos`` profiles) to
        ``ros2_meta.default_qos()``.
        """
        if topic in self._conns:
            conn = self._conns[topic]
            if msgtype is not None and msgtype != conn.msgtype:
                raise ValueError(f"{self.path}: topic {topic!r} already has {conn.msgtype!r}")
            return conn
        if msgtype is None:
            if topic not in rc.TOPICS:
                raise KeyError(f"topic {topic!r} is not an imupipe topic; give its msgtype")
            msgtype = rc.TOPICS[topic].msgtype
        self.open()
        assert self._writer is not None
        if msgdef is None:
            msgdef, digest = msgs.definition(msgtype, self.ros_version)
        if isinstance(self._writer, Writer1):
            conn = self._writer.add_connection(topic, msgtype, msgdef=msgdef, md5sum=digest)
        else:
            from imupipe.formats.ros2_meta import default_qos

            conn = self._writer.add_connection(
                topic,
                msgtype,
                msgdef=msgdef,
                rihs01=digest,
                offered_qos_profiles=qos or default_qos(),
            )
        self._conns[topic] = conn
        self._seq[topic] = 0
        return conn

    # --------------------------------------------------------------------- writing

    def write_batch(self, topic: str, log_time_ns: Any, payloads: Any) -> None:
        """Write n raw messages (ROS 1 serialized for ``.bag``, CDR for ROS 2)."""
        conn = self._conns.get(topic) or self.add_topic(topic)
        times = np.asarray(log_time_ns, dtype=np.int64).reshape(-1)
        datas = rc.as_payload_list(payloads)
        if len(datas) != times.shape[0]:
            raise ValueError(f"{len(datas)} payloads for {times.shape[0]} times")
        if times.size and times.min() < 0:
            raise ValueError("bag times must be non-negative")
        write = self._writer.write  # type: ignore[union-attr]
        for t, data in zip(times.tolist(), datas, strict=True):
            write(conn, t, data)
        self._seq[topic] = (self._seq[topic] + len(datas)) & 0xFFFFFFFF

    def write_fields(
        self,
        topic: str,
        t_ns: Any,
        fields: Mapping[str, Any],
        units: Mapping[str, str] | None = None,
        *,
        log_time_ns: Any = None,
        frame_id: str = rc.DEFAULT_FRAME_ID,
        covariances: Mapping[str, Any] | None = None,
    ) -> None:
        """Encode imupipe fields for ``topic`` (header stamp ``t_ns``) and write them.

        The bag time is ``log_time_ns`` (default ``t_ns``). ROS 1 headers get running
        ``seq`` numbers per topic.
        """
        conn = self._conns.get(topic) or self.add_topic(topic)
        rows = rc.encode(
            topic,
            t_ns,
            fields,
            units,
            frame_id=frame_id,
            ros_version=self.ros_version,
            seq0=self._seq[topic],
            msgtype=conn.msgtype,
            covariances=covariances,
        )
        self.write_batch(topic, t_ns if log_time_ns is None else log_time_ns, rows)
