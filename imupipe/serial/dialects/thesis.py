"""``thesis``: the thesis firmware's console blocks (algorithm.md §5).

A block is three DCM rows ``|a\\tb\\tc|`` then ``Formula 1:\\t[r\\t\\tp\\t\\ty\\t]`` and
``Formula 2:\\t[...]``, on consecutive lines. The parser does not need the leading
``\\t`` line, so noise glued to it does not cost the block. Every line of a block must
match the format exactly (10 decimals in DCM entries, 2 in angles, by default), so a
line cut short, glued to the next one, or missing a digit is rejected and its block
dropped (``incomplete_blocks``). Text has no checksum: a flipped digit that leaves a
well-formed number cannot be detected.

Values are the printed decimals parsed with ``float`` (the nearest double to what the
board printed). Arduino prints ``nan``, ``inf`` (sign dropped) and ``ovf``
(|x| > 4294967040, sign dropped): ``nan``/``ovf`` -> NaN, ``inf`` -> +inf, each counted
in ``nonfinite_values``.

The start-up header sets ``metadata["gyro_ok"]`` and ``metadata["mag_ok"]``; see
:meth:`ThesisParser._header`.
"""

from __future__ import annotations

import re

import numpy as np

from imupipe.serial.dialects.base import F64, I64, ColumnSpec, LineParser, SampleChunk

_SPECIAL = {b"nan": float("nan"), b"inf": float("inf"), b"ovf": float("nan")}


def _num(decimals: int | None) -> bytes:
    frac = rb"\d+" if decimals is None else rb"\d{%d}" % decimals
    return rb"(-?\d+\." + frac + rb"|nan|inf|ovf)"


class ThesisParser(LineParser):
    name = "thesis"
    default_baud = 115200
    columns = (
        ColumnSpec("t_host_ns", (), "ns", I64),
        ColumnSpec("dcm", (3, 3), "1", F64),
        ColumnSpec("angles", (3,), "deg", F64),
        ColumnSpec("angles2", (3,), "deg", F64),
    )

    def __init__(self, dcm_decimals: int | None = 10, angle_decimals: int | None = 2):
        super().__init__()
        d, a = _num(dcm_decimals), _num(angle_decimals)
        self._row_re = re.compile(rb"\|" + d + rb"\t" + d + rb"\t" + d + rb"\|")
        self._f_re = re.compile(
            rb"Formula ([12]):\t\[" + a + rb"\t\t" + a + rb"\t\t" + a + rb"\t\]"
        )
        self.metadata.update(gyro_ok=None, mag_ok=None, mag_status=None, header_count=0)
        self._section: str | None = None
        self._rows: list[tuple[float, float, float]] = []
        self._f1: tuple[float, float, float] | None = None
        self._prev = ""  # kind of the previous line: "row", "f1" or ""

    # ---------------------------------------------------------------- values
    def _vals(self, groups) -> tuple[float, float, float]:
        out = []
        for g in groups:
            v = _SPECIAL.get(g)
            if v is None:
                out.append(float(g))
            else:
                self.stats.nonfinite_values += 1
                out.append(v)
        return out[0], out[1], out[2]

    # ---------------------------------------------------------------- header
    def _header(self, text: bytes) -> bool:
        """Start-up header lines. Returns True when ``text`` was one.

        ``gyro_ok`` is set by "3-Axis Gyroscope: ok!". ``mag_ok`` comes from the line
        after "Inicializacion del HMC5883L:" ("ok!" or "Error"); the stray
        "3-Axis Magnetometer: ok!" that the gyro routine prints is ignored. The firmware
        prints nothing when only the y or z reference is out of limits (its if/else
        slip), so a first block with no status line means mag_ok False.
        """
        s = text.strip()
        md = self.metadata
        if s == b"Inicio del programa":
            md["header_count"] += 1
            md.update(gyro_ok=None, mag_ok=None, mag_status=None)
            self._section = "start"
        elif s == b"Inicializacion del MPU6000:":
            self._section = "mpu"
        elif s == b"3-Axis Gyroscope: ok!":
            md["gyro_ok"] = True
        elif s == b"Inicializacion del HMC5883L:":
            self._section = "hmc"
        elif s == b"3-Axis Magnetometer: ok!":
            if self._section == "hmc":
                md.update(mag_ok=True, mag_status="ok")
                self._section = None
        elif s.startswith(b"3-Axis Magnetometer: Error"):
            md.update(mag_ok=False, mag_status="error")
            self._section = None
        else:
            return False
        return True

    def _block_seen(self) -> None:
        if self._section == "hmc":
            self.metadata.update(mag_ok=False, mag_status="missing")
            self._section = None
        if self.metadata["gyro_ok"] is None and self.metadata["header_count"]:
            self.metadata["gyro_ok"] = False

    # ---------------------------------------------------------------- lines
    def _abandon(self) -> None:
        if self._rows or self._f1 is not None:
            self.stats.incomplete_blocks += 1
        self._rows = []
        self._f1 = None

    def _bad(self, line: bytes) -> None:
        self.stats.bad_lines += 1
        self.stats.resyncs += 1
        self.stats.bytes_skipped += len(line) + 1

    def _ignored(self, line: bytes) -> None:
        self.stats.ignored_lines += 1
        self.stats.bytes_skipped += len(line) + 1

    def finish(self, host_ns: int = 0) -> SampleChunk:
        out = super().finish(host_ns)
        self._abandon()
        return out

    def _lines(self, lines: list[bytes], host_ns: int) -> SampleChunk:
        st = self.stats
        out: list[tuple] = []
        row_match = self._row_re.fullmatch
        f_match = self._f_re.fullmatch
        for line in lines:
            if line.endswith(b"\r"):
                line = line[:-1]
            c = line[:1]
            if c == b"|":
                m = row_match(line)
                if m is None:
                    self._bad(line)
                    self._abandon()
                    self._prev = ""
                    continue
                if self._prev != "row" or len(self._rows) >= 3:
                    self._abandon()
                self._rows.append(self._vals(m.groups()))
                self._prev = "row"
                self._block_seen()
            elif c == b"F":
                m = f_match(line)
                if m is None:
                    if line.startswith(b"Formula"):
                        self._bad(line)
                    else:
                        self._ignored(line)
                    self._abandon()
                    self._prev = ""
                    continue
                vals = self._vals(m.groups()[1:])
                if m.group(1) == b"1":
                    if self._prev == "row" and len(self._rows) == 3:
                        self._f1 = vals
                        self._prev = "f1"
                    else:
                        self._abandon()
                        self._prev = ""
                else:
                    if self._prev == "f1" and self._f1 is not None:
                        out.append((self._rows, self._f1, vals))
                        self._rows = []
                        self._f1 = None
                    else:
                        self._abandon()
                    self._prev = ""
            else:
                self._prev = ""
                if self._rows or self._f1 is not None:
                    self._abandon()
                if line.strip(b"\t ") == b"":
                    continue  # the block's leading "\t" line, or an empty line
                if not self._header(line):
                    self._ignored(line)
        if not out:
            return self.empty()
        n = len(out)
        st.frames_ok += n
        dcm = np.array([b[0] for b in out], dtype=np.float64).reshape(n, 3, 3)
        ang = np.array([b[1] for b in out], dtype=np.float64).reshape(n, 3)
        ang2 = np.array([b[2] for b in out], dtype=np.float64).reshape(n, 3)
        return self._chunk(host_ns, {"dcm": dcm, "angles": ang, "angles2": ang2})
