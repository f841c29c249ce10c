"""MCAP output in log-time order across channels, right chunk times, the ROS 2 profile's
channel metadata: checked with a re-implementation of ``mcap doctor``'s checks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from mcap.reader import make_reader

from imupipe.formats.mcap_write import McapLogWriter
from imupipe.formats.ros2_meta import parse_qos
from tests.cli.test_convert import imupipe
from tests.formats.mcap_doctor import doctor
from tests.plugins.test_mcap import RAW_CSV, physical_csv


def _log_times(path) -> list[int]:
    with path.open("rb") as f:
        return [m.log_time for _s, _c, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.mark.parametrize("chunk_size", [1 << 20, 700])
def test_write_multi_interleaves_topics_in_log_time_order(tmp_path, chunk_size):
    out = tmp_path / "multi.mcap"
    rng = np.random.default_rng(1)
    with McapLogWriter(out, chunk_size=chunk_size) as w:
        w.add_channel("/a", "std_msgs/msg/String", schema=b"string data")
        w.add_channel("/b", "std_msgs/msg/String", schema=b"string data")
        for k in range(5):
            ta = np.sort(rng.integers(0, 1000, 40)) + k * 1000
            tb = np.sort(rng.integers(0, 1000, 25)) + k * 1000
            a = np.zeros((40, 12), np.uint8)  # one size: the vectorised path
            b = [bytes(rng.integers(0, 255, rng.integers(1, 30), dtype=np.uint8)) for _ in tb]
            w.write_multi([("/a", ta, None, a), ("/b", tb, None, b)])
    times = _log_times(out)
    assert len(times) == 5 * 65
    assert times == sorted(times)
    assert doctor(out) == []
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.channel_message_counts == {1: 200, 2: 125}
        # sequences per channel run on, payloads arrive intact
        seqs: dict[int, list[int]] = {}
        for _s, ch, m in reader.iter_messages():
            seqs.setdefault(ch.id, []).append(m.sequence)
        assert seqs[1] == list(range(200)) and seqs[2] == list(range(125))
    if chunk_size == 700:
        assert len(summary.chunk_indexes) > 5


@pytest.mark.parametrize("src", ["raw", "physical"])
def test_imupipe_mcap_passes_doctor_strict_message_order(tmp_path, src):
    inp = RAW_CSV if src == "raw" else physical_csv(tmp_path / "phys.csv", 3000)
    out = tmp_path / "out.mcap"
    r = imupipe("convert", inp, out)
    assert r.exit_code == 0, r.stderr
    assert doctor(out) == []
    times = _log_times(out)
    assert times == sorted(times)
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    if src == "physical":
        assert len(summary.channels) >= 2  # several topics, interleaved
    for ch in summary.channels.values():
        qos = parse_qos(ch.metadata["offered_qos_profiles"])
        assert len(qos) == 1 and qos[0].reliability.name == "RELIABLE"


def test_doctor_sees_per_topic_blocks(tmp_path):
    """The checker finds what the old writer did: one topic's block after another's."""
    out = tmp_path / "blocks.mcap"
    with McapLogWriter(out) as w:
        w.add_channel("/a", "std_msgs/msg/String", schema=b"string data")
        w.add_channel("/b", "std_msgs/msg/String", schema=b"string data")
        t = np.arange(10, dtype=np.int64)
        w.write_batch("/a", t, None, np.zeros((10, 4), np.uint8))
        w.write_batch("/b", t, None, np.zeros((10, 4), np.uint8))
    errors = doctor(out)
    assert len(errors) == 9 and "is less than the latest log time 9" in errors[0]


@pytest.mark.parametrize("chunk_size", [1 << 20, 900])
def test_sink_rows_of_several_topics_in_order(tmp_path, chunk_size):
    """The fast path: several topics of the same rows, side by side."""
    out = tmp_path / "rows.mcap"
    n = 300
    t = np.arange(n, dtype=np.int64) * 10_000_000 + 1_700_000_000_000_000_000
    rng = np.random.default_rng(2)
    fields = {"accel": rng.random((n, 3)), "gyro": rng.random((n, 3)), "mag": rng.random((n, 3))}
    units = {"accel": "g", "gyro": "deg/s", "mag": "uT"}
    with McapLogWriter(out, chunk_size=chunk_size) as w:
        for k in range(0, n, 100):
            part = {f: v[k : k + 100] for f, v in fields.items()}
            w.write_fields_multi(
                [
                    ("/imu/data_raw", {"accel": part["accel"], "gyro": part["gyro"]}),
                    ("/imu/mag", {"mag": part["mag"]}),
                ],
                t[k : k + 100],
                units,
            )
    assert doctor(out) == []
    with out.open("rb") as f:
        reader = make_reader(f)
        messages = reader.iter_messages(log_time_order=False)  # file order
        got = [(c.topic, m.log_time, m.sequence) for _s, c, m in messages]
        chunks = len(reader.get_summary().chunk_indexes)
    want = [(tp, int(x), i) for i, x in enumerate(t) for tp in ("/imu/data_raw", "/imu/mag")]
    assert got == want
    assert (chunks > 10) == (chunk_size == 900)


@pytest.mark.parametrize("chunk_size", [1 << 20, 5000, 333])
def test_sink_rows_encoded_in_place_are_the_general_paths_bytes(tmp_path, chunk_size):
    """write_fields_multi encodes the topics straight into the chunk rows: the file is
    byte for byte the one from the same messages encoded first and written with
    write_multi (the general path), with frame ids, covariances and batch sizes that
    do not divide the chunks."""
    from imupipe.formats import ros_codec as rc

    n = 1000
    t = np.arange(n, dtype=np.int64) * 5_000_000 + 1_700_000_000_000_000_000
    host = t + 17
    rng = np.random.default_rng(3)
    dcm = rc.quat_to_matrix(rng.normal(size=(n, 4)))
    fields = {
        "accel": rng.random((n, 3)),
        "gyro": rng.random((n, 3)),
        "mag": rng.random((n, 3)),
        "dcm": dcm,
        "angles": rng.random((n, 3)),
        "angles2": rng.random((n, 3)),
    }
    units = {"accel": "g", "gyro": "deg/s", "mag": "uT", "angles": "deg", "angles2": "deg"}
    topics = {
        "/imu/data": ("accel", "gyro", "dcm"),
        "/imu/mag": ("mag",),
        "/imupipe/attitude": ("dcm", "angles", "angles2"),
    }
    extras = {
        "/imu/data": {
            "frame_id": "board",
            "covariances": {"angular_velocity_covariance": [1e-3] * 9},
        },
        "/imu/mag": {"frame_id": ""},
    }
    fast, slow = tmp_path / "fast.mcap", tmp_path / "slow.mcap"
    cuts = [0, 1, 170, 171, 600, n]
    with McapLogWriter(fast, chunk_size=chunk_size, flush_interval_s=None) as w:
        for a, b in itertools.pairwise(cuts):
            items = [(tp, {f: fields[f][a:b] for f in fs}) for tp, fs in topics.items()]
            w.write_fields_multi(items, t[a:b], units, log_time_ns=host[a:b], extras=extras)
    with McapLogWriter(slow, chunk_size=chunk_size, flush_interval_s=None) as w:
        for a, b in itertools.pairwise(cuts):
            parts = []
            for tp, fs in topics.items():
                kw = {"frame_id": rc.DEFAULT_FRAME_ID, **extras.get(tp, {})}
                rows = rc.encode(tp, t[a:b], {f: fields[f][a:b] for f in fs}, units, **kw)
                parts.append((tp, host[a:b], t[a:b], rows))
            w.write_multi(parts)
    assert fast.read_bytes() == slow.read_bytes()
    assert doctor(fast) == []
