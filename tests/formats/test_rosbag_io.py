"""ROS 1 / ROS 2 bag round trips, checked against rosbags' own readers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Reader as RosbagsReader1
from rosbags.rosbag1 import Writer as RosbagsWriter1

from imupipe.formats import msgs
from imupipe.formats import ros_codec as rc
from imupipe.formats.rosbag_io import (
    BagWriter,
    Ros1BagReader,
    bag_kind,
    bag_topics,
    iter_batches,
    iter_messages,
)

N = 3000
KINDS = [
    pytest.param("log.bag", {}, id="ros1"),
    pytest.param("log.bag", {"compression": "lz4"}, id="ros1-lz4"),
    pytest.param("log.bag", {"compression": "bz2"}, id="ros1-bz2"),
    pytest.param("log_bag", {}, id="ros2-sqlite3"),
    pytest.param("log_bag", {"compression": "zstd"}, id="ros2-sqlite3-zstd"),
    pytest.param("log_bag", {"storage": "mcap"}, id="ros2-mcap"),
    pytest.param("log_bag", {"storage": "mcap", "compression": None}, id="ros2-mcap-plain"),
]


@pytest.fixture(scope="module")
def streams():
    rng = np.random.default_rng(11)
    t = 1_600_000_000 * 10**9 + np.cumsum(rng.integers(1, 30_000_000, N))
    q = rng.normal(size=(N, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    phys = {
        "accel": rng.normal(size=(N, 3)),
        "gyro": rng.normal(size=(N, 3)) * 90,
        "mag": rng.normal(size=(N, 3)) * 50,
        "temp": rng.normal(size=N) * 10,
        "dcm": rc.quat_enu_to_dcm_nwu(q),
        "angles": rng.uniform(-180, 180, (N, 3)),
        "angles2": rng.uniform(-180, 180, (N, 3)),
    }
    units = {"accel": "g", "gyro": "deg/s", "mag": "uT", "temp": "degC"}
    raw = {k: rng.integers(-32768, 32768, (N, 3)) for k in ("accel", "gyro", "mag", "mag_ref")}
    raw["temp"] = rng.integers(-32768, 32768, N)
    raw["t_device_ms"] = rng.integers(0, 2**32, N)
    return t, phys, units, raw


def write_bag(path, streams, batch=500, **kw):
    t, phys, units, raw = streams
    with BagWriter(path, **kw) as w:
        for i in range(0, N, batch):
            s = slice(i, i + batch)
            part = {k: v[s] for k, v in phys.items()}
            w.write_fields("/imu/data", t[s], part, units)
            w.write_fields("/imu/mag", t[s], part, units)
            w.write_fields("/imu/temperature", t[s], part, units)
            w.write_fields("/imupipe/raw", t[s], {k: v[s] for k, v in raw.items()})
            w.write_fields("/imupipe/attitude", t[s], part, log_time_ns=t[s] + 1)
    return Path(path)


def collect(path, **kw):
    out: dict[str, list] = {}
    for b in iter_batches(path, **kw):
        out.setdefault(b.topic, []).append(b)
    return out


def cat(batches, name):
    return np.concatenate([b.decoded.fields[name] for b in batches])


@pytest.mark.parametrize(("name", "kw"), KINDS)
def test_round_trip(tmp_path, streams, name, kw):
    t, phys, _units, raw = streams
    path = write_bag(tmp_path / name, streams, **kw)
    assert not list(path.parent.glob(".*.part"))
    kind = "ros1" if name.endswith(".bag") else "ros2"
    assert bag_kind(path) == kind
    topics = bag_topics(path)
    assert set(topics) == set(rc.TOPICS) - {"/imu/data_raw"}
    assert all(x.count == N and x.decodable for x in topics.values())

    got = collect(path, batch_size=700)
    for topic, batches in got.items():
        assert all(b.ros_version == (1 if kind == "ros1" else 2) for b in batches)
        assert max(len(b) for b in batches) <= 700
        times = np.concatenate([b.log_time_ns for b in batches])
        stamps = np.concatenate([b.decoded.t_ns for b in batches])
        np.testing.assert_array_equal(stamps, t)
        np.testing.assert_array_equal(times, t + (1 if topic == "/imupipe/attitude" else 0))
    # raw data: bit-exact
    raw_b = got["/imupipe/raw"]
    for f in ("accel", "gyro", "mag", "mag_ref", "temp", "t_device_ms"):
        np.testing.assert_array_equal(cat(raw_b, f), raw[f])
    # physical data: exact up to the unit conversion
    imu = got["/imu/data"]
    np.testing.assert_allclose(cat(imu, "accel") / 9.80665, phys["accel"], rtol=1e-12)
    np.testing.assert_allclose(np.rad2deg(cat(imu, "gyro")), phys["gyro"], rtol=1e-12)
    np.testing.assert_allclose(cat(imu, "dcm"), phys["dcm"], atol=1e-13)
    mag = got["/imu/mag"]
    np.testing.assert_allclose(cat(mag, "mag") * 1e6, phys["mag"], rtol=1e-12)
    np.testing.assert_array_equal(cat(got["/imu/temperature"], "temp"), phys["temp"])
    att = got["/imupipe/attitude"]
    np.testing.assert_array_equal(cat(att, "dcm"), phys["dcm"])
    np.testing.assert_array_equal(cat(att, "angles"), phys["angles"])
    np.testing.assert_array_equal(cat(att, "angles2"), phys["angles2"])


@pytest.mark.parametrize(("name", "kw"), KINDS)
def test_rosbags_anyreader_decodes_our_bags(tmp_path, streams, name, kw):
    t, phys, _units, raw = streams
    path = write_bag(tmp_path / name, streams, **kw)
    ros1 = name.endswith(".bag")
    with AnyReader([path]) as reader:
        conns = {c.topic: c for c in reader.connections}
        for topic, c in conns.items():
            assert c.msgtype == rc.TOPICS[topic].msgtype
            assert c.msgcount == N
            if ros1:
                assert c.digest == msgs.definition(c.msgtype, 1)[1]
        raws = [
            reader.deserialize(d, c.msgtype)
            for c, _, d in reader.messages(connections=[conns["/imupipe/raw"]])
        ]
        imus = [
            reader.deserialize(d, c.msgtype)
            for c, _, d in reader.messages(connections=[conns["/imu/data"]])
        ]
    np.testing.assert_array_equal(np.array([m.mag_ref for m in raws]), raw["mag_ref"])
    np.testing.assert_array_equal([m.device_time_ms for m in raws], raw["t_device_ms"])
    np.testing.assert_array_equal(
        [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in raws], t
    )
    if ros1:
        assert [m.header.seq for m in raws] == list(range(N))
    lin = np.array(
        [[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in imus]
    )
    np.testing.assert_allclose(lin, phys["accel"] * 9.80665, rtol=1e-15)
    assert all(m.orientation_covariance[0] == 0 for m in imus)


def test_ros1_reader_matches_rosbags(tmp_path, streams):
    """Same (topic, time, bytes) sequence as rosbags' reader, incl. timestamp ties."""
    path = write_bag(tmp_path / "a.bag", streams, compression="lz4")
    ours = [(m.topic, m.log_time_ns, m.data) for m in iter_messages(path)]
    with RosbagsReader1(path) as r:
        theirs = [(c.topic, ts, bytes(d)) for c, ts, d in r.messages()]
    assert len(ours) == 5 * N
    assert sorted(ours) == sorted(theirs)
    assert [x[1] for x in ours] == sorted(x[1] for x in ours)
    # per topic, the order is the same as rosbags'
    for topic in rc.TOPICS:
        assert [x for x in ours if x[0] == topic] == [x for x in theirs if x[0] == topic]


