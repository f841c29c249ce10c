"""Through the IMU stream path (a graph, or convert --fields), Imu / MagneticField keep
their source's frame_id and covariances; sink parameters override them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from imupipe.testing import run_yaml
from tests.cli.test_convert import imupipe
from tests.conftest import DATA

ARDRONE = DATA / "bags" / "ardrone_imu.bag"
RL1 = DATA / "bags" / "rl_test1.bag"


def first_messages(bag: Path) -> dict[str, object]:
    out = {}
    with AnyReader([bag]) as r:
        for c, _t, raw in r.messages():
            if c.msgtype not in out:
                out[c.msgtype] = r.deserialize(raw, c.msgtype)
    return out


def mcap_first(path: Path) -> dict[str, object]:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    out = {}
    with path.open("rb") as f:
        for schema, _c, m in make_reader(f).iter_messages():
            if schema.name not in out and schema.name in ts.fielddefs:
                out[schema.name] = ts.deserialize_cdr(m.data, schema.name)
    return out


def test_convert_fields_keeps_frame_id_and_covariances(tmp_path):
    out = tmp_path / "imu.bag"
    r = imupipe("convert", ARDRONE, out, "--fields", "accel,gyro,mag")
    assert r.exit_code == 0, r.stderr
    src, got = first_messages(ARDRONE), first_messages(out)
    for t in ("sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField"):
        assert got[t].header.frame_id == src[t].header.frame_id
    imu_s, imu_g = src["sensor_msgs/msg/Imu"], got["sensor_msgs/msg/Imu"]
    for name in ("linear_acceleration_covariance", "angular_velocity_covariance"):
        assert np.array_equal(getattr(imu_g, name), getattr(imu_s, name)), name
    mag_s, mag_g = src["sensor_msgs/msg/MagneticField"], got["sensor_msgs/msg/MagneticField"]
    assert np.array_equal(mag_g.magnetic_field_covariance, mag_s.magnetic_field_covariance)


def test_graph_sink_takes_covariances_from_input_and_params(tmp_path):
    out = tmp_path / "g.mcap"
    run_yaml(
        "imupipe: 1\n"
        f"sources: {{src: {{plugin: rosbag, path: '{RL1}'}}}}\n"
        f"sinks: {{out: {{plugin: mcap, inputs: [src], path: '{out}', frame_id: base_imu, "
        "covariances: {angular_velocity_covariance: [1, 0, 0, 0, 1, 0, 0, 0, 1]}}}\n",
        tmp_path,
    )
    src = first_messages(RL1)["sensor_msgs/msg/Imu"]
    got = mcap_first(out)["sensor_msgs/msg/Imu"]
    assert got.header.frame_id == "base_imu"
    assert np.array_equal(got.angular_velocity_covariance, np.eye(3).ravel())
    assert np.array_equal(got.linear_acceleration_covariance, src.linear_acceleration_covariance)
    assert np.array_equal(got.orientation_covariance, src.orientation_covariance)
    assert src.linear_acceleration_covariance[0] != 0
