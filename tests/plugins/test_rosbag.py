"""The rosbag source and sink: ROS 1 bags, ROS 2 bags (sqlite3 and mcap storage)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from imupipe.errors import GraphError
from imupipe.formats import ros_codec as rc
from imupipe.formats.msgs import typestore
from imupipe.testing import run_yaml
from tests.plugins.test_mcap import (
    RAW_CSV,
    T0,
    assert_close_csv,
    convert,
    physical_batch,
    physical_csv,
)

BAGS = {
    "bag": ("out.bag", ""),
    "ros2-sqlite3": ("out_ros2", ", format: ros2, storage: sqlite3"),
    "ros2-mcap": ("out_ros2", ", format: ros2, storage: mcap"),
}


@pytest.mark.parametrize("kind", list(BAGS))
def test_raw_round_trip_is_byte_identical(tmp_path, kind):
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    out, extra = BAGS[kind]
    convert(tmp_path, "raw.csv", out, sink="rosbag", extra=extra, batch_size=1000)
    convert(tmp_path, out, "back.csv", source="rosbag", batch_size=777)
    assert (tmp_path / "back.csv").read_bytes() == RAW_CSV.read_bytes()
    if kind == "ros2-mcap":
        assert [p.suffix for p in (tmp_path / out).iterdir()] != []
        assert any(p.suffix == ".mcap" for p in (tmp_path / out).iterdir())
    if kind == "ros2-sqlite3":
        assert any(p.suffix == ".db3" for p in (tmp_path / out).iterdir())


@pytest.mark.parametrize("kind", list(BAGS))
def test_physical_round_trip_within_1e12(tmp_path, kind):
    src = physical_csv(tmp_path / "p.csv", 1500)
    out, extra = BAGS[kind]
    convert(tmp_path, "p.csv", out, sink="rosbag", extra=extra, batch_size=400)
    convert(tmp_path, out, "back.csv", source="rosbag")
    assert_close_csv(src, tmp_path / "back.csv")


@pytest.mark.parametrize("kind", list(BAGS))
def test_written_bags_decode_in_rosbags(tmp_path, kind):
    physical_csv(tmp_path / "p.csv", 300)
    out, extra = BAGS[kind]
    convert(tmp_path, "p.csv", out, sink="rosbag", extra=extra)
    _, ref = physical_batch(300)
    store = get_typestore(Stores.ROS1_NOETIC if kind == "bag" else Stores.ROS2_HUMBLE)
    with AnyReader([tmp_path / out], default_typestore=store) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        assert counts == {
            "/imu/data": 300,
            "/imu/mag": 300,
            "/imu/temperature": 300,
            "/imupipe/attitude": 300,
        }
        seen = dict.fromkeys(counts, 0)
        for conn, t, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            i = seen[conn.topic]
            seen[conn.topic] += 1
            assert t == int(ref.t_ns[i])
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t
            if conn.topic == "/imu/data":
                la = msg.linear_acceleration
                np.testing.assert_allclose([la.x, la.y, la.z], ref["accel"][i] * 9.80665)
            elif conn.topic == "/imu/mag":
                mf = msg.magnetic_field
                np.testing.assert_allclose([mf.x, mf.y, mf.z], ref["mag"][i] * 1e-6)
            elif conn.topic == "/imupipe/attitude" and i >= 20:
                assert msg.dcm.tolist() == ref["dcm"][i].reshape(9).tolist()
                assert msg.angles2.tolist() == ref["angles2"][i].tolist()
    # rosbags' own deserializer on the raw bytes of imupipe_msgs
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    out2 = "raw.bag" if kind == "bag" else "raw_ros2"
    convert(tmp_path, "raw.csv", out2, sink="rosbag", extra=extra)
    raw_ref = np.loadtxt(RAW_CSV, delimiter=",", skiprows=1, dtype=np.int64)
    ts = typestore(1 if kind == "bag" else 2)
    with AnyReader([tmp_path / out2], default_typestore=store) as r:
        for i, (conn, _t, raw) in enumerate(r.messages()):
            if kind == "bag":
                msg = ts.deserialize_ros1(raw, conn.msgtype)
            else:
                msg = ts.deserialize_cdr(raw, conn.msgtype)
            got = [*msg.accel, *msg.gyro, *msg.mag, *msg.mag_ref, msg.temp]
            assert got == raw_ref[i, 1:].tolist()
        assert i == 2999


def _foreign_bag(path, kind: str):
    """A bag as ROS tools write it: /imu/data_raw 100 Hz, /imu/mag 20 Hz, other topics."""
    store = get_typestore(Stores.ROS1_NOETIC if kind == "bag" else Stores.ROS2_HUMBLE)
    T = store.types
    Imu, Mag, Hdr, Time, Vec = (
        T["sensor_msgs/msg/Imu"],
        T["sensor_msgs/msg/MagneticField"],
        T["std_msgs/msg/Header"],
        T["builtin_interfaces/msg/Time"],
        T["geometry_msgs/msg/Vector3"],
    )
    Quat, String = T["geometry_msgs/msg/Quaternion"], T["std_msgs/msg/String"]
    rng = np.random.default_rng(7)
    imu_t = T0 + np.arange(200, dtype=np.int64) * 10_000_000
    mag_t = T0 + np.arange(40, dtype=np.int64) * 50_000_000
    acc = rng.normal(size=(200, 3))
    mag = rng.normal(size=(40, 3)) * 3e-5
    cov = np.zeros(9)
    ocov = cov.copy()
    ocov[0] = -1

    def hdr(t, seq):
        stamp = Time(int(t // 10**9), int(t % 10**9))
        return Hdr(seq, stamp, "imu") if kind == "bag" else Hdr(stamp, "imu")

    msgs = []
    for i, t in enumerate(imu_t.tolist()):
        m = Imu(hdr(t, i), Quat(0, 0, 0, 1), ocov, Vec(0, 0, 0), ocov, Vec(*acc[i]), cov)
        msgs.append((t + 500_000, "/imu/data_raw", m, Imu.__msgtype__))
    for i, t in enumerate(mag_t.tolist()):
        msgs.append((t + 100_000, "/imu/mag", Mag(hdr(t, i), Vec(*mag[i]), cov), Mag.__msgtype__))
    msgs.append((T0 + 5, "/rosout_text", String("hello"), String.__msgtype__))
    msgs.sort(key=lambda m: m[0])
    if kind == "bag":
        w = Writer1(path)
        ser = store.serialize_ros1
    else:
        w = Writer2(path, version=8)
        ser = store.serialize_cdr
    w.open()
    conns = {}
    for _lt, topic, _m, mt in msgs:
        if topic not in conns:
            conns[topic] = w.add_connection(topic, mt, typestore=store)
    for lt, topic, m, mt in msgs:
        w.write(conns[topic], lt, bytes(ser(m, mt)))
    w.close()
    return imu_t, acc, mag_t, mag


@pytest.mark.parametrize("kind", ["bag", "ros2"])
def test_foreign_bag_joins_topics(tmp_path, kind):
    path = tmp_path / ("f.bag" if kind == "bag" else "f_ros2")
    imu_t, acc, mag_t, mag = _foreign_bag(path, kind)
    text = (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: rosbag, path: '{path}'}}}}\n"
        "sinks: {out: {plugin: memory, inputs: [imu]}}\n"
    )
    result = run_yaml(text, tmp_path, batch_size=32)
    schema = result.graph.schemas["imu"]
    assert schema.names == ["accel", "mag"]  # gyro covariance[0] = -1: not provided
    out = result.output("out")
    assert out.t_ns.tolist() == imu_t.tolist()
    np.testing.assert_allclose(out["accel"], acc / 9.80665)
    idx = np.searchsorted(mag_t, imu_t, "right") - 1
    np.testing.assert_allclose(out["mag"], mag[idx] * 1e6)


def test_ros2_folder_without_metadata_reads_its_storage_file(tmp_path):
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    convert(tmp_path, "raw.csv", "b", sink="rosbag", extra=", format: ros2")
    (tmp_path / "b" / "metadata.yaml").unlink()
    convert(tmp_path, "b", "back.csv", source="rosbag")
    assert (tmp_path / "back.csv").read_bytes() == RAW_CSV.read_bytes()


def test_sink_checks(tmp_path):
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt").write_text("mine")
    with pytest.raises(GraphError, match=r"refusing to replace .*stuff: a folder that is not"):
        convert(tmp_path, "raw.csv", "stuff", sink="rosbag", extra=", format: ros2")
    assert (tmp_path / "stuff" / "notes.txt").exists()
    with pytest.raises(GraphError, match="ROS 1 bags compress with lz4 or bz2"):
        convert(tmp_path, "raw.csv", "x.bag", sink="rosbag", extra=", compression: zstd")
    convert(tmp_path, "raw.csv", "c.bag", sink="rosbag", extra=", compression: lz4")
    convert(tmp_path, "c.bag", "back.csv", source="rosbag")
    assert (tmp_path / "back.csv").read_bytes() == RAW_CSV.read_bytes()
    # replacing an existing bag (folder) is fine, and atomic
    convert(tmp_path, "raw.csv", "r2", sink="rosbag", extra=", format: ros2")
    convert(tmp_path, "raw.csv", "r2", sink="rosbag", extra=", format: ros2, storage: mcap")
    assert sorted(p.suffix for p in (tmp_path / "r2").iterdir()) == [".mcap", ".yaml"]
    with pytest.raises(GraphError, match="refusing to overwrite"):
        convert(tmp_path, "r2", "r2", source="rosbag", sink="rosbag", extra=", format: ros2")


def test_host_time_is_the_bag_time(tmp_path):
    schema, batch = physical_batch(50, uninit=0)
    from imupipe.pipeline.batch import Batch
    from imupipe.pipeline.schema import INT, Field, Schema
    from tests.plugins.test_mcap import write_csv

    host = batch.t_ns + 777
    schema = Schema((Field("t_host_ns", (), "ns", INT), *schema.fields))
    batch = Batch(batch.t_ns, {"t_host_ns": host, **batch.columns})
    src = write_csv(tmp_path / "live.csv", schema, batch)
    convert(tmp_path, "live.csv", "live", sink="rosbag", extra=", format: ros2")
    with AnyReader([tmp_path / "live"], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        times = sorted({t for _c, t, _r in r.messages()})
    assert times == host.tolist()
    convert(tmp_path, "live", "back.csv", source="rosbag")
    assert_close_csv(src, tmp_path / "back.csv")


def test_no_imu_topics_is_a_clear_error(tmp_path):
    store = get_typestore(Stores.ROS1_NOETIC)
    String = store.types["std_msgs/msg/String"]
    with Writer1(tmp_path / "chat.bag") as w:
        c = w.add_connection("/chatter", String.__msgtype__, typestore=store)
        w.write(c, 1, bytes(store.serialize_ros1(String("hi"), String.__msgtype__)))
    with pytest.raises(GraphError, match=r"holds no IMU data \(its topics: /chatter"):
        convert(tmp_path, "chat.bag", "x.csv", source="rosbag")
    assert rc.TOPICS  # the layout the sinks write is the registry's