def test_ros1_interleaved_and_filters(tmp_path):
    """A bag written by rosbags directly, with interleaved topics; time/topic filters."""
    path = tmp_path / "i.bag"
    store = msgs.typestore(1)
    with RosbagsWriter1(path) as w:
        w.chunk_threshold = 2000  # many small chunks
        conns = {
            tp: w.add_connection(tp, rc.TOPICS[tp].msgtype, typestore=store)
            for tp in ("/imu/temperature", "/imupipe/raw")
        }
        for i in range(400):
            tp = "/imu/temperature" if i % 3 else "/imupipe/raw"
            fields = {"temp": [float(i)]} if tp == "/imu/temperature" else {"temp": [i]}
            data = rc.as_payload_list(rc.encode(tp, [i * 1000], fields, ros_version=1, seq0=i))
            w.write(conns[tp], i * 1000, data[0])
    msgs_all = list(iter_messages(path))
    assert [m.log_time_ns for m in msgs_all] == [i * 1000 for i in range(400)]
    window = list(iter_messages(path, topics=["/imupipe/raw"], start_ns=30_000, stop_ns=90_000))
    assert [m.log_time_ns for m in window] == [i * 1000 for i in range(30, 90) if i % 3 == 0]
    b = list(iter_batches(path, topics=["/imu/temperature"], batch_size=50))
    temps = np.concatenate([x.decoded.fields["temp"] for x in b])
    assert temps.tolist() == [float(i) for i in range(400) if i % 3]


