"""Foreign CSV time columns to exact t_ns (no float64 rounding), ISO 8601 date-times,
and ``--columns`` (a YAML map or a named layout) for convert and info."""

from __future__ import annotations

import json
from decimal import Decimal

import numpy as np
import pytest

from imupipe.errors import DataError
from imupipe.formats.time_text import parse_time_cell, parse_times
from tests.cli.test_convert import imupipe

# mavlogdump's seconds: older pymavlink str(float), newer "{:.8f}"
STAMPS = ["1429446076.5849998", "1429446076.60500002", "1429446076.6250001", "1429446076.64500000"]


def exact_ns(text: str) -> int:
    return int(Decimal(text) * 10**9)


def test_the_stamps_are_ones_float64_rounds():
    rounded = [round(float(s) * 1e9) for s in STAMPS]
    assert sum(r != exact_ns(s) for r, s in zip(rounded, STAMPS, strict=True)) >= 3


@pytest.mark.parametrize(
    "cell, unit, ns",
    [
        ("1429446076.5849998", "s", 1429446076584999800),
        ("1429446076584999.8", "us", 1429446076584999800),
        ("-0.5", "s", -500_000_000),
        ("1.5e-3", "s", 1_500_000),
        ("12", "ms", 12_000_000),
        ("0.0000000005", "s", 0),  # half a ns: to even
        ("0.0000000015", "s", 2),
        ("2015-04-19T12:21:16.5849998Z", "s", 1429446076584999800),
        ("2015-04-19 14:21:16.5849998+02:00", "s", 1429446076584999800),
        ("2015-04-19T12:21:16", "s", 1429446076000000000),
        ("2015-04-19T12:21", "ms", 1429446060000000000),
        ("2015-04-19T12:21:16.123456789123Z", "s", 1429446076123456789),
    ],
)
def test_parse_time_cell(cell, unit, ns):
    assert parse_time_cell(cell, unit) == ns


def test_bad_cell_names_file_and_line():
    with pytest.raises(DataError, match=r"f.csv:7: time cell: 'soon'"):
        parse_times(np.array(["1.0", "soon"]), "s", "f.csv", 6)


def write_mavlogdump_csv(path, stamps=STAMPS):
    lines = ["timestamp,TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz"]
    for i, s in enumerate(stamps):
        lines.append(
            f"{s},{1000 + i * 20000},0,0.01,-0.02,0.03,0.1,-0.2,-9.8,0,0,41.5,1,1,1000,1000"
        )
    path.write_text("\n".join(lines) + "\n")
    return path


def csv_t_ns(path) -> list[int]:
    rows = [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    return [int(r.split(",", 1)[0]) for r in rows[1:]]


def test_convert_named_layout_gives_exact_t_ns(tmp_path):
    src = write_mavlogdump_csv(tmp_path / "imu.csv")
    out = tmp_path / "out.csv"
    r = imupipe("convert", src, out, "--columns", "mavlogdump-imu")
    assert r.exit_code == 0, r.stderr
    assert csv_t_ns(out) == [exact_ns(s) for s in STAMPS]
    head = out.read_text().splitlines()
    assert any(h.startswith("t_ns") and "accel" in h and "gyro" in h for h in head)


def test_columns_yaml_with_iso_times_for_convert_and_info(tmp_path):
    src = tmp_path / "phone.csv"
    src.write_text(
        "when,ax,ay,az\n"
        "2024-03-01T12:00:00.000000001Z,0,0,1\n"
        "2024-03-01T12:00:00.010000001Z,0,0,1\n"
        "2024-03-01T12:00:00.020000001Z,0,0,1\n"
    )
    cmap = tmp_path / "map.yaml"
    cmap.write_text(
        "time: {column: when, unit: s}\ncolumns:\n  accel: {columns: [ax, ay, az], unit: g}\n"
    )
    out = tmp_path / "out.csv"
    r = imupipe("convert", src, out, "--columns", cmap)
    assert r.exit_code == 0, r.stderr
    base = parse_time_cell("2024-03-01T12:00:00Z")
    assert csv_t_ns(out) == [base + 1, base + 10_000_001, base + 20_000_001]
    r = imupipe("info", src, "--columns", cmap, "--json")
    assert r.exit_code == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["samples"] == 3 and s["start_ns"] == base + 1 and s["end_ns"] == base + 20_000_001


def test_columns_errors_are_one_line(tmp_path):
    src = write_mavlogdump_csv(tmp_path / "imu.csv")
    r = imupipe("convert", src, tmp_path / "o.csv", "--columns", "nonesuch")
    assert r.exit_code != 0 and "named layout" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("columns: {}\n")
    r = imupipe("info", src, "--columns", bad)
    assert r.exit_code != 0 and "'time:' and 'columns:'" in r.stderr


@pytest.mark.parametrize(
    ("layout", "header", "rows", "field", "t_ns"),
    [
        (
            "phyphox-magnetometer",
            '"Time (s)","Magnetic field x (µT)","Magnetic field y (µT)","Magnetic field z (µT)"',
            ["0.0,21.5,-3.25,40.0", "0.0100002,21.75,-3.0,40.25"],
            "mag",
            [0, 10_000_200],
        ),
        (
            "phyphox-gyroscope",
            '"Time (s)","Gyroscope x (rad/s)","Gyroscope y (rad/s)","Gyroscope z (rad/s)"',
            ["1.5,0.01,0.02,0.03", "1.505,0.0,0.0,0.0"],
            "gyro",
            [1_500_000_000, 1_505_000_000],
        ),
        (
            "sensorlogger-totalacceleration",
            "time,seconds_elapsed,z,y,x",
            ["1698501144401773000,0.2167,9.81,0.1,0.2", "1698501144411773000,0.2267,9.8,0.1,0.2"],
            "accel",
            [1698501144401773000, 1698501144411773000],
        ),
    ],
)
def test_phone_app_layouts(tmp_path, layout, header, rows, field, t_ns):
    src = tmp_path / "sensor.csv"
    src.write_text("\n".join([header, *rows]) + "\n", encoding="utf-8")
    out = tmp_path / "out.csv"
    r = imupipe("convert", src, out, "--columns", layout)
    assert r.exit_code == 0, r.stderr
    assert csv_t_ns(out) == t_ns
    head = next(ln for ln in out.read_text().splitlines() if ln.startswith("t_ns"))
    assert f"{field}_x" in head
    if layout.startswith("sensorlogger"):  # columns are z, y, x in the file: x is x
        first = next(ln for ln in out.read_text().splitlines()[1:] if ln and ln[0].isdigit())
        cols = head.split(",")
        values = dict(zip(cols, first.split(","), strict=True))
        assert float(values[next(c for c in cols if c.startswith("accel_x"))]) == 0.2
