"""A linear, bounded-memory MCAP reader that survives truncated and unusual files.

Why not ``mcap.reader.make_reader(...).iter_messages()``: it relies on the summary
section when one exists and fails (``KeyError``) on valid chunk-indexed files whose
summary does not repeat the channels/schemas (112 of the 416 conformance files), and
for unindexed files it sorts messages in memory by default. This module reads the
file front to back instead, holding at most one chunk (compressed + decompressed) and
a small read buffer in memory, and yields messages in file order.

Robustness:

* every valid MCAP: chunked or not, indexed or not, with or without summary, padded
  records (records longer than the fields we know are skipped by their length),
  unknown opcodes (skipped), out-of-order log times (yielded as they come);
* chunk compression ``""`` (none), ``"zstd"``, ``"lz4"`` (LZ4 frame format);
* truncated files (a crashed recorder): every complete message is yielded, including
  the decodable part of a chunk cut in the middle; the scan then stops and reports
  ``truncated=True`` with the byte offset, never raising;
* chunk CRCs are checked (when non-zero); a chunk that fails its CRC or does not
  decompress is skipped with a warning rather than yielding corrupt messages.

Speed: this hand-written reader is 6-100x faster than the ``mcap`` library's. For a
long log, :meth:`McapScan.iter_blocks` finds a chunk's records with one numba kernel
(:mod:`~imupipe.formats.mcap_blocks`) and yields each run of one channel's messages as a
:class:`MessageBlock` of arrays (log times, payloads), with no Python object per
message; the ``mcap`` source uses it for long logs. Every file gives the same messages,
warnings and truncation either way (tested on the conformance suite).

Layout: :mod:`~imupipe.formats.mcap_records` (opcodes, record types, parsers),
:mod:`~imupipe.formats.mcap_blocks` (the array scan of a chunk) and this module, the
state machine (buffering, chunks, damage, the summary).

Use :func:`scan_mcap` when you want to look at ``.truncated`` / ``.warnings`` after
iterating, or :func:`iter_mcap`, which does the same and also emits a
:class:`McapWarning` through :mod:`warnings` when the file was damaged.
"""

from __future__ import annotations

import io
import os
import struct
import warnings as _warnings
import zlib
from collections.abc import Iterable, Iterator
from typing import IO, Any

import lz4.frame
import zstandard

from imupipe.formats import mcap_blocks
from imupipe.formats.mcap_blocks import BLOCKS_MAX_CHUNK
from imupipe.formats.mcap_records import (
    CHUNK_FIXED,
    MAGIC,
    MSG_FIXED,
    OP_ATTACHMENT,
    OP_ATTACHMENT_INDEX,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    OP_NAMES,
    OP_SCHEMA,
    OP_STATISTICS,
    OP_SUMMARY_OFFSET,
    REC_HDR,
    REC_MSG,
    U64,
    Cursor,
    Malformed,
    McapChannel,
    McapError,
    McapMessage,
    McapSchema,
    McapWarning,
    MessageBlock,
    new_message,
    parse_channel,
    parse_footer,
    parse_schema,
    parse_statistics,
    parse_summary,
)

__all__ = [
    "MAGIC",
    "McapChannel",
    "McapError",
    "McapMessage",
    "McapScan",
    "McapSchema",
    "McapWarning",
    "MessageBlock",
    "iter_mcap",
    "scan_mcap",
]

_BLOCK = 1 << 20  # read-ahead size of the top-level record buffer
_PIECE = 64 << 20  # largest single read() on streams of unknown length
_SKIP_THRESHOLD = 8 << 20  # records we do not need that are larger are skipped, not loaded
#: a record, or a chunk's uncompressed records, claiming more is treated as damage (real
#: writers use 1-8 MiB chunks; the cap keeps a hostile file within ~300 MB of memory)
DEFAULT_MAX_RECORD_SIZE = 64 << 20
#: records other than messages (zero-length padding, unknown opcodes) allowed in one
#: chunk before the rest of the chunk is given up (a flood of them would take minutes)
MAX_OTHER_RECORDS = 100_000


_SUMMARY_MAX = 256 << 20  # a summary section claiming more is not read
# records always loaded, however large (the others are skipped past _SKIP_THRESHOLD)
_NEEDED = frozenset(
    (OP_CHUNK, OP_MESSAGE, OP_SCHEMA, OP_CHANNEL, OP_STATISTICS, OP_HEADER, OP_FOOTER)
)
# what _load_record did
_LOADED, _SKIPPED, _STOP, _CUT_CHUNK = range(4)


# --------------------------------------------------------------------------- the scan


