"""Header stamp or log time as t_ns (``--time``), and unusable stamps detected: a bag
whose stamps are all 0 gives a warning naming the topic and t_ns from the log time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer

from imupipe.logs.streams import stamp_problem
from tests.cli.test_convert import imupipe
from tests.conftest import DATA

RAZOR = DATA / "bags" / "sparkfun_razor.bag"


def restamp(src: Path, dst: Path, stamp) -> None:
    """A copy of ``src`` with every header stamp replaced by ``stamp(i, log_time)`` ns."""
    with AnyReader([src]) as r, Writer(dst) as w:
        conns = {}
        for c in r.connections:
            conns[c.id] = w.add_connection(c.topic, c.msgtype, typestore=r.typestore)
        for i, (c, t, raw) in enumerate(r.messages()):
            msg = r.deserialize(raw, c.msgtype)
            ns = stamp(i, t)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
            w.write(conns[c.id], t, r.typestore.serialize_ros1(msg, c.msgtype))


def log_times(bag: Path, topic: str) -> list[int]:
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [t for _c, t, _raw in r.messages(connections=conns)]


def header_times(bag: Path, topic: str) -> list[int]:
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        out = []
        for c, _t, raw in r.messages(connections=conns):
            s = r.deserialize(raw, c.msgtype).header.stamp
            out.append(s.sec * 10**9 + s.nanosec)
        return out


def csv_t_ns(path: Path) -> list[int]:
    lines = [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    assert lines[0].startswith("t_ns")
    return [int(ln.split(",", 1)[0]) for ln in lines[1:]]


def test_all_zero_stamps_warn_and_fall_back_to_log_time(tmp_path):
    bag = tmp_path / "zero.bag"
    restamp(RAZOR, bag, lambda i, t: 0)
    out = tmp_path / "zero.csv"
    r = imupipe("convert", bag, out)
    assert r.exit_code == 0, r.stderr
    assert "/imu/data_raw: the header stamps are all 0" in r.stderr
    assert "log (receive) time" in r.stderr
    got = csv_t_ns(out)
    assert got == log_times(bag, "/imu/data_raw")
    assert len(set(got)) == len(got) > 2000


def test_all_zero_stamps_with_strict_exit_1_and_nothing_written(tmp_path):
    bag = tmp_path / "zero.bag"
    restamp(RAZOR, bag, lambda i, t: 0)
    out = tmp_path / "zero.csv"
    r = imupipe("convert", bag, out, "--strict", "--imu-topic", "/imu/data_raw")
    assert r.exit_code == 1
    assert "header stamps are all 0" in r.stderr
    assert not out.exists()


def test_time_log_and_header(tmp_path):
    # a real bag whose header stamps differ from its log times
    head, logt = header_times(RAZOR, "/imu/data_raw"), log_times(RAZOR, "/imu/data_raw")
    assert head != logt
    a, b = tmp_path / "h.csv", tmp_path / "l.csv"
    r = imupipe("convert", RAZOR, a)
    assert r.exit_code == 0, r.stderr
    assert "header stamps" not in r.stderr
    assert csv_t_ns(a) == sorted(head)
    r = imupipe("convert", RAZOR, b, "--time", "log")
    assert r.exit_code == 0, r.stderr
    assert csv_t_ns(b) == logt


@pytest.mark.parametrize(
    "t, problem",
    [
        ([0, 0, 0], "are all 0"),
        ([5, 5, 5, 5], "are all the same"),
        ([9, 8, 7, 6, 7], "run backwards"),
        ([1, 2, 3, 2, 4, 5], None),  # jitter is the reorder window's job
        ([7], None),
    ],
)
def test_stamp_problem(t, problem):
    got = stamp_problem(np.array(t))
    assert (got is None) if problem is None else problem in got
