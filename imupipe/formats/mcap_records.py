"""MCAP records: opcodes, the message and block types the reader yields, and the
bounds-checked parsers of the rare records (mcap.dev/spec).

Schema and Channel records are :mod:`mcap.records`' own classes (imported here as
:class:`McapSchema` and :class:`McapChannel`): they are built once per definition, so
sharing the library's types costs no speed and lets the summary read by
``mcap.reader`` and this reader's scan hand out the same kind of object. Messages are
not: a :class:`McapMessage` is a tuple built with ``tuple.__new__`` on the hot path,
and a :class:`MessageBlock` holds a run of them as arrays.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from mcap.records import Channel as McapChannel
from mcap.records import Schema as McapSchema

__all__ = [
    "MAGIC",
    "McapChannel",
    "McapError",
    "McapMessage",
    "McapSchema",
    "McapWarning",
    "MessageBlock",
]

MAGIC = b"\x89MCAP0\r\n"

# Opcodes (mcap.dev/spec).
OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_ATTACHMENT = 0x09
OP_ATTACHMENT_INDEX = 0x0A
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F

OP_NAMES = {
    OP_HEADER: "Header",
    OP_FOOTER: "Footer",
    OP_SCHEMA: "Schema",
    OP_CHANNEL: "Channel",
    OP_MESSAGE: "Message",
    OP_CHUNK: "Chunk",
    OP_MESSAGE_INDEX: "MessageIndex",
    OP_CHUNK_INDEX: "ChunkIndex",
    OP_ATTACHMENT: "Attachment",
    OP_ATTACHMENT_INDEX: "AttachmentIndex",
    OP_STATISTICS: "Statistics",
    OP_METADATA: "Metadata",
    OP_METADATA_INDEX: "MetadataIndex",
    OP_SUMMARY_OFFSET: "SummaryOffset",
    OP_DATA_END: "DataEnd",
}

REC_HDR = struct.Struct("<BQ")  # opcode, content length
# A record header immediately followed by a Message body: opcode, length, channel_id,
# sequence, log_time, publish_time. One unpack per message on the hot path.
REC_MSG = struct.Struct("<BQHIQQ")
MSG_FIXED = 22  # channel_id u16 + sequence u32 + log_time u64 + publish_time u64
CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
U64 = struct.Struct("<Q")


class McapError(ValueError):
    """The input is not an MCAP file (bad magic) or cannot be read at all."""


class McapWarning(UserWarning):
    """The MCAP file is damaged (truncated, bad CRC, malformed records); data was recovered."""


class Malformed(Exception):
    """A record's fields run past its end (caught by the scan, reported as a warning)."""


class McapMessage(NamedTuple):
    """One message, in file order. ``data`` is a ``bytes`` copy (safe to keep)."""

    channel: McapChannel
    schema: McapSchema | None
    sequence: int
    log_time: int
    publish_time: int
    data: bytes

    @property
    def topic(self) -> str:
        return self.channel.topic

    @property
    def channel_id(self) -> int:
        return self.channel.id


new_message = tuple.__new__


@dataclass(frozen=True, slots=True)
class MessageBlock:
    """Consecutive messages of one channel inside a chunk, as arrays (what
    :meth:`McapScan.iter_blocks` yields for chunked data): no Python object per
    message."""

    channel: McapChannel
    schema: McapSchema | None
    log_times: np.ndarray  # (n,) uint64
    payloads: np.ndarray | list[bytes]  # (n, size) uint8 when the sizes are equal

    @property
    def topic(self) -> str:
        return self.channel.topic

    def __len__(self) -> int:
        return int(self.log_times.shape[0])


# --------------------------------------------------------------------------- parsing


