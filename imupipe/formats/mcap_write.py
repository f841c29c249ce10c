"""Fast, crash-tolerant MCAP writer for the imupipe ROS 2 layout (interfaces.md §5).

:class:`McapLogWriter` writes MCAP files with the ``ros2`` profile: zstd (or lz4, or no)
compressed chunks, a message index per channel after each chunk, and a summary with
schemas, channels, statistics, chunk indexes and summary offsets, plus a CRC-checked
footer. Every channel has a ``ros2msg`` schema holding the full definition text with its
dependencies (``====`` / ``MSG:`` sections, as rosbag2 writes them), so Foxglove,
PlotJuggler and rosbags can decode ``imupipe_msgs`` without a ROS installation.

Speed. ``mcap.writer.Writer.add_message`` costs about 4 µs per message in Python, which
alone caps a writer far below the project goal. So the hot path (message records,
message indexes, chunk framing) is built here with numpy, a whole batch of equally sized
payloads at once; all other records are serialized by the ``mcap`` package's own record
classes (``mcap.records``), and the output is checked against ``mcap.reader`` in the
tests.

Durability and atomic output:

- Data goes to a fresh temporary file ``.<name>.<random>.part`` in the same folder
  (:mod:`imupipe.outputs`: ``O_EXCL``, no symlink followed, a leftover of an earlier
  crash is kept and reported); it is ``temp_path`` below. :meth:`McapLogWriter.close`
  writes the summary and footer and renames it to ``<path>`` (:func:`imupipe.outputs.commit`:
  fsync, atomic ``os.replace``), so ``<path>`` only ever holds complete files; the file
  is put on disk as it is written (:class:`imupipe.outputs.WriteBehind`), so that fsync
  is short.
- A chunk is closed and the file flushed whenever ``chunk_size`` bytes (uncompressed)
  are pending, or at the first write after ``flush_interval_s`` seconds, or on
  :meth:`flush`. Schemas and channels are written to the data section as they are
  registered. So a crash (kill, power loss with ``fsync=True``) leaves ``temp_path``
  holding every closed chunk: a valid MCAP prefix without summary that a recovering
  reader (imupipe's, ``mcap recover``) reads completely. Such a crash loses at most
  the last ``flush_interval_s`` seconds.
- An exception inside ``with McapLogWriter(...)`` (including Ctrl-C) still finishes
  the file with everything written so far and renames it: the result is a complete,
  indexed MCAP that is just shorter. Only if the exception interrupted a write to the
  file itself (so the byte stream may be torn) is the file left as ``temp_path``
  without summary. :meth:`abort` also leaves ``temp_path`` (``keep=False``
  deletes it).

Threads. With ``background=True`` (the default) a closed chunk is checked (CRC),
compressed and written on a background thread, in order with every other record:
zstd, lz4 and zlib release the GIL, so on a second core the compression runs beside
the caller's next batch. When that thread is behind (:attr:`McapLogWriter.BEHIND`
chunks wait), the caller compresses the next chunk itself rather than wait, and hands
it over to be written in order: so both cores compress when compression is what limits
the speed, and the caller's core is not shared with a second compression thread when
it is not. A chunk's bytes do not depend on the thread that compressed it (each has
its own codec context with the same settings). At most
:attr:`McapLogWriter.MAX_PENDING_CHUNKS` chunks wait, so memory stays bounded; an
error on that thread is raised by the next write or by :meth:`close`; :meth:`flush`
returns once everything is on its way to the disk.
"""

from __future__ import annotations

import collections
import contextlib
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from concurrent import futures
from concurrent.futures import Future, ThreadPoolExecutor
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import CompressionType

from imupipe import outputs
from imupipe.formats import msgs
from imupipe.formats import ros_codec as rc

__all__ = ["McapLogWriter", "ros2_schema"]

MAGIC = b"\x89MCAP0\r\n"
_MSG_HEADER = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log, publish

try:
    _VERSION = version("imupipe")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    _VERSION = "0"
LIBRARY = f"imupipe-{_VERSION}"


def ros2_schema(msgtype: str) -> bytes:
    """The ``ros2msg`` schema text of ``msgtype`` including its dependencies."""
    text, _ = msgs.definition(msgtype, ros_version=2)
    return text.encode()


def _record_dtype(size: int) -> np.dtype:
    return np.dtype(
        {
            "names": ["op", "len", "channel", "seq", "log", "pub", "data"],
            "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8", ("u1", (size,))],
            "offsets": [0, 1, 9, 11, 15, 23, 31],
            "itemsize": _MSG_HEADER + size,
        }
    )


@lru_cache(maxsize=256)
def _head_dtype(col: int, width: int) -> np.dtype:
    """The sequence and times of the message record at byte ``col`` of ``width``-byte
    rows (the fields :meth:`McapLogWriter._encode_rows` writes per message)."""
    return np.dtype(
        {
            "names": ["seq", "log", "pub"],
            "formats": ["<u4", "<u8", "<u8"],
            "offsets": [col + 11, col + 15, col + 23],
            "itemsize": width,
        }
    )


