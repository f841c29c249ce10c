"""Dialect parsers fed directly (no pty): framing rules, ignore rules, properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from imupipe.serial.dialects import (
    DecimalTextFirmwareError,
    RawParser,
    SampleChunk,
    StockAsciiParser,
    StockBinaryParser,
    ThesisParser,
    detect,
    make_parser,
    parse_bytes,
)
from imupipe.serial.emulator import arduino_float, encode_units, thesis_block, thesis_header
from imupipe.serial.frames import encode_frame, encode_raw_records, fletcher8
from imupipe.serial.port import DeviceClock

PUBLISHED = (
    b"!!!VER:1.9,RLL:-0.52,PCH:0.06,YAW:80.24,IMUH:253,MGX:44,MGY:-254,MGZ:-257,MGH:80.11,"
    b"LAT:-412937350,LON:1732472000,ALT:14,COG:116,SOG:0,FIX:1,SAT:5,TOW:22504700***"
)


def feed_all(parser, data: bytes, step: int = 7) -> SampleChunk:
    out = [parser.feed(data[i : i + step], i) for i in range(0, len(data), step)]
    out.append(parser.finish())
    return SampleChunk.concat(out)


def raw_frames(n, seed=0):
    rng = np.random.default_rng(seed)
    rec = {k: rng.integers(-32768, 32768, (n, 3)) for k in ("accel", "gyro", "mag", "mag_ref")}
    rec["temp"] = rng.integers(-32768, 32768, n)
    rec["t_device_ms"] = np.arange(n) * 20
    data = encode_raw_records(rec)
    return rec, [data[i * 38 : (i + 1) * 38] for i in range(n)]


# ------------------------------------------------------------------ raw


def test_raw_byte_by_byte_and_columns():
    rec, frames = raw_frames(50)
    c = feed_all(RawParser(), b"".join(frames), step=1)
    assert len(c) == 50
    for k in ("accel", "gyro", "mag", "mag_ref", "temp"):
        assert c.columns[k].dtype == np.int64
        assert (c.columns[k] == rec[k]).all()
    assert (c.columns["t_device_ms"] == rec["t_device_ms"]).all()


def test_raw_rescans_after_the_D_of_a_failed_frame():
    _, frames = raw_frames(4)
    truncated = frames[0][:20]  # a cut-off frame, the next one starts inside its span
    fake = b"DIYd\x1e\x10" + b"\x00" * 5  # a false preamble in garbage
    flipped = bytearray(frames[2])
    flipped[10] ^= 0x04
    data = truncated + frames[1] + fake + bytes(flipped) + b"xDIY" + frames[3]
    p = RawParser()
    c = feed_all(p, data, step=5)
    assert c.columns["t_device_ms"].tolist() == [20, 60]
    assert p.stats.frames_ok == 2
    assert p.stats.bad_checksum == 3  # truncated+next, fake+flipped, flipped
    assert p.stats.bytes_skipped == len(data) - 2 * 38


def test_raw_truncated_frame_at_end_of_stream_hides_a_frame():
    _, frames = raw_frames(2)
    data = b"DIYd\x1e\x10\x01\x02" + frames[1]  # header claims 38 bytes, only 8 + 38 arrive
    p = RawParser()
    c = SampleChunk.concat([p.feed(data, 0), p.finish()])
    assert c.columns["t_device_ms"].tolist() == [20]


def test_raw_resync_counts():
    _, frames = raw_frames(3)
    p = RawParser()
    feed_all(p, b"junk" + frames[0] + b"noise" + frames[1] + frames[2] + b"tail")
    assert p.stats.resyncs == 2  # lost sync twice after the first good frame
    assert p.stats.bytes_skipped == 4 + 5 + 4


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.binary(max_size=40).map(lambda b: b.replace(b"D", b"d")),
            st.integers(0, 2**32 - 1),
        ),
        min_size=1,
        max_size=30,
    ),
    st.binary(max_size=40).map(lambda b: b.replace(b"D", b"d")),
    st.lists(st.integers(1, 64), min_size=1, max_size=8),
)
def test_property_every_valid_frame_recovered(pairs, tail, steps):
    rng = np.random.default_rng(len(pairs))
    data = bytearray()
    want = []
    garbage = len(tail)
    for g, ms in pairs:
        payload = ms.to_bytes(4, "little") + rng.integers(0, 256, 26, dtype=np.uint8).tobytes()
        data += g + encode_frame(0x10, payload)
        want.append(ms)
        garbage += len(g)
    data += tail
    p = RawParser()
    out, i, k = [], 0, 0
    while i < len(data):
        s = steps[k % len(steps)]
        out.append(p.feed(bytes(data[i : i + s]), i))
        i, k = i + s, k + 1
    out.append(p.finish())
    c = SampleChunk.concat(out)
    assert c.columns["t_device_ms"].tolist() == want
    assert p.stats.bytes_skipped == garbage


@settings(max_examples=80, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=20),
            st.just(b"DIYd"),
            st.just(b"DIYd\x1e\x10"),
            st.just(b"DIYd\x06\x02"),
            st.just(b"DIYd12345678"),
            st.builds(lambda p: encode_frame(0x10, p), st.binary(min_size=30, max_size=30)),
            st.builds(lambda p: encode_frame(0x02, p), st.binary(min_size=6, max_size=6)),
        ),
        max_size=25,
    ),
    st.booleans(),
)
def test_python_and_numpy_classifiers_agree(parts, final):
    buf = b"".join(parts)
    cands, i = [], buf.find(b"DIYd")
    while i != -1:
        cands.append(i)
        i = buf.find(b"DIYd", i + 1)
    for cls in (RawParser, StockBinaryParser):
        p = cls()
        few = p._classify_few(buf, cands, final)
        arr = np.frombuffer(buf, np.uint8)
        many = p._classify(arr, np.asarray(cands, dtype=np.int64), final).tolist()
        assert few == many


def test_raw_parser_reads_every_frame_of_a_long_stream():
    # the speed of this loop is measured in bench/, not asserted here
    rec, _ = raw_frames(20000)
    data = encode_raw_records(rec)
    p = RawParser()
    for i in range(0, len(data), 4096):
        p.feed(data[i : i + 4096], 0)
    assert p.stats.frames_ok == 20000


# ------------------------------------------------------------------ stock binary


def _decimal_text_frame(msg_id: int, payload: bytes) -> bytes:
    body = bytes([len(payload), msg_id]) + payload
    a, b = fletcher8(body)
    return b"DIYd" + "".join(str(x) for x in body + bytes([a, b])).encode()


def test_stock_binary_attitude_gps_perf():
    att = encode_frame(0x02, np.array([1234, -567, -17999], "<i2").tobytes())
    gps = encode_frame(
        0x03,
        np.array([1732472000, -412937350], "<i4").tobytes()
        + np.array([14, 250, 11600], "<i2").tobytes()
        + np.array([22504700], "<u4").tobytes()
        + bytes([253]),
    )
    perf = encode_frame(0x0A, bytes(17))
    p = StockBinaryParser()
    c = feed_all(p, b"ArduIMU start-up text\r\n" + att + perf + gps + att, step=3)
    assert len(c) == 3 and p.stats.frames_skipped == 1
    assert c.columns["msg_id"].tolist() == [2, 3, 2]
    np.testing.assert_allclose(c.columns["rpy_ned"][0], [12.34, -5.67, -179.99])
    np.testing.assert_allclose(c.columns["angles"][0], [-12.34, -5.67, -179.99])
    assert c.present["angles"].tolist() == [True, False, True]
    assert c.present["gps_lat"].tolist() == [False, True, False]
    assert c.columns["gps_lat"][1] == pytest.approx(-41.293735)
    assert c.columns["gps_lon"][1] == pytest.approx(173.2472)
    assert c.columns["gps_sog_mps"][1] == 2.5 and c.columns["gps_cog_deg"][1] == 116.0
    assert c.columns["gps_tow_ms"][1] == 22504700 and c.columns["imu_health"][1] == 253


def test_stock_binary_unknown_id_resumes_after_D():
    good = encode_frame(0x02, bytes(6))
    bogus = b"DIYd\x06\x07" + good  # unknown id 7: resume at the byte after its 'D'
    p = StockBinaryParser()
    c = feed_all(p, bogus)
    assert len(c) == 1 and p.stats.unknown_id == 1


@pytest.mark.parametrize("dialect", ["stock-binary", "raw", "auto"])
def test_decimal_text_bug_is_reported(dialect):
    frames = b"".join(
        _decimal_text_frame(0x02, np.array([i, -i, 3 * i], "<i2").tobytes()) for i in range(10)
    )
    p = make_parser(dialect)
    with pytest.raises(DecimalTextFirmwareError) as ei:
        feed_all(p, b"start\r\n" + frames, step=11)
    msg = str(ei.value)
    assert "decimal" in msg and "Arduino 1.0" in msg and "PRINT_BINARY" in msg


# ------------------------------------------------------------------ stock ascii


def test_stock_ascii_published_line_and_ignore_rules():
    lines = [
        b"\xff\x00garbage",
        b"???Welcome...***",
        b"???You are using Hardware Version 2...***",
        b"!!!INT:1***",
        b"!!!ADC:512,510,509***",
        b"27",
        b"-3",
        b"4096",
        b"$PMTK220,200*2C",
        b"$PGCMD,16,0,0,0,0,0*6A",
        PUBLISHED,
        b"PPPpTm:20002,mLc:1000,DtM:21,gsc:0,adc:0,rsc:0,rbc:0,gms:5,imu:253,***"
        b"!!!VER:1.9, RLL:-250.31, PCH:190.00,YAW:-3.50,IMUH:253,FOO:12,TOW:0***",
        b"!!!VER:1.9.8,AN0:-1.25,AN1:2.00,AN2:0.50,AN3:10.00,AN4:-20.00,AN5:4096.00,"
        b"EX0:10000000,EX1:0,EX2:0,EX3:0,EX4:10000000,EX5:0,EX6:0,EX7:0,EX8:10000000,"
        b"RLL:0.00,PCH:0.00,YAW:0.00,IMUH:253,TOW:0***",
        b"!!!VER:1.9,RLL:1.00,PCH:2.0",  # cut short: rejected
    ]
    p = StockAsciiParser()
    c = feed_all(p, b"\r\n".join(lines) + b"\r\n", step=13)
    assert len(c) == 3
    a = c.columns
    np.testing.assert_allclose(a["rpy_ned"][0], [-0.52, 0.06, 80.24])
    np.testing.assert_allclose(a["angles"][0], [0.52, 0.06, 80.24])
    np.testing.assert_allclose(a["mag"][0], [-44, -254, 257])
    assert a["mag_heading_deg"][0] == 80.11 and a["imu_health"][0] == 253
    assert a["gps_lat"][0] == pytest.approx(-41.293735)
    assert a["gps_lon"][0] == pytest.approx(173.2472)
    assert (a["gps_alt_m"][0], a["gps_cog_deg"][0], a["gps_sog_mps"][0]) == (14, 116, 0)
    assert (a["gps_fix"][0], a["gps_sat"][0], a["gps_tow_ms"][0]) == (1, 5, 22504700)
    # glued PPP report, spaces after commas, no range check, unknown key
    np.testing.assert_allclose(a["rpy_ned"][1], [-250.31, 190.0, -3.5])
    assert p.stats.unknown_keys == {"FOO": 1}
    assert c.present["gps_lat"].tolist() == [True, False, False]
    # AN -> sensor axes, EX -> imupipe DCM (identity stays identity)
    np.testing.assert_allclose(a["gyro"][2], [-1.25, -2.0, -0.5])
    np.testing.assert_allclose(a["accel"][2], [-10.0, -20.0, 4096.0])
    np.testing.assert_allclose(a["dcm"][2], np.eye(3))
    assert c.present["dcm"].tolist() == [False, False, True]
    assert p.metadata["firmware_version"] == "1.9.8"
    assert p.stats.bad_lines == 1
    assert p.stats.ignored_lines == 10


def test_stock_ascii_frame_conversion_is_consistent(sh):
    """The firmware's own Euler formulas on EX give RLL/PCH/YAW; imupipe's formula 1 on
    the converted dcm gives the converted angles."""
    rec = sh.attitude_records(200, seed=5)
    _, units = encode_units(rec, "stock-ascii")
    c = parse_bytes(b"".join(units), "stock-ascii")
    ex = (
        np.array(
            [
                [float(kv.split(b":")[1]) for kv in u.split(b",") if kv.startswith(b"EX")]
                for u in units
            ]
        ).reshape(-1, 3, 3)
        * 1e-7
    )
    stock = np.degrees(
        np.column_stack(
            [
                np.arctan2(ex[:, 2, 1], ex[:, 2, 2]),
                -np.arcsin(ex[:, 2, 0]),
                np.arctan2(ex[:, 1, 0], ex[:, 0, 0]),
            ]
        )
    )
    np.testing.assert_allclose(stock, c.columns["rpy_ned"], atol=0.006)
    d = c.columns["dcm"]
    f1 = np.degrees(
        np.column_stack(
            [
                np.arctan2(-d[:, 1, 2], d[:, 2, 2]),
                np.arcsin(d[:, 0, 2]),
                np.arctan2(-d[:, 0, 1], d[:, 0, 0]),
            ]
        )
    )
    np.testing.assert_allclose(f1, c.columns["angles"], atol=0.006)
    np.testing.assert_allclose(c.columns["angles"], rec["angles"], atol=0.006)


# ------------------------------------------------------------------ thesis


def test_arduino_float_printing():
    assert arduino_float(-0.001, 2) == "-0.00"
    assert arduino_float(1.005, 2) in ("1.00", "1.01")
    assert arduino_float(2.5, 0) == "3"
    assert arduino_float(float("nan")) == "nan"
    assert arduino_float(float("-inf")) == "inf"
    assert arduino_float(5e9) == "ovf" and arduino_float(-5e9) == "ovf"
    assert arduino_float(0.5, 10) == "0.5000000000"


@pytest.mark.parametrize("mag_ok,status", [(True, "ok"), (False, "error"), (None, "missing")])
def test_thesis_header_and_blocks(sh, mag_ok, status):
    rec = sh.attitude_records(5, seed=2)
    data = thesis_header(mag_ok) + b"".join(
        thesis_block(rec["dcm"][i], rec["angles"][i], rec["angles2"][i]) for i in range(5)
    )
    p = ThesisParser()
    c = feed_all(p, data, step=17)
    assert len(c) == 5
    assert p.metadata["gyro_ok"] is True
    assert p.metadata["mag_ok"] is (status == "ok")
    assert p.metadata["mag_status"] == status
    tokens = [t for blk in data.split(b"Formula 2")[:-1] for t in blk.split(b"|")[-6::2]]
    assert len(tokens) == 15
    np.testing.assert_allclose(c.columns["dcm"], rec["dcm"], atol=1e-6)
    np.testing.assert_allclose(c.columns["angles"], rec["angles"], atol=0.0051)


def test_thesis_values_are_the_printed_digits_and_specials():
    block = (
        b"\t\r\n|0.1234567890\t-0.0000000001\tnan|\r\n|inf\tovf\t1.0000000000|\r\n"
        b"|-0.5000000000\t0.5000000000\t0.0000000000|\r\n"
        b"Formula 1:\t[-0.00\t\t12.34\t\t-179.99\t]\r\nFormula 2:\t[1.00\t\tnan\t\t3.00\t]\r\n"
    )
    p = ThesisParser()
    c = feed_all(p, block * 2, step=5)
    assert len(c) == 2
    d = c.columns["dcm"][0]
    assert d[0, 0] == 0.1234567890 and d[0, 1] == -0.0000000001 and np.isnan(d[0, 2])
    assert d[1, 0] == np.inf and np.isnan(d[1, 1])
    assert c.columns["angles"][0].tolist()[1:] == [12.34, -179.99]
    assert np.signbit(c.columns["angles"][0][0])
    assert p.stats.nonfinite_values == 2 * 4


def test_thesis_rejects_damaged_lines():
    good = thesis_block(np.eye(3), np.zeros(3), np.ones(3))
    rows = good.split(b"\r\n")
    damaged = [
        good.replace(b"0.0000000000\t", b"0.000000000\t", 1),  # a dropped digit
        good[: good.index(b"Formula 1") - 5] + good[good.index(b"Formula 1") :],  # cut row
        good.replace(b"\t]\r\nFormula 2", b"\t\r\nFormula 2"),  # damaged Formula 1
        b"\r\n".join(rows[:5]) + b"\r\n",  # no Formula 2
    ]
    p = ThesisParser()
    c = feed_all(p, good + b"".join(damaged) + good)
    assert len(c) == 2
    assert p.stats.bad_lines >= 2 and p.stats.incomplete_blocks >= 3


# ------------------------------------------------------------------ auto / clock


@pytest.mark.parametrize("dialect", ["raw", "thesis", "stock-ascii", "stock-binary"])
def test_detect(sh, dialect):
    rec = sh.raw_records(20) if dialect == "raw" else sh.attitude_records(20)
    pre, units = encode_units(rec, dialect)
    data = b"\x00\xffjunk\r\n" + pre + b"".join(units)
    assert detect(data)[0] == dialect
    p = make_parser("auto")
    c = feed_all(p, data, step=9)
    assert p.dialect == dialect and len(c) == 20


def test_device_clock_unwraps_and_handles_resets(events):
    clk = DeviceClock(nominal_period_ns=20_000_000, on_event=events)
    wrap = 1 << 32
    t = clk.convert(np.array([wrap - 40, wrap - 20]))
    t2 = clk.convert(np.array([0, 20, 40, 5, 25]))  # wrap, then a reset back to 5 ms
    allt = np.concatenate([t, t2]) // 1_000_000
    assert np.diff(allt).tolist() == [20, 20, 20, 20, 20, 20]
    assert clk.wraps == 1 and clk.resets == 1
    assert [k for k, _ in events.list] == ["time_wrap", "time_reset"]
    assert allt[0] == wrap - 40
