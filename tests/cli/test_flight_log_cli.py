"""``imupipe convert`` and ``imupipe info`` on PX4 ULog and ArduPilot DataFlash logs
(found by content, no --from), and the two examples that read flight logs and phone CSVs."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest

from imupipe.testing import run_yaml
from tests.cli.test_convert import imupipe
from tests.conftest import REPO
from tests.plugins.test_flight_logs import BIN, ULG, pymavlink_messages


def mcap_rows(path) -> dict:
    """Everything an mcap source reads back, as one batch."""
    text = f"""
    imupipe: 1
    sources: {{m: {{plugin: mcap, path: {path}}}}}
    sinks: {{out: {{plugin: memory, inputs: [m]}}}}
    """
    return run_yaml(text, path.parent).output("out")


def test_convert_ulog_to_mcap_without_from(tmp_path):
    out = tmp_path / "x.mcap"
    r = imupipe("convert", ULG, out)
    assert r.exit_code == 0, r.stderr
    assert "(ulog) ->" in r.stderr and "1,298 samples" in r.stderr
    back = mcap_rows(out)
    direct = run_yaml(
        f"""
        imupipe: 1
        sources: {{log: {{plugin: ulog, path: {ULG}}}}}
        sinks: {{out: {{plugin: memory, inputs: [log]}}}}
        """,
        tmp_path,
    ).output("out")
    assert np.array_equal(back.t_ns, direct.t_ns)
    assert np.array_equal(back["gyro"], direct["gyro"])
    assert np.array_equal(back["accel"], direct["accel"])


def test_convert_dataflash_to_csv_without_from_equals_pymavlink(tmp_path):
    out = tmp_path / "x.csv"
    r = imupipe("convert", BIN, out)
    assert r.exit_code == 0, r.stderr
    assert "(dataflash) ->" in r.stderr
    assert "cut off" in r.stderr  # the public log ends in the middle of a record: said
    rows = list(csv.reader(out.open()))
    assert rows[0][:7] == [
        "t_ns", "accel_x [m/s^2]", "accel_y [m/s^2]", "accel_z [m/s^2]",
        "gyro_x [rad/s]", "gyro_y [rad/s]", "gyro_z [rad/s]",
    ]  # fmt: skip
    imu = pymavlink_messages(BIN)["IMU"]
    assert len(rows) - 1 == len(imu)
    for row, m in zip(rows[1:], imu, strict=True):
        assert int(row[0]) == m.TimeUS * 1000
        assert [float(v) for v in row[1:7]] == [m.AccX, m.AccY, m.AccZ, m.GyrX, m.GyrY, m.GyrZ]


@pytest.mark.parametrize("to", ["bag", "ros2"])
def test_flight_logs_convert_to_ros_bags(tmp_path, to):
    for src in (ULG, BIN):
        out = tmp_path / f"{src.stem}_{to}" if to == "ros2" else tmp_path / f"{src.stem}.bag"
        r = imupipe("convert", src, out, "--to", to)
        assert r.exit_code == 0, r.stderr
        info = json.loads(imupipe("info", out, "--json").stdout)
        assert "/imu/data_raw" in info["imu_topics"]


def test_detection_by_content_not_name(tmp_path):
    ulg = tmp_path / "flight"
    shutil.copy(ULG, ulg)
    binlog = tmp_path / "00000042.dat"
    shutil.copy(BIN, binlog)
    for src in (ulg, binlog):
        r = imupipe("convert", src, tmp_path / f"{src.name}.csv")
        assert r.exit_code == 0, r.stderr


def test_info_lists_the_topics(tmp_path):
    r = imupipe("info", ULG)
    assert r.exit_code == 0, r.stderr
    assert "PX4 ULog" in r.stdout and "sensor_combined" in r.stdout
    s = json.loads(imupipe("info", ULG, "--json").stdout)
    by = {t["topic"]: t for t in s["topics"]}
    assert by["sensor_combined"]["count"] == 1298 and by["vehicle_imu[2]"]["count"] == 12
    assert {"sensor_combined", "vehicle_magnetometer", "sensor_baro[1]"} <= set(s["imu_topics"])
    r = imupipe("info", BIN)
    assert r.exit_code == 0, r.stderr
    assert "ArduPilot DataFlash" in r.stdout
    s = json.loads(imupipe("info", BIN, "--json").stdout)
    by = {t["topic"]: t for t in s["topics"]}
    assert by["IMU"]["count"] == 45 and by["MAG3"]["count"] == 8
    assert 40 < by["IMU"]["rate_hz"] < 50
    assert "the last record is cut off" in s["warnings"]


def test_not_a_flight_log_is_one_line(tmp_path):
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35" + b"\xff" * 40)
    r = imupipe("info", bad)
    assert r.exit_code == 1
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    r = imupipe("convert", bad, tmp_path / "x.csv")
    assert r.exit_code != 0 and "Traceback" not in r.stderr
    assert not (tmp_path / "x.csv").exists()


def test_from_accepts_flight_logs_but_to_does_not(tmp_path):
    r = imupipe("convert", BIN, tmp_path / "x.csv", "--from", "dataflash")
    assert r.exit_code == 0, r.stderr
    r = imupipe("convert", BIN, tmp_path / "x.ulg", "--to", "ulog")
    assert r.exit_code == 2 and "--to 'ulog'" in r.stderr


# ----------------------------------------------------------------- examples


def test_example_phone_to_mcap_interpolates_the_gyroscope(tmp_path):
    text = (REPO / "examples" / "phone_to_mcap.yaml").read_text()
    text = text.replace("data/phone/", f"{REPO}/examples/data/phone/")
    text = text.replace("out/phone.mcap", str(tmp_path / "phone.mcap"))
    res = run_yaml(text, tmp_path)
    back = mcap_rows(tmp_path / "phone.mcap")
    acc = np.loadtxt(REPO / "examples/data/phone/Accelerometer.csv", delimiter=",", skiprows=1)
    gyr = np.loadtxt(REPO / "examples/data/phone/Gyroscope.csv", delimiter=",", skiprows=1)
    assert len(back) == len(acc) == res.report.node_stats["imu"]["rows"]
    assert np.array_equal(back["accel"], acc[:, 1:])
    # gyro samples sit half-way between accel rows: each value is the mean of two samples
    inside = (acc[:, 0] >= gyr[0, 0]) & (acc[:, 0] <= gyr[-1, 0])
    want = np.stack([np.interp(acc[inside, 0], gyr[:, 0], gyr[:, k]) for k in (1, 2, 3)], 1)
    assert np.allclose(back["gyro"][inside], want, rtol=1e-12, atol=1e-14)


def test_example_ulog_to_foxglove(tmp_path):
    text = (REPO / "examples" / "ulog_to_foxglove.yaml").read_text()
    text = text.replace("data/px4/", f"{REPO}/examples/data/px4/")
    text = text.replace("out/ulog_orientation.mcap", str(tmp_path / "o.mcap"))
    run_yaml(text, tmp_path)
    info = json.loads(imupipe("info", tmp_path / "o.mcap", "--json").stdout)
    topics = {t["topic"]: t["count"] for t in info["topics"]}
    assert topics["/imu/data"] == 1298 and topics["/imupipe/attitude"] == 1298
    assert topics["/imu/mag"] == 1298
