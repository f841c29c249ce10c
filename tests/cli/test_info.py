"""``imupipe info``: MCAP (all 416 conformance files), bags and CSV in one shape."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from tests.cli.test_convert import CONFORMANCE, imupipe
from tests.conftest import DATA
from tests.plugins.test_mcap import RAW_CSV, physical_csv


def _messages(path) -> int:
    doc = json.loads(path.with_suffix(".json").read_text())
    return [r["type"] for r in doc["records"]].count("Message")


@pytest.mark.parametrize("group", sorted({p.parent.name for p in CONFORMANCE}))
def test_conformance_message_counts(group):
    files = [p for p in CONFORMANCE if p.parent.name == group]
    for path in files:
        r = imupipe("info", path, "--json")
        assert r.exit_code == 0, (path.name, r.stderr)
        s = json.loads(r.stdout)
        assert s["messages"] == _messages(path), path.name
        assert sum(t["count"] for t in s["topics"]) == s["messages"]
        for t in s["topics"]:
            assert {"topic", "type", "count", "rate_hz", "duration_s", "gaps"} <= set(t)
        r = imupipe("info", path)
        assert r.exit_code == 0 and "no IMU topics in this file" in r.stdout
    assert len(CONFORMANCE) == 416


def test_mcap_text_and_json(tmp_path):
    physical_csv(tmp_path / "p.csv", 500)
    assert imupipe("convert", tmp_path / "p.csv", tmp_path / "p.mcap").exit_code == 0
    r = imupipe("info", tmp_path / "p.mcap")
    assert r.exit_code == 0
    assert "summary present" in r.stdout and "zstd" in r.stdout
    assert "IMU topics:  /imu/data, /imu/mag, /imu/temperature, /imupipe/attitude" in r.stdout
    s = json.loads(imupipe("info", tmp_path / "p.mcap", "--json").stdout)
    assert s["messages"] == 2000 and s["chunks"] >= 1 and s["summary"] is True
    by = {t["topic"]: t for t in s["topics"]}
    assert by["/imu/mag"]["type"] == "sensor_msgs/msg/MagneticField"
    assert by["/imu/mag"]["count"] == 500
    assert by["/imu/mag"]["rate_hz"] == pytest.approx(100.0)


@pytest.mark.parametrize("kind", ["bag", "ros2"])
def test_bags_have_the_same_shape(tmp_path, kind):
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    out = tmp_path / ("r.bag" if kind == "bag" else "r_ros2")
    assert imupipe("convert", tmp_path / "raw.csv", out, "--to", kind).exit_code == 0
    r = imupipe("info", out, "--json")
    assert r.exit_code == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["format"] == kind and s["messages"] == 3000
    (t,) = s["topics"]
    assert t["topic"] == "/imupipe/raw" and t["type"] == "imupipe_msgs/msg/RawImu"
    assert t["count"] == 3000 and t["rate_hz"] == pytest.approx(50.0, rel=1e-3)
    assert s["imu_topics"] == ["/imupipe/raw"]
    text = imupipe("info", out).stdout
    assert "/imupipe/raw" in text and "3000" in text and "IMU topics:  /imupipe/raw" in text


def test_csv_fields_and_gaps(tmp_path):
    lines = RAW_CSV.read_text().splitlines()
    # drop 1.2 s of samples: one gap (> 5x the 20 ms median period)
    (tmp_path / "gap.csv").write_text("\n".join(lines[:1001] + lines[1061:]) + "\n")
    r = imupipe("info", tmp_path / "gap.csv", "--json")
    assert r.exit_code == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["format"] == "csv" and s["messages"] == 2940
    assert [t["topic"] for t in s["topics"]] == ["accel", "gyro", "mag", "mag_ref", "temp"]
    assert s["topics"][0]["unit"] == "lsb" and s["topics"][0]["shape"] == [3]
    assert s["gap_count"] == 1 and s["gaps"][0]["length_s"] == pytest.approx(1.22, abs=0.02)
    text = imupipe("info", tmp_path / "gap.csv").stdout
    assert "samples:     2940 at 49.0" in text and "gaps (intervals longer than 5x" in text
    # orientation missing before init: fewer values than rows
    physical_csv(tmp_path / "p.csv", 300)
    s = json.loads(imupipe("info", tmp_path / "p.csv", "--json").stdout)
    counts = {t["topic"]: t["count"] for t in s["topics"]}
    assert counts["accel"] == 300 and counts["dcm"] == 280


def test_mcap_with_a_gap_and_a_truncated_one(tmp_path):
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    lines = RAW_CSV.read_text().splitlines()
    (tmp_path / "gap.csv").write_text("\n".join(lines[:1001] + lines[1061:]) + "\n")
    imupipe("convert", tmp_path / "gap.csv", tmp_path / "gap.mcap")
    s = json.loads(imupipe("info", tmp_path / "gap.mcap", "--json").stdout)
    assert s["topics"][0]["gap_count"] == 1
    data = (tmp_path / "gap.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    r = imupipe("info", tmp_path / "cut.mcap")
    assert r.exit_code == 0 and "TRUNCATED" in r.stdout


def test_errors(tmp_path):
    r = imupipe("info", tmp_path / "nope.mcap")
    assert r.exit_code == 2 and "no such file" in r.stderr
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap at all")
    r = imupipe("info", tmp_path / "bad.mcap")
    assert r.exit_code == 1 and "not an MCAP file" in r.stderr and "Traceback" not in r.stderr
    src = DATA / "mcap-conformance" / "NoData" / "NoData.mcap"
    r = imupipe("info", src, "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["messages"] == 0
    assert np.isfinite(json.loads(r.stdout)["size_bytes"])
