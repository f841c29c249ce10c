"""``imupipe convert`` between bag, ros2 and mcap keeps every topic (issue #12), on the
real bags of tests/data/bags: same topics, types, counts, log times and decoded fields,
read back by rosbags on both sides; ROS 2 output read by every distro's rules."""

from __future__ import annotations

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
    """topic -> (type, [log times], [decoded messages]) via rosbags."""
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
