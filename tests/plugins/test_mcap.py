"""The mcap source and sink: exact round trips, other readers, foreign files, merging."""

from __future__ import annotations

import functools
import logging
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from imupipe.errors import GraphError
from imupipe.formats import ros_codec as rc
from imupipe.formats.csv_codec import format_rows, header_line
from imupipe.formats.mcap_read import McapScan
from imupipe.formats.mcap_write import ros2_schema
from imupipe.formats.msgs import typestore
from imupipe.logs import streams as ls
from imupipe.logs.inventory import mcap_inventory
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.plugin import NodeContext
from imupipe.pipeline.schema import FLOAT, INT, Field, Schema, canonical_field
from imupipe.plugins.mcapfile import McapSink, McapSinkParams
from imupipe.testing import run_yaml
from tests.conftest import DATA

RAW_CSV = DATA / "vectors" / "synth-a.raw.csv"
PHYS_UNITS = {
    "accel": "g",
    "gyro": "deg/s",
    "mag": "uT",
    "temp": "degC",
    "dcm": "1",
    "angles": "deg",
    "angles2": "deg",
}
T0 = 1_700_000_000_000_000_000


# --------------------------------------------------------------------- helpers


@pytest.fixture(autouse=True, params=["messages", "blocks"])
def read_mode(request, monkeypatch):
    """Every test here reads MCAP both ways: message by message (what a short log gets)
    and in MessageBlock runs found by the numba kernel (what a long log gets)."""
    import imupipe.plugins.mcapfile as mcapfile

    backend = "numba" if request.param == "blocks" else "python"
    monkeypatch.setattr(mcapfile, "auto_backend", lambda *a, **k: backend)
    return request.param


def physical_batch(n: int = 2000, *, seed: int = 0, uninit: int = 20) -> tuple[Schema, Batch]:
    """Physical-unit data: accel g, gyro deg/s, mag uT, temp degC, dcm/angles/angles2;
    orientation missing for the first ``uninit`` samples (before DCM init)."""
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    cols = {
        "accel": rng.normal(size=(n, 3)),
        "gyro": rng.normal(size=(n, 3)) * 50,
        "mag": rng.normal(size=(n, 3)) * 40,
        "temp": rng.normal(size=n) + 25,
        "dcm": rc.quat_enu_to_dcm_nwu(q),
        "angles": rng.uniform(-180, 180, size=(n, 3)),
        "angles2": rng.uniform(-180, 180, size=(n, 3)),
    }
    m = np.ones(n, bool)
    m[:uninit] = False
    for k in ("dcm", "angles", "angles2"):
        cols[k][~m] = np.nan
    schema = Schema(tuple(canonical_field(k, u).with_unit(u, FLOAT) for k, u in PHYS_UNITS.items()))
    masks = {k: m for k in ("dcm", "angles", "angles2")} if uninit else {}
    return schema, Batch(t, cols, masks)


def write_csv(path: Path, schema: Schema, batch: Batch) -> Path:
    path.write_bytes(header_line(schema).encode() + format_rows(batch, schema))
    return path


def physical_csv(path: Path, n: int = 2000, **kw) -> Path:
    schema, batch = physical_batch(n, **kw)
    return write_csv(path, schema, batch)


def read_csv_floats(path: Path) -> tuple[str, np.ndarray]:
    text = path.read_text()
    header, _, body = text.partition("\n")
    rows = [[float(c) if c else np.nan for c in line.split(",")] for line in body.splitlines()]
    return header, np.array(rows)


def assert_close_csv(a: Path, b: Path, rtol: float = 1e-12) -> None:
    ha, va = read_csv_floats(a)
    hb, vb = read_csv_floats(b)
    assert ha == hb
    assert va.shape == vb.shape
    assert (np.isnan(va) == np.isnan(vb)).all()
    ok = ~np.isnan(va)
    assert (va[:, 0] == vb[:, 0]).all()  # t_ns exact
    np.testing.assert_allclose(vb[ok], va[ok], rtol=rtol, atol=0)


