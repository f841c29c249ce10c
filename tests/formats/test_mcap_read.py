"""The linear MCAP reader: conformance suite, truncation recovery, layouts, memory."""

from __future__ import annotations

import io
import json
import struct
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from imupipe.formats.mcap_read import (
    MAGIC,
    McapError,
    McapMessage,
    McapScan,
    McapWarning,
    MessageBlock,
    iter_mcap,
    scan_mcap,
)

CONFORMANCE = Path(__file__).resolve().parents[1] / "data" / "mcap-conformance"
CONFORMANCE_FILES = sorted(CONFORMANCE.glob("*/*.mcap"))


def _conformance_expected(mcap_path: Path) -> tuple[list[tuple], dict, dict]:
    """(messages, channels by id, schemas by id) from the conformance JSON."""
    doc = json.loads(mcap_path.with_suffix(".json").read_text())
    messages, channels, schemas = [], {}, {}
    for rec in doc["records"]:
        f = dict(rec["fields"])
        if rec["type"] == "Message":
            messages.append(
                (
                    int(f["channel_id"]),
                    int(f["sequence"]),
                    int(f["log_time"]),
                    int(f["publish_time"]),
                    bytes(int(b) for b in f["data"]),
                )
            )
        elif rec["type"] == "Channel":
            channels[int(f["id"])] = f
        elif rec["type"] == "Schema":
            schemas[int(f["id"])] = f
    return messages, channels, schemas


def _as_tuples(msgs) -> list[tuple]:
    return [(m.channel.id, m.sequence, m.log_time, m.publish_time, bytes(m.data)) for m in msgs]


def test_conformance_suite_is_complete():
    assert len(CONFORMANCE_FILES) == 416
    assert all(p.with_suffix(".json").exists() for p in CONFORMANCE_FILES)


@pytest.mark.parametrize("path", CONFORMANCE_FILES, ids=lambda p: p.stem)
def test_conformance_messages(path: Path):
    expected, channels, schemas = _conformance_expected(path)
    scan = scan_mcap(path)
    got = list(scan)
    assert _as_tuples(got) == expected
    assert not scan.truncated
    assert scan.warnings == []
    assert scan.done and scan.ok
    assert scan.message_count == len(expected)
    for m in got:
        ch = channels[m.channel.id]
        assert m.channel.topic == ch["topic"]
        assert m.channel.message_encoding == ch["message_encoding"]
        assert m.channel.metadata == ch["metadata"]
        sid = int(ch["schema_id"])
        if sid == 0:
            assert m.schema is None
        else:
            assert m.schema is not None
            assert m.schema.id == sid
            assert m.schema.name == schemas[sid]["name"]
            assert m.schema.encoding == schemas[sid]["encoding"]
            assert m.schema.data == bytes(int(b) for b in schemas[sid]["data"])
    # topic filters (these use the chunk index when there is one)
    topics = {c["topic"] for c in channels.values()}
    assert _as_tuples(scan_mcap(path, topics=topics)) == expected
    none = scan_mcap(path, topics={"/not/there"})
    assert list(none) == [] and none.ok


@pytest.mark.parametrize("path", CONFORMANCE_FILES[::7], ids=lambda p: p.stem)
def test_conformance_from_unseekable_stream(path: Path):
    expected, _, _ = _conformance_expected(path)
    scan = scan_mcap(_Unseekable(path.read_bytes()))
    assert _as_tuples(scan) == expected
    assert scan.ok


# --------------------------------------------------------------------------- helpers


class _Unseekable(io.RawIOBase):
    """A pipe-like stream: short reads, no seeking."""

    def __init__(self, data: bytes) -> None:
        self._b = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b) -> int:
        chunk = self._b.read(min(len(b), 777))
        b[: len(chunk)] = chunk
        return len(chunk)


def _payload(i: int) -> bytes:
    # unique per message, so its position in the file can be found
    return b"<" + struct.pack("<Q", i) + b"imu" * (i % 7) + b">"


