"""The sketch's ``struct RawFrame`` and frame code are the same table as frames.py."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from imupipe.serial.frames import CTYPES, RAW_RECORD, encode_raw_records

INO = Path(__file__).resolve().parents[2] / "firmware" / "arduimu_raw" / "arduimu_raw.ino"


def _source() -> str:
    return INO.read_text()


def _struct_members(src: str) -> list[tuple[str, str, int]]:
    m = re.search(r"struct\s+RawFrame\s*\{(.*?)\}\s*__attribute__\(\(packed\)\)\s*;", src, re.S)
    assert m, "struct RawFrame { ... } __attribute__((packed)); not found in the sketch"
    body = re.sub(r"//[^\n]*", "", m.group(1))
    members = []
    for decl in filter(None, (d.strip() for d in body.split(";"))):
        dm = re.fullmatch(r"(\w+)\s+(\w+)\s*(?:\[\s*(\d+)\s*\])?", decl)
        assert dm, f"cannot read struct member {decl!r}"
        members.append((dm.group(2), dm.group(1), int(dm.group(3) or 1)))
    return members


def _define(src: str, name: str) -> int:
    m = re.search(rf"#define\s+{name}\s+(0x[0-9A-Fa-f]+|\d+)", src)
    assert m, f"#define {name} not found"
    return int(m.group(1), 0)


def test_struct_matches_table():
    members = _struct_members(_source())
    offset = 0
    got = []
    for name, ctype, count in members:
        assert ctype in CTYPES, f"unknown C type {ctype}"
        got.append((name, offset, ctype, count))
        offset += np.dtype(CTYPES[ctype]).itemsize * count
    want = [(f.name, f.offset, f.ctype, f.count) for f in RAW_RECORD.fields]
    assert got == want
    assert offset == RAW_RECORD.length


def test_constants_and_checksum_code():
    src = _source()
    assert _define(src, "RAW_MSG_ID") == RAW_RECORD.msg_id
    assert _define(src, "RAW_MSG_LEN") == RAW_RECORD.length
    assert _define(src, "SERIAL_BAUD") == 115200
    assert _define(src, "MPU_SMPLRT_DIV_50HZ") == 19
    assert _define(src, "BITS_DLPF_CFG_20HZ") == 0x04
    assert _define(src, "BITS_FS_250DPS") == 0x00
    assert _define(src, "BITS_FS_8G") == 0x10
    assert _define(src, "COMPASS_ADDRESS") == 0x1E
    assert _define(src, "HMC_GAIN_1_3GA") == 0x20
    # the preamble, and the checksum running over len, id and payload (RAW_MSG_LEN + 2)
    assert re.search(r"out\[0\] = 'D';\s*out\[1\] = 'I';\s*out\[2\] = 'Y';\s*out\[3\] = 'd';", src)
    assert "fletcher8(out + 4, RAW_MSG_LEN + 2," in src
    assert re.search(r"a \+= data\[i\];\s*b \+= a;", src)
    assert "Serial.write(out_buf, n)" in src


@pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)
def test_portable_section_compiles_to_the_same_bytes(tmp_path):
    src = _source()
    portable = src.split("// BEGIN PORTABLE", 1)[1].split("// END PORTABLE", 1)[0]
    rng = np.random.default_rng(11)
    n = 64
    rec = {k: rng.integers(-32768, 32768, (n, 3)) for k in ("accel", "gyro", "mag", "mag_ref")}
    rec["temp"] = rng.integers(-32768, 32768, n)
    rec["t_device_ms"] = rng.integers(0, 1 << 32, n, dtype=np.uint64)
    rows = []
    for i in range(n):
        vals = [int(rec["t_device_ms"][i])]
        for k in ("accel", "temp", "gyro", "mag", "mag_ref"):
            vals += np.atleast_1d(rec[k][i]).tolist()
        rows.append("{" + ",".join(f"{v}" for v in vals) + "}")
    harness = (
        portable
        + """
#include <stdio.h>
static const long long recs[][14] = {"""
        + ",".join(rows)
        + """};
int main(void) {
  for (size_t r = 0; r < sizeof(recs) / sizeof(recs[0]); r++) {
    struct RawFrame f;
    f.t_device_ms = (uint32_t)recs[r][0];
    for (int k = 0; k < 3; k++) f.accel[k] = (int16_t)recs[r][1 + k];
    f.temp = (int16_t)recs[r][4];
    for (int k = 0; k < 3; k++) f.gyro[k] = (int16_t)recs[r][5 + k];
    for (int k = 0; k < 3; k++) f.mag[k] = (int16_t)recs[r][8 + k];
    for (int k = 0; k < 3; k++) f.mag_ref[k] = (int16_t)recs[r][11 + k];
    uint8_t out[RAW_FRAME_SIZE];
    size_t len = encode_raw_frame(&f, out);
    fwrite(out, 1, len, stdout);
  }
  return 0;
}
"""
    )
    c = tmp_path / "harness.c"
    c.write_text(harness)
    exe = tmp_path / "harness"
    cc = shutil.which("cc") or shutil.which("gcc")
    subprocess.run([cc, "-std=c99", "-Wall", "-Werror", "-o", str(exe), str(c)], check=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True).stdout
    assert out == encode_raw_records(rec)
