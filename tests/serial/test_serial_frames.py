"""frames.py: the table, the dtype, the checksum and the encoders."""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from imupipe.serial.frames import (
    RAW_RECORD,
    STOCK_ATTITUDE,
    STOCK_GPS,
    STOCK_PERF,
    encode_frame,
    encode_frames,
    encode_raw_records,
    fletcher8,
    fletcher8_rows,
)


def test_raw_table_is_the_spec_table():
    rows = [(f.name, f.offset, f.ctype, f.count) for f in RAW_RECORD.fields]
    assert rows == [
        ("t_device_ms", 0, "uint32_t", 1),
        ("accel", 4, "int16_t", 3),
        ("temp", 10, "int16_t", 1),
        ("gyro", 12, "int16_t", 3),
        ("mag", 18, "int16_t", 3),
        ("mag_ref", 24, "int16_t", 3),
    ]
    assert RAW_RECORD.msg_id == 0x10 and RAW_RECORD.length == 30
    assert RAW_RECORD.dtype.itemsize == 30
    assert RAW_RECORD.dtype.fields["gyro"][1] == 12


def test_stock_tables():
    assert (STOCK_ATTITUDE.msg_id, STOCK_ATTITUDE.length) == (0x02, 6)
    assert (STOCK_GPS.msg_id, STOCK_GPS.length) == (0x03, 19)
    assert (STOCK_PERF.msg_id, STOCK_PERF.length) == (0x0A, 17)


def test_fletcher_known_values():
    # a += b; b += a over 1, 2, 3: a = 1, 3, 6; b = 1, 4, 10
    assert fletcher8(bytes([1, 2, 3])) == (6, 10)
    assert fletcher8(b"") == (0, 0)
    assert fletcher8(bytes([255, 255])) == (254, 253)


@given(st.lists(st.binary(min_size=7, max_size=7), min_size=1, max_size=20))
def test_fletcher_rows_matches_loop(rows):
    arr = np.frombuffer(b"".join(rows), np.uint8).reshape(len(rows), 7)
    a, b = fletcher8_rows(arr)
    assert [(int(x), int(y)) for x, y in zip(a, b, strict=True)] == [fletcher8(r) for r in rows]


def test_encode_frame_layout_little_endian():
    payload = struct.pack("<I3hh3h3h3h", 123456, 1, -2, 3, -4, 5, -6, 7, 8, 9, 10, -32768, 32767, 0)
    frame = encode_frame(0x10, payload)
    assert frame[:4] == b"DIYd" and frame[4] == 30 and frame[5] == 0x10
    assert frame[6:36] == payload
    assert tuple(frame[36:]) == fletcher8(frame[4:36])
    rec = {
        "t_device_ms": np.array([123456]),
        "accel": np.array([[1, -2, 3]]),
        "temp": np.array([-4]),
        "gyro": np.array([[5, -6, 7]]),
        "mag": np.array([[8, 9, 10]]),
        "mag_ref": np.array([[-32768, 32767, 0]]),
    }
    assert encode_raw_records(rec) == frame


def test_encode_raw_records_roundtrip_and_t_ns():
    rng = np.random.default_rng(3)
    n = 100
    rec = {k: rng.integers(-32768, 32768, (n, 3)) for k in ("accel", "gyro", "mag", "mag_ref")}
    rec["temp"] = rng.integers(-32768, 32768, n)
    rec["t_ns"] = (np.arange(n, dtype=np.int64) * 20 + (1 << 32) - 500) * 1_000_000
    data = encode_raw_records(rec)
    assert len(data) == n * 38
    rows = np.frombuffer(data, np.uint8).reshape(n, 38)
    dec = RAW_RECORD.decode(rows[:, 6:36])
    for k in ("accel", "gyro", "mag", "mag_ref", "temp"):
        assert (dec[k] == rec[k]).all()
    assert (dec["t_device_ms"] == ((rec["t_ns"] // 1_000_000) & 0xFFFFFFFF)).all()
    frames = [data[i : i + 38] for i in range(0, len(data), 38)]
    assert all(encode_frame(0x10, f[6:36]) == f for f in frames)


def test_encode_frames_generic():
    out = encode_frames(
        STOCK_ATTITUDE, {"roll_cdeg": [100], "pitch_cdeg": [-200], "yaw_cdeg": [300]}
    )
    assert out.tobytes() == encode_frame(0x02, struct.pack("<3h", 100, -200, 300))