def _write_mcap(
    n: int = 2000,
    *,
    compression: CompressionType = CompressionType.ZSTD,
    chunked: bool = True,
    chunk_size: int = 4096,
    times: list[int] | None = None,
    summary: bool = True,
    two_topics: bool = True,
    payload=_payload,
) -> tuple[bytes, list[tuple]]:
    """An MCAP written by the official writer, and its messages as (topic, seq, t, data)."""
    buf = io.BytesIO()
    kw = {}
    if not summary:
        kw = dict(
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_statistics=False,
            use_summary_offsets=False,
        )
    w = Writer(buf, compression=compression, chunk_size=chunk_size, use_chunking=chunked, **kw)
    w.start("ros2", "imupipe-tests")
    sid = w.register_schema("sensor_msgs/msg/Imu", "ros2msg", b"# Imu definition")
    imu = w.register_channel("/imu/data_raw", "cdr", sid, {"k": "v"})
    other = w.register_channel("/other", "json", 0)
    msgs = []
    for i in range(n):
        t = times[i] if times is not None else 1_000_000 + i * 20_000_000
        ch, topic = (other, "/other") if two_topics and i % 4 == 3 else (imu, "/imu/data_raw")
        data = payload(i)
        w.add_message(ch, log_time=t, publish_time=t + 1, data=data, sequence=i)
        msgs.append((topic, i, t, data))
    w.finish()
    return buf.getvalue(), msgs


def _msg_tuples(msgs) -> list[tuple]:
    return [(m.channel.topic, m.sequence, m.log_time, bytes(m.data)) for m in msgs]


def _read_cut(data: bytes, cut: int) -> tuple[list[tuple], McapScan]:
    scan = scan_mcap(io.BytesIO(data[:cut]))
    return _msg_tuples(scan), scan


def _complete_in_uncompressed(data: bytes, msgs: list[tuple], cut: int) -> int:
    """How many messages are wholly inside data[:cut] (uncompressed layouts only)."""
    k = 0
    start = 0
    for _, _, _, payload in msgs:
        at = data.find(payload, start)
        assert at >= 0
        if at + len(payload) > cut:
            break
        k += 1
        start = at + len(payload)
    return k


# --------------------------------------------------------------------------- layouts


@pytest.mark.parametrize(
    "compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE]
)
@pytest.mark.parametrize("chunked", [True, False], ids=["chunked", "unchunked"])
@pytest.mark.parametrize("summary", [True, False], ids=["summary", "nosummary"])
def test_layouts_roundtrip(compression, chunked, summary):
    data, msgs = _write_mcap(500, compression=compression, chunked=chunked, summary=summary)
    scan = scan_mcap(io.BytesIO(data))
    got = list(scan)
    assert _msg_tuples(got) == msgs
    assert [m.publish_time for m in got] == [t + 1 for _, _, t, _ in msgs]
    assert scan.ok, scan.warnings
    imu = next(m for m in got if m.topic == "/imu/data_raw")
    assert imu.schema is not None and imu.schema.name == "sensor_msgs/msg/Imu"
    assert imu.channel.metadata == {"k": "v"}
    assert next(m for m in got if m.topic == "/other").schema is None
    if chunked:
        assert scan.chunk_count > 1
        name = {CompressionType.ZSTD: "zstd", CompressionType.LZ4: "lz4"}.get(compression, "")
        assert set(scan.compressions) == {name}
        assert (scan.chunk_index_count > 0) == summary
    else:
        assert scan.chunk_count == 0
    assert scan.has_summary == summary


def test_path_input_and_lz4_file(tmp_path):
    data, msgs = _write_mcap(300, compression=CompressionType.LZ4)
    p = tmp_path / "x.mcap"
    p.write_bytes(data)
    assert _msg_tuples(iter_mcap(p)) == msgs
    assert _msg_tuples(iter_mcap(str(p))) == msgs
    with p.open("rb") as f:
        assert _msg_tuples(iter_mcap(f)) == msgs
        assert not f.closed  # a caller's file stays open


def test_out_of_order_log_times_yield_in_file_order():
    rng = np.random.default_rng(1)
    times = [int(t) for t in rng.integers(0, 10**12, size=800)]
    for chunked in (True, False):
        data, msgs = _write_mcap(800, times=times, chunked=chunked)
        got = list(scan_mcap(io.BytesIO(data)))
        assert _msg_tuples(got) == msgs
        assert [m.log_time for m in got] == times


