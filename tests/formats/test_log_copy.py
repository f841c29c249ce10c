"""``imupipe convert`` between bag, ros2 and mcap keeps every topic (issue #12), on the
real bags of tests/data/bags: same topics, types, counts, log times and decoded fields,
read back by rosbags on both sides; ROS 2 output read by every distro's rules."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from tests.cli.test_convert import imupipe
from tests.conftest import DATA
from tests.formats.mcap_doctor import doctor
from tests.formats.rosbag2_rules import read_metadata

BAGS = sorted((DATA / "bags").glob("*.bag"))
IDS = [b.stem for b in BAGS]


def plain(value, *, drop_seq: bool):
    """A message as nested plain values (numpy arrays as lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [plain(v, drop_seq=drop_seq) for v in value]
    if hasattr(value, "__dataclass_fields__"):
        out = {}
        for name in value.__dataclass_fields__:
            if name == "__msgtype__":
                continue
            if drop_seq and name == "seq" and type(value).__name__.endswith("Header"):
                continue
            out[name] = plain(getattr(value, name), drop_seq=drop_seq)
        return out
    return value


def read_all(path: Path, *, drop_seq: bool = False) -> dict[str, tuple[str, list, list]]:
    """topic -> (type, [log times], [decoded messages]) via rosbags (the bundled bags
    decoded once per session: several tests compare against the same bag; read only)."""
    if Path(path).is_relative_to(DATA):
        return _read_bundled(Path(path), drop_seq)
    return _read_all(path, drop_seq)


@functools.cache
def _read_bundled(path: Path, drop_seq: bool) -> dict[str, tuple[str, list, list]]:
    return _read_all(path, drop_seq)


def _read_all(path: Path, drop_seq: bool) -> dict[str, tuple[str, list, list]]:
    out: dict[str, tuple[str, list, list]] = {}
    with AnyReader([path]) as r:
        for c in r.connections:
            out.setdefault(c.topic, (c.msgtype, [], []))
        for c, t, raw in r.messages():
            msg = r.deserialize(raw, c.msgtype)
            out[c.topic][1].append(t)
            out[c.topic][2].append(plain(msg, drop_seq=drop_seq))
    return out


def assert_same_log(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for topic in a:
        ta, tb = a[topic], b[topic]
        assert ta[0] == tb[0], topic
        assert len(ta[1]) == len(tb[1]), topic
        assert ta[1] == tb[1], f"{topic}: log times differ"
        assert ta[2] == tb[2], f"{topic}: decoded messages differ"


@pytest.mark.parametrize("bag", BAGS, ids=IDS)
def test_bag_mcap_bag_keeps_everything(tmp_path, bag):
    mid, back = tmp_path / "mid.mcap", tmp_path / "back.bag"
    r = imupipe("convert", bag, mid)
    assert r.exit_code == 0, r.stderr
    r = imupipe("convert", mid, back)
    assert r.exit_code == 0, r.stderr
    assert_same_log(read_all(bag), read_all(back))
    # the MCAP in between: every topic, ros1 encoding (bytes copied), in order
    assert doctor(mid) == []
    with mid.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == sum(len(v[1]) for v in read_all(bag).values())
        assert {c.message_encoding for c in summary.channels.values()} == {"ros1"}
        assert {s.encoding for s in summary.schemas.values()} == {"ros1msg"}
        assert reader.get_header().profile == "ros1"


@pytest.mark.parametrize("bag", BAGS, ids=IDS)
def test_bag_ros2_bag_keeps_everything(tmp_path, bag):
    mid, back = tmp_path / "mid_ros2", tmp_path / "back.bag"
    r = imupipe("convert", bag, mid, "--to", "ros2")
    assert r.exit_code == 0, r.stderr
    r = imupipe("convert", mid, back)
    assert r.exit_code == 0, r.stderr
    # ROS 2 has no Header.seq: compared without it (as rosbags-convert does)
    src = read_all(bag, drop_seq=True)
    assert_same_log(src, read_all(back, drop_seq=True))
    assert_same_log(src, read_all(mid, drop_seq=True))
    for distro in ("humble", "iron", "jazzy", "rolling"):
        assert read_metadata(mid, distro) == [], distro


def test_ros2_mcap_storage_and_ros2_to_mcap(tmp_path):
    bag = DATA / "bags" / "rl_test2.bag"
    mid, mc, back = tmp_path / "mid_ros2", tmp_path / "cdr.mcap", tmp_path / "back_ros2"
    assert imupipe("convert", bag, mid, "--to", "ros2", "--storage", "mcap").exit_code == 0
    r = imupipe("convert", mid, mc)  # ROS 2 -> MCAP: cdr, ros2 profile, QoS metadata
    assert r.exit_code == 0, r.stderr
    assert doctor(mc) == []
    with mc.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        for ch in reader.get_summary().channels.values():
            assert ch.message_encoding == "cdr"
            assert "reliability" in ch.metadata["offered_qos_profiles"]
    assert imupipe("convert", mc, back, "--to", "ros2").exit_code == 0
    src = read_all(bag, drop_seq=True)
    assert_same_log(src, read_all(back, drop_seq=True))


def test_topic_globs_and_time_window_apply_to_every_topic(tmp_path):
    bag = DATA / "bags" / "rl_test1.bag"
    src = read_all(bag)
    out = tmp_path / "sel.bag"
    r = imupipe(
        "convert", bag, out, "--exclude-topics", "/fix,/husky*", "--start", "10", "--end", "20"
    )
    assert r.exit_code == 0, r.stderr
    assert "not copied" in r.stderr and "/fix" in r.stderr
    got = read_all(out)
    assert sorted(got) == ["/imu/data"]
    t0 = min(min(v[1]) for v in src.values())
    want = [t for t in src["/imu/data"][1] if t0 + 10e9 <= t < t0 + 20e9]
    assert got["/imu/data"][1] == want and len(want) > 100
    out2 = tmp_path / "only.mcap"
    r = imupipe("convert", bag, out2, "--topics", "/fix,/imu/*", "--start", "10", "--end", "20")
    assert r.exit_code == 0, r.stderr
    with out2.open("rb") as f:
        s = make_reader(f).get_summary()
    assert sorted(c.topic for c in s.channels.values()) == ["/fix", "/imu/data"]
    fix = [t for t in src["/fix"][1] if t0 + 10e9 <= t < t0 + 20e9]
    counts = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
    assert counts == {"/fix": len(fix), "/imu/data": len(want)}


def test_no_topic_selected_is_an_error_and_writes_nothing(tmp_path):
    out = tmp_path / "none.mcap"
    r = imupipe("convert", DATA / "bags" / "rl_test2.bag", out, "--topics", "/nothing*")
    assert r.exit_code != 0
    assert "no topic" in r.stderr and "/imu/data" in r.stderr
    assert not out.exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize("distro", ["jazzy", "rolling"])
def test_ros2_distro_version_9_is_what_humble_cannot_read(tmp_path, distro):
    out = tmp_path / "v9"
    r = imupipe(
        "convert", DATA / "bags" / "rl_test2.bag", out, "--to", "ros2", "--ros2-distro", distro
    )
    assert r.exit_code == 0, r.stderr
    assert "version: 9" in (out / "metadata.yaml").read_text()
    assert read_metadata(out, "jazzy") == [] and read_metadata(out, "rolling") == []
    problems = read_metadata(out, "humble")
    assert problems and "offered_qos_profiles" in problems[0]
    assert read_all(out)  # rosbags reads it


@pytest.mark.parametrize("distro", ["humble", "iron"])
def test_ros2_distro_humble_iron_write_version_8(tmp_path, distro):
    out = tmp_path / "v8"
    r = imupipe(
        "convert",
        DATA / "bags" / "sparkfun_razor.bag",
        out,
        "--to",
        "ros2",
        "--ros2-distro",
        distro,
    )
    assert r.exit_code == 0, r.stderr
    assert "version: 8" in (out / "metadata.yaml").read_text()
    for d in ("humble", "iron", "jazzy"):
        assert read_metadata(out, d) == []


def test_imupipe_stream_metadata_survives_the_copy(tmp_path):
    """Field order and units recorded by imupipe (MCAP channel metadata, ROS 2
    custom_data) go along, so the copy reads back into the same CSV."""
    from tests.plugins.test_mcap import physical_csv

    src = physical_csv(tmp_path / "phys.csv", 500)
    a, b, c = tmp_path / "a.mcap", tmp_path / "b_ros2", tmp_path / "c.mcap"
    assert imupipe("convert", src, a).exit_code == 0
    assert imupipe("convert", a, b, "--to", "ros2").exit_code == 0
    assert imupipe("convert", b, c).exit_code == 0
    direct, copied = tmp_path / "direct.csv", tmp_path / "copied.csv"
    assert imupipe("convert", a, direct).exit_code == 0
    r = imupipe("convert", c, copied)
    assert r.exit_code == 0, r.stderr
    assert copied.read_text() == direct.read_text()


def _mixed_mcap(path: Path) -> None:
    """An MCAP (written by the mcap package) with a ROS 2 topic and a JSON topic."""
    import json

    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    String = ts.types["std_msgs/msg/String"]
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        s1 = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        s2 = w.register_schema("Point", "jsonschema", b'{"type": "object"}')
        c1 = w.register_channel("/chatter", "cdr", s1)
        c2 = w.register_channel("/points", "json", s2, metadata={"k": "v"})
        for i in range(20):
            data = bytes(ts.serialize_cdr(String(data=f"hi {i}"), "std_msgs/msg/String"))
            w.add_message(c1, log_time=1000 + 10 * i, publish_time=1000 + 10 * i, data=data)
            w.add_message(
                c2, log_time=1005 + 10 * i, publish_time=1005, data=json.dumps({"x": i}).encode()
            )
        w.finish()


def test_mcap_to_mcap_copies_non_ros_channels_verbatim(tmp_path):
    src, out = tmp_path / "mixed.mcap", tmp_path / "out.mcap"
    _mixed_mcap(src)
    r = imupipe("convert", src, out)
    assert r.exit_code == 0, r.stderr
    assert doctor(out) == []

    def content(p):
        with p.open("rb") as f:
            return [
                (c.topic, c.message_encoding, s.name, s.encoding, s.data, m.log_time, m.data)
                for s, c, m in make_reader(f).iter_messages()
            ]

    assert content(out) == content(src)
    with out.open("rb") as f:
        chans = {c.topic: c for c in make_reader(f).get_summary().channels.values()}
    assert chans["/points"].metadata == {"k": "v"}


def test_a_bag_cannot_hold_json_topics_and_says_so(tmp_path):
    src = tmp_path / "mixed.mcap"
    _mixed_mcap(src)
    out = tmp_path / "out.bag"
    r = imupipe("convert", src, out)
    assert r.exit_code == 0, r.stderr
    assert "/points (json encoding)" in r.stderr
    got = read_all(out)
    assert sorted(got) == ["/chatter"] and len(got["/chatter"][1]) == 20
    assert got["/chatter"][2][3] == {"data": "hi 3"}
    strict = tmp_path / "strict.bag"
    r = imupipe("convert", src, strict, "--strict")
    assert r.exit_code == 1 and "/points" in r.stderr and not strict.exists()


def test_info_lists_every_topic(tmp_path):
    import json

    r = imupipe("info", DATA / "bags" / "rl_test1.bag", "--json")
    assert r.exit_code == 0, r.stderr
    s = json.loads(r.stdout)
    counts = {t["topic"]: t["count"] for t in s["topics"]}
    assert counts == {"/fix": 989, "/husky_velocity_controller/odom": 3952, "/imu/data": 11865}
    mc = tmp_path / "t.mcap"
    assert imupipe("convert", DATA / "bags" / "rl_test1.bag", mc).exit_code == 0
    s = json.loads(imupipe("info", mc, "--json").stdout)
    assert {t["topic"]: t["count"] for t in s["topics"]} == counts


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_imu_stream_ros2_output_is_read_by_every_distro(tmp_path, storage):
    from tests.plugins.test_mcap import RAW_CSV

    out = tmp_path / "imu_ros2"
    r = imupipe("convert", RAW_CSV, out, "--to", "ros2", "--storage", storage)
    assert r.exit_code == 0, r.stderr
    for distro in ("humble", "iron", "jazzy", "rolling"):
        assert read_metadata(out, distro) == [], distro


def test_strict_refuses_fields_the_output_cannot_hold(tmp_path):
    src = tmp_path / "dev.csv"
    src.write_text(
        "t_ns,accel_x [g],accel_y [g],accel_z [g],t_device_ms [ms]\n"
        "1000,0,0,1,5\n2000,0,0,1,6\n3000,0,0,1,7\n"
    )
    out = tmp_path / "dev.mcap"
    r = imupipe("convert", src, out)
    assert r.exit_code == 0 and "t_device_ms" in r.stderr  # said, and written without it
    out.unlink()
    r = imupipe("convert", src, out, "--strict")
    assert r.exit_code == 1 and "cannot hold the fields t_device_ms" in r.stderr
    assert not out.exists()


def test_strict_refuses_topics_left_out_of_a_csv(tmp_path):
    out = tmp_path / "imu.csv"
    r = imupipe("convert", DATA / "bags" / "rl_test1.bag", out, "--strict")
    assert r.exit_code == 1
    assert "/fix (sensor_msgs/msg/NavSatFix, 989 messages)" in r.stderr
    assert not out.exists()
    r = imupipe("convert", DATA / "bags" / "rl_test1.bag", out)
    assert r.exit_code == 0
    assert r.stderr.count("left out:") == 1 and "/husky_velocity_controller/odom" in r.stderr


def test_stream_options_are_refused_for_a_copy(tmp_path):
    r = imupipe("convert", DATA / "bags" / "rl_test2.bag", tmp_path / "x.mcap", "--time", "log")
    assert r.exit_code == 2 and "--time applies to the IMU stream" in r.stderr
    assert not (tmp_path / "x.mcap").exists()