class McapScan:
    """One linear pass over an MCAP file: iterate it for :class:`McapMessage` objects.

    ``McapScan(source, topics=None)`` where *source* is a path or a binary file object
    (read from its current position; need not be seekable). A path is opened and closed
    by the scan; a file object is left open. The scan is single-use.

    After (or during) iteration the attributes describe what was seen:

    ``truncated`` (the file ends before its footer + closing magic, or a record claims
    more bytes than exist), ``truncated_at`` (byte offset of the first incomplete
    record), ``file_size``, ``warnings`` (human-readable problems, including a final
    "file truncated at byte N; recovered K messages"), ``bytes_read`` (bytes consumed),
    ``message_count`` (messages yielded), ``done`` (the scan reached the end of the
    input; False after an early ``close()``), and file structure: ``header``,
    ``footer``, ``statistics`` (dict or None), ``has_summary``, ``chunk_count``,
    ``compressions`` (compression -> chunk count, ``""`` = none),
    ``message_index_count``, ``chunk_index_count``, ``attachment_count``,
    ``metadata_count``, ``attachment_index_count``, ``metadata_index_count``,
    ``channels``/``schemas`` (id -> record), ``chunks_skipped`` (not decompressed
    because their index showed no wanted topic).

    With ``topics`` given, only messages on those topics are yielded; if the file is
    seekable and has a chunk index, chunks holding none of them are not decompressed.

    :meth:`iter_blocks` instead gives the messages inside chunks as
    :class:`MessageBlock` runs: the fast way to read a long log. Both ways see the
    same messages and problems.
    """

    def __init__(
        self,
        source: str | os.PathLike[str] | IO[bytes],
        *,
        topics: Iterable[str] | None = None,
        validate_crc: bool = True,
        warn: bool = False,
        max_record_size: int = DEFAULT_MAX_RECORD_SIZE,
    ) -> None:
        if isinstance(source, (str, os.PathLike)):
            self.path: str | None = os.fspath(source)
            self._f: Any = open(self.path, "rb")  # noqa: SIM115 - closed by the scan
            self._owns = True
        else:
            self.path = getattr(source, "name", None)
            if not isinstance(self.path, str):
                self.path = None
            self._f = source
            self._owns = False
        self._topics = None if topics is None else frozenset(topics)
        self._validate_crc = validate_crc
        self._warn = warn
        self._max_record = max_record_size
        self._blocks = False  # set by the first iteration: iter_blocks() or not

        self.truncated = False
        self.truncated_at: int | None = None
        self.warnings: list[str] = []
        self.bytes_read = 0
        self.message_count = 0
        self.done = False
        self.header: dict[str, str] | None = None
        self.footer: dict[str, int] | None = None
        self.statistics: dict[str, Any] | None = None
        self.has_summary = False
        self.chunk_count = 0
        self.compressions: dict[str, int] = {}
        self.message_index_count = 0
        self.chunk_index_count = 0
        self.attachment_count = 0
        self.metadata_count = 0
        self.attachment_index_count = 0
        self.metadata_index_count = 0
        self.chunks_skipped = 0
        self.channels: dict[int, McapChannel] = {}
        self.schemas: dict[int, McapSchema] = {}
        #: chunks whose messages were dropped (bad CRC, no decompression, ...): dicts of
        #: offset, start/end (log times, None when unknown), topics (None: unknown),
        #: reason
        self.lost: list[dict[str, Any]] = []

        # channel id -> (McapChannel, McapSchema | None) for channels whose messages we yield
        self._targets: dict[int, tuple[McapChannel, McapSchema | None]] = {}
        self._unknown_warned: set[int] = set()
        self._trunc_reason = ""
        self._summary: dict[str, Any] | None = None  # footer-located summary (lazy)
        self._in_summary = False
        self._aborted = False
        self._finished = False
        self._junk = 0  # top-level records of no known kind

        try:
            self._origin = 0
            self._seekable = False
            try:
                if self._f.seekable():
                    self._origin = self._f.tell()
                    self._seekable = True
            except (AttributeError, OSError, ValueError):
                pass
            self.file_size: int | None = self._stat_size()
            self._pos_in_file = 0  # bytes read from the file, relative to _origin
            head = self._read(len(MAGIC))
            if head != MAGIC:
                if MAGIC.startswith(head):
                    self._set_truncated(0, "the file ends inside the opening magic")
                    self._first: bytes | None = None
                else:
                    raise McapError(f"{self.path or 'input'}: not an MCAP file (bad magic)")
            else:
                self._first = b""
        except BaseException:
            self._close()
            raise
        self._gen: Iterator[Any] | None = None

    # -- iteration -------------------------------------------------------------------

    def __iter__(self) -> Iterator[McapMessage]:
        return self._generator(False)

    def iter_blocks(self) -> Iterator[MessageBlock | McapMessage]:
        """The messages inside chunks as :class:`MessageBlock` runs (one per run of
        consecutive messages of a channel, found by a numba kernel), the rare messages
        outside chunks as :class:`McapMessage`: the fast way to read a long log. It
        sees the same messages and problems as iterating the scan itself."""
        return self._generator(True)

    def _generator(self, blocks: bool) -> Iterator[Any]:
        """The single pass, started on first use in the way asked for."""
        if self._gen is None:
            self._blocks = blocks
            self._gen = self._run()
        elif blocks != self._blocks:
            raise RuntimeError("a McapScan is read either by message or by block, not both")
        return self._gen

    def __next__(self) -> McapMessage:
        return next(self._generator(False))

    def close(self) -> None:
        """Stop early and release the file (also done when iteration ends)."""
        if self._gen is None:
            self._gen = self._run()  # never started: closing it runs nothing
        self._gen.close()
        self._close()

    def __enter__(self) -> McapScan:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read_all(self) -> McapScan:
        """Run the scan to the end, discarding messages (for the structure/counters)."""
        for _ in self._generator(self._blocks):
            pass
        return self

    @property
    def ok(self) -> bool:
        """True when the file was complete and nothing looked wrong."""
        return self.done and not self.truncated and not self.warnings

    # -- low-level I/O ---------------------------------------------------------------

    def _stat_size(self) -> int | None:
        if not self._seekable:
            return None
        try:
            return os.fstat(self._f.fileno()).st_size - self._origin
        except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
            pass
        try:
            here = self._f.tell()
            end = self._f.seek(0, os.SEEK_END)
            self._f.seek(here)
            return end - self._origin
        except (OSError, ValueError):
            return None

    def _read(self, amount: int) -> bytes:
        """Read up to *amount* bytes (fewer only at EOF), in bounded pieces."""
        f = self._f
        if self.file_size is not None:
            left = self.file_size - self._pos_in_file
            if left < amount:
                self.file_size = self._stat_size() or self.file_size  # a growing file?
                amount = min(amount, max(self.file_size - self._pos_in_file, 0))
        if amount <= 0:
            return b""
        data = f.read(min(amount, _PIECE)) or b""
        if len(data) < amount and data:
            pieces = [data]
            got = len(data)
            while got < amount:
                more = f.read(min(amount - got, _PIECE))
                if not more:
                    break
                pieces.append(more)
                got += len(more)
            data = b"".join(pieces)
        self._pos_in_file += len(data)
        return data

    def _skip(self, amount: int) -> int:
        """Skip *amount* bytes of the file without keeping them; return how many existed."""
        if amount <= 0:
            return 0
        if self._seekable and self.file_size is not None:
            left = self.file_size - self._pos_in_file
            if left < amount:
                self.file_size = self._stat_size() or self.file_size
                left = self.file_size - self._pos_in_file
            n = max(0, min(amount, left))
            self._f.seek(self._origin + self._pos_in_file + n)
            self._pos_in_file += n
            return n
        got = 0
        while got < amount:
            chunk = self._f.read(min(amount - got, _BLOCK))
            if not chunk:
                break
            got += len(chunk)
        self._pos_in_file += got
        return got

    def _close(self) -> None:
        if self._owns and self._f is not None:
            try:
                self._f.close()
            finally:
                self._f = None

    # -- bookkeeping -----------------------------------------------------------------

    def _set_truncated(self, offset: int, reason: str) -> None:
        if not self.truncated:
            self.truncated = True
            self.truncated_at = offset
            self._trunc_reason = reason

    def _problem(self, text: str) -> None:
        self.warnings.append(text)

    def _finish(self, consumed: int) -> None:
        if self._finished:
            return
        self._finished = True
        self.done = not self._aborted
        self.bytes_read = consumed
        if self.truncated:
            size = self.file_size if self.file_size is not None else self._pos_in_file
            self._problem(
                f"file truncated at byte {size} ({self._trunc_reason}; last complete "
                f"record ends at byte {self.truncated_at}); recovered "
                f"{self.message_count} message{'s' if self.message_count != 1 else ''}"
            )
        self._close()
        if self._warn:
            where = self.path or "MCAP input"
            for w in self.warnings:
                _warnings.warn(f"{where}: {w}", McapWarning, stacklevel=3)

    # -- channels --------------------------------------------------------------------

    def _add_schema(self, s: McapSchema) -> None:
        if s.id == 0:
            self._problem("a Schema record uses the reserved id 0; ignored")
            return
        self.schemas[s.id] = s

    def _add_channel(self, ch: McapChannel) -> None:
        old = self.channels.get(ch.id)
        if old is not None and old == ch and ch.id in self._targets:
            return  # a repeat (in another chunk or the summary)
        self.channels[ch.id] = ch
        sch = None
        if ch.schema_id != 0:
            sch = self.schemas.get(ch.schema_id)
            if sch is None:
                sch = self._summary_lookup().get("schemas", {}).get(ch.schema_id)
                if sch is None:
                    self._problem(
                        f"channel {ch.id} ({ch.topic!r}) refers to schema {ch.schema_id}, "
                        "which is not defined before it; reading its messages without a schema"
                    )
        if self._topics is None or ch.topic in self._topics:
            self._targets[ch.id] = (ch, sch)
        else:
            self._targets.pop(ch.id, None)

    def _unknown_channel(self, cid: int) -> tuple[McapChannel, McapSchema | None] | None:
        """A message on a channel id never defined before it (invalid, but recoverable)."""
        ch = self._summary_lookup().get("channels", {}).get(cid)
        if cid not in self._unknown_warned:
            self._unknown_warned.add(cid)
            if ch is not None and self.chunks_skipped:
                pass  # defined in a chunk we skipped (topic filter): the summary has it
            elif ch is not None:
                self._problem(
                    f"messages on channel {cid} come before its Channel record; "
                    "using the channel from the summary section"
                )
            else:
                self._problem(
                    f"messages on channel {cid}, which is defined nowhere in the file; "
                    "reading them with an empty topic"
                )
        if ch is None:
            ch = McapChannel(id=cid, topic="", message_encoding="", metadata={}, schema_id=0)
        else:
            sch = self._summary_lookup().get("schemas", {}).get(ch.schema_id)
            if sch is not None and ch.schema_id not in self.schemas:
                self.schemas[ch.schema_id] = sch
        self._add_channel(ch)
        return self._targets.get(cid)

    def _summary_lookup(self) -> dict[str, Any]:
        """Channels, schemas and chunk indexes from the summary section, found via the
        footer (seekable inputs only). Loaded once; empty when unavailable."""
        if self._summary is not None:
            return self._summary
        self._summary = {}
        if not self._seekable or self.file_size is None or self._f is None:
            return self._summary
        here = self._f.tell()
        try:
            blob = self._summary_blob()
        except (OSError, ValueError):
            blob = None
        finally:
            self._f.seek(here)
        if blob is None:
            return self._summary
        schemas, channels, chunk_index = parse_summary(blob)
        # Skipping chunks loses the Schema/Channel records inside them, so it is only
        # safe when the summary repeats every channel (and schema) the chunks use.
        used = {cid for ci in chunk_index.values() for cid in ci["message_index_offsets"]}
        skip_ok = all(
            cid in channels and (channels[cid].schema_id == 0 or channels[cid].schema_id in schemas)
            for cid in used
        )
        self._summary = {
            "schemas": schemas,
            "channels": channels,
            "chunks": chunk_index if skip_ok else {},
        }
        return self._summary

    def _summary_blob(self) -> bytes | None:
        """The summary section's bytes, located by the footer and checked against its
        CRC; None when the file has none (or it is implausible or fails its CRC)."""
        f = self._f
        size = self.file_size
        assert size is not None
        tail_len = 9 + 20 + len(MAGIC)
        if size < len(MAGIC) + tail_len:
            return None
        f.seek(self._origin + size - tail_len)
        tail = f.read(tail_len)
        if len(tail) != tail_len or tail[-8:] != MAGIC or tail[0] != OP_FOOTER:
            return None
        if U64.unpack_from(tail, 1)[0] < 20:
            return None
        footer = parse_footer(Cursor(tail, 9, 29))
        start = footer["summary_start"]
        stop = footer["summary_offset_start"] or (size - tail_len)
        if not start or not (len(MAGIC) <= start < stop <= size - tail_len):
            return None
        rest_len = size - tail_len - stop
        if stop - start > _SUMMARY_MAX or rest_len > _SUMMARY_MAX:
            return None
        f.seek(self._origin + start)
        blob = f.read(stop - start)
        if footer["summary_crc"] and self._validate_crc:
            # the CRC covers the summary and summary offset sections and the footer up
            # to its CRC field
            crc = zlib.crc32(blob)
            crc = zlib.crc32(f.read(rest_len), crc) if rest_len else crc
            crc = zlib.crc32(tail[: 1 + 8 + 16], crc)
            if crc != footer["summary_crc"]:
                self._problem(
                    "the summary section fails its CRC; ignored it (the data section "
                    "was read on its own)"
                )
                return None
        return blob

    def _chunk_wanted(self, offset: int) -> bool:
        """False only when the chunk index proves the chunk has no wanted message."""
        ci = self._summary_lookup().get("chunks", {}).get(offset)
        if ci is None:
            return True
        ids = ci["message_index_offsets"]
        if not ids:
            return True  # no message index: the chunk index says nothing about channels
        known = self._summary_lookup().get("channels", {})
        for cid in ids:
            ch = self.channels.get(cid) or known.get(cid)
            if ch is None or ch.topic in self._topics:  # type: ignore[operator]
                return True
        return False

    # -- chunks ----------------------------------------------------------------------

    def _chunk_records(self, buf: bytes, body: int, end: int, rec_off: int) -> bytes | None:
        """Decompressed records of a complete Chunk record ``buf[body:end]``."""
        try:
            c = Cursor(buf, body, end)
            _start, _stop, usize, crc, clen = CHUNK_FIXED.unpack_from(buf, c._take(32))
            comp = c.raw(clen).decode("utf-8", "replace")
            rlen = c.u64()
            p = c._take(rlen)
        except (Malformed, struct.error):
            self._problem(f"malformed Chunk record at byte {rec_off}; skipped")
            self._lose(rec_off, None, None, "malformed")
            return None
        self.chunk_count += 1
        self.compressions[comp] = self.compressions.get(comp, 0) + 1
        if self._topics is not None and not self._chunk_wanted(rec_off):
            self.chunks_skipped += 1
            return None
        if usize > self._max_record:
            self._problem(
                f"Chunk at byte {rec_off} claims {usize:,} uncompressed bytes (the limit is "
                f"{self._max_record:,}); skipped"
            )
            self._lose(rec_off, _start, _stop, "too large")
            return None
        try:
            if comp == "":
                data = buf[p : p + rlen]
            elif comp == "zstd":
                src = memoryview(buf)[p : p + rlen]
                fcs = zstandard.frame_content_size(src)
                if fcs > usize:
                    raise ValueError(f"zstd frame holds {fcs} bytes, chunk says {usize}")
                data = zstandard.ZstdDecompressor().decompress(src, max_output_size=usize)
            elif comp == "lz4":
                src = memoryview(buf)[p : p + rlen]
                data = lz4.frame.LZ4FrameDecompressor().decompress(src, max_length=usize + 1)
            else:
                self._problem(f"Chunk at byte {rec_off} uses unsupported compression {comp!r}")
                self._lose(rec_off, _start, _stop, "unsupported compression")
                return None
        except Exception as e:  # zstd/lz4 raise their own error types
            self._problem(f"Chunk at byte {rec_off} does not decompress ({e}); skipped")
            self._lose(rec_off, _start, _stop, "does not decompress")
            return None
        if len(data) != usize:
            self._problem(
                f"Chunk at byte {rec_off}: {len(data)} bytes after decompression, "
                f"header says {usize}"
            )
        if self._validate_crc and crc != 0:
            actual = zlib.crc32(data)
            if actual != crc:
                self._problem(
                    f"Chunk at byte {rec_off} fails its CRC (stored {crc:#010x}, "
                    f"computed {actual:#010x}); its messages were skipped"
                )
                self._lose(rec_off, _start, _stop, "CRC mismatch")
                return None
        elif self._validate_crc and len(data) != usize:
            self._lose(rec_off, _start, _stop, "wrong size")
            return None  # no CRC to trust the records of a chunk of the wrong size
        return data

    def _lose(self, rec_off: int, start: int | None, stop: int | None, reason: str) -> None:
        """Note a chunk whose messages were dropped: when and which topics (from the
        summary's chunk index, if there is one)."""
        topics: list[str] | None = None
        ci = self._summary_lookup().get("chunks", {}).get(rec_off)
        if ci is not None and ci["message_index_offsets"]:
            known = self._summary_lookup().get("channels", {})
            names = []
            for cid in ci["message_index_offsets"]:
                ch = self.channels.get(cid) or known.get(cid)
                if ch is None:
                    names = None
                    break
                names.append(ch.topic)
            topics = sorted(set(names)) if names is not None else None
        if start is not None and stop is not None and not (0 <= start <= stop):
            start = stop = None  # the header itself is damaged
        self.lost.append(
            {"offset": rec_off, "start": start, "end": stop, "topics": topics, "reason": reason}
        )

    def _partial_chunk_records(self, buf: bytes, body: int, avail_end: int, rec_off: int) -> bytes:
        """What can be decoded from a Chunk record cut short by the end of the file."""
        try:
            c = Cursor(buf, body, avail_end)
            _start, _stop, usize, _crc, clen = CHUNK_FIXED.unpack_from(buf, c._take(32))
            comp = c.raw(clen).decode("utf-8", "replace")
            rlen = c.u64()
        except (Malformed, struct.error):
            return b""
        self.chunk_count += 1
        self.compressions[comp] = self.compressions.get(comp, 0) + 1
        p = c.pos
        src = memoryview(buf)[p : min(p + rlen, avail_end)]
        limit = min(usize, self._max_record)
        try:
            if comp == "":
                return bytes(src)
            if comp == "zstd":
                return zstandard.ZstdDecompressor().decompressobj().decompress(src)[:limit]
            if comp == "lz4":
                return lz4.frame.LZ4FrameDecompressor().decompress(src, max_length=limit)
        except Exception:
            return b""
        return b""

    def _chunk_messages(self, data: bytes, rec_off: int, partial: bool) -> Iterator[Any]:
        """Messages in the decompressed records of one chunk (the hot loop)."""
        if self._blocks and len(data) <= BLOCKS_MAX_CHUNK:
            yield from self._chunk_blocks(data, rec_off, partial)
            return
        n = len(data)
        off = 0
        k = 0
        unpack_msg = REC_MSG.unpack_from
        unpack_hdr = REC_HDR.unpack_from
        targets_get = self._targets.get
        channels = self.channels
        new = new_message
        M = McapMessage
        other = 0
        try:
            while off + 31 <= n:
                op, ln, cid, seq, lt, pt = unpack_msg(data, off)
                end = off + 9 + ln
                if end > n:
                    break
                if op == 5 and ln >= 22:
                    t = targets_get(cid)
                    if t is None:
                        if cid in channels:
                            off = end
                            continue
                        t = self._unknown_channel(cid)
                        if t is None:
                            off = end
                            continue
                    k += 1
                    yield new(M, (t[0], t[1], seq, lt, pt, data[off + 31 : end]))
                else:
                    other += 1
                    if other > MAX_OTHER_RECORDS:
                        self._flood(rec_off)
                        return
                    self._inner_record(data, op, off + 9, end, rec_off)
                off = end
            # tail: records shorter than a message header
            while off + 9 <= n:
                op, ln = unpack_hdr(data, off)
                end = off + 9 + ln
                if end > n:
                    break
                other += 1
                if other > MAX_OTHER_RECORDS:
                    self._flood(rec_off)
                    return
                self._inner_record(data, op, off + 9, end, rec_off)
                off = end
            if off != n and not partial:
                self._problem(
                    f"Chunk at byte {rec_off}: {n - off} stray bytes at the end of its "
                    "records; ignored"
                )
        finally:
            self.message_count += k

    def _chunk_blocks(self, data: bytes, rec_off: int, partial: bool) -> Iterator[Any]:
        """:meth:`_chunk_messages` as :class:`MessageBlock` runs (:meth:`iter_blocks`)."""
        recs = mcap_blocks.scan_chunk(data)
        other = 0
        for a, b in mcap_blocks.runs(recs):
            c = int(recs.cid[a])
            if c < 0:
                other += 1
                if other > MAX_OTHER_RECORDS:
                    self._flood(rec_off)
                    return
                self._inner_record(
                    data, int(recs.op[a]), int(recs.body[a]), int(recs.end[a]), rec_off
                )
                continue
            t = self._targets.get(c)
            if t is None:
                if c in self.channels:
                    continue  # a topic not asked for
                t = self._unknown_channel(c)
                if t is None:
                    continue
            self.message_count += b - a
            yield MessageBlock(
                t[0], t[1], recs.log[a:b].copy(), mcap_blocks.payloads(recs, data, a, b)
            )
        if recs.consumed != len(data) and not partial:
            self._problem(
                f"Chunk at byte {rec_off}: {len(data) - recs.consumed} stray bytes at the end "
                "of its records; ignored"
            )

    def _flood(self, rec_off: int) -> None:
        self._problem(
            f"Chunk at byte {rec_off} holds more than {MAX_OTHER_RECORDS:,} records that are "
            "not messages (damage or padding); gave up the rest of it"
        )
        self._lose(rec_off, None, None, "flooded with empty records")

    def _inner_record(self, data: bytes, op: int, body: int, end: int, rec_off: int) -> None:
        try:
            if op == OP_SCHEMA:
                self._add_schema(parse_schema(Cursor(data, body, end)))
            elif op == OP_CHANNEL:
                self._add_channel(parse_channel(Cursor(data, body, end)))
            elif op == OP_MESSAGE:
                self._problem(f"Chunk at byte {rec_off}: a Message record too short; skipped")
            # anything else inside a chunk is not allowed by the spec: ignore it
        except Malformed:
            name = OP_NAMES.get(op, f"opcode {op:#04x}")
            self._problem(f"Chunk at byte {rec_off}: malformed {name} record; skipped")

    # -- top level -------------------------------------------------------------------

    def _top_record(self, buf: bytes, op: int, body: int, end: int, rec_off: int) -> None:
        """Every top-level record except Message and Chunk (handled inline)."""
        try:
            c = Cursor(buf, body, end)
            if op == OP_SCHEMA:
                self._add_schema(parse_schema(c))
            elif op == OP_CHANNEL:
                self._add_channel(parse_channel(c))
            elif op == OP_MESSAGE_INDEX:
                self.message_index_count += 1
            elif op == OP_HEADER:
                self.header = {"profile": c.string(), "library": c.string()}
            elif op == OP_DATA_END:
                self._in_summary = True
            elif op == OP_ATTACHMENT:
                self.attachment_count += 1
            elif op == OP_METADATA:
                self.metadata_count += 1
            elif op == OP_STATISTICS:
                self.statistics = parse_statistics(c)
                self.has_summary = True
            elif op == OP_CHUNK_INDEX:
                self.chunk_index_count += 1
                self.has_summary = True
            elif op == OP_ATTACHMENT_INDEX:
                self.attachment_index_count += 1
                self.has_summary = True
            elif op == OP_METADATA_INDEX:
                self.metadata_index_count += 1
                self.has_summary = True
            elif op == OP_SUMMARY_OFFSET:
                pass
            # unknown opcodes are skipped, as the spec asks
        except Malformed:
            name = OP_NAMES.get(op, f"opcode {op:#04x}")
            self._problem(f"malformed {name} record at byte {rec_off}; skipped")
        if self._in_summary and op in (OP_SCHEMA, OP_CHANNEL):
            self.has_summary = True

    def _run(self) -> Iterator[Any]:
        """The state machine over the top-level records (the hot path for messages
        outside chunks; chunks go to :meth:`_chunk_messages`)."""
        buf = b""
        pos = 0
        base = len(MAGIC)  # file offset (from the origin) of buf[0]
        consumed = base
        try:
            if self._first is None:  # truncated inside the opening magic
                consumed = self._pos_in_file
                return
            unpack_msg = REC_MSG.unpack_from
            unpack_hdr = REC_HDR.unpack_from
            new = new_message
            M = McapMessage
            while True:
                n = len(buf)
                if pos + 31 > n:
                    # refill, keeping the unread tail
                    buf = buf[pos:] + self._read(_BLOCK)
                    base += pos
                    pos = 0
                    n = len(buf)
                    if n < 9:
                        consumed = base
                        why = "no Footer record" if n == 0 else "cut inside a record header"
                        self._set_truncated(base, why)
                        return
                if pos + 31 <= n:
                    op, ln, cid, seq, lt, pt = unpack_msg(buf, pos)
                else:
                    op, ln = unpack_hdr(buf, pos)
                body = pos + 9
                end = body + ln
                if end > n:
                    rec_off = base + pos
                    buf, base, got = self._load_record(buf, base, pos, op, ln)
                    pos = 0
                    if got == _SKIPPED:
                        continue
                    if got != _LOADED:
                        consumed = rec_off
                        if got == _CUT_CHUNK:
                            data = self._partial_chunk_records(buf, 9, len(buf), rec_off)
                            if data:
                                yield from self._chunk_messages(data, rec_off, True)
                        return
                    n = len(buf)
                    body = 9
                    end = body + ln
                    if op == OP_MESSAGE and ln >= MSG_FIXED:
                        cid, seq, lt, pt = unpack_msg(buf, 0)[2:]
                # a complete record buf[pos : end]
                if op == OP_MESSAGE:
                    if ln < MSG_FIXED:
                        self._problem(f"Message record at byte {base + pos} too short; skipped")
                        pos = end
                        continue
                    t = self._targets.get(cid)
                    if t is None and cid not in self.channels:
                        t = self._unknown_channel(cid)
                    pos = end
                    if t is not None:
                        self.message_count += 1
                        yield new(M, (t[0], t[1], seq, lt, pt, buf[body + MSG_FIXED : end]))
                elif op == OP_CHUNK:
                    rec_off = base + pos
                    data = self._chunk_records(buf, body, end, rec_off)
                    pos = end
                    if data:
                        yield from self._chunk_messages(data, rec_off, False)
                elif op == OP_FOOTER:
                    consumed = self._footer(buf, base, pos, end)
                    return
                else:
                    if op not in OP_NAMES and self._junk_flood(base + pos):
                        consumed = base + pos
                        return
                    self._top_record(buf, op, body, end, base + pos)
                    pos = end
                consumed = base + pos
        except GeneratorExit:
            self._aborted = True
            raise
        finally:
            self._finish(consumed)

    def _load_record(
        self, buf: bytes, base: int, pos: int, op: int, ln: int
    ) -> tuple[bytes, int, int]:
        """A record ``buf[pos:]`` that runs past the buffer: read the rest of it (and read
        ahead), or skip it when it is big and not needed. Returns the new buffer (the
        record at its start), its file offset and what happened (``_LOADED``, ...)."""
        rec_off = base + pos
        n = len(buf)
        end = pos + 9 + ln
        name = OP_NAMES.get(op, f"opcode {op:#04x}")
        if ln > self._max_record:
            self._problem(
                f"record at byte {rec_off} claims {ln} bytes; treating the rest "
                "of the file as damaged"
            )
            self._set_truncated(rec_off, "a record with an impossible length")
            return buf, base, _STOP
        if ln > _SKIP_THRESHOLD and op not in _NEEDED:
            # a big record we do not need (attachment, unknown): skip it
            missing = end - n
            if self._skip(missing) < missing:
                self._set_truncated(rec_off, f"cut inside a {name} record")
                return buf, base, _STOP
            if op == OP_ATTACHMENT:
                self.attachment_count += 1
            elif op == OP_METADATA:
                self.metadata_count += 1
            return b"", rec_off + 9 + ln, _SKIPPED
        # load the whole record (and keep reading ahead)
        buf = buf[pos:] + self._read(max(end - n, _BLOCK))
        if 9 + ln > len(buf):
            self._set_truncated(rec_off, f"cut inside a {name} record")
            return buf, rec_off, _CUT_CHUNK if op == OP_CHUNK and not self._in_summary else _STOP
        return buf, rec_off, _LOADED

    def _footer(self, buf: bytes, base: int, pos: int, end: int) -> int:
        """The Footer record ``buf[pos:end]`` and the closing magic after it; returns the
        bytes consumed."""
        rec_off = base + pos
        try:
            self.footer = parse_footer(Cursor(buf, pos + 9, end))
        except Malformed:
            self._problem(f"malformed Footer record at byte {rec_off}")
        if self.footer and self.footer["summary_start"]:
            self.has_summary = True
        pos = end
        n = len(buf)
        if n - pos < len(MAGIC):
            buf = buf[pos:] + self._read(len(MAGIC) - (n - pos))
            base += pos
            pos = 0
        tail = buf[pos : pos + len(MAGIC)]
        if tail != MAGIC:
            if MAGIC.startswith(tail):
                self._set_truncated(base + pos, "cut inside the closing magic")
            else:
                self._problem(f"bad closing magic at byte {base + pos}")
        return base + pos + len(tail)

    def _junk_flood(self, at: int) -> bool:
        """Count a top-level record of no known kind (opcode 0 padding, unknown records);
        True when there have been too many (the rest of the file is given up)."""
        self._junk += 1
        if self._junk <= MAX_OTHER_RECORDS:
            return False
        self._problem(
            f"more than {MAX_OTHER_RECORDS:,} records of no known kind (zero-length "
            f"padding?) by byte {at}; treating the rest of the file as damaged"
        )
        self._set_truncated(at, "a flood of unknown records")
        return True


def scan_mcap(
    source: str | os.PathLike[str] | IO[bytes],
    *,
    topics: Iterable[str] | None = None,
    validate_crc: bool = True,
) -> McapScan:
    """A :class:`McapScan` that collects problems in ``.warnings`` (no Python warnings)."""
    return McapScan(source, topics=topics, validate_crc=validate_crc, warn=False)


def iter_mcap(
    source: str | os.PathLike[str] | IO[bytes],
    *,
    topics: Iterable[str] | None = None,
    warn: bool = True,
) -> McapScan:
    """Iterate the messages of an MCAP file in file order, in bounded memory.

    Returns a :class:`McapScan` (an iterator of :class:`McapMessage`); its
    ``truncated``/``warnings`` attributes tell what went wrong. With ``warn=True``
    each problem is also emitted as a :class:`McapWarning` when iteration ends.
    Raises :class:`McapError` only if the input is not MCAP at all (bad magic),
    and ``OSError`` if it cannot be opened.
    """
    return McapScan(source, topics=topics, warn=warn)
