"""The ArduIMU binary frame: the ONE place where every frame layout lives.

Framing (serial.md §1, the ArduIMU "DIYd" convention)::

    'D' 'I' 'Y' 'd' | len | id | payload[len] | ck_a | ck_b

``ck_a``/``ck_b`` are an 8-bit Fletcher checksum (u-blox UBX style) over ``len``,
``id`` and the payload: ``a = b = 0``; for each byte ``a += byte; b += a`` (mod 256).
Payloads are little-endian.

Each message is a table of ``(field, offset, ctype, count)`` rows. The numpy dtype,
the vectorised decoder and the encoder are all derived from the table, and
``tests/serial/test_firmware_layout.py`` checks that the ``struct RawFrame`` of
``firmware/arduimu_raw/arduimu_raw.ino`` matches :data:`RAW_RECORD` row by row.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np

PREAMBLE = b"DIYd"
HEADER_SIZE = len(PREAMBLE) + 2  # preamble, len, id
OVERHEAD = HEADER_SIZE + 2  # + ck_a, ck_b

#: C type name -> numpy little-endian type code.
CTYPES: dict[str, str] = {
    "uint8_t": "u1",
    "int8_t": "i1",
    "uint16_t": "<u2",
    "int16_t": "<i2",
    "uint32_t": "<u4",
    "int32_t": "<i4",
}


@dataclass(frozen=True)
class FieldSpec:
    """One row of a frame table: ``count`` consecutive ``ctype`` values at ``offset``."""

    name: str
    offset: int
    ctype: str
    count: int = 1

    @property
    def size(self) -> int:
        return np.dtype(CTYPES[self.ctype]).itemsize * self.count


@dataclass(frozen=True)
class MessageLayout:
    """A DIYd message: id, payload length and the payload table."""

    msg_id: int
    name: str
    length: int
    fields: tuple[FieldSpec, ...]

    def __post_init__(self) -> None:
        end = 0
        for f in self.fields:
            if f.offset != end:
                raise ValueError(f"{self.name}.{f.name}: offset {f.offset}, expected {end}")
            end += f.size
        if end != self.length:
            raise ValueError(f"{self.name}: fields cover {end} bytes, len is {self.length}")

    @cached_property
    def dtype(self) -> np.dtype:
        """Structured little-endian dtype of the payload (itemsize == ``length``)."""
        formats = [
            CTYPES[f.ctype] if f.count == 1 else (CTYPES[f.ctype], (f.count,)) for f in self.fields
        ]
        return np.dtype(
            {
                "names": [f.name for f in self.fields],
                "formats": formats,
                "offsets": [f.offset for f in self.fields],
                "itemsize": self.length,
            }
        )

    @property
    def frame_size(self) -> int:
        return self.length + OVERHEAD

    def decode(self, payloads: np.ndarray) -> dict[str, np.ndarray]:
        """(m, length) uint8 payloads -> one array per field ((m,) or (m, count))."""
        rec = np.ascontiguousarray(payloads, dtype=np.uint8).reshape(-1, self.length)
        rec = rec.view(self.dtype).reshape(-1)
        return {f.name: rec[f.name] for f in self.fields}

    def encode_payloads(self, arrays: Mapping[str, np.ndarray]) -> np.ndarray:
        """Field arrays -> (n, length) uint8 payloads (values cast to the C type)."""
        n = None
        for f in self.fields:
            a = np.asarray(arrays[f.name])
            m = a.shape[0] if a.ndim else 1
            n = m if n is None else n
            if m != n:
                raise ValueError(f"{self.name}: field {f.name} has {m} rows, expected {n}")
        rec = np.zeros(n or 0, dtype=self.dtype)
        for f in self.fields:
            a = np.asarray(arrays[f.name])
            want = (n,) if f.count == 1 else (n, f.count)
            rec[f.name] = a.reshape(want).astype(np.dtype(CTYPES[f.ctype]), casting="unsafe")
        return rec.view(np.uint8).reshape(-1, self.length)


#: id 0x10, the raw record streamed by ``firmware/arduimu_raw`` (serial.md §1).
RAW_RECORD = MessageLayout(
    0x10,
    "raw_record",
    30,
    (
        FieldSpec("t_device_ms", 0, "uint32_t"),
        FieldSpec("accel", 4, "int16_t", 3),
        FieldSpec("temp", 10, "int16_t"),
        FieldSpec("gyro", 12, "int16_t", 3),
        FieldSpec("mag", 18, "int16_t", 3),
        FieldSpec("mag_ref", 24, "int16_t", 3),
    ),
)

#: Stock ArduIMU firmware, ``PRINT_BINARY 1`` (serial.md §4): attitude, 50 Hz.
STOCK_ATTITUDE = MessageLayout(
    0x02,
    "stock_attitude",
    6,
    (
        FieldSpec("roll_cdeg", 0, "int16_t"),
        FieldSpec("pitch_cdeg", 2, "int16_t"),
        FieldSpec("yaw_cdeg", 4, "int16_t"),
    ),
)

#: Stock firmware GPS message, sent instead of an attitude frame on a new fix.
STOCK_GPS = MessageLayout(
    0x03,
    "stock_gps",
    19,
    (
        FieldSpec("lon_e7", 0, "int32_t"),
        FieldSpec("lat_e7", 4, "int32_t"),
        FieldSpec("alt_m", 8, "int16_t"),
        FieldSpec("sog_cms", 10, "int16_t"),
        FieldSpec("cog_cdeg", 12, "int16_t"),
        FieldSpec("tow_ms", 14, "uint32_t"),
        FieldSpec("imu_health", 18, "uint8_t"),
    ),
)

#: Stock firmware performance report (every ~20 s); recognised and skipped.
STOCK_PERF = MessageLayout(
    0x0A,
    "stock_perf",
    17,
    (
        FieldSpec("interval_ms", 0, "uint32_t"),
        FieldSpec("main_loop_count", 4, "int16_t"),
        FieldSpec("g_dt_max", 6, "int16_t"),
        FieldSpec("counters", 8, "uint8_t", 9),
    ),
)

RAW_MESSAGES: dict[int, MessageLayout] = {RAW_RECORD.msg_id: RAW_RECORD}
STOCK_MESSAGES: dict[int, MessageLayout] = {
    m.msg_id: m for m in (STOCK_ATTITUDE, STOCK_GPS, STOCK_PERF)
}


# --------------------------------------------------------------------------- checksums


def fletcher8(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """8-bit Fletcher (UBX) checksum of ``data`` (the frame's len, id and payload)."""
    a = b = 0
    for byte in bytes(data):
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return a, b


def _weights(n: int) -> np.ndarray:
    return np.arange(n, 0, -1, dtype=np.int64)


def fletcher8_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`fletcher8` of each row of an (m, n) uint8 array.

    ``a = Σ x_j`` and ``b = Σ (n - j) x_j`` (mod 256), which is what the byte loop computes.
    """
    rows = np.asarray(rows, dtype=np.uint8)
    if rows.ndim != 2:
        raise ValueError("fletcher8_rows expects a 2-D array")
    r64 = rows.astype(np.int64)
    a = r64.sum(axis=1) & 0xFF
    b = (r64 @ _weights(rows.shape[1])) & 0xFF
    return a.astype(np.uint8), b.astype(np.uint8)


# --------------------------------------------------------------------------- encoders


def encode_frame(msg_id: int, payload: bytes | bytearray) -> bytes:
    """One DIYd frame: preamble, len, id, payload, ck_a, ck_b."""
    payload = bytes(payload)
    if not 0 <= msg_id <= 255 or len(payload) > 255:
        raise ValueError("msg_id and len must each fit in one byte")
    body = bytes((len(payload), msg_id)) + payload
    a, b = fletcher8(body)
    return PREAMBLE + body + bytes((a, b))


def encode_frames(layout: MessageLayout, arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """Vectorised: field arrays -> (n, frame_size) uint8, one complete frame per row."""
    payloads = layout.encode_payloads(arrays)
    n = payloads.shape[0]
    out = np.empty((n, layout.frame_size), dtype=np.uint8)
    out[:, :4] = np.frombuffer(PREAMBLE, dtype=np.uint8)
    out[:, 4] = layout.length
    out[:, 5] = layout.msg_id
    out[:, HEADER_SIZE : HEADER_SIZE + layout.length] = payloads
    a, b = fletcher8_rows(out[:, 4 : HEADER_SIZE + layout.length])
    out[:, -2] = a
    out[:, -1] = b
    return out


def raw_record_arrays(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Fill ``t_device_ms`` from ``t_ns`` (ms, mod 2^32) when only ``t_ns`` is given."""
    out = dict(arrays)
    if "t_device_ms" not in out:
        t_ns = np.asarray(out["t_ns"], dtype=np.int64)
        out["t_device_ms"] = (t_ns // 1_000_000) & 0xFFFFFFFF
    return out


def encode_raw_records(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Vectorised: a recording (``t_device_ms`` or ``t_ns``, accel, temp, gyro, mag,
    mag_ref) -> the concatenated id-0x10 frames the raw firmware would send."""
    return encode_frames(RAW_RECORD, raw_record_arrays(arrays)).tobytes()