def test_topic_filter_skips_chunks_via_index(tmp_path):
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD, chunk_size=2048)
    w.start()
    a = w.register_channel("/a", "raw", 0)
    b = w.register_channel("/b", "raw", 0)
    for i in range(1000):
        w.add_message(a, log_time=i, publish_time=i, data=b"a%d" % i, sequence=i)
    for i in range(1000):
        w.add_message(b, log_time=i, publish_time=i, data=b"b%d" % i, sequence=i)
    w.finish()
    p = tmp_path / "ab.mcap"
    p.write_bytes(buf.getvalue())

    scan = scan_mcap(p, topics={"/b"})
    got = list(scan)
    assert [bytes(m.data) for m in got] == [b"b%d" % i for i in range(1000)]
    assert {m.topic for m in got} == {"/b"}
    assert scan.chunks_skipped > 0
    assert scan.ok
    # the same from a stream (no index lookup): same messages, nothing skipped
    scan = scan_mcap(_Unseekable(buf.getvalue()), topics=["/b"])
    assert [bytes(m.data) for m in scan] == [b"b%d" % i for i in range(1000)]
    assert scan.chunks_skipped == 0
    assert list(scan_mcap(p, topics=set())) == []


def test_unknown_and_padded_top_level_records_are_skipped():
    data, msgs = _write_mcap(50, chunked=False)
    (hlen,) = struct.unpack_from("<Q", data, len(MAGIC) + 1)
    at = len(MAGIC) + 9 + hlen
    unknown = bytes([0x80]) + struct.pack("<Q", 5) + b"xxxxx"
    data2 = data[:at] + unknown + data[at:]
    scan = scan_mcap(io.BytesIO(data2))
    assert _msg_tuples(scan) == msgs
    assert scan.ok


def test_padded_message_record():
    # header + a schema-less channel + one message record with trailing padding:
    # padding inside a Message is, by definition, part of its data
    def rec(op, body):
        return bytes([op]) + struct.pack("<Q", len(body)) + body

    def s(x: bytes) -> bytes:
        return struct.pack("<I", len(x)) + x

    header = rec(0x01, s(b"") + s(b"lib") + b"PAD")  # padded Header
    channel = rec(0x04, struct.pack("<HH", 1, 0) + s(b"/t") + s(b"raw") + s(b"") + b"PADPAD")
    msg = rec(0x05, struct.pack("<HIQQ", 1, 7, 5, 6) + b"hello")
    footer = rec(0x02, struct.pack("<QQI", 0, 0, 0) + b"P")
    data = MAGIC + header + channel + msg + rec(0x0F, struct.pack("<I", 0)) + footer + MAGIC
    scan = scan_mcap(io.BytesIO(data))
    got = list(scan)
    assert [(m.topic, m.sequence, m.log_time, m.publish_time, m.data) for m in got] == [
        ("/t", 7, 5, 6, b"hello")
    ]
    assert scan.ok
    assert scan.header == {"profile": "", "library": "lib"}


def test_bad_magic_raises():
    with pytest.raises(McapError):
        scan_mcap(io.BytesIO(b"not an mcap file at all"))
    with pytest.raises(McapError):
        scan_mcap(io.BytesIO(b"#ROSBAG V2.0\n"))


def test_crc_mismatch_skips_only_that_chunk():
    data, msgs = _write_mcap(400, compression=CompressionType.NONE, chunk_size=1024)
    victim = msgs[200][3]
    at = data.find(victim)
    corrupt = bytearray(data)
    corrupt[at + 1] ^= 0xFF
    scan = scan_mcap(io.BytesIO(bytes(corrupt)))
    got = _msg_tuples(scan)
    assert msgs[200] not in got
    assert all(m in msgs for m in got)  # nothing corrupt was yielded
    assert len(got) > 300
    assert any("CRC" in w for w in scan.warnings)
    assert not scan.truncated


def test_message_on_undefined_channel_is_recovered_with_a_warning():
    def rec(op, body):
        return bytes([op]) + struct.pack("<Q", len(body)) + body

    data = (
        MAGIC
        + rec(0x01, struct.pack("<I", 0) + struct.pack("<I", 0))
        + rec(0x05, struct.pack("<HIQQ", 9, 1, 2, 3) + b"x")
        + rec(0x0F, struct.pack("<I", 0))
        + rec(0x02, struct.pack("<QQI", 0, 0, 0))
        + MAGIC
    )
    scan = scan_mcap(io.BytesIO(data))
    got = list(scan)
    assert [(m.channel.id, m.data) for m in got] == [(9, b"x")]
    assert any("channel 9" in w for w in scan.warnings)


# --------------------------------------------------------------------------- truncation