class Cursor:
    """Bounds-checked little-endian cursor over ``buf[pos:end]`` (for the rare records)."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: Any, pos: int, end: int) -> None:
        self.buf = buf
        self.pos = pos
        self.end = end

    def _take(self, n: int) -> int:
        p = self.pos
        if n < 0 or p + n > self.end:
            raise Malformed("field runs past the end of its record")
        self.pos = p + n
        return p

    def u8(self) -> int:
        return self.buf[self._take(1)]

    def u16(self) -> int:
        return struct.unpack_from("<H", self.buf, self._take(2))[0]

    def u32(self) -> int:
        return struct.unpack_from("<I", self.buf, self._take(4))[0]

    def u64(self) -> int:
        return struct.unpack_from("<Q", self.buf, self._take(8))[0]

    def raw(self, n: int) -> bytes:
        p = self._take(n)
        return bytes(self.buf[p : p + n])

    def string(self) -> str:
        return self.raw(self.u32()).decode("utf-8", "replace")

    def bytes4(self) -> bytes:
        return self.raw(self.u32())

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        sub = Cursor(self.buf, self._take(n), self.pos)
        out: dict[str, str] = {}
        while sub.pos < sub.end:
            k = sub.string()
            out[k] = sub.string()
        return out

    def u16_u64_map(self) -> dict[int, int]:
        n = self.u32()
        sub = Cursor(self.buf, self._take(n), self.pos)
        out: dict[int, int] = {}
        while sub.pos < sub.end:
            k = sub.u16()
            out[k] = sub.u64()
        return out


def parse_schema(c: Cursor) -> McapSchema:
    sid = c.u16()
    name = c.string()
    enc = c.string()
    return McapSchema(id=sid, name=name, encoding=enc, data=c.bytes4())


def parse_channel(c: Cursor) -> McapChannel:
    cid = c.u16()
    sid = c.u16()
    topic = c.string()
    enc = c.string()
    return McapChannel(
        id=cid, topic=topic, message_encoding=enc, metadata=c.str_map(), schema_id=sid
    )


def parse_statistics(c: Cursor) -> dict[str, Any]:
    return {
        "message_count": c.u64(),
        "schema_count": c.u16(),
        "channel_count": c.u32(),
        "attachment_count": c.u32(),
        "metadata_count": c.u32(),
        "chunk_count": c.u32(),
        "message_start_time": c.u64(),
        "message_end_time": c.u64(),
        "channel_message_counts": c.u16_u64_map(),
    }


def parse_chunk_index(c: Cursor) -> dict[str, Any]:
    return {
        "message_start_time": c.u64(),
        "message_end_time": c.u64(),
        "chunk_start_offset": c.u64(),
        "chunk_length": c.u64(),
        "message_index_offsets": c.u16_u64_map(),
        "message_index_length": c.u64(),
        "compression": c.string(),
        "compressed_size": c.u64(),
        "uncompressed_size": c.u64(),
    }


def parse_footer(c: Cursor) -> dict[str, int]:
    return {"summary_start": c.u64(), "summary_offset_start": c.u64(), "summary_crc": c.u32()}


def parse_summary(
    blob: bytes,
) -> tuple[dict[int, McapSchema], dict[int, McapChannel], dict[int, dict[str, Any]]]:
    """Schemas, channels and chunk indexes (by chunk offset) of a summary section;
    malformed records are skipped (the summary is only a help to the linear scan)."""
    schemas: dict[int, McapSchema] = {}
    channels: dict[int, McapChannel] = {}
    chunk_index: dict[int, dict[str, Any]] = {}
    pos = 0
    while pos + 9 <= len(blob):
        op, ln = REC_HDR.unpack_from(blob, pos)
        body, end = pos + 9, pos + 9 + ln
        if end > len(blob):
            break
        try:
            if op == OP_SCHEMA:
                s = parse_schema(Cursor(blob, body, end))
                schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = parse_channel(Cursor(blob, body, end))
                channels[c.id] = c
            elif op == OP_CHUNK_INDEX:
                ci = parse_chunk_index(Cursor(blob, body, end))
                chunk_index[ci["chunk_start_offset"]] = ci
        except Malformed:
            pass
        pos = end
    return schemas, channels, chunk_index
