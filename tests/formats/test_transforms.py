"""/tf in files: tf2_msgs/msg/TFMessage written by the mcap and rosbag sinks
(``transforms: true``), read back by the reference readers (rosbags, mcap_ros2) and
compared with the DCM the csv sink writes in the same graph."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from imupipe.algorithm.quaternion import quat_from_rotmat, rotmat_from_quat
from imupipe.errors import GraphError
from imupipe.formats import msgs
from imupipe.formats import transforms as tf
from imupipe.testing import run_yaml
from tests.conftest import DATA

RAW_CSV = DATA / "vectors" / "synth-a.raw.csv"
# v_NWU = P v_ENU (ros_codec's convention); the world of /tf is ENU
P = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

THESIS = """\
imupipe: 1
description: thesis DCM with /tf
sources:
  imu: {{plugin: csv, path: {raw}}}
stages:
  scale: {{plugin: scale, inputs: [imu], preset: arduimu_v3}}
  offset: {{plugin: offset, inputs: [scale], preset: arduimu_v3}}
  axis_sign: {{plugin: axis_sign, inputs: [offset], preset: arduimu_v3}}
  dcm_init: {{plugin: dcm_init, inputs: [axis_sign], samples: 20}}
  propagate: {{plugin: propagate, inputs: [dcm_init], mode: thesis}}
  angles: {{plugin: angles, inputs: [propagate]}}
sinks:
  csv: {{plugin: csv, inputs: [angles], path: out.csv}}
{sinks}
"""


def csv_dcm(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns, dcm (n,3,3)) of the rows with a DCM, parsed from the csv sink's text."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cols = [header.index(f"dcm_{i}{j} [1]") for i in range(3) for j in range(3)]
    t, d = [], []
    for line in lines[1:]:
        cells = line.split(",")
        if cells[cols[0]] == "":
            continue
        t.append(int(cells[0]))
        d.append([float(cells[c]) for c in cols])
    return np.array(t, dtype=np.int64), np.array(d).reshape(-1, 3, 3)


def expected_xyzw(dcm: np.ndarray) -> np.ndarray:
    """The rotation ENU world <- body of imupipe DCMs, as x, y, z, w, computed here with
    the algorithm's own quaternion helper (not the writer's code path)."""
    q = quat_from_rotmat(P.T @ np.swapaxes(dcm, 1, 2))  # w, x, y, z
    return q[:, [1, 2, 3, 0]]


def assert_same_rotation(got: np.ndarray, want: np.ndarray) -> None:
    sign = np.where(np.sum(got * want, axis=1) < 0, -1.0, 1.0)[:, None]
    assert np.max(np.abs(got * sign - want)) <= 1e-12


def test_tf_rows_are_what_rosbags_serializes():
    ts = msgs.typestore(2)
    rng = np.random.default_rng(7)
    q = rng.normal(size=(50, 4))
    dcm = rotmat_from_quat(q)
    dcm[3] = np.nan  # before DCM0: no transform
    t = rng.integers(0, 2**31 * 10**9, size=50)
    rows, ok = tf.tf_messages(t, dcm, child="board")
    assert ok.sum() == 49 and len(rows) == 49
    for row, t_i in zip(rows, t[ok], strict=True):
        raw = row.tobytes()
        msg = ts.deserialize_cdr(raw, tf.TF_TYPE)
        assert bytes(ts.serialize_cdr(msg, tf.TF_TYPE)) == raw
        (x,) = msg.transforms
        assert x.header.stamp.sec * 1_000_000_000 + x.header.stamp.nanosec == t_i
        assert (x.header.frame_id, x.child_frame_id) == ("world", "board")


def test_mcap_and_ros2_bag_tf_equal_the_csv_dcm(tmp_path):
    sinks = (
        "  mcap: {plugin: mcap, inputs: [angles], path: out.mcap, transforms: true}\n"
        "  bag: {plugin: rosbag, inputs: [angles], path: out_bag, format: ros2, "
        "transforms: true}\n"
    )
    run_yaml(THESIS.format(raw=RAW_CSV, sinks=sinks), tmp_path)
    t_csv, dcm = csv_dcm(tmp_path / "out.csv")
    want = expected_xyzw(dcm)
    assert len(want) > 2900

    # mcap_ros2 (Foxglove's own Python decoder for ROS 2 MCAP)
    from mcap_ros2.decoder import DecoderFactory

    with (tmp_path / "out.mcap").open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        schemas = reader.get_summary().schemas
        assert schemas[channels["/tf"].schema_id].name == "tf2_msgs/msg/TFMessage"
        got, stamps = [], []
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=["/tf"]):
            (x,) = msg.transforms
            assert (x.header.frame_id, x.child_frame_id) == ("world", "imu_link")
            r = x.transform.rotation
            got.append([r.x, r.y, r.z, r.w])
            stamps.append(x.header.stamp.sec * 1_000_000_000 + x.header.stamp.nanosec)
    assert np.array_equal(np.array(stamps), t_csv)
    assert_same_rotation(np.array(got), want)

    # rosbags, on the bare MCAP file and on the ROS 2 bag folder
    for path in (tmp_path / "out.mcap", tmp_path / "out_bag"):
        with AnyReader([path], default_typestore=msgs.typestore(2)) as r:
            conns = [c for c in r.connections if c.topic == "/tf"]
            assert [c.msgtype for c in conns] == ["tf2_msgs/msg/TFMessage"]
            got = []
            for conn, _t, raw in r.messages(connections=conns):
                (x,) = r.deserialize(raw, conn.msgtype).transforms
                q = x.transform.rotation
                got.append([q.x, q.y, q.z, q.w])
        assert_same_rotation(np.array(got), want)

    # /tf goes into the same log-time ordered stream as the other topics
    from tests.formats.mcap_doctor import doctor

    assert doctor(tmp_path / "out.mcap") == []


def test_transforms_need_a_dcm(tmp_path):
    text = (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: csv, path: {RAW_CSV}}}}}\n"
        "sinks: {out: {plugin: mcap, inputs: [imu], path: o.mcap, transforms: true}}\n"
    )
    with pytest.raises(GraphError, match="transforms: true needs a dcm"):
        run_yaml(text, tmp_path)
    assert not (tmp_path / "o.mcap").exists()


def test_ros1_bags_get_no_tf(tmp_path):
    text = (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: csv, path: {RAW_CSV}}}}}\n"
        "sinks: {out: {plugin: rosbag, inputs: [imu], path: o.bag, transforms: true}}\n"
    )
    with pytest.raises(GraphError, match="ROS 2 bags"):
        run_yaml(text, tmp_path)