def test_truncated_zstd_file_recovers_a_clean_prefix():
    data, msgs = _write_mcap(2000, compression=CompressionType.ZSTD, chunk_size=16 * 1024)
    full = list(scan_mcap(io.BytesIO(data)))
    assert len(full) == 2000
    chunk_indexes = make_reader(io.BytesIO(data)).get_summary().chunk_indexes
    assert len(chunk_indexes) > 5
    for frac in (0.1, 0.3, 0.6, 0.9):
        cut = int(len(data) * frac)
        got, scan = _read_cut(data, cut)
        assert got == msgs[: len(got)]
        assert scan.truncated
        assert scan.truncated_at is not None and scan.truncated_at <= cut
        assert scan.done
        assert any("truncated" in w and f"recovered {len(got)} message" in w for w in scan.warnings)
        # at least every message of the chunks that are complete
        complete = [
            ci.message_end_time
            for ci in chunk_indexes
            if ci.chunk_start_offset + ci.chunk_length <= cut
        ]
        if complete:
            assert len(got) >= sum(1 for m in msgs if m[2] <= max(complete))


def test_truncated_uncompressed_recovers_every_complete_message():
    for chunked in (True, False):
        data, msgs = _write_mcap(
            2000, compression=CompressionType.NONE, chunked=chunked, chunk_size=64 * 1024
        )
        for frac in (0.1, 0.3, 0.6, 0.9, 0.97):
            cut = int(len(data) * frac)
            got, scan = _read_cut(data, cut)
            assert got == msgs[: _complete_in_uncompressed(data, msgs, cut)]
            assert scan.truncated