@lru_cache(maxsize=256)
def _shifted(dtype: np.dtype, base: int, width: int) -> np.dtype:
    """``dtype``'s fields moved ``base`` bytes on, in ``width``-byte rows."""
    assert dtype.names is not None and dtype.fields is not None
    return np.dtype(
        {
            "names": list(dtype.names),
            "formats": [dtype.fields[k][0] for k in dtype.names],
            "offsets": [dtype.fields[k][1] + base for k in dtype.names],
            "itemsize": width,
        }
    )


class _Packed(NamedTuple):
    """A chunk ready to be written (:meth:`McapLogWriter._pack_chunk`)."""

    head: bytes  # the chunk record up to its compressed records
    comp: bytes  # the compressed records
    indexes: list[tuple[int, bytes]]  # (channel id, message index record)
    size: int  # uncompressed
    t_min: int
    t_max: int


def _sorted_times(t: np.ndarray) -> bool:
    return bool(len(t) < 2 or (t[1:] >= t[:-1]).all())


def _compressor(
    compression: str | CompressionType, level: int | None
) -> tuple[str, Callable[[], Callable[[Any], bytes]] | None]:
    """The codec's name and a factory of compress functions (one per thread: a zstd
    context must not be used by two threads at once); None for no compression."""
    if isinstance(compression, CompressionType):
        compression = {
            CompressionType.NONE: "",
            CompressionType.LZ4: "lz4",
            CompressionType.ZSTD: "zstd",
        }[compression]
    compression = (compression or "").lower()
    if compression in ("", "none"):
        return "", None
    if compression == "zstd":
        import zstandard

        zlevel = 1 if level is None else level
        return "zstd", lambda: zstandard.ZstdCompressor(level=zlevel).compress
    if compression == "lz4":
        import lz4.frame

        lvl = 0 if level is None else level
        return "lz4", lambda: lambda data: lz4.frame.compress(data, compression_level=lvl)
    raise ValueError(f"unknown MCAP chunk compression {compression!r} (zstd, lz4 or none)")


