"""The ``serial`` source plugin inside real graphs, against real pseudo-terminals.

The emulator (:class:`imupipe.serial.PtyEmulator`) plays the board on a pty in this
process; the graph runs in-process through :mod:`imupipe.testing` (the subprocess CLI
tests are in tests/cli/test_record_emulate.py).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from imupipe.errors import GraphError, Interrupted, NodeError
from imupipe.serial import Faults, PtyEmulator, make_parser
from imupipe.serial.emulator import encode_units
from imupipe.testing import build_yaml, run_yaml
from tests.serial.records import attitude_records, raw_records

RAW_FIELDS = ("accel", "temp", "gyro", "mag", "mag_ref")


def graph(port: str, sink: str = "{plugin: memory}", **params) -> str:
    extra = "".join(f", {k}: {v}" for k, v in params.items())
    return (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: serial, port: '{port}'{extra}}}}}\n"
        f"sinks: {{out: {sink[:-1]}, inputs: [imu]}}}}\n"
    )


def read_csv(path):
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = np.array([[int(x) for x in line.split(",")] for line in lines[1:]], dtype=np.int64)
    return header, rows.reshape(-1, len(header))


def raw_columns(header, rows) -> dict:
    def col(name):
        return rows[:, header.index(name)]

    def vec(name):
        return np.stack([col(f"{name}_{a} [lsb]") for a in "xyz"], axis=1)

    return {
        "t_ns": rows[:, 0],
        "t_device_ms": col("t_device_ms [ms]"),
        "accel": vec("accel"),
        "temp": col("temp [lsb]"),
        "gyro": vec("gyro"),
        "mag": vec("mag"),
        "mag_ref": vec("mag_ref"),
    }


# ------------------------------------------------------------------ build time


@pytest.mark.parametrize("dialect", ["raw", "thesis", "stock-ascii", "stock-binary"])
def test_schema_comes_from_the_dialect_without_opening_the_port(tmp_path, dialect):
    g = build_yaml(graph("/dev/does-not-exist", dialect=dialect), tmp_path)
    schema = g.schemas["imu"]
    want = [c.name for c in make_parser(dialect).columns]
    assert schema.names == want and "t_host_ns" in schema.names
    md = schema.metadata
    assert md["port"] == "/dev/does-not-exist" and md["dialect"] == dialect
    assert md["baud"] == (38400 if dialect.startswith("stock") else 115200)
    assert md["device_time"] is (dialect == "raw")
    if dialect == "raw":
        assert schema["accel"].unit == "lsb" and schema["accel"].dtype == np.int64
    src = g.nodes["imu"]
    assert src.reader._port is None  # nothing opened at build time
    g.close_all()


def test_bad_parameters_are_reported_with_positions(tmp_path):
    with pytest.raises(GraphError) as ei:
        build_yaml(graph("/dev/x", dialect="rwa", backoff="[2, 1]", count=0), tmp_path)
    text = str(ei.value)
    assert "graph.yaml:2:" in text and "parameter 'dialect'" in text
    assert "backoff" in text and "count" in text


def test_auto_detection_failure_is_a_graph_problem(tmp_path):
    with pytest.raises(GraphError) as ei:
        build_yaml(graph("/dev/does-not-exist", dialect="auto"), tmp_path)
    assert "source 'imu'" in str(ei.value) and "cannot open serial port" in str(ei.value)


@pytest.mark.parametrize("dialect", ["raw", "thesis", "stock-ascii", "stock-binary"])
def test_auto_detects_at_build_time_and_keeps_every_byte(tmp_path, dialect):
    rec = raw_records(40) if dialect == "raw" else attitude_records(40)
    with PtyEmulator(rec, dialect, speed=None) as emu:
        g = build_yaml(graph(emu.path, dialect="auto", count=40), tmp_path)
        assert g.schemas["imu"].metadata["dialect"] == dialect
        assert g.schemas["imu"].names == [c.name for c in make_parser(dialect).columns]
        from imupipe.pipeline.executor import run_graph

        run_graph(g)
    out = _memory_output(g)
    assert len(out) == 40
    if dialect == "raw":
        assert (out.columns["accel"] == rec["accel"]).all()
    else:
        np.testing.assert_allclose(out.columns["angles"][:, 1], rec["angles"][:, 1], atol=0.0101)


def _memory_output(g):
    from imupipe.testing import Result

    return Result(g, None).output("out")


# ------------------------------------------------------------------ dialects


PUBLISHED = [
    b"!!!VER:1.9,RLL:-0.52,PCH:0.06,YAW:80.24,IMUH:253,MGX:44,MGY:-254,MGZ:-257,MGH:80.11,"
    b"LAT:-412937350,LON:1732472000,ALT:14,COG:116,SOG:0,FIX:1,SAT:5,TOW:22504700***\r\n",
    b"!!!VER:1.9, RLL:-0.50,PCH:0.07,YAW:80.26,IMUH:253,MGX:45,MGY:-253,MGZ:-257,MGH:80.13,"
    b"TOW:22504820***\r\n",
]
CHATTER = [
    b"???Welcome to ArduIMU***\r\n",
    b"!!!INT:1***\r\n",
    b"!!!ADC:512,510,509***\r\n",
    b"-12\r\n",
    b"$PMTK220,200*2C\r\n$PGCMD,16,0,0,0,0,0*6A\r\n",
]
PPP = b"PPPpTm:20002,mLc:1000,DtM:21,gsc:0,adc:0,rsc:0,rbc:0,gms:5,imu:253,***"


def test_stock_ascii_published_lines_with_debug_and_glued_reports(tmp_path):
    rng = np.random.default_rng(3)
    units, which = [], []
    for i in range(300):
        pre = b"".join(CHATTER[k] for k in rng.choice(len(CHATTER), rng.integers(0, 3)))
        glued = PPP if i % 7 == 3 else b""  # no newline: glued to the front of the line
        units.append(pre + glued + PUBLISHED[i % 2])
        which.append(i % 2)
    which = np.array(which)
    with PtyEmulator(dialect="stock-ascii", units=units, speed=None) as emu:
        r = run_yaml(graph(emu.path, dialect="stock-ascii", count=300), tmp_path)
    out = r.output("out")
    assert len(out) == 300
    first = which == 0
    np.testing.assert_allclose(out.columns["rpy_ned"][first], [[-0.52, 0.06, 80.24]] * first.sum())
    np.testing.assert_allclose(out.columns["angles"][first], [[0.52, 0.06, 80.24]] * first.sum())
    np.testing.assert_allclose(out.columns["rpy_ned"][~first][:, 2], 80.26)
    assert out.present["gps_lat"].tolist() == first.tolist()
    np.testing.assert_allclose(out.columns["gps_lat"][first], -41.293735)
    np.testing.assert_allclose(out.columns["gps_lon"][first], 173.2472)
    np.testing.assert_allclose(out.columns["mag"][0], [-44, -254, 257])
    assert (out.columns["imu_health"] == 253).all()
    st = r.report.node_stats["imu"]
    assert st["frames_ok"] == 300 and st["ignored_lines"] > 100
    assert st["firmware_version"] == "1.9"
    assert r.graph.schemas["imu"].metadata["baud"] == 38400


def test_stock_binary_frames_with_noise(tmp_path):
    n = 600
    rec = attitude_records(n, seed=4)
    lat = np.full(n, np.nan)
    lat[::40] = -41.293735
    rec.update(gps_lat=lat, gps_lon=np.full(n, 173.2472), gps_tow_ms=np.arange(n) * 20.0)
    faults = Faults(seed=5, garbage_prob=0.3, bitflip_prob=0.05, truncate_prob=0.05)
    with PtyEmulator(rec, "stock-binary", speed=None, faults=faults) as emu:
        expected = np.flatnonzero(emu.truth.status == "intact")  # known before sending
        r = run_yaml(graph(emu.path, dialect="stock-binary", count=len(expected)), tmp_path)
    intact = emu.truth.intact()
    assert intact.tolist() == expected.tolist()
    out = r.output("out")
    assert len(out) == len(intact) and len(emu.truth.corrupted()) > 20
    gps = out.columns["msg_id"] == 3
    assert (intact[gps] % 40 == 0).all() and gps.sum() == (intact % 40 == 0).sum()
    want = np.trunc(rec["angles"][intact] * [-1, 1, 1] * 100) / 100
    np.testing.assert_allclose(out.columns["rpy_ned"][~gps], want[~gps], atol=1e-9)
    assert out.present["angles"].tolist() == (~gps).tolist()
    np.testing.assert_allclose(out.columns["gps_lat"][gps], -41.293735)
    st = r.report.node_stats["imu"]
    assert st["frames_ok"] == len(intact) and st["bad_checksum"] > 0 and st["resyncs"] > 0


def test_thesis_header_status_goes_into_the_stats(tmp_path):
    rec = attitude_records(30, seed=6)
    with PtyEmulator(rec, "thesis", speed=None, mag_ok=False) as emu:
        r = run_yaml(graph(emu.path, dialect="thesis", count=30), tmp_path)
    assert len(r.output("out")) == 30
    st = r.report.node_stats["imu"]
    assert st["gyro_ok"] is True and st["mag_status"] == "error"
    assert r.graph.nodes["imu"].metadata["mag_ok"] is False


# ------------------------------------------------------------------ disconnects, limits


def test_hangup_then_reconnect_loses_nothing_through_a_csv_sink(tmp_path):
    rec = raw_records(500, seed=7)
    faults = Faults(hangups={200: 0.3, 350: 0.05})
    with PtyEmulator(rec, "raw", speed=None, faults=faults) as emu:
        r = run_yaml(
            graph(emu.path, "{plugin: csv, path: out.csv}", count=500, backoff="[0.02, 0.1]"),
            tmp_path,
        )
    assert emu.hangups_done == 2
    header, rows = read_csv(tmp_path / "out.csv")
    got = raw_columns(header, rows)
    assert len(rows) == 500
    for k in RAW_FIELDS:
        assert (got[k] == rec[k]).all(), k
    assert (got["t_ns"] == rec["t_ns"]).all()
    st = r.report.node_stats["imu"]
    assert st["reconnects"] == 2 and st["disconnects"] == 2 and st["gap_s"] >= 0.3
    assert st["frames_ok"] == 500 and st["bad_checksum"] == 0


def test_count_ends_cleanly_with_the_sink_flushed(tmp_path):
    rec = raw_records(2000, seed=8)
    with PtyEmulator(rec, "raw", speed=None) as emu:
        run_yaml(graph(emu.path, "{plugin: csv, path: out.csv}", count=123), tmp_path)
    header, rows = read_csv(tmp_path / "out.csv")
    got = raw_columns(header, rows)
    assert len(rows) == 123 and (got["accel"] == rec["accel"][:123]).all()
    assert not list(tmp_path.glob(".*.part"))


def test_duration_ends_cleanly_with_the_sink_flushed(tmp_path):
    rec = raw_records(3000, seed=9)  # 60 s of data, sent at 10x
    with PtyEmulator(rec, "raw", speed=10.0) as emu:
        t0 = time.monotonic()
        run_yaml(graph(emu.path, "{plugin: csv, path: out.csv}", duration=0.6), tmp_path)
        elapsed = time.monotonic() - t0
    header, rows = read_csv(tmp_path / "out.csv")
    got = raw_columns(header, rows)
    assert elapsed >= 0.55  # ran at least the duration (no upper bound: the load varies)
    assert 1 <= len(rows) < 3000  # stopped before the recording ended
    assert (got["accel"] == rec["accel"][: len(rows)]).all()  # a clean prefix
    assert not list(tmp_path.glob(".*.part"))


def test_reconnect_false_ends_with_an_error_and_the_sink_closed(tmp_path):
    rec = raw_records(300, seed=10)
    with (
        PtyEmulator(rec, "raw", speed=None, faults=Faults(hangups={120: 5.0})) as emu,
        pytest.raises(NodeError) as ei,
    ):
        run_yaml(graph(emu.path, "{plugin: csv, path: out.csv}", reconnect="false"), tmp_path)
    assert ei.value.exit_code == 1 and "disconnected" in str(ei.value)
    assert "node 'imu'" in str(ei.value)
    # a failed run: what was received is kept under the temporary name, said in the log
    assert not (tmp_path / "out.csv").exists()
    (kept,) = tmp_path.glob(".out.csv.*.part")
    header, rows = read_csv(kept)
    assert len(rows) == 120
    assert (raw_columns(header, rows)["gyro"] == rec["gyro"][:120]).all()


def test_timeout_names_the_baud_rate_and_the_dialect(tmp_path):
    _, units = encode_units(attitude_records(200), "stock-ascii")
    with (
        PtyEmulator(dialect="stock-ascii", units=units, speed=5.0) as emu,
        pytest.raises(NodeError) as ei,
    ):
        run_yaml(graph(emu.path, dialect="raw", baud=57600, timeout=0.4), tmp_path)
    msg = str(ei.value)
    assert ei.value.exit_code == 1
    assert "57600 baud" in msg and "'raw'" in msg and "wrong baud rate" in msg


def test_decimal_text_firmware_bug_is_a_clear_error(tmp_path):
    from imupipe.serial.frames import fletcher8

    units = []
    for i in range(20):
        body = bytes([6, 2]) + np.array([i, -i, 2 * i], "<i2").tobytes()
        units.append(b"DIYd" + "".join(str(x) for x in body + bytes(fletcher8(body))).encode())
    with (
        PtyEmulator(dialect="stock-binary", units=units, speed=None) as emu,
        pytest.raises(NodeError) as ei,
    ):
        run_yaml(graph(emu.path, dialect="stock-binary"), tmp_path)
    assert ei.value.exit_code == 1 and "decimal" in str(ei.value)


def test_keyboard_interrupt_forwards_everything_received(tmp_path, monkeypatch):
    """A KeyboardInterrupt inside the reader: the samples it held reach the sink."""
    from imupipe.pipeline.executor import run_graph

    rec = raw_records(80, seed=11)
    with PtyEmulator(rec, "raw", speed=None) as emu:
        g = build_yaml(
            graph(emu.path, "{plugin: csv, path: out.csv}", latency=30, timeout=30), tmp_path
        )
        reader = g.nodes["imu"].reader
        real_read = reader._read

        def read():
            if reader._pending_n >= 80:  # everything parsed, nothing yielded yet
                raise KeyboardInterrupt
            return real_read()

        monkeypatch.setattr(reader, "_read", read)
        with pytest.raises(Interrupted):
            run_graph(g)
    header, rows = read_csv(tmp_path / "out.csv")
    assert len(rows) == 80 and (raw_columns(header, rows)["mag"] == rec["mag"]).all()
    assert not list(tmp_path.glob(".*.part"))


def test_batches_are_at_most_batch_size(tmp_path):
    rec = raw_records(1000, seed=12)
    with PtyEmulator(rec, "raw", speed=None) as emu:
        r = run_yaml(graph(emu.path, count=1000, latency=5), tmp_path, batch_size=64)
    sizes = [len(b) for _, b in r.received("out")]
    assert sum(sizes) == 1000 and max(sizes) <= 64
    assert (r.output("out").columns["temp"] == rec["temp"]).all()


def test_a_cut_short_frame_whose_checksum_matches_by_chance_is_refused():
    """A frame with a dropped byte borrows the next frame's 'D', and its Fletcher checksum
    matches by chance (1 in 65536; found by the noise test): the genuine frame that
    starts inside it wins, however the bytes are split into reads."""
    from imupipe.serial.dialects import RawParser, SampleChunk

    cut = bytes.fromhex(
        "444959641e10207600006d424737d544faf43e5b686a71d3b0f38140dfc90f9d91f217aca5"
    )
    good = bytes.fromhex(
        "444959641e10347600001752863cbe51d7cc92a30d8edd428dd98380b1dfdaa15a64e415cfe4"
    )
    data = cut + good
    for step in (1, 5, 37, 38, len(data)):
        p = RawParser()
        parts = [p.feed(data[i : i + step], 0) for i in range(0, len(data), step)]
        c = SampleChunk.concat([*parts, p.finish()])
        assert c.columns["t_device_ms"].tolist() == [0x7634], step
        assert p.stats.frames_ok == 1 and p.stats.bad_checksum == 1


def test_the_example_graph_runs_on_an_emulated_board(tmp_path):
    from imupipe.pipeline.build import build_graph
    from imupipe.pipeline.executor import run_graph
    from imupipe.pipeline.graph import load_graph
    from tests.conftest import REPO

    rec = raw_records(100, seed=13)
    out = tmp_path / "out.csv"
    with PtyEmulator(rec, "raw", speed=None) as emu:
        spec = load_graph(
            REPO / "examples" / "serial_to_csv.yaml",
            [f"sources.imu.port={emu.path}", "sources.imu.count=100", f"sinks.out.path={out}"],
        )
        run_graph(build_graph(spec))
    header, rows = read_csv(out)
    assert (raw_columns(header, rows)["mag_ref"] == rec["mag_ref"]).all()


def test_a_silent_board_does_not_block_the_other_sources(tmp_path):
    """The executor polls its sources in turn on one thread: a source waiting for data
    must hand control back (empty batches), or the other board would not be read."""
    rec = raw_records(100, seed=14)
    with (
        PtyEmulator(rec, "raw", speed=None, faults=Faults(pauses={0: 60.0})) as silent,
        PtyEmulator(rec, "raw", speed=None) as talking,
    ):
        t0 = time.time_ns()
        r = run_yaml(
            "imupipe: 1\n"
            f"sources: {{a: {{plugin: serial, port: '{silent.path}', duration: 1.2, timeout: null}},\n"
            f"          b: {{plugin: serial, port: '{talking.path}', count: 100}}}}\n"
            "sinks: {oa: {plugin: memory, inputs: [a]}, ob: {plugin: memory, inputs: [b]}}\n",
            tmp_path,
        )
    b = r.output("ob")
    assert len(r.output("oa")) == 0 and len(b) == 100
    assert (b.columns["accel"] == rec["accel"]).all()
    assert b.columns["t_host_ns"][0] - t0 < 0.8e9  # read while 'a' was still waiting