def convert(tmp_path: Path, src: str, dst: str, *, source="csv", sink="csv", extra="", **kw):
    """Run source -> sink as a graph in tmp_path."""
    text = (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: {source}, path: '{src}'}}}}\n"
        f"sinks: {{out: {{plugin: {sink}, inputs: [imu], path: '{dst}'{extra}}}}}\n"
    )
    return run_yaml(text, tmp_path, **kw)


@functools.cache
def schema_store(schema_text: str, msgtype: str):
    """A rosbags typestore built only from an MCAP schema (ros2msg with dependencies)."""
    store = get_typestore(Stores.EMPTY)
    sections = re.split(r"^=+\s*$", schema_text, flags=re.M)
    types = dict(get_types_from_msg(sections[0], msgtype))
    for sec in sections[1:]:
        sec = sec.strip()
        name, _, body = sec.partition("\n")
        name = name.removeprefix("MSG:").strip()
        pkg, _, short = name.rpartition("/")
        types.update(get_types_from_msg(body, f"{pkg}/msg/{short}"))
    store.register(types)
    return store


def foreign_mcap(
    path: Path,
    streams: dict[str, tuple[str, np.ndarray, dict]],
    *,
    order: str = "time",
    chunked: bool = True,
    summary: bool = True,
    log_offset: dict[str, int] | None = None,
    encoding: str = "cdr",
) -> Path:
    """An MCAP as other tools write it: rosbags serialize per message + mcap Writer.

    ``streams``: topic -> (msgtype, stamps, fields in ROS units)."""
    ros_version = 2 if encoding == "cdr" else 1
    store = typestore(ros_version)
    msgs = []
    for topic, (msgtype, stamps, fields) in streams.items():
        rows = rc.encode_msgtype(msgtype, stamps, fields, ros_version=ros_version)
        payloads = rc.as_payload_list(rows)
        # round-trip through rosbags to be sure these are what rosbags would write
        for i, (t, p) in enumerate(zip(stamps.tolist(), payloads, strict=True)):
            if ros_version == 2:
                assert bytes(store.serialize_cdr(store.deserialize_cdr(p, msgtype), msgtype)) == p
            lt = t + (log_offset or {}).get(topic, 0)
            msgs.append((lt, topic, msgtype, p, i))
    if order == "time":
        msgs.sort(key=lambda m: m[0])
    with path.open("wb") as f:
        w = Writer(
            f,
            compression=CompressionType.ZSTD,
            use_chunking=chunked,
            index_types=IndexType.ALL if summary else IndexType.NONE,
            use_statistics=summary,
            use_summary_offsets=summary,
            repeat_channels=summary,
            repeat_schemas=summary,
        )
        w.start("ros2" if ros_version == 2 else "ros1", "test")
        cids = {}
        for topic, (msgtype, _s, _f) in streams.items():
            if ros_version == 2:
                sid = w.register_schema(msgtype, "ros2msg", ros2_schema(msgtype))
            else:
                text, _ = ls.msgs.definition(msgtype, 1)
                sid = w.register_schema(msgtype.replace("/msg/", "/"), "ros1msg", text.encode())
            cids[topic] = w.register_channel(topic, encoding, sid)
        for lt, topic, _mt, p, seq in msgs:
            w.add_message(cids[topic], lt, p, lt, seq)
        w.finish()
    return path


def mcap_source(tmp_path: Path, path: Path, params: str = "", batch_size: int = 4096):
    text = (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: mcap, path: '{path}'{params}}}}}\n"
        "sinks: {out: {plugin: memory, inputs: [imu]}}\n"
    )
    result = run_yaml(text, tmp_path, batch_size=batch_size)
    return result.graph.schemas["imu"], result.output("out"), result


# ----------------------------------------------------------------- round trips


@pytest.mark.parametrize("batch_size", [4096, 333])
def test_raw_csv_round_trip_is_byte_identical(tmp_path, batch_size):
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    convert(tmp_path, "raw.csv", "raw.mcap", sink="mcap", batch_size=batch_size)
    convert(tmp_path, "raw.mcap", "back.csv", source="mcap", batch_size=batch_size)
    assert (tmp_path / "back.csv").read_bytes() == RAW_CSV.read_bytes()