def test_partial_zstd_chunk_is_partly_recovered():
    # one big chunk, cut in the middle: zstd blocks before the cut still decode
    big = lambda i: _payload(i) + bytes(np.random.default_rng(i).integers(0, 256, 3000, np.uint8))  # noqa: E731
    data, msgs = _write_mcap(400, compression=CompressionType.ZSTD, chunk_size=8 << 20, payload=big)
    got, scan = _read_cut(data, len(data) // 2)
    assert scan.truncated
    assert got == msgs[: len(got)]
    assert len(got) > 100


@pytest.mark.parametrize(
    "compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE]
)
@pytest.mark.parametrize("chunked", [True, False], ids=["chunked", "unchunked"])
def test_truncated_at_every_byte_of_a_tiny_file(compression, chunked):
    data, msgs = _write_mcap(6, compression=compression, chunked=chunked, chunk_size=60)
    exact = compression == CompressionType.NONE or not chunked
    previous = 0
    for cut in range(len(data) + 1):
        got, scan = _read_cut(data, cut)
        assert got == msgs[: len(got)], cut
        assert len(got) >= previous, cut  # more bytes never means fewer messages
        previous = len(got)
        assert scan.truncated == (cut < len(data)), cut
        assert scan.done
        if exact:
            assert len(got) == _complete_in_uncompressed(data, msgs, cut), cut
    assert previous == 6


def test_truncated_file_from_path_and_iter_mcap_warns(tmp_path):
    data, msgs = _write_mcap(500)
    p = tmp_path / "crashed.mcap"
    p.write_bytes(data[: len(data) // 2])
    with pytest.warns(McapWarning, match="truncated"):
        got = _msg_tuples(iter_mcap(p))
    assert 0 < len(got) < 500 and got == msgs[: len(got)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got2 = _msg_tuples(iter_mcap(p, warn=False))
    assert got2 == got


def test_missing_closing_magic_or_footer_is_truncation_only():
    data, msgs = _write_mcap(100)
    for cut in (len(data) - 1, len(data) - 8, len(data) - 9, len(data) - 37):
        got, scan = _read_cut(data, cut)
        assert got == msgs
        assert scan.truncated


def test_early_close_releases_the_file(tmp_path):
    data, _ = _write_mcap(500)
    p = tmp_path / "x.mcap"
    p.write_bytes(data)
    scan = scan_mcap(p)
    first = next(scan)
    assert first.sequence == 0
    scan.close()
    assert scan._f is None
    assert not scan.done and not scan.truncated
    with scan_mcap(p) as scan:
        next(scan)
    assert scan._f is None


# --------------------------------------------------------------------------- memory


def test_reading_a_large_file_is_bounded_in_memory(tmp_path):
    p = tmp_path / "big.mcap"
    rng = np.random.default_rng(0)
    n, size = 1000, 50_000  # ~50 MB of incompressible payload
    with p.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=1 << 20)
        w.start()
        ch = w.register_channel("/blob", "raw", 0)
        for i in range(n):
            w.add_message(ch, log_time=i, publish_time=i, data=rng.bytes(size), sequence=i)
        w.finish()
    file_size = p.stat().st_size
    assert file_size > 45_000_000

    tracemalloc.start()
    try:
        count = 0
        total = 0
        for m in iter_mcap(p):
            count += 1
            total += len(m.data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == n and total == n * size
    assert peak < 12_000_000, f"peak {peak / 1e6:.1f} MB for a {file_size / 1e6:.0f} MB file"


def test_large_attachment_is_skipped_not_loaded(tmp_path):
    p = tmp_path / "att.mcap"
    blob = np.random.default_rng(5).bytes(20_000_000)
    with p.open("wb") as f:
        w = Writer(f, use_chunking=False)  # (the writer would put the chunk after it)
        w.start()
        ch = w.register_channel("/t", "raw", 0)
        w.add_message(ch, log_time=1, publish_time=1, data=b"before", sequence=0)
        w.add_attachment(create_time=0, log_time=2, name="video", media_type="x", data=blob)
        w.add_message(ch, log_time=3, publish_time=3, data=b"after", sequence=1)
        w.finish()
    data = p.read_bytes()
    for source in (lambda: p, lambda: _Unseekable(data)):
        tracemalloc.start()
        try:
            scan = scan_mcap(source())
            got = [bytes(m.data) for m in scan]
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert got == [b"before", b"after"]
        assert scan.attachment_count == 1 and scan.ok
        assert peak < 8_000_000
    # cut inside the attachment: the message before it survives
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    scan = scan_mcap(cut)
    assert [bytes(m.data) for m in scan] == [b"before"]
    assert scan.truncated


# --------------------------------------------------------------------------- blocks


def _flat(scan) -> list[tuple]:
    """(channel id, topic, log time, payload) of every message, blocks expanded."""
    out = []
    for m in scan:
        if isinstance(m, MessageBlock):
            payloads = [bytes(p) for p in m.payloads]
            out += [
                (m.channel.id, m.topic, int(t), p)
                for t, p in zip(m.log_times.tolist(), payloads, strict=True)
            ]
        else:
            out.append((m.channel.id, m.topic, m.log_time, m.data))
    return out


def _both_ways(data: bytes, **kw) -> None:
    one = scan_mcap(io.BytesIO(data), **kw)
    msgs = _flat(one)
    blk = McapScan(io.BytesIO(data), warn=False, **kw)
    blocks = _flat(blk.iter_blocks())
    assert blocks == msgs
    assert (blk.message_count, blk.truncated, blk.truncated_at) == (
        one.message_count, one.truncated, one.truncated_at,
    )  # fmt: skip
    assert blk.warnings == one.warnings



@pytest.mark.parametrize("path", CONFORMANCE_FILES, ids=lambda p: p.stem)
def test_blocks_see_the_same_messages_and_problems(path: Path):
    _both_ways(path.read_bytes())


def test_blocks_on_damaged_and_cut_files():
    data, msgs = _write_mcap(2000, compression=CompressionType.ZSTD, chunk_size=16 * 1024)
    for frac in (0.1, 0.5, 0.93):
        _both_ways(data[: int(len(data) * frac)])
    data, msgs = _write_mcap(400, compression=CompressionType.NONE, chunk_size=1024)
    corrupt = bytearray(data)
    corrupt[data.find(msgs[200][3]) + 1] ^= 0xFF  # a CRC failure
    _both_ways(bytes(corrupt))
    for cut in range(0, len(data), 97):  # cut anywhere, inside chunks too
        _both_ways(data[:cut])
    _both_ways(data, topics=["/nothing"])


def test_iterating_gives_messages_and_iter_blocks_gives_blocks():
    """``for m in scan`` is typed as messages and yields only messages; blocks come from
    iter_blocks(), and one scan cannot be read both ways."""
    data, _ = _write_mcap(300, compression=CompressionType.ZSTD, chunk_size=4096)
    kinds = {type(m) for m in McapScan(io.BytesIO(data))}
    assert kinds == {McapMessage}
    blk = McapScan(io.BytesIO(data))
    first = next(iter(blk.iter_blocks()))
    assert isinstance(first, MessageBlock)
    with pytest.raises(RuntimeError, match="either by message or by block"):
        next(blk)
    blk.close()
