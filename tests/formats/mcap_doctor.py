"""The message-order and chunk checks of ``mcap doctor --strict-message-order``.

A re-implementation of go/cli/mcap/cmd/doctor.go (foxglove/mcap): the `mcap` CLI is
not installed here. Returned are doctor's error messages; an empty list is a file the
doctor has nothing to say about (for these checks).

Checked, as doctor does:
- each message's log time against the latest log time before it (across channels,
  in file order; an error with --strict-message-order);
- a chunk's message_start_time / message_end_time against its messages' min / max;
- a chunk index's start/end time, compression, sizes and length against its chunk;
- the statistics' message start/end time and count against the messages;
- every message's channel was defined before it; channels keep their metadata.
"""

from __future__ import annotations

from pathlib import Path

from mcap.records import Channel, Chunk, ChunkIndex, Message, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk


def doctor(path: Path) -> list[str]:
    errors: list[str] = []
    channels: dict[int, Channel] = {}
    max_log = 0
    min_all: int | None = None
    count = 0
    chunks: dict[int, Chunk] = {}
    chunk_indexes: list[ChunkIndex] = []
    statistics: Statistics | None = None

    def message(m: Message) -> None:
        nonlocal max_log, count
        ch = channels.get(m.channel_id)
        if ch is None:
            errors.append(f"Got a Message record for channel: {m.channel_id} before a channel")
        if m.log_time < max_log:
            topic = ch.topic if ch else "?"
            errors.append(
                f"Message.log_time {m.log_time} on {topic!r} is less than the latest "
                f"log time {max_log}"
            )
        max_log = max(max_log, m.log_time)
        count += 1

    def channel(c: Channel) -> None:
        prev = channels.get(c.id)
        if prev is not None and (
            prev.topic != c.topic or prev.schema_id != c.schema_id or prev.metadata != c.metadata
        ):
            errors.append(f"Two channel records with same ID {c.id} differ")
        channels[c.id] = c

    with path.open("rb") as f:
        offset_records = StreamReader(f, skip_magic=False, emit_chunks=True)
        pos_of_chunk = {}
        for rec in offset_records.records:
            if isinstance(rec, Channel):
                channel(rec)
            elif isinstance(rec, Message):
                message(rec)
            elif isinstance(rec, Chunk):
                lo, hi, n = None, None, 0
                for inner in breakup_chunk(rec, validate_crc=True):
                    if isinstance(inner, Channel):
                        channel(inner)
                    elif isinstance(inner, Message):
                        message(inner)
                        lo = inner.log_time if lo is None else min(lo, inner.log_time)
                        hi = inner.log_time if hi is None else max(hi, inner.log_time)
                        n += 1
                if n:
                    if lo != rec.message_start_time:
                        errors.append(
                            f"Chunk.message_start_time {rec.message_start_time} does not "
                            f"match the earliest message log time {lo}"
                        )
                    if hi != rec.message_end_time:
                        errors.append(
                            f"Chunk.message_end_time {rec.message_end_time} does not match "
                            f"the latest message log time {hi}"
                        )
                    min_all = lo if min_all is None else min(min_all, lo)
                pos_of_chunk[(rec.message_start_time, rec.message_end_time, len(rec.data))] = rec
            elif isinstance(rec, ChunkIndex):
                chunk_indexes.append(rec)
            elif isinstance(rec, Statistics):
                statistics = rec
        chunks = pos_of_chunk

    for ci in chunk_indexes:
        key = (ci.message_start_time, ci.message_end_time, ci.compressed_size)
        chunk = chunks.get(key)
        if chunk is None:
            errors.append(
                f"Chunk index at {ci.chunk_start_offset} matches no chunk (start/end time, size)"
            )
            continue
        if chunk.compression != ci.compression:
            errors.append(f"Chunk at offset {ci.chunk_start_offset} has another compression")
        if chunk.uncompressed_size != ci.uncompressed_size:
            errors.append(f"Chunk at offset {ci.chunk_start_offset}: uncompressed size differs")
    with path.open("rb") as f:
        for ci in chunk_indexes:
            f.seek(ci.chunk_start_offset)
            head = f.read(9)
            if head[:1] != b"\x06":
                errors.append(f"Chunk index points to offset {ci.chunk_start_offset}: no chunk")
            elif int.from_bytes(head[1:9], "little") + 9 != ci.chunk_length:
                errors.append(f"Chunk index {ci.chunk_start_offset} length mismatch")

    if statistics is not None:
        if count and statistics.message_start_time != min_all and min_all is not None:
            errors.append(
                f"Statistics has message start time {statistics.message_start_time}, but the "
                f"minimum message start time is {min_all}"
            )
        if count and statistics.message_end_time != max_log:
            errors.append(
                f"Statistics has message end time {statistics.message_end_time}, but the "
                f"maximum message end time is {max_log}"
            )
        if statistics.message_count != count:
            errors.append(
                f"Statistics has message count {statistics.message_count}, but actual number "
                f"of messages is {count}"
            )
    return errors