def test_raw_columns_in_any_order_come_back_in_that_order(tmp_path):
    rng = np.random.default_rng(5)
    lines = ["t_ns,temp [lsb],mag_x [lsb],mag_y [lsb],mag_z [lsb]"]
    for i in range(500):
        vals = rng.integers(-32768, 32768, 4).tolist()
        lines.append(",".join(map(str, [1000 + i * 20_000_000, *vals])))
    src = tmp_path / "in.csv"
    src.write_text("\n".join(lines) + "\n")
    convert(tmp_path, "in.csv", "o.mcap", sink="mcap")
    convert(tmp_path, "o.mcap", "back.csv", source="mcap")
    assert (tmp_path / "back.csv").read_bytes() == src.read_bytes()


def test_physical_round_trip_within_1e12(tmp_path):
    src = physical_csv(tmp_path / "phys.csv", 3000)
    convert(tmp_path, "phys.csv", "p.mcap", sink="mcap", batch_size=500)
    convert(tmp_path, "p.mcap", "back.csv", source="mcap", batch_size=700)
    assert_close_csv(src, tmp_path / "back.csv")
    # orientation before DCM init is missing (empty cells), as in the input
    first = (tmp_path / "back.csv").read_text().splitlines()[1]
    assert first.endswith("," * 15)


def test_other_physical_units_come_back_in_their_units(tmp_path):
    schema, batch = physical_batch(300, uninit=0)
    units = {"accel": "m/s^2", "gyro": "rad/s", "mag": "gauss"}
    schema = Schema(tuple(f.with_unit(units.get(f.name, f.unit)) for f in schema.fields))
    src = write_csv(tmp_path / "si.csv", schema, batch)
    convert(tmp_path, "si.csv", "si.mcap", sink="mcap")
    convert(tmp_path, "si.mcap", "back.csv", source="mcap")
    assert_close_csv(src, tmp_path / "back.csv")


def test_units_param_converts(tmp_path):
    physical_csv(tmp_path / "p.csv", 100, uninit=0)
    convert(tmp_path, "p.csv", "p.mcap", sink="mcap")
    schema, out, _ = mcap_source(
        tmp_path, tmp_path / "p.mcap", ", units: {accel: m/s^2, gyro: rad/s, mag: T}"
    )
    _, ref = physical_batch(100, uninit=0)
    assert schema["accel"].unit == "m/s^2" and schema["mag"].unit == "T"
    np.testing.assert_allclose(out["accel"], ref["accel"] * 9.80665, rtol=1e-15)
    np.testing.assert_allclose(out["gyro"], np.deg2rad(ref["gyro"]), rtol=1e-15)
    np.testing.assert_allclose(out["mag"], ref["mag"] * 1e-6, rtol=1e-15)
    with pytest.raises(GraphError, match="units: accel cannot be in 'deg/s'"):
        mcap_source(tmp_path, tmp_path / "p.mcap", ", units: {accel: deg/s}")


def test_host_time_is_the_log_time_and_comes_back(tmp_path):
    n = 200
    t = 5_000_000_000 + np.arange(n, dtype=np.int64) * 20_000_000
    host = T0 + np.arange(n, dtype=np.int64) * 20_000_000 + 1234
    raw = np.arange(n * 3, dtype=np.int64).reshape(n, 3) - 300
    schema = Schema(
        (
            Field("t_host_ns", (), "ns", INT),
            canonical_field("accel", "lsb"),
            Field("t_device_ms", (), "ms", INT),
        )
    )
    batch = Batch(t, {"t_host_ns": host, "accel": raw, "t_device_ms": np.arange(n) * 20})
    src = write_csv(tmp_path / "live.csv", schema, batch)
    convert(tmp_path, "live.csv", "live.mcap", sink="mcap")
    with (tmp_path / "live.mcap").open("rb") as f:
        msgs_ = list(make_reader(f).iter_messages())
    assert [m.log_time for _, _, m in msgs_] == host.tolist()
    assert [m.publish_time for _, _, m in msgs_] == t.tolist()
    convert(tmp_path, "live.mcap", "back.csv", source="mcap")
    assert (tmp_path / "back.csv").read_bytes() == src.read_bytes()


