"""McapLogWriter output checked with the mcap package's readers and with rosbags.

The throughput benchmark is ``python bench/logs.py``.
"""

from __future__ import annotations

import io
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer, Header, MessageIndex
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from imupipe.formats import ros_codec as rc
from imupipe.formats.mcap_write import McapLogWriter, ros2_schema

N = 5000


@pytest.fixture(scope="module")
def streams():
    rng = np.random.default_rng(3)
    t = 1_700_000_000 * 10**9 + np.arange(N, dtype=np.int64) * 20_000_000
    q = rng.normal(size=(N, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    phys = {
        "accel": rng.normal(size=(N, 3)),
        "gyro": rng.normal(size=(N, 3)) * 50,
        "mag": rng.normal(size=(N, 3)) * 0.4,
        "temp": rng.normal(size=N) * 10 + 25,
        "dcm": rc.quat_enu_to_dcm_nwu(q),
        "angles": rng.uniform(-180, 180, (N, 3)),
    }
    units = {"accel": "g", "gyro": "deg/s", "mag": "gauss", "temp": "degC"}
    raw = {k: rng.integers(-32768, 32768, (N, 3)) for k in ("accel", "gyro", "mag", "mag_ref")}
    raw["temp"] = rng.integers(-32768, 32768, N)
    raw["t_device_ms"] = rng.integers(0, 2**32, N)
    return t, phys, units, raw


def write_all(path, streams, batch=700, **kw):
    t, phys, units, raw = streams
    with McapLogWriter(path, **kw) as w:
        for i in range(0, N, batch):
            s = slice(i, i + batch)
            part = {k: v[s] for k, v in phys.items()}
            w.write_fields("/imu/data", t[s], part, units)
            w.write_fields("/imu/mag", t[s], part, units)
            w.write_fields("/imu/temperature", t[s], part, units)
            w.write_fields("/imupipe/raw", t[s], {k: v[s] for k, v in raw.items()})
            w.write_fields("/imupipe/attitude", t[s], part, units, log_time_ns=t[s] + 5)
    return Path(path)


def typestore_from_schemas(summary):
    store = get_typestore(Stores.EMPTY)
    for schema in summary.schemas.values():
        assert schema.encoding == "ros2msg"
        store.register(get_types_from_msg(schema.data.decode(), schema.name))
    return store


def test_summary_statistics_and_indexes(tmp_path, streams):
    path = write_all(tmp_path / "log.mcap", streams, chunk_size=64 * 1024)
    assert not list(tmp_path.glob(".*.part"))
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        assert header.profile == "ros2" and header.library.startswith("imupipe")
        s = reader.get_summary()
        assert s is not None and s.statistics is not None
        topics = {c.topic: c for c in s.channels.values()}
        assert set(topics) == set(rc.TOPICS) - {"/imu/data_raw"}
        for topic, ch in topics.items():
            assert ch.message_encoding == "cdr"
            assert s.schemas[ch.schema_id].name == rc.TOPICS[topic].msgtype
            assert s.schemas[ch.schema_id].data == ros2_schema(rc.TOPICS[topic].msgtype)
            assert s.statistics.channel_message_counts[ch.id] == N
        st = s.statistics
        assert st.message_count == 5 * N
        assert st.schema_count == 5 and st.channel_count == 5
        assert st.message_start_time == streams[0][0]
        assert st.message_end_time == streams[0][-1] + 5
        assert st.chunk_count == len(s.chunk_indexes) > 10
        for ci in s.chunk_indexes:
            assert ci.compression == "zstd" and ci.message_index_offsets
        n = sum(1 for _ in reader.iter_messages())
        assert n == 5 * N


def test_records_stream_and_message_indexes(tmp_path, streams):
    """Walk every record (CRCs checked) and resolve every message index entry."""
    path = write_all(tmp_path / "log.mcap", streams, chunk_size=32 * 1024)
    data = path.read_bytes()
    records = list(StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True).records)
    assert isinstance(records[0], Header)
    assert isinstance(records[-1], Footer)
    assert any(isinstance(r, DataEnd) for r in records)
    # summary CRC over the summary section and the footer's first fields
    footer = records[-1]
    body = data[footer.summary_start : len(data) - 8 - 4]
    assert zlib.crc32(body) == footer.summary_crc
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    seen = 0
    for ci in summary.chunk_indexes:
        stream = ReadDataStream(io.BytesIO(data[ci.chunk_start_offset + 9 :]))
        chunk = Chunk.read(stream)
        raw, _ = get_chunk_data_stream(chunk, validate_crc=True)
        buf = raw.read(chunk.uncompressed_size)
        for cid, off in ci.message_index_offsets.items():
            assert data[off] == 0x07
            (length,) = struct.unpack_from("<Q", data, off + 1)
            idx = MessageIndex.read(ReadDataStream(io.BytesIO(data[off + 9 : off + 9 + length])))
            assert idx.channel_id == cid
            times = [t for t, _ in idx.records]
            assert times == sorted(times)
            for log_time, rec_off in idx.records:
                assert buf[rec_off] == 0x05
                ch, _seq, lt = struct.unpack_from("<HIQ", buf, rec_off + 9)
                assert (ch, lt) == (cid, log_time)
                seen += 1
    assert seen == 5 * N


def test_decode_with_embedded_schemas(tmp_path, streams):
    t, phys, _units, raw = streams
    path = write_all(tmp_path / "log.mcap", streams)
    with open(path, "rb") as f:
        reader = make_reader(f)
        store = typestore_from_schemas(reader.get_summary())
        got: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append(
                (message, store.deserialize_cdr(message.data, schema.name))
            )
    for topic, items in got.items():
        assert len(items) == N
        for k, (message, obj) in enumerate(items[:: N // 50]):
            i = k * (N // 50)
            stamp = obj.header.stamp.sec * 10**9 + obj.header.stamp.nanosec
            assert stamp == t[i] == message.publish_time
            assert message.log_time == t[i] + (5 if topic == "/imupipe/attitude" else 0)
            assert message.sequence == i
            if topic == "/imu/data":
                acc = [
                    obj.linear_acceleration.x,
                    obj.linear_acceleration.y,
                    obj.linear_acceleration.z,
                ]
                np.testing.assert_allclose(acc, phys["accel"][i] * 9.80665, rtol=1e-15)
                q = [obj.orientation.x, obj.orientation.y, obj.orientation.z, obj.orientation.w]
                np.testing.assert_allclose(rc.quat_enu_to_dcm_nwu(q)[0], phys["dcm"][i], atol=1e-14)
            elif topic == "/imu/mag":
                np.testing.assert_allclose(
                    obj.magnetic_field.x, phys["mag"][i, 0] * 1e-4, rtol=1e-15
                )
            elif topic == "/imu/temperature":
                assert obj.temperature == phys["temp"][i]
            elif topic == "/imupipe/raw":
                np.testing.assert_array_equal(obj.accel, raw["accel"][i])
                assert obj.device_time_ms == raw["t_device_ms"][i]
            else:
                np.testing.assert_array_equal(obj.dcm, phys["dcm"][i].reshape(9))
                assert np.isnan(obj.angles2).all()
    # and the vectorised decoder gives the same, in bulk
    items = got["/imupipe/raw"]
    dec = rc.decode("/imupipe/raw", [m.data for m, _ in items])
    np.testing.assert_array_equal(dec.fields["mag_ref"], raw["mag_ref"])
    np.testing.assert_array_equal(dec.t_ns, t)


def test_anyreader_opens_mcap_file(tmp_path, streams):
    raw = streams[3]
    path = write_all(tmp_path / "log.mcap", streams)
    with AnyReader([path]) as reader:
        assert reader.message_count == 5 * N
        assert {c.topic: c.msgtype for c in reader.connections} == {
            k: v.msgtype for k, v in rc.TOPICS.items() if k != "/imu/data_raw"
        }
        conns = [c for c in reader.connections if c.topic == "/imupipe/raw"]
        objs = [reader.deserialize(d, c.msgtype) for c, _, d in reader.messages(connections=conns)]
    assert len(objs) == N
    np.testing.assert_array_equal(np.array([o.gyro for o in objs]), raw["gyro"])
    np.testing.assert_array_equal([o.temp for o in objs], raw["temp"])


def test_variable_size_payloads_and_foreign_topic(tmp_path):
    store = get_typestore(Stores.ROS2_HUMBLE)
    String = store.types["std_msgs/msg/String"]
    texts = ["", "a", "hello world", "x" * 1000] * 50
    payloads = [bytes(store.serialize_cdr(String(data=s), "std_msgs/msg/String")) for s in texts]
    path = tmp_path / "s.mcap"
    with McapLogWriter(path, chunk_size=4096, compression="lz4") as w:
        w.add_channel("/chatter", "std_msgs/msg/String", schema=b"string data\n")
        w.write_batch("/chatter", np.arange(len(texts)), None, payloads)
        with pytest.raises(KeyError):
            w.write_batch("/unknown", [1], None, [b""])
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        got = [m.data for _, _, m in reader.iter_messages()]
        assert reader.get_summary().chunk_indexes[0].compression == "lz4"
    assert got == payloads


def test_uncompressed_and_empty(tmp_path):
    path = tmp_path / "e.mcap"
    with McapLogWriter(path, compression="none"):
        pass
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        assert s.statistics.message_count == 0 and not s.chunk_indexes
        assert list(reader.iter_messages()) == []
    path = tmp_path / "n.mcap"
    with McapLogWriter(path, compression="none") as w:
        w.write_fields("/imu/temperature", np.array([5, 6]), {"temp": [1.0, 2.0]})
    with open(path, "rb") as f:
        assert [m.log_time for _, _, m in make_reader(f).iter_messages()] == [5, 6]


def test_atomic_rename_and_overwrite(tmp_path):
    path = tmp_path / "a.mcap"
    path.write_bytes(b"old")
    w = McapLogWriter(path, flush_interval_s=None)
    w.write_fields("/imu/temperature", np.array([1]), {"temp": [1.0]})
    assert path.read_bytes() == b"old" and w.temp_path.exists()
    w.close()
    assert not w.temp_path.exists() and path.read_bytes()[:8] == b"\x89MCAP0\r\n"
    with pytest.raises(FileExistsError):
        McapLogWriter(path, overwrite=False).open()


def test_exception_in_with_still_finishes_file(tmp_path):
    path = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError), McapLogWriter(path) as w:
        w.write_fields("/imu/temperature", np.arange(10), {"temp": np.arange(10.0)})
        raise RuntimeError("boom")
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 10
        assert len(list(reader.iter_messages())) == 10


def test_interrupt_inside_write_batch_keeps_file_consistent(tmp_path, monkeypatch):
    """Ctrl-C in the middle of a batch: the finished file has exactly what is indexed."""
    path = tmp_path / "k.mcap"
    t = np.arange(20000, dtype=np.int64)
    calls = {"n": 0}
    w = McapLogWriter(path, chunk_size=16 * 1024)
    real = w._add_fixed

    def flaky(*args):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*args)

    w.write_fields("/imu/temperature", t[:100], {"temp": np.ones(100)})
    monkeypatch.setattr(w, "_add_fixed", flaky)
    with pytest.raises(KeyboardInterrupt), w:
        w.write_fields("/imu/temperature", t[100:], {"temp": np.ones(19900)})
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        count = reader.get_summary().statistics.message_count
        times = [m.log_time for _, _, m in reader.iter_messages()]
    assert count == len(times) > 100
    assert times == list(range(count))


def test_crash_leaves_readable_part_file(tmp_path):
    """Kill after a flush: the .part file holds every closed chunk."""
    path = tmp_path / "c.mcap"
    w = McapLogWriter(path, flush_interval_s=0.0)
    for i in range(5):
        w.write_fields("/imu/temperature", np.arange(i * 10, i * 10 + 10), {"temp": np.ones(10)})
    size = w.temp_path.stat().st_size
    crashed = tmp_path / "crashed.mcap"
    shutil.copy(w.temp_path, crashed)  # what a SIGKILL would leave behind
    w.abort()
    assert w.temp_path.exists() and not path.exists()
    data = crashed.read_bytes()
    assert len(data) == size
    # a plain streaming reader gets every message before hitting the missing end
    times = []
    try:
        for rec in StreamReader(io.BytesIO(data), validate_crcs=True).records:
            if hasattr(rec, "log_time"):
                times.append(rec.log_time)
    except Exception:
        pass
    assert times == list(range(50))
    # imupipe's recovering reader (if present) also gets them all, and says truncated
    try:
        from imupipe.formats.mcap_read import scan_mcap
    except ImportError:
        return
    scan = scan_mcap(crashed)
    assert [m.log_time for m in scan] == list(range(50))
    assert scan.truncated


def test_flush_interval_closes_chunks(tmp_path):
    path = tmp_path / "f.mcap"
    w = McapLogWriter(path, flush_interval_s=0.0)
    w.write_fields("/imu/temperature", np.array([1]), {"temp": [1.0]})
    s1 = w.temp_path.stat().st_size
    w.write_fields("/imu/temperature", np.array([2]), {"temp": [1.0]})
    assert w.temp_path.stat().st_size > s1
    w.close()
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().statistics.chunk_count == 2


def test_chunk_size_respected(tmp_path):
    path = tmp_path / "s.mcap"
    t = np.arange(30000, dtype=np.int64)
    with McapLogWriter(path, chunk_size=100_000) as w:
        w.write_fields(
            "/imu/data_raw", t, {"accel": np.zeros((30000, 3)), "gyro": np.zeros((30000, 3))}
        )
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    sizes = [ci.uncompressed_size for ci in s.chunk_indexes]
    rec = 31 + 324  # message record: header + 324-byte Imu payload ("imu_link")
    assert all(100_000 <= x < 100_000 + rec for x in sizes[:-1])
    assert sum(sizes) == 30000 * rec


def test_validation_errors(tmp_path):
    with McapLogWriter(tmp_path / "v.mcap") as w:
        with pytest.raises(ValueError, match="non-negative"):
            w.write_batch("/imu/temperature", [-1], None, [b"1234"])
        with pytest.raises(ValueError, match="payloads"):
            w.write_batch("/imu/temperature", [1, 2], None, [b"1234"])
        w.add_channel("/imu/temperature")
        with pytest.raises(ValueError, match="already has type"):
            w.add_channel("/imu/temperature", "sensor_msgs/msg/Imu")


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("behind", [0, 2, 1000])
def test_background_thread_writes_the_same_bytes(
    tmp_path, streams, monkeypatch, compression, behind
):
    """Chunks compressed on the background thread, or by the caller when that thread is
    behind (``BEHIND`` 0: always), land in order: the file is the same byte for byte as
    one written on the caller's thread alone."""
    import threading

    where = []
    real = McapLogWriter._pack_chunk

    def spy(self, *a):
        where.append(threading.current_thread() is threading.main_thread())
        return real(self, *a)

    monkeypatch.setattr(McapLogWriter, "_pack_chunk", spy)
    monkeypatch.setattr(McapLogWriter, "BEHIND", behind)
    kw = {"chunk_size": 16 * 1024, "flush_interval_s": None, "compression": compression}
    a = write_all(tmp_path / "bg.mcap", streams, **kw)
    if behind == 0:
        assert all(where)
    elif behind == 1000:
        assert not any(where)
    b = write_all(tmp_path / "fg.mcap", streams, background=False, **kw)
    assert a.read_bytes() == b.read_bytes()
    with open(a, "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 10


def test_a_failed_compression_by_the_caller_leaves_the_chunk_pending(tmp_path, streams):
    """The caller compresses a chunk (the thread is behind) and fails: the error reaches
    the caller, the batch is not written and nothing of it is counted; what comes after
    is written and counted as usual."""
    t, phys, units, _ = streams
    path = tmp_path / "x.mcap"
    w = McapLogWriter(path, chunk_size=4096)
    w.BEHIND = 0  # the caller compresses every chunk
    make = w._make_compress

    def broken(data):
        raise OSError("no memory for the codec")

    w._make_compress = lambda: broken
    part = {k: v[:100] for k, v in phys.items()}
    with pytest.raises(OSError, match="no memory"):
        w.write_fields("/imu/data", t[:100], part, units)
    assert w.message_count == 0 and not w._chunk_indexes
    w._make_compress = make
    w._local = type(w._local)()  # a fresh codec for the caller's thread
    w.write_fields("/imu/data", t[100:200], {k: v[100:200] for k, v in phys.items()}, units)
    w.close()
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 100
        assert [m.log_time for _s, _c, m in reader.iter_messages()] == t[100:200].tolist()


def test_the_writer_puts_the_file_on_disk_as_it_goes(tmp_path, streams, monkeypatch):
    """The MCAP is fdatasynced while it is written (imupipe.outputs.WriteBehind) and
    fsynced before the rename; the bytes are those of a writer that does not."""
    import os

    from imupipe import outputs

    plain = write_all(tmp_path / "plain.mcap", streams, chunk_size=16 * 1024, flush_interval_s=None)
    synced, fsynced = [], []
    real_data, real_sync = os.fdatasync, os.fsync
    monkeypatch.setattr(
        os, "fdatasync", lambda fd: (synced.append(os.fstat(fd).st_size), real_data(fd))[1]
    )
    monkeypatch.setattr(
        os, "fsync", lambda fd: (fsynced.append(os.fstat(fd).st_size), real_sync(fd))[1]
    )
    monkeypatch.setattr(outputs, "SYNC_BYTES", 20_000)
    path = write_all(tmp_path / "k.mcap", streams, chunk_size=16 * 1024, flush_interval_s=None)
    assert path.read_bytes() == plain.read_bytes()
    assert len(synced) >= 2 and all(s >= 20_000 for s in synced)
    assert path.stat().st_size in fsynced  # the whole file, before the rename


def test_an_error_on_the_background_thread_reaches_the_caller(tmp_path, streams):
    t, phys, units, _ = streams
    w = McapLogWriter(tmp_path / "x.mcap", chunk_size=4096)

    def broken(data):
        raise OSError("disk full")

    w._make_compress = lambda: broken  # every compression thread's codec
    with pytest.raises(OSError, match="disk full"):
        for i in range(0, N, 100):
            w.write_fields(
                "/imu/data", t[i : i + 100], {k: v[i : i + 100] for k, v in phys.items()}, units
            )
        w.close()
    w.abort()
    assert not (tmp_path / "x.mcap").exists()  # never renamed into place
    assert w.temp_path is not None and w.temp_path.exists()  # kept, not renamed