def test_ros1_unindexed_and_truncated(tmp_path, streams):
    """A crashed recording: no index (abort), and cut in the middle of a chunk."""
    t = np.arange(5000, dtype=np.int64) * 1_000_000 + 10**9
    path = tmp_path / "crash.bag"
    w = BagWriter(path, chunk_size=50_000)
    w.write_fields("/imu/temperature", t, {"temp": np.arange(5000.0)})
    w.abort()  # rosbags writes the chunks but no index
    part = w.temp_path
    assert not path.exists() and part.exists()
    with Ros1BagReader(part) as r:
        assert not r.indexed
        (conn,) = r.connections
        times = [ts for _, ts, _ in r.messages()]
    # the chunks that made it to disk are complete; the open one is lost
    assert conn.msgcount == len(times) > 4000
    assert times == t[: len(times)].tolist()
    data = part.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) - 20_000])  # inside the last 50 kB chunk
    with Ros1BagReader(cut) as r:
        cut_times = [ts for _, ts, _ in r.messages()]
    # uncompressed: the cut chunk still gives its complete messages
    assert cut_times == times[: len(cut_times)]
    assert len(times) - 600 < len(cut_times) < len(times)


def test_decodable_checks_the_type_hash(tmp_path):
    """A bag whose imupipe_msgs/RawImu has another definition is not decoded."""
    path = tmp_path / "other.bag"
    other = "std_msgs/Header header\nint32 something_else\n"
    with RosbagsWriter1(path) as w:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        store = get_typestore(Stores.ROS1_NOETIC)
        store.register(get_types_from_msg(other, "imupipe_msgs/msg/RawImu"))
        conn = w.add_connection("/imupipe/raw", "imupipe_msgs/msg/RawImu", typestore=store)
        T = store.types
        msg = T["imupipe_msgs/msg/RawImu"](
            header=T["std_msgs/msg/Header"](
                seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=""
            ),
            something_else=5,
        )
        w.write(conn, 10**9, store.serialize_ros1(msg, "imupipe_msgs/msg/RawImu"))
    assert not bag_topics(path)["/imupipe/raw"].decodable
    (b,) = list(iter_batches(path))
    assert b.decoded is None and len(b.payloads) == 1


def test_writer_atomic_and_overwrite(tmp_path):
    for name, kw in (("o.bag", {}), ("o_bag", {"storage": "mcap"})):
        path = tmp_path / name
        w = BagWriter(path, **kw)
        w.write_fields("/imu/temperature", [1, 2], {"temp": [1.0, 2.0]})
        assert not path.exists()
        w.close()
        assert path.exists() and not list(tmp_path.glob(".*.part"))
        with pytest.raises(FileExistsError):
            BagWriter(path, **kw).open()
        with BagWriter(path, overwrite=True, **kw) as w2:
            w2.write_fields("/imu/temperature", [5], {"temp": [3.0]})
        assert [m.log_time_ns for m in iter_messages(path)] == [5]
    # a folder that is not a bag is never replaced
    folder = tmp_path / "precious"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    w = BagWriter(folder, overwrite=True)
    w.write_fields("/imu/temperature", [1], {"temp": [1.0]})
    with pytest.raises(FileExistsError):
        w.close()
    assert (folder / "notes.txt").read_text() == "keep me"


def test_exception_in_with_finishes_bag(tmp_path):
    path = tmp_path / "e.bag"
    with pytest.raises(RuntimeError), BagWriter(path) as w:
        w.write_fields("/imu/temperature", [1, 2, 3], {"temp": [1.0, 2.0, 3.0]})
        raise RuntimeError("boom")
    assert [m.log_time_ns for m in iter_messages(path)] == [1, 2, 3]


def test_bag_kind_errors(tmp_path):
    with pytest.raises(ValueError, match=r"metadata\.yaml"):
        bag_kind(tmp_path)
    p = tmp_path / "x.dat"
    p.write_bytes(b"#ROSBAG V2.0\n")
    assert bag_kind(p) == "ros1"
    p.write_bytes(b"hello")
    with pytest.raises(ValueError):
        bag_kind(p)