# ------------------------------------------------------------ other readers


def test_written_files_decode_in_mcap_and_rosbags(tmp_path):
    physical_csv(tmp_path / "p.csv", 500)
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    convert(tmp_path, "p.csv", "p.mcap", sink="mcap")
    convert(tmp_path, "raw.csv", "raw.mcap", sink="mcap")
    _, ref = physical_batch(500)
    raw_ref = np.loadtxt(RAW_CSV, delimiter=",", skiprows=1, dtype=np.int64)

    seen: dict[str, int] = {}
    for name in ("p.mcap", "raw.mcap"):
        with (tmp_path / name).open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
            assert reader.get_header().profile == "ros2"
            for schema, channel, m in reader.iter_messages():
                store = schema_store(schema.data.decode(), schema.name)
                msg = store.deserialize_cdr(m.data, schema.name)
                i = seen.get(channel.topic, 0)
                seen[channel.topic] = i + 1
                stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                assert m.log_time == m.publish_time == stamp
                if channel.topic == "/imupipe/raw":
                    assert stamp == raw_ref[i, 0]
                    got = [*msg.accel, *msg.gyro, *msg.mag, *msg.mag_ref, msg.temp]
                    assert got == raw_ref[i, 1:].tolist()
                    continue
                assert stamp == int(ref.t_ns[i])
                if channel.topic == "/imu/data":
                    la = msg.linear_acceleration
                    np.testing.assert_allclose(
                        [la.x, la.y, la.z], ref["accel"][i] * 9.80665, rtol=1e-15
                    )
                    av = msg.angular_velocity
                    np.testing.assert_allclose(
                        [av.x, av.y, av.z], np.deg2rad(ref["gyro"][i]), rtol=1e-15
                    )
                    assert (msg.orientation_covariance[0] == -1) == (i < 20)
                elif channel.topic == "/imu/mag":
                    mf = msg.magnetic_field
                    np.testing.assert_allclose([mf.x, mf.y, mf.z], ref["mag"][i] * 1e-6, rtol=1e-15)
                elif channel.topic == "/imu/temperature":
                    assert msg.temperature == ref["temp"][i]
                elif channel.topic == "/imupipe/attitude":
                    if i >= 20:
                        assert msg.dcm.tolist() == ref["dcm"][i].reshape(9).tolist()
                        assert msg.angles.tolist() == ref["angles"][i].tolist()
                    else:
                        assert np.isnan(msg.dcm).all()
    assert seen == {
        "/imu/data": 500,
        "/imu/mag": 500,
        "/imu/temperature": 500,
        "/imupipe/attitude": 500,
        "/imupipe/raw": 3000,
    }

    with AnyReader([tmp_path / "p.mcap"], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        assert counts == {k: 500 for k in seen if k != "/imupipe/raw"}
        for conn, t, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            if conn.topic == "/imupipe/attitude" and t == int(ref.t_ns[100]):
                assert msg.angles2.tolist() == ref["angles2"][100].tolist()


def test_live_sink_flushes_chunks_periodically(tmp_path):
    path = tmp_path / "live.mcap"
    sink = McapSink(McapSinkParams(path=path, flush_interval=0.01), NodeContext("live"))
    schema, batch = physical_batch(100, uninit=0)
    sink.accept({"imu": schema})
    sink.open()
    try:
        sink.write(batch.slice(0, 10), "imu")
        time.sleep(0.05)
        sink.write(batch.slice(10, 20), "imu")  # the flush interval has passed
        part = sink._w.temp_path
        assert part.exists() and not path.exists()
        scan = McapScan(part)
        got = sum(1 for _ in scan)
        assert scan.truncated and got >= 10 * 4  # a crash now keeps these samples
    finally:
        sink.close()
    assert path.exists() and not part.exists()


# -------------------------------------------------------------- foreign files


def _stamps(n: int, period_ns: int, start: int = T0) -> np.ndarray:
    return start + np.arange(n, dtype=np.int64) * period_ns


def _imu_fields(n: int, seed: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    return {"accel": rng.normal(size=(n, 3)), "gyro": rng.normal(size=(n, 3))}


@pytest.mark.parametrize(
    "layout",
    [
        {"chunked": True, "summary": True},
        {"chunked": False, "summary": True},
        {"chunked": True, "summary": False},
        {"chunked": False, "summary": False},
    ],
    ids=["chunked", "unchunked", "chunked-nosummary", "unchunked-nosummary"],
)
def test_foreign_standard_topics_join_latest(tmp_path, layout):
    imu_t = _stamps(400, 10_000_000)  # 100 Hz
    mag_t = _stamps(80, 50_000_000, T0 + 3_000_000)  # 20 Hz, 3 ms after the IMU
    temp_t = _stamps(4, 1_000_000_000)  # 1 Hz
    imu = _imu_fields(400)
    mag = {"mag": np.random.default_rng(2).normal(size=(80, 3)) * 3e-5}
    temp = {"temp": np.array([20.0, 21.0, 22.0, 23.0])}
    path = foreign_mcap(
        tmp_path / "f.mcap",
        {
            "/imu/data_raw": (rc.IMU, imu_t, imu),
            "/imu/mag": (rc.MAG, mag_t, mag),
            "/imu/temperature": (rc.TEMP, temp_t, temp),
        },
        **layout,
    )
    schema, out, result = mcap_source(tmp_path, path, batch_size=64)
    assert schema.names == ["accel", "gyro", "mag", "temp"]
    assert [f.unit for f in schema.fields] == ["g", "deg/s", "uT", "degC"]
    assert out.t_ns.tolist() == imu_t.tolist()
    np.testing.assert_allclose(out["accel"], imu["accel"] / 9.80665, rtol=1e-15)
    np.testing.assert_allclose(out["gyro"], np.rad2deg(imu["gyro"]), rtol=1e-15)
    # mag: the latest message with stamp <= the row's (none before 3 ms)
    idx = np.searchsorted(mag_t, imu_t, "right") - 1
    mask = out.mask("mag")
    assert mask is not None and (mask == (idx >= 0)).all()
    np.testing.assert_allclose(out["mag"][idx >= 0], mag["mag"][idx[idx >= 0]] * 1e6, rtol=1e-15)
    assert out["temp"].tolist() == [20.0 + i // 100 for i in range(400)]
    assert result.report.node_stats["imu"]["rows"] == 400


def test_join_exact_and_max_age(tmp_path):
    imu_t = _stamps(100, 10_000_000)
    mag_t = imu_t[::4]  # same stamps as every 4th IMU message
    mag = {"mag": np.random.default_rng(3).normal(size=(25, 3)) * 1e-5}
    path = foreign_mcap(
        tmp_path / "f.mcap",
        {"/imu/data_raw": (rc.IMU, imu_t, _imu_fields(100)), "/imu/mag": (rc.MAG, mag_t, mag)},
    )
    _, out, _ = mcap_source(tmp_path, path, ", join: exact")
    assert out.mask("mag").tolist() == [i % 4 == 0 for i in range(100)]
    np.testing.assert_allclose(out["mag"][::4], mag["mag"] * 1e6)
    assert np.isnan(out["mag"][1::4]).all()
    _, out, _ = mcap_source(tmp_path, path, ", max_age: 0.015")  # held for 10 ms, not 20
    assert out.mask("mag").tolist() == [i % 4 in (0, 1) for i in range(100)]


def test_several_imus_are_read_one_at_a_time(tmp_path):
    t = _stamps(50, 10_000_000)
    rng = np.random.default_rng(4)
    streams = {}
    for k in (0, 1):
        streams[f"/imu{k}/data_raw"] = (rc.IMU, t, _imu_fields(50, seed=10 + k))
        streams[f"/imu{k}/mag"] = (rc.MAG, t, {"mag": rng.normal(size=(50, 3)) * 1e-5})
    path = foreign_mcap(tmp_path / "two.mcap", streams)
    with pytest.raises(GraphError, match=r"several IMU topics \(/imu0/data_raw, /imu1/data_raw\)"):
        mcap_source(tmp_path, path)
    _, out, result = mcap_source(tmp_path, path, ", imu_topic: /imu1/data_raw")
    assert result.graph.schemas["imu"].metadata["topics"] == ["/imu1/data_raw", "/imu1/mag"]
    np.testing.assert_allclose(out["accel"], streams["/imu1/data_raw"][2]["accel"] / 9.80665)
    np.testing.assert_allclose(out["mag"], streams["/imu1/mag"][2]["mag"] * 1e6)
    _, out, _ = mcap_source(tmp_path, path, ", imu_topic: /imu0/data_raw, mag_topic: ''")
    assert "mag" not in out.columns
    with pytest.raises(GraphError, match=r"has no topic '/imu2/data_raw'.*did you mean"):
        mcap_source(tmp_path, path, ", imu_topic: /imu2/data_raw")
    with pytest.raises(GraphError, match="is a sensor_msgs/msg/MagneticField, not a"):
        mcap_source(tmp_path, path, ", imu_topic: /imu0/mag")


def test_out_of_order_stamps_are_sorted_within_the_window(tmp_path, caplog):
    t = _stamps(300, 10_000_000)
    imu = _imu_fields(300)
    # swap neighbours: log times (file order) follow the stamps but jitter
    perm = np.arange(300)
    perm[1:-1:2], perm[2::2] = perm[2::2].copy(), perm[1:-1:2].copy()
    path = foreign_mcap(
        tmp_path / "jitter.mcap",
        {"/imu/data_raw": (rc.IMU, t[perm], {k: v[perm] for k, v in imu.items()})},
        order="file",
    )
    _, out, _ = mcap_source(tmp_path, path, batch_size=16)
    assert out.t_ns.tolist() == t.tolist()
    np.testing.assert_allclose(out["accel"], imu["accel"] / 9.80665)
    # one message 5 s late (beyond reorder_window): dropped with a warning
    t2 = t.copy()
    late = np.concatenate([np.arange(150), np.arange(151, 300), [150]])
    path = foreign_mcap(
        tmp_path / "late.mcap",
        {"/imu/data_raw": (rc.IMU, t2[late], {k: v[late] for k, v in imu.items()})},
        order="file",
    )
    with caplog.at_level(logging.WARNING):
        _, out, result = mcap_source(tmp_path, path, ", reorder_window: 0.5", batch_size=16)
    assert len(out) == 299 and 150 * 10_000_000 + T0 not in out.t_ns.tolist()
    assert result.report.node_stats["imu"]["late_dropped"] == 1
    assert "out of stamp order and were dropped" in caplog.text


def test_ros1_encoded_mcap(tmp_path):
    t = _stamps(40, 10_000_000)
    imu = _imu_fields(40)
    path = foreign_mcap(tmp_path / "r1.mcap", {"/imu/data_raw": (rc.IMU, t, imu)}, encoding="ros1")
    _, out, _ = mcap_source(tmp_path, path)
    np.testing.assert_allclose(out["gyro"], np.rad2deg(imu["gyro"]))


def test_a_topic_that_never_comes_does_not_hold_everything(tmp_path, caplog):
    """Bounded memory: a declared topic with no messages (no summary to tell) makes the
    merge go on once a queue is full."""
    t = _stamps(3000, 10_000_000)
    path = foreign_mcap(
        tmp_path / "f.mcap",
        {
            "/imu/data_raw": (rc.IMU, t, _imu_fields(3000)),
            "/imu/mag": (rc.MAG, t[:0], {"mag": np.zeros((0, 3))}),
        },
        summary=False,
    )
    inv = mcap_inventory(path)
    plan = ls.plan_read(inv, ls.LogSourceParams(path=path, mag_topic="/imu/mag"))
    merger = ls.StreamMerger(plan, batch_size=100, max_queue=500)
    scan = McapScan(path)
    sizes = []
    with caplog.at_level(logging.WARNING):
        for m in scan:
            if merger.add(m.topic, m.log_time, m.data):
                for b in merger.ready():
                    sizes.append(len(b))
                q = merger._queue["/imu/data_raw"]
                assert q is None or len(q) <= 600
        sizes += [len(b) for b in merger.finish()]
    assert sum(sizes) == 3000
    assert "merging with what has arrived" in caplog.text


def test_no_imu_topics_is_a_clear_error(tmp_path):
    path = tmp_path / "other.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start("ros2", "test")
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        cid = w.register_channel("/chatter", "cdr", sid)
        w.add_message(cid, 1, b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00", 1)
        w.finish()
    with pytest.raises(GraphError, match=r"holds no IMU data \(its topics: /chatter"):
        mcap_source(tmp_path, path)


def test_truncated_file_gives_a_clean_prefix(tmp_path, caplog):
    src = physical_csv(tmp_path / "p.csv", 6000)
    convert(tmp_path, "p.csv", "p.mcap", sink="mcap", extra=", chunk_size: 100000")
    convert(tmp_path, "p.mcap", "full.csv", source="mcap")
    data = (tmp_path / "p.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
    with caplog.at_level(logging.WARNING):
        convert(tmp_path, "cut.mcap", "cut.csv", source="mcap")
    full = (tmp_path / "full.csv").read_text().splitlines()
    cut = (tmp_path / "cut.csv").read_text().splitlines()
    assert 1000 < len(cut) < len(full) and full[: len(cut)] == cut
    assert "truncated" in caplog.text
    assert_close_csv(src, tmp_path / "full.csv")


# ----------------------------------------------------------------------- sink


def test_sink_fields_and_unwritable_fields(tmp_path, caplog):
    physical_csv(tmp_path / "p.csv", 50)
    convert(tmp_path, "p.csv", "sel.mcap", sink="mcap", extra=", fields: [gyro, accel]")
    schema, _, _ = mcap_source(tmp_path, tmp_path / "sel.mcap")
    assert schema.names == ["gyro", "accel"]
    with (tmp_path / "sel.mcap").open("rb") as f:
        assert [c.topic for c in make_reader(f).get_summary().channels.values()] == [
            "/imu/data_raw"
        ]
    with pytest.raises(GraphError, match=r"fields \['nope'\] are not in its input"):
        convert(tmp_path, "p.csv", "x.mcap", sink="mcap", extra=", fields: [nope]")
    # mag in arbitrary units has no ROS topic
    lines = ["t_ns,mag_x [au],mag_y [au],mag_z [au],accel_x [g],accel_y [g],accel_z [g]"]
    lines += [f"{i},1.5,2.5,3.5,0.0,0.0,1.0" for i in range(10)]
    (tmp_path / "au.csv").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING):
        convert(tmp_path, "au.csv", "au.mcap", sink="mcap")
    assert "not written: mag [au]" in caplog.text
    with pytest.raises(GraphError, match=r"cannot write mag \[au\]"):
        convert(tmp_path, "au.csv", "au.mcap", sink="mcap", extra=", fields: [mag, accel]")


def test_sink_refuses_to_overwrite_its_input(tmp_path):
    shutil.copy(RAW_CSV, tmp_path / "raw.csv")
    convert(tmp_path, "raw.csv", "raw.mcap", sink="mcap")
    before = (tmp_path / "raw.mcap").read_bytes()
    with pytest.raises(GraphError, match="refusing to overwrite"):
        convert(tmp_path, "raw.mcap", "raw.mcap", source="mcap", sink="mcap")
    assert (tmp_path / "raw.mcap").read_bytes() == before


def test_missing_file_is_a_build_error(tmp_path):
    with pytest.raises(GraphError, match="no such file"):
        mcap_source(tmp_path, tmp_path / "nope.mcap")