class McapLogWriter:
    """Write an MCAP file (ROS 2 profile) in bulk batches.

    Example::

        with McapLogWriter("flight.mcap") as w:
            w.write_fields("/imu/data_raw", t_ns, {"accel": a, "gyro": g},
                           {"accel": "g", "gyro": "deg/s"})
            w.write_batch("/imupipe/raw", t_ns, None, raw_payloads)

    Topics of :data:`imupipe.formats.ros_codec.TOPICS` are registered on first use; any
    other topic needs :meth:`add_channel` first.

    Args:
        path: output file (written as ``temp_path``, ``.<name>.<random>.part``, until
            :meth:`close`).
        chunk_size: uncompressed bytes per chunk (default 1 MiB, as mcap's writer).
        compression: ``"zstd"`` (default), ``"lz4"``, ``"none"`` or a
            ``mcap.writer.CompressionType``.
        compression_level: codec level. zstd default 1: ~1.6x the speed of level 3
            (mcap's default) for ~1% larger files on IMU data. lz4 default 0.
        flush_interval_s: close the current chunk and flush the file at the first write
            after this many seconds (``None``: only when a chunk is full).
        fsync: ``os.fsync`` after each flush (survives power loss, costs latency).
        background: compress and write chunks on background threads (see Threads).
        overwrite: replace an existing ``path`` (a stale temporary file is never
            touched).
        library: the header's library string.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = 1 << 20,
        compression: str | CompressionType = "zstd",
        compression_level: int | None = None,
        flush_interval_s: float | None = 2.0,
        fsync: bool = False,
        overwrite: bool = True,
        library: str = LIBRARY,
        profile: str = "ros2",
        background: bool = True,
    ) -> None:
        self.path = Path(path)
        self.temp_path: Path | None = None  # created by open()
        if chunk_size <= 0:
            raise ValueError("chunk_size must be positive")
        self.chunk_size = int(chunk_size)
        self.compression, self._make_compress = _compressor(compression, compression_level)
        self._local = threading.local()  # each thread's compress function
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.overwrite = overwrite
        self.library = library
        self.profile = profile
        self.background = background
        self._pool: ThreadPoolExecutor | None = None  # the ordered writes
        self._jobs: collections.deque[tuple[Future, bool]] = collections.deque()

        self._f: BinaryIO | None = None
        self._closed = False
        self._torn = False  # a write to the file was interrupted: the stream may be torn
        self._schemas: dict[int, Schema] = {}
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[int, Channel] = {}
        self._topic_channel: dict[str, int] = {}
        self._channel_seq: dict[int, int] = {}
        self._chunk_indexes: list[ChunkIndex] = []  # appended by the chunk writer
        self._chunks_closed = 0
        self._metadata_indexes: list[MetadataIndex] = []
        # statistics of the messages in closed chunks
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._t_min: int | None = None
        self._t_max: int | None = None
        # pending chunk
        self._blocks: list[bytes] = []
        self._pending = 0
        self._pending_msgs = 0
        self._index: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._chunk_t_min = 0
        self._chunk_t_max = 0
        self._last_flush = time.monotonic()
        self._behind: outputs.WriteBehind | None = None  # made by open()

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> McapLogWriter:
        """Create the temporary file and write the MCAP header (done on first use)."""
        if self._f is not None:
            return self
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        if not self.overwrite and self.path.exists():
            raise FileExistsError(f"{self.path} exists already")
        outputs.warn_leftovers(self.path)
        self._f, self.temp_path = outputs.open_temp(self.path, buffering=-1)
        self._behind = outputs.WriteBehind(self._f)
        if self.background:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix=f"mcap {self.path.name}")
        b = RecordBuilder()
        Header(profile=self.profile, library=self.library).write(b)
        self._emit(MAGIC + b.end())
        self._last_flush = time.monotonic()
        return self

    def __enter__(self) -> McapLogWriter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        # Let the background thread finish what it was given: only then does _torn say
        # whether a write was interrupted (an interrupt of this thread cannot tear those).
        futures.wait([job for job, _chunk in self._jobs])
        if exc_type is None or not self._torn:
            self.close()
        else:
            self.abort()

    def close(self) -> Path:
        """Write the last chunk, the summary and footer; rename to ``path``."""
        if self._closed:
            return self.path
        self.open()
        try:
            self._finish_chunk()
            self._drain()
            self._stop_pool()  # the summary is written here, needing the file's offsets
            if self._torn:
                raise OSError(f"{self.temp_path}: an earlier write failed; left without summary")
            self._write_summary()
        except BaseException:
            self.abort()
            raise
        assert self._f is not None and self._behind is not None
        self._f.flush()
        try:
            self._behind.finish()
        except BaseException:
            self.abort()
            raise
        self._f.close()
        self._f = None
        self._closed = True
        assert self.temp_path is not None
        outputs.commit(self.temp_path, self.path)  # fsynced there
        return self.path

    def abort(self, *, keep: bool = True) -> None:
        """Stop without summary: keep ``temp_path`` (all closed chunks) or delete it."""
        with contextlib.suppress(BaseException):  # already failing: the file is what it is
            self._drain()
        self._stop_pool()
        if self._behind is not None:
            with contextlib.suppress(OSError):
                self._behind.finish()
        if self._f is not None:
            try:
                if not self._torn:
                    self._f.flush()
            finally:
                self._f.close()
                self._f = None
        self._closed = True
        if not keep and self.temp_path is not None:
            outputs.discard(self.temp_path)

    # ----------------------------------------------------------------- registration

    def add_schema(self, name: str, data: bytes, encoding: str = "ros2msg") -> int:
        """Register a schema (deduplicated); returns its id."""
        key = (name, encoding, bytes(data))
        if key in self._schema_ids:
            return self._schema_ids[key]
        self.open()
        sid = len(self._schemas) + 1
        schema = Schema(id=sid, name=name, encoding=encoding, data=bytes(data))
        b = RecordBuilder()
        schema.write(b)
        self._emit_data_record(b.end())
        self._schemas[sid] = schema
        self._schema_ids[key] = sid
        return sid

    def add_channel(
        self,
        topic: str,
        msgtype: str | None = None,
        *,
        schema: bytes | None = None,
        schema_encoding: str = "ros2msg",
        message_encoding: str = "cdr",
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register ``topic`` with ``msgtype`` (default from ``TOPICS``); returns its id.

        ``schema`` defaults to the full ``ros2msg`` text from the imupipe typestore.
        """
        if topic in self._topic_channel:
            cid = self._topic_channel[topic]
            have = self._schemas[self._channels[cid].schema_id].name
            if msgtype is not None and msgtype != have:
                raise ValueError(f"{self.path}: topic {topic!r} already has type {have!r}")
            return cid
        if msgtype is None:
            if topic not in rc.TOPICS:
                raise KeyError(f"topic {topic!r} is not an imupipe topic; give its msgtype")
            msgtype = rc.TOPICS[topic].msgtype
        data = ros2_schema(msgtype) if schema is None else schema
        sid = self.add_schema(msgtype, data, schema_encoding)
        meta = dict(metadata or {})
        ros2 = self.profile == "ros2" and message_encoding == "cdr"
        if ros2 and "offered_qos_profiles" not in meta:
            # the ROS 2 profile's channel metadata (what rosbag2's mcap storage writes)
            from imupipe.formats.ros2_meta import qos_yaml

            meta["offered_qos_profiles"] = qos_yaml()
        cid = len(self._channels) + 1
        channel = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=sid,
            metadata=meta,
        )
        b = RecordBuilder()
        channel.write(b)
        self._emit_data_record(b.end())
        self._channels[cid] = channel
        self._topic_channel[topic] = cid
        self._channel_seq[cid] = 0
        self._counts[cid] = 0
        return cid

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (indexed in the summary)."""
        self.open()
        self._finish_chunk()
        assert self._f is not None
        b = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(b)
        rec = b.end()
        offset = self._f.tell()
        self._emit(rec)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(rec), name=name))

    # ---------------------------------------------------------------------- writing

    def write(
        self,
        topic: str,
        log_time_ns: int,
        payload: bytes,
        publish_time_ns: int | None = None,
    ) -> None:
        """Write one message (convenience; prefer :meth:`write_batch`)."""
        self.write_batch(
            topic,
            np.array([log_time_ns], dtype=np.int64),
            None if publish_time_ns is None else np.array([publish_time_ns], dtype=np.int64),
            [payload],
        )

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
        """Encode imupipe fields for ``topic`` (``ros_codec.encode``) and write them.

        Header stamp and publish time are ``t_ns``; log time is ``log_time_ns``
        (default ``t_ns``).
        """
        msgtype = self._msgtype(topic)
        rows = rc.encode(
            topic,
            t_ns,
            fields,
            units,
            frame_id=frame_id,
            msgtype=msgtype,
            covariances=covariances,
        )
        t = np.asarray(t_ns, dtype=np.int64)
        self.write_batch(topic, t if log_time_ns is None else log_time_ns, t, rows)

    def _msgtype(self, topic: str) -> str | None:
        cid = self._topic_channel.get(topic)
        return None if cid is None else self._schemas[self._channels[cid].schema_id].name

    def write_batch(
        self, topic: str, log_time_ns: Any, publish_time_ns: Any, payloads: Any
    ) -> None:
        """Write n messages of ``topic``.

        Args:
            log_time_ns: (n,) int log times.
            publish_time_ns: (n,) int publish times, or None (= log times).
            payloads: the serialized messages: a structured array from
                ``ros_codec.encode``, an (n, size) uint8 array, or a sequence of
                bytes-like (equal sizes take the vectorised path).
        """
        cid = self._topic_channel.get(topic) or self.add_channel(topic)
        log = np.asarray(log_time_ns, dtype=np.int64).reshape(-1)
        n = log.shape[0]
        pub = log if publish_time_ns is None else np.asarray(publish_time_ns, dtype=np.int64)
        pub = pub.reshape(-1)
        if pub.shape[0] != n:
            raise ValueError("log_time_ns and publish_time_ns differ in length")
        if n == 0:
            return
        if log.min() < 0 or pub.min() < 0:
            raise ValueError("MCAP times must be non-negative")
        mat = rc.as_payload_matrix(payloads)
        if mat is not None and mat.shape[0] != n:
            raise ValueError(f"{mat.shape[0]} payloads for {n} times")
        if mat is None and len(payloads) != n:
            raise ValueError(f"{len(payloads)} payloads for {n} times")
        self.open()

        # An exception (Ctrl-C) in here puts the pending chunk back to a consistent
        # state, so that close() still writes a valid file.
        snapshot = self._snapshot()
        try:
            seq0 = self._channel_seq[cid]
            start = 0
            while start < n:
                if mat is not None:
                    rec_size = _MSG_HEADER + mat.shape[1]
                    room = max(self.chunk_size - self._pending, 1)
                    stop = min(n, start + -(-room // rec_size))
                    self._add_fixed(cid, seq0, start, stop, log, pub, mat)
                else:
                    stop = self._add_variable(cid, seq0, start, log, pub, payloads)
                start = stop
                if self._pending >= self.chunk_size:
                    self._flush_stream()
            self._channel_seq[cid] = (seq0 + n) & 0xFFFFFFFF
        except BaseException:
            self._restore(snapshot)
            raise
        self._timed_flush()

    def write_multi(self, parts: Sequence[tuple[str, Any, Any, Any]]) -> None:
        """Write the messages of several topics, merged into log-time order.

        ``parts`` holds ``(topic, log_time_ns, publish_time_ns, payloads)`` as for
        :meth:`write_batch`. The messages go to the file sorted by log time (stable:
        equal times keep the order of ``parts``), so a file written batch by batch
        from time-ordered batches is in log-time order across channels, as
        ``mcap doctor --strict-message-order`` and streaming readers expect.
        """
        prepared = []
        for topic, log_time_ns, publish_time_ns, payloads in parts:
            cid = self._topic_channel.get(topic) or self.add_channel(topic)
            log, pub = self._times(log_time_ns, publish_time_ns)
            if log.shape[0] == 0:
                continue
            prepared.append((cid, log, pub, payloads))
        if not prepared:
            return
        if len(prepared) == 1:
            cid, log, pub, payloads = prepared[0]
            self.write_batch(self._channels[cid].topic, log, pub, payloads)
            return
        self.open()
        snapshot = self._snapshot()
        try:
            mats = [rc.as_payload_matrix(p[3]) for p in prepared]
            if self._same_rows(prepared, mats):
                mat, col = self._row_records(prepared, mats)
                self._add_rows([(p[0], p[1]) for p in prepared], mat, col)
            else:
                recs = []
                for cid, log, pub, payloads in prepared:
                    recs.append(self._records(cid, self._channel_seq[cid], log, pub, payloads))
                self._add_interleaved(prepared, recs)
            for cid, log, _pub, _p in prepared:
                self._channel_seq[cid] = (self._channel_seq[cid] + len(log)) & 0xFFFFFFFF
        except BaseException:
            self._restore(snapshot)
            raise
        self._timed_flush()

    def write_fields_multi(
        self,
        items: Sequence[tuple[str, Mapping[str, Any]]],
        t_ns: Any,
        units: Mapping[str, str] | None = None,
        *,
        log_time_ns: Any = None,
        frame_id: str = rc.DEFAULT_FRAME_ID,
        extras: Mapping[str, Mapping[str, Any]] | None = None,
        encoded: Sequence[tuple[str, Any, Any, Any]] = (),
    ) -> None:
        """:meth:`write_fields` for several topics of the same rows, in log-time order
        across the topics (see :meth:`write_multi`). ``extras``: per topic, keyword
        arguments of ``ros_codec.encode`` (``frame_id``, ``covariances``); ``encoded``:
        more parts already serialized, as :meth:`write_multi` takes them (``/tf``)."""
        t = np.asarray(t_ns, dtype=np.int64)
        log = t if log_time_ns is None else log_time_ns
        jobs = []
        for topic, fields in items:
            if topic not in self._topic_channel:
                self.add_channel(topic)
            kw = {"frame_id": frame_id, **(extras or {}).get(topic, {})}
            jobs.append((topic, fields, kw))
        if not encoded and jobs and self._encode_rows(jobs, t, log, units):
            return
        parts = []
        for topic, fields, kw in jobs:
            rows = rc.encode(topic, t_ns, fields, units, msgtype=self._msgtype(topic), **kw)
            parts.append((topic, log, t, rows))
        self.write_multi([*parts, *encoded])

    def _encode_rows(self, jobs: list, t: np.ndarray, log_time_ns: Any, units: Any) -> bool:
        """:meth:`write_fields_multi`'s usual case, topics of the same time-ordered rows:
        each topic's messages are encoded straight into their columns of the rows
        :meth:`_add_rows` cuts into chunks (no per-topic batch, no copy of it).
        Returns False (nothing done) when the rows are not in log-time order."""
        log, pub = self._times(log_time_ns, t)
        n = log.shape[0]
        if n == 0 or t.shape != (n,) or not _sorted_times(log):
            return False
        cids = [self._topic_channel[topic] for topic, _f, _kw in jobs]
        lays = []
        for topic, _f, kw in jobs:
            spec = rc.spec_for(topic, self._msgtype(topic))
            lays.append(rc.layout(spec.msgtype, 2, kw.get("frame_id", rc.DEFAULT_FRAME_ID)))
        widths = [_MSG_HEADER + lay.size for lay in lays]
        cols = np.cumsum([0, *widths[:-1]]).tolist()
        row = bytearray()
        for cid, lay in zip(cids, lays, strict=True):
            row += struct.pack("<BQH", Opcode.MESSAGE, _MSG_HEADER - 9 + lay.size, cid)
            row += bytes(_MSG_HEADER - 11) + rc.template(lay)
        width = len(row)
        snapshot = self._snapshot()
        try:
            mat = np.empty((n, width), np.uint8)
            mat[:] = np.frombuffer(row, np.uint8)
            for (topic, fields, kw), cid, lay, c in zip(jobs, cids, lays, cols, strict=True):
                head = mat.view(_head_dtype(c, width))[:, 0]
                head["seq"] = (np.arange(n, dtype=np.int64) + self._channel_seq[cid]) & 0xFFFFFFFF
                head["log"] = log
                head["pub"] = pub
                out = mat.view(_shifted(lay.dtype, c + _MSG_HEADER, width))[:, 0]
                rc.encode(topic, t, fields, units, msgtype=self._msgtype(topic), out=out, **kw)
            self._add_rows([(cid, log) for cid in cids], mat, cols)
            for cid in cids:
                self._channel_seq[cid] = (self._channel_seq[cid] + n) & 0xFFFFFFFF
        except BaseException:
            self._restore(snapshot)
            raise
        self._timed_flush()
        return True

    def _timed_flush(self) -> None:
        if (
            self.flush_interval_s is not None
            and time.monotonic() - self._last_flush >= self.flush_interval_s
        ):
            self.flush()

    def _times(self, log_time_ns: Any, publish_time_ns: Any) -> tuple[np.ndarray, np.ndarray]:
        log = np.asarray(log_time_ns, dtype=np.int64).reshape(-1)
        pub = log if publish_time_ns is None else np.asarray(publish_time_ns, dtype=np.int64)
        pub = pub.reshape(-1)
        if pub.shape[0] != log.shape[0]:
            raise ValueError("log_time_ns and publish_time_ns differ in length")
        if log.shape[0] and (log.min() < 0 or pub.min() < 0):
            raise ValueError("MCAP times must be non-negative")
        return log, pub

    def _records(self, cid, seq0, log, pub, payloads) -> np.ndarray | list[bytes]:
        """The message records of one channel: an (n, size) uint8 matrix when the
        payloads have one size, else a list of bytes."""
        n = log.shape[0]
        mat = rc.as_payload_matrix(payloads)
        if mat is not None:
            if mat.shape[0] != n:
                raise ValueError(f"{mat.shape[0]} payloads for {n} times")
            size = mat.shape[1]
            recs = np.empty(n, dtype=_record_dtype(size))
            recs["op"] = Opcode.MESSAGE
            recs["len"] = _MSG_HEADER - 9 + size
            recs["channel"] = cid
            recs["seq"] = (np.arange(n, dtype=np.int64) + seq0) & 0xFFFFFFFF
            recs["log"] = log
            recs["pub"] = pub
            recs["data"] = mat
            return recs.view(np.uint8).reshape(n, _MSG_HEADER + size)
        if len(payloads) != n:
            raise ValueError(f"{len(payloads)} payloads for {n} times")
        pack = struct.Struct("<BQHIQQ").pack
        out = []
        for j in range(n):
            data = bytes(payloads[j])
            head = pack(
                Opcode.MESSAGE,
                _MSG_HEADER - 9 + len(data),
                cid,
                (seq0 + j) & 0xFFFFFFFF,
                int(log[j]),
                int(pub[j]),
            )
            out.append(head + data)
        return out

    @staticmethod
    def _same_rows(prepared: list, mats: list) -> bool:
        """All channels fixed-size with the same, sorted log times (a sink's topics of
        the same rows): log-time order is then row by row, channel after channel."""
        first = prepared[0][1]
        return (
            all(m is not None and m.shape[0] == len(first) for m in mats)
            and all(p[1] is first or np.array_equal(p[1], first) for p in prepared[1:])
            and _sorted_times(first)
        )

    def _row_records(self, prepared: list, mats: list) -> tuple[np.ndarray, list[int]]:
        """The message records of every channel side by side, one row per time, written
        in place into one (n, width) matrix; and each channel's column."""
        widths = [_MSG_HEADER + m.shape[1] for m in mats]
        mat = np.empty((len(prepared[0][1]), sum(widths)), np.uint8)
        cols = np.cumsum([0, *widths[:-1]]).tolist()
        head = np.empty(len(prepared[0][1]), _record_dtype(0))
        for (cid, log, pub, _p), m, c, w in zip(prepared, mats, cols, widths, strict=True):
            head["op"] = Opcode.MESSAGE
            head["len"] = w - 9
            head["channel"] = cid
            seq = np.arange(len(log), dtype=np.int64) + self._channel_seq[cid]
            head["seq"] = seq & 0xFFFFFFFF
            head["log"] = log
            head["pub"] = pub
            # 2-D byte copies (a memcpy per row), not field by field into wide rows
            mat[:, c : c + _MSG_HEADER] = head.view(np.uint8).reshape(-1, _MSG_HEADER)
            mat[:, c + _MSG_HEADER : c + w] = m
        return mat, cols

    def _add_rows(self, channels: list[tuple[int, np.ndarray]], mat: np.ndarray, col: list) -> None:
        """The fast case of :meth:`_add_interleaved`: the records side by side, one row
        per time (what a stable sort by log time gives), cut into chunks by rows.
        ``channels``: (channel id, log times) of each column ``col`` of ``mat``."""
        width = mat.shape[1]
        n = mat.shape[0]
        start = 0
        while start < n:
            room = max(self.chunk_size - self._pending, 1)
            stop = min(n, start + -(-room // width))
            rows = np.arange(stop - start, dtype=np.uint64) * np.uint64(width)
            entries = [
                (cid, p_log[start:stop], rows + np.uint64(c))
                for (cid, p_log), c in zip(channels, col, strict=True)
            ]
            # a view, not a copy: ``mat`` is this call's own and never written again
            self._add_records(memoryview(mat[start:stop]).cast("B"), entries)
            start = stop
            if self._pending >= self.chunk_size:
                self._flush_stream()

    def _add_interleaved(self, prepared: list, recs: list) -> None:
        """Merge the channels' records into log-time order: one gather of their bytes
        (no Python object per message), cut into chunks of ``chunk_size``."""
        logs = [p[1] for p in prepared]
        t_all = np.concatenate(logs)
        part = np.concatenate([np.full(len(x), i, np.int64) for i, x in enumerate(logs)])
        local = np.concatenate([np.arange(len(x), dtype=np.int64) for x in logs])
        flat, size_parts = [], []
        for r in recs:
            if isinstance(r, np.ndarray):
                flat.append(r.reshape(-1))
                size_parts.append(np.full(r.shape[0], r.shape[1], np.int64))
            else:
                flat.append(np.frombuffer(b"".join(r), np.uint8))
                size_parts.append(np.fromiter(map(len, r), np.int64, len(r)))
        src = np.concatenate(flat)
        sizes_all = np.concatenate(size_parts)
        src_start = np.cumsum(sizes_all) - sizes_all
        order = np.argsort(t_all, kind="stable")
        ends = np.cumsum(sizes_all[order])
        n = len(order)
        pos = 0
        while pos < n:
            room = max(self.chunk_size - self._pending, 1)
            base = int(ends[pos - 1]) if pos else 0
            stop = max(int(np.searchsorted(ends, base + room, "right")), pos + 1)
            sel = order[pos:stop]
            sz = sizes_all[sel]
            dst = np.cumsum(sz) - sz
            idx = np.repeat(src_start[sel] - dst, sz) + np.arange(int(dst[-1] + sz[-1]))
            buf = src[idx]
            sel_part = part[sel]
            sel_local = local[sel]
            entries = []
            for i, (cid, log, _pub, _p) in enumerate(prepared):
                m = sel_part == i
                if m.any():
                    entries.append((cid, log[sel_local[m]], dst[m].astype(np.uint64)))
            self._add_records(buf.tobytes(), entries)
            pos = stop
            if self._pending >= self.chunk_size:
                self._flush_stream()

    def _snapshot(self) -> tuple:
        return (
            self._chunks_closed,
            list(self._blocks),
            self._pending,
            self._pending_msgs,
            {k: list(v) for k, v in self._index.items()},
            self._chunk_t_min,
            self._chunk_t_max,
        )

    def _restore(self, snapshot: tuple) -> None:
        if snapshot[0] != self._chunks_closed:
            # chunks were closed since: what is pending is a tail of the failed batch
            snapshot = (0, [], 0, 0, {}, 0, 0)
        (
            _,
            self._blocks,
            self._pending,
            self._pending_msgs,
            self._index,
            self._chunk_t_min,
            self._chunk_t_max,
        ) = snapshot

    def _add_block(self, cid: int, block: bytes, log: np.ndarray, offsets: np.ndarray) -> None:
        self._add_records(block, [(cid, log, offsets)])

    def _add_records(
        self, block: bytes | memoryview, entries: list[tuple[int, np.ndarray, np.ndarray]]
    ) -> None:
        """Append ``block`` (message records) to the pending chunk; ``entries`` holds
        each channel's log times and record offsets within the block."""
        lo = min(int(log.min()) for _c, log, _o in entries)
        hi = max(int(log.max()) for _c, log, _o in entries)
        if self._pending_msgs == 0:
            self._chunk_t_min, self._chunk_t_max = lo, hi
        else:
            self._chunk_t_min = min(self._chunk_t_min, lo)
            self._chunk_t_max = max(self._chunk_t_max, hi)
        for cid, log, offsets in entries:
            self._index.setdefault(cid, []).append((log, offsets + np.uint64(self._pending)))
            self._pending_msgs += len(log)
        self._blocks.append(block)
        self._pending += len(block)

    def _add_fixed(self, cid, seq0, start, stop, log, pub, mat) -> None:
        k = stop - start
        size = mat.shape[1]
        recs = np.empty(k, dtype=_record_dtype(size))
        recs["op"] = Opcode.MESSAGE
        recs["len"] = _MSG_HEADER - 9 + size
        recs["channel"] = cid
        recs["seq"] = (np.arange(start, stop, dtype=np.int64) + seq0) & 0xFFFFFFFF
        recs["log"] = log[start:stop]
        recs["pub"] = pub[start:stop]
        recs["data"] = mat[start:stop]
        offsets = np.arange(k, dtype=np.uint64) * np.uint64(_MSG_HEADER + size)
        self._add_block(cid, recs.tobytes(), log[start:stop], offsets)

    def _add_variable(self, cid, seq0, start, log, pub, payloads) -> int:
        parts: list[bytes] = []
        offsets: list[int] = []
        pos = 0
        n = len(payloads)
        stop = start
        pack = struct.Struct("<BQHIQQ").pack
        while stop < n and self._pending + pos < self.chunk_size:
            data = bytes(payloads[stop])
            offsets.append(pos)
            rec = pack(
                Opcode.MESSAGE,
                _MSG_HEADER - 9 + len(data),
                cid,
                (seq0 + stop) & 0xFFFFFFFF,
                int(log[stop]),
                int(pub[stop]),
            )
            parts.append(rec)
            parts.append(data)
            pos += len(rec) + len(data)
            stop += 1
        self._add_block(cid, b"".join(parts), log[start:stop], np.asarray(offsets, dtype=np.uint64))
        return stop

    def flush(self) -> None:
        """Close the current chunk and flush the file (a crash now loses nothing)."""
        if self._f is None:
            return
        self._flush_stream()
        self._drain()

    def _flush_stream(self) -> None:
        """Close the pending chunk and flush the file after it: in the chunk's own job
        (one job, one handover of the GIL per chunk), else in a job of its own."""
        if not self._finish_chunk(flush=True):
            self._submit(self._flush_file)
        self._last_flush = time.monotonic()

    def _flush_file(self) -> None:
        assert self._f is not None
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    # ----------------------------------------------------------- background jobs

    #: chunks that may wait for the background thread before a write blocks
    MAX_PENDING_CHUNKS = 4
    #: chunks waiting for the background thread from which on the caller compresses
    #: the next one itself (see Threads): one below :attr:`MAX_PENDING_CHUNKS`, so that
    #: a caller whose own work limits the speed seldom takes a chunk
    BEHIND = 3

    def _backlog(self) -> int:
        """Chunks handed to the background thread and not written yet."""
        return sum(chunk and not job.done() for job, chunk in self._jobs)

    def _submit(self, job: Callable[..., None], *args: Any, chunk: bool = False) -> None:
        """Run ``job`` now, or queue it behind the earlier ones on the background thread
        (``chunk``: it holds a chunk, counted against :attr:`MAX_PENDING_CHUNKS`)."""
        if self._pool is None:
            job(*args)
            return
        while self._jobs and self._jobs[0][0].done():
            self._jobs.popleft()[0].result()  # raises the thread's error here
        self._jobs.append((self._pool.submit(self._run_job, job, args), chunk))
        while sum(c for _j, c in self._jobs) > self.MAX_PENDING_CHUNKS:
            self._jobs.popleft()[0].result()

    def _run_job(self, job: Callable[..., None], args: tuple) -> None:
        if not self._torn:  # nothing is written after a failed write
            job(*args)

    def _drain(self) -> None:
        """Wait for every queued job; raise the first error."""
        error: BaseException | None = None
        while self._jobs:
            try:
                self._jobs.popleft()[0].result()
            except BaseException as exc:
                error = error or exc
        if error is not None:
            raise error

    def _stop_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    # ------------------------------------------------------------------- internals

    def _emit(self, data: bytes) -> None:
        self._submit(self._write_raw, data)

    def _write_raw(self, data: bytes) -> None:
        assert self._f is not None
        self._torn = True  # stays set if the write is interrupted
        self._f.write(data)
        self._torn = False

    def _emit_data_record(self, rec: bytes) -> None:
        # schema/channel records go to the data section between chunks
        self._finish_chunk()
        self._emit(rec)

    def _finish_chunk(self, flush: bool = False) -> bool:
        """Close the pending chunk: account for it here, compress and write it in order
        (on the background thread when there is one), then flush the file if ``flush``.
        Returns False if there was no chunk to close."""
        if self._pending_msgs == 0:
            return False
        assert self._f is not None
        lo, hi = self._chunk_t_min, self._chunk_t_max
        job: _Packed | tuple = (self._blocks, self._index, lo, hi)
        if self._pool is not None and self._backlog() >= self.BEHIND:
            # the thread is behind: compress here rather than wait (before the chunk
            # is accounted for, so that an error leaves it pending)
            job = self._pack_chunk(*job)
        for cid, pieces in self._index.items():
            self._counts[cid] += sum(len(p[0]) for p in pieces)
        self._message_count += self._pending_msgs
        self._t_min = lo if self._t_min is None else min(self._t_min, lo)
        self._t_max = hi if self._t_max is None else max(self._t_max, hi)
        self._chunks_closed += 1
        self._blocks = []
        self._pending = 0
        self._pending_msgs = 0
        self._index = {}
        self._submit(self._write_chunk, job, flush, chunk=True)
        return True

    def _pack_chunk(self, blocks: list, index: dict, t_min: int, t_max: int) -> _Packed:
        """A chunk record and its message indexes, but for the file offsets: CRC and
        compression (both release the GIL), on any thread."""
        data = blocks[0] if len(blocks) == 1 else b"".join(blocks)
        crc = zlib.crc32(data)
        if self._make_compress is None:
            comp = data
        else:
            compress = getattr(self._local, "compress", None)
            if compress is None:
                compress = self._local.compress = self._make_compress()
            comp = compress(data)
        cname = self.compression.encode()
        head = struct.pack(
            "<BQQQQI",
            Opcode.CHUNK,
            8 + 8 + 8 + 4 + 4 + len(cname) + 8 + len(comp),
            t_min,
            t_max,
            len(data),
            crc,
        ) + struct.pack(f"<I{len(cname)}sQ", len(cname), cname, len(comp))
        # message indexes, one per channel, sorted by log time
        indexes: list[tuple[int, bytes]] = []
        for cid, pieces in index.items():
            t = np.concatenate([p[0] for p in pieces]).astype(np.uint64)
            o = np.concatenate([p[1] for p in pieces]).astype(np.uint64)
            order = np.argsort(t, kind="stable")
            pairs = np.empty((len(t), 2), dtype="<u8")
            pairs[:, 0] = t[order]
            pairs[:, 1] = o[order]
            body = pairs.tobytes()
            rec = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(body), cid, len(body))
            indexes.append((cid, rec + body))
        return _Packed(head, comp, indexes, len(data), t_min, t_max)

    def _write_chunk(self, job: _Packed | tuple, flush: bool = False) -> None:
        """Write a chunk (packed here, or already by the caller) where the file is; then
        flush the file if ``flush``."""
        assert self._f is not None
        p = job if isinstance(job, _Packed) else self._pack_chunk(*job)
        chunk_start = self._f.tell()
        chunk_len = len(p.head) + len(p.comp)
        pos = chunk_start + chunk_len
        idx_offsets: dict[int, int] = {}
        for cid, rec in p.indexes:
            idx_offsets[cid] = pos
            pos += len(rec)
        self._torn = True  # until the chunk is written *and* indexed
        # one write: each call to the file lets go of the GIL and waits to get it back
        self._f.write(b"".join([p.head, p.comp, *(rec for _cid, rec in p.indexes)]))
        assert self._behind is not None
        self._behind.wrote(pos)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=p.t_min,
                message_end_time=p.t_max,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_len,
                message_index_offsets=idx_offsets,
                message_index_length=pos - chunk_start - chunk_len,
                compression=self.compression,
                compressed_size=len(p.comp),
                uncompressed_size=p.size,
            )
        )
        self._torn = False
        if flush:
            self._flush_file()

    def _write_summary(self) -> None:
        assert self._f is not None
        b = RecordBuilder()
        DataEnd(data_section_crc=0).write(b)
        self._emit(b.end())
        summary_start = self._f.tell()
        s = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: list) -> None:
            if not records:
                return
            g0 = s.count
            for r in records:
                r.write(s)
            offsets.append(SummaryOffset(opcode, summary_start + g0, s.count - g0))

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(
            Opcode.STATISTICS,
            [
                Statistics(
                    attachment_count=0,
                    channel_count=len(self._channels),
                    channel_message_counts=dict(self._counts),
                    chunk_count=len(self._chunk_indexes),
                    message_count=self._message_count,
                    message_end_time=self._t_max or 0,
                    message_start_time=self._t_min or 0,
                    metadata_count=len(self._metadata_indexes),
                    schema_count=len(self._schemas),
                )
            ],
        )
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + s.count
        for o in offsets:
            o.write(s)
        summary = s.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        f = RecordBuilder()
        Footer(
            summary_start=summary_start,
            summary_offset_start=summary_offset_start,
            summary_crc=crc,
        ).write(f)
        self._emit(summary + f.end() + MAGIC)

    # ------------------------------------------------------------------ inspection

    @property
    def message_count(self) -> int:
        """Messages written so far (closed chunks and the pending one)."""
        return self._message_count + self._pending_msgs

    @property
    def channels(self) -> dict[str, int]:
        """topic -> channel id."""
        return dict(self._topic_channel)
