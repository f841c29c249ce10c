"""``stock-ascii``: stock ArduIMU firmware v1.9-1.9.8, ``PRINT_BINARY 0`` (serial.md §3).

Lines look like ``!!!VER:1.9,RLL:-0.52,PCH:0.06,YAW:80.24,...,TOW:22504700***\\r\\n``.
Each ``!!!...***`` segment of a line with a ``VER`` key is one sample; everything else
is ignored without stopping (``???`` debug lines, ``!!!INT:``/``!!!ADC:`` lines, bare
numbers, ``$PGCMD``/``$PMTK`` strings, and ``PPP...,***`` performance reports, which
have no newline and glue onto the front of the next line). Keys are parsed by name:
unknown keys are counted (``stats.unknown_keys``) and skipped, a space after a comma is
accepted, and nothing is range-checked (v1.9.8 scales RLL/PCH by 1.9).

Frames: the firmware works in NED (world) and FRD (body: X forward, Y right, Z down).
imupipe works in NWU (world) and the sensor's own axes (X forward, Y left, Z up for
the ArduIMU+ V3's MPU-6000, which the stock firmware flips with its SENSOR_SIGN).
Both differ by a 180° turn about X, ``S = diag(1, -1, -1)``. The parser converts into
imupipe's fields and keeps the firmware's numbers where they are not canonical:

=================  ==========================================================
``angles``         ``(-RLL, PCH, YAW)`` deg: imupipe's formula-1 roll, pitch, yaw
``rpy_ned``        ``(RLL, PCH, YAW)`` as printed
``dcm``            ``S · Cᵀ · S`` with ``C = EX0..EX8 × 1e-7`` (row-major, body→NED)
``gyro``           ``(AN0, -AN1, -AN2)`` lsb, sensor axes, offset removed
``accel``          ``(-AN3, AN4, AN5)`` lsb, sensor axes, offset removed (+1 g up)
``mag``            ``(-MGX, MGY, -MGZ)`` lsb, the HMC5883L's own X, Y, Z (what the
                   ``arduimu_v3`` axis-sign preset expects)
=================  ==========================================================

The stock V3 firmware's scales are not the thesis's (gyro ±2000 °/s, 16.4 LSB per
°/s): do not apply the ``arduimu_v3`` scale preset to its gyro. Fields a line lacks are
NaN with ``present`` False (e.g. GPS keys, printed only with a new fix).
"""

from __future__ import annotations

import numpy as np

from imupipe.serial.dialects.base import (
    F64,
    I64,
    ColumnSpec,
    LineParser,
    SampleChunk,
    masks_from_nan,
)

_S = np.array([1.0, -1.0, -1.0])  # FRD <-> sensor axes, NED <-> NWU
_ANG = np.array([-1.0, 1.0, 1.0])  # (RLL, PCH, YAW) <-> formula-1 (roll, pitch, yaw)
_SS = np.outer(_S, _S)

#: scalar output column -> (key, scale, unit)
_SCALARS = {
    "imu_health": ("IMUH", 1.0, "1"),
    "mag_heading_deg": ("MGH", 1.0, "deg"),
    "gps_lat": ("LAT", 1e-7, "deg"),
    "gps_lon": ("LON", 1e-7, "deg"),
    "gps_alt_m": ("ALT", 1.0, "m"),
    "gps_cog_deg": ("COG", 1.0, "deg"),
    "gps_sog_mps": ("SOG", 1.0, "m/s"),
    "gps_fix": ("FIX", 1.0, "1"),
    "gps_sat": ("SAT", 1.0, "1"),
    "gps_tow_ms": ("TOW", 1.0, "ms"),
}
_KNOWN = {
    "VER",
    *(f"AN{i}" for i in range(6)),
    *(f"EX{i}" for i in range(9)),
    "RLL",
    "PCH",
    "YAW",
    "MGX",
    "MGY",
    "MGZ",
    *(k for k, _, _ in _SCALARS.values()),
}


class StockAsciiParser(LineParser):
    name = "stock-ascii"
    default_baud = 38400
    columns = (
        ColumnSpec("t_host_ns", (), "ns", I64),
        ColumnSpec("angles", (3,), "deg", F64),
        ColumnSpec("rpy_ned", (3,), "deg", F64),
        ColumnSpec("dcm", (3, 3), "1", F64),
        ColumnSpec("gyro", (3,), "lsb", F64),
        ColumnSpec("accel", (3,), "lsb", F64),
        ColumnSpec("mag", (3,), "lsb", F64),
        *(ColumnSpec(n, (), unit, F64) for n, (_, _, unit) in _SCALARS.items()),
    )

    def __init__(self) -> None:
        super().__init__()
        self.metadata["firmware_version"] = None

    def _segment(self, seg: bytes) -> dict[str, float] | None:
        """``KEY:v,KEY:v...***`` (after ``!!!``) -> dict, or None when not a sample."""
        st = self.stats
        seg = seg.rstrip(b"\r")
        if not seg.endswith(b"***"):
            st.bad_lines += 1  # cut short
            return None
        items = [it.strip() for it in seg[:-3].split(b",")]
        if not any(it.startswith(b"VER:") for it in items):
            st.ignored_lines += 1  # !!!INT:, !!!ADC:, ...
            return None
        d: dict[str, float] = {}
        unknown: list[str] = []
        ver = None
        for item in items:
            if not item:
                continue
            k, sep, v = item.partition(b":")
            if not sep:
                st.bad_lines += 1
                return None
            key = k.strip().decode("ascii", "replace")
            if key == "VER":
                ver = v.strip().decode("ascii", "replace")
            elif key not in _KNOWN:
                unknown.append(key)
            else:
                try:
                    d[key] = float(v)
                except ValueError:
                    st.bad_lines += 1
                    return None
        self.metadata["firmware_version"] = ver
        for key in unknown:
            st.unknown_keys[key] = st.unknown_keys.get(key, 0) + 1
        return d

    def _lines(self, lines: list[bytes], host_ns: int) -> SampleChunk:
        recs = []
        st = self.stats
        for line in lines:
            i = line.find(b"!!!")
            if i < 0:
                st.ignored_lines += 1
                st.bytes_skipped += len(line) + 1
                continue
            bad0 = st.bad_lines
            for seg in line[i + 3 :].split(b"!!!"):
                d = self._segment(seg.lstrip(b"!"))  # noise may end in '!': "!!!!VER"
                if d is not None:
                    recs.append(d)
            if st.bad_lines > bad0:
                st.resyncs += st.bad_lines - bad0
                st.bytes_skipped += len(line) + 1
        if not recs:
            return self.empty()
        n = len(recs)
        st.frames_ok += n
        nan = float("nan")

        def grab(keys):
            return np.array([[r.get(k, nan) for k in keys] for r in recs], dtype=np.float64)

        rpy = grab(("RLL", "PCH", "YAW"))
        ex = grab([f"EX{i}" for i in range(9)]).reshape(n, 3, 3) * 1e-7
        an = grab([f"AN{i}" for i in range(6)])
        mg = grab(("MGX", "MGY", "MGZ"))
        cols = {
            "angles": rpy * _ANG,
            "rpy_ned": rpy,
            "dcm": _SS * ex.transpose(0, 2, 1),
            "gyro": an[:, :3] * _S,
            "accel": -an[:, 3:] * _S,
            "mag": mg * np.array([-1.0, 1.0, -1.0]),
        }
        for col, (key, scale, _) in _SCALARS.items():
            cols[col] = grab((key,))[:, 0] * scale
        present = masks_from_nan(cols, list(cols))
        return self._chunk(host_ns, cols, present)
