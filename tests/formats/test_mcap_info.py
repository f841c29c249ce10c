"""summarize_mcap / format_info_text: what ``imupipe info`` reports for MCAP files."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, IndexType, Writer

from imupipe.formats.mcap_info import format_info_text, is_imu_type, summarize_mcap

CONFORMANCE = Path(__file__).resolve().parents[1] / "data" / "mcap-conformance"
CONFORMANCE_FILES = sorted(CONFORMANCE.glob("*/*.mcap"))


def _types(path: Path) -> list[str]:
    doc = json.loads(path.with_suffix(".json").read_text())
    return [r["type"] for r in doc["records"]]


@pytest.mark.parametrize("path", CONFORMANCE_FILES, ids=lambda p: p.stem)
def test_conformance_summary(path: Path):
    types = _types(path)
    s = summarize_mcap(path)
    assert s["format"] == "mcap"
    assert s["path"] == str(path)
    assert s["messages"] == types.count("Message")
    assert sum(t["count"] for t in s["topics"]) == s["messages"]
    after_data_end = types[types.index("DataEnd") + 1 : -1]
    assert s["summary"] == bool(after_data_end)
    assert s["indexed"] == ("ChunkIndex" in types)
    assert s["attachments"] == types.count("Attachment")
    assert s["metadata"] == types.count("Metadata")
    features = path.stem.split("-")[1:]
    if "ch" not in features:
        assert s["chunks"] == 0 and s["compression"] == []
    elif s["messages"]:
        assert s["chunks"] >= 1
    assert not s["truncated"]
    assert s["warnings"] == []
    assert s["imu_topics"] == []
    json.dumps(s)  # serializable as is
    assert "no IMU topics in this file" in format_info_text(s)


# --------------------------------------------------------------------------- synthetic


def _write(
    path: Path,
    streams: dict[str, tuple[str | None, list[int]]],
    *,
    compression=CompressionType.ZSTD,
    chunked: bool = True,
    summary: bool = True,
) -> int:
    """Write topic -> (type, log times) interleaved in time order; return the message count."""
    kw = {}
    if not summary:
        kw = dict(
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_statistics=False,
            use_summary_offsets=False,
        )
    events = []
    with path.open("wb") as f:
        w = Writer(f, compression=compression, use_chunking=chunked, chunk_size=8192, **kw)
        w.start("ros2", "test")
        for topic, (type_name, times) in streams.items():
            sid = w.register_schema(type_name, "ros2msg", b"") if type_name else 0
            cid = w.register_channel(topic, "cdr", sid)
            events += [(t, cid) for t in times]
        for seq, (t, cid) in enumerate(sorted(events)):
            w.add_message(cid, log_time=t, publish_time=t, data=b"\0" * 16, sequence=seq)
        w.finish()
    return len(events)


T0 = 1_700_000_000_000_000_000


def test_rates_spans_gaps_and_imu_topics(tmp_path):
    imu = [T0 + i * 20_000_000 for i in range(500)]  # 50 Hz, 10 s
    imu = imu[:200] + [t + 1_500_000_000 for t in imu[200:]]  # a 1.52 s hole after #199
    mag = [T0 + i * 100_000_000 for i in range(101)]  # 10 Hz
    p = tmp_path / "imu.mcap"
    n = _write(
        p,
        {
            "/imu/data_raw": ("sensor_msgs/msg/Imu", imu),
            "/imu/mag": ("sensor_msgs/MagneticField", mag),  # ROS 1 spelling
            "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", [T0, T0 + 10**9]),
            "/raw": (None, [T0 + 5]),
        },
    )
    s = summarize_mcap(p)
    assert s["messages"] == n == 500 + 101 + 2 + 1
    by = {t["topic"]: t for t in s["topics"]}
    assert [t["topic"] for t in s["topics"]] == sorted(by)
    t = by["/imu/data_raw"]
    assert t["type"] == "sensor_msgs/msg/Imu" and t["encoding"] == "cdr"
    assert t["count"] == 500
    assert t["first_ns"] == imu[0] and t["last_ns"] == imu[-1]
    assert t["duration_s"] == pytest.approx((imu[-1] - imu[0]) / 1e9)
    assert t["rate_hz"] == pytest.approx(499 / t["duration_s"])
    assert t["gaps"] == [{"after_ns": imu[199], "length_s": pytest.approx(1.52)}]
    assert by["/imu/mag"]["rate_hz"] == pytest.approx(10.0)
    assert by["/imu/mag"]["gaps"] == []
    assert by["/raw"]["type"] is None and by["/raw"]["rate_hz"] is None
    assert s["imu_topics"] == ["/imu/data_raw", "/imu/mag"]
    assert s["chunks"] > 1 and s["compression"] == ["zstd"]
    assert s["summary"] and s["indexed"] and not s["truncated"]
    assert s["start_ns"] == T0 and s["warnings"] == []

    text = format_info_text(s)
    assert "/imu/data_raw" in text and "sensor_msgs/msg/Imu" in text
    assert "10.00" in text  # the /imu/mag rate
    assert "1.520 s after" in text
    assert "IMU topics:  /imu/data_raw, /imu/mag" in text
    assert "no IMU topics" not in text


def test_no_imu_topics_line(tmp_path):
    p = tmp_path / "other.mcap"
    _write(p, {"/chatter": ("std_msgs/msg/String", [T0, T0 + 1])})
    s = summarize_mcap(p)
    assert s["imu_topics"] == []
    assert "no IMU topics in this file" in format_info_text(s)


def test_unchunked_no_summary_and_lz4(tmp_path):
    times = [T0 + i * 10_000_000 for i in range(300)]
    p = tmp_path / "plain.mcap"
    _write(p, {"/imu": ("sensor_msgs/msg/Imu", times)}, chunked=False, summary=False)
    s = summarize_mcap(p)
    assert s["messages"] == 300 and s["chunks"] == 0 and s["compression"] == []
    assert not s["summary"] and not s["indexed"] and not s["statistics"]
    text = format_info_text(s)
    assert "not chunked" in text and "no summary" in text

    p = tmp_path / "lz4.mcap"
    _write(p, {"/imu": ("sensor_msgs/msg/Imu", times)}, compression=CompressionType.LZ4)
    s = summarize_mcap(p)
    assert s["messages"] == 300 and s["compression"] == ["lz4"]


def test_out_of_order_log_times(tmp_path):
    rng = np.random.default_rng(3)
    times = sorted(int(x) for x in T0 + rng.permutation(1000) * 10_000_000)
    shuffled = [times[i] for i in rng.permutation(1000)]
    p = tmp_path / "ooo.mcap"
    with p.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("sensor_msgs/msg/Imu", "ros2msg", b"")
        cid = w.register_channel("/imu", "cdr", sid)
        for i, t in enumerate(shuffled):
            w.add_message(cid, log_time=t, publish_time=t, data=b"x", sequence=i)
        w.finish()
    s = summarize_mcap(p)
    (t,) = s["topics"]
    assert t["first_ns"] == min(times) and t["last_ns"] == max(times)
    assert t["rate_hz"] == pytest.approx(100.0)
    assert t["gaps"] == []


def test_truncated_file(tmp_path):
    full = tmp_path / "full.mcap"
    _write(full, {"/imu": ("sensor_msgs/msg/Imu", [T0 + i * 10**7 for i in range(3000)])})
    data = full.read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: len(data) * 2 // 3])
    s = summarize_mcap(p)
    assert s["truncated"] and not s["summary"]
    assert 0 < s["messages"] < 3000
    assert s["topics"][0]["count"] == s["messages"]
    assert any("truncated" in w for w in s["warnings"])
    assert "TRUNCATED" in format_info_text(s)


def test_stale_statistics_are_reported_not_trusted(tmp_path):
    # a file whose Statistics record disagrees with its content: counts come from the scan
    p = tmp_path / "a.mcap"
    _write(p, {"/imu": ("sensor_msgs/msg/Imu", [T0 + i for i in range(10)])}, chunked=False)
    data = bytearray(p.read_bytes())
    at = 8  # walk the top-level records to the Statistics record (opcode 0x0B)
    while data[at] != 0x0B:
        at += 9 + int.from_bytes(data[at + 1 : at + 9], "little")
    data[at + 9 : at + 17] = (999).to_bytes(8, "little")
    s = summarize_mcap(io.BytesIO(bytes(data)))
    assert s["messages"] == 10
    assert any("Statistics" in w for w in s["warnings"])


def test_file_object_and_channel_without_messages(tmp_path):
    p = tmp_path / "x.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        w.start()
        w.register_channel("/empty", "cdr", w.register_schema("sensor_msgs/msg/Imu", "x", b""))
        w.finish()
    with p.open("rb") as f:
        s = summarize_mcap(f)
    assert s["messages"] == 0
    assert s["topics"] == [
        {
            "topic": "/empty",
            "type": "sensor_msgs/msg/Imu",
            "encoding": "cdr",
            "count": 0,
            "first_ns": None,
            "last_ns": None,
            "duration_s": None,
            "rate_hz": None,
            "gaps": [],
            "gap_count": 0,
            "median_period_s": None,
            "channel_ids": [1],
        }
    ]
    assert s["imu_topics"] == ["/empty"]
    format_info_text(s)


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("sensor_msgs/msg/Imu", True),
        ("sensor_msgs/Imu", True),
        ("sensor_msgs::msg::Imu", True),
        ("sensor_msgs/msg/MagneticField", True),
        ("sensor_msgs/Temperature", True),
        ("imupipe_msgs/msg/RawImu", True),
        ("imupipe_msgs/Attitude", True),
        ("sensor_msgs/msg/Image", False),
        ("", False),
        (None, False),
    ],
)
def test_is_imu_type(name, expected):
    assert is_imu_type(name) is expected
