"""``imupipe convert``: every direction, detection, trimming, refusals, the conformance suite."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import click.testing
import numpy as np
import pytest
import typer

from imupipe.cli.app import app
from imupipe.errors import ConfigError
from imupipe.pipeline.build import ParamError
from imupipe.plugins.trim import parse_time
from imupipe.testing import make_batch, run_yaml, schema_of
from tests.conftest import DATA
from tests.plugins.test_mcap import RAW_CSV, assert_close_csv, physical_csv

CONFORMANCE = sorted((DATA / "mcap-conformance").glob("*/*.mcap"))
_CMD = typer.main.get_command(app)  # built once: invoking it costs ~1 ms, not ~20


def imupipe(*args: str | Path) -> click.testing.Result:
    """Run the command line in-process (stdout and stderr kept apart)."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        return click.testing.CliRunner().invoke(_CMD, [str(a) for a in args])
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)


@pytest.fixture
def raw(tmp_path) -> Path:
    return Path(shutil.copy(RAW_CSV, tmp_path / "raw.csv"))


# ------------------------------------------------------------------ directions


@pytest.mark.parametrize(
    "out, extra",
    [
        ("raw.mcap", []),
        ("raw.bag", []),
        ("raw_ros2", ["--to", "ros2"]),
        ("raw_ros2", ["--to", "ros2", "--storage", "mcap"]),
    ],
    ids=["mcap", "bag", "ros2-sqlite3", "ros2-mcap"],
)
def test_raw_csv_round_trips_bit_exact(tmp_path, raw, out, extra):
    r = imupipe("convert", raw, tmp_path / out, *extra)
    assert r.exit_code == 0, r.stderr
    assert r.stdout == ""
    summary = r.stderr.strip().splitlines()
    assert len(summary) == 1 and "3,000 samples" in summary[0] and "->" in summary[0]
    r = imupipe("convert", tmp_path / out, tmp_path / "back.csv")
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "back.csv").read_bytes() == RAW_CSV.read_bytes()
    if "mcap" in extra:
        assert any(p.suffix == ".mcap" for p in (tmp_path / out).iterdir())


@pytest.mark.parametrize("fmt", ["mcap", "bag", "ros2"])
def test_physical_round_trips(tmp_path, fmt):
    src = physical_csv(tmp_path / "p.csv", 800)
    out = tmp_path / f"p.{fmt}" if fmt != "ros2" else tmp_path / "p_bag"
    assert imupipe("convert", src, out, "--to", fmt).exit_code == 0
    r = imupipe("convert", out, tmp_path / "back.csv")
    assert r.exit_code == 0, r.stderr
    assert_close_csv(src, tmp_path / "back.csv")


def test_every_direction(tmp_path, raw):
    """csv -> each format -> each other format -> csv gives the recording back."""
    names = {"mcap": "a.mcap", "bag": "a.bag", "ros2": "a_ros2"}
    for fmt, name in names.items():
        assert imupipe("convert", raw, tmp_path / name, "--to", fmt).exit_code == 0
    for a, na in names.items():
        for b in names:
            if a == b:
                continue
            out = tmp_path / f"{a}-to-{b}"
            r = imupipe("convert", tmp_path / na, out, "--to", b)
            assert r.exit_code == 0, r.stderr
            r = imupipe("convert", out, tmp_path / "x.csv", "--from", b)
            assert r.exit_code == 0, r.stderr
            assert (tmp_path / "x.csv").read_bytes() == RAW_CSV.read_bytes(), (a, b)


def test_ros1_bag_to_mcap_and_back(tmp_path, raw):
    assert imupipe("convert", raw, tmp_path / "r.bag").exit_code == 0
    assert imupipe("convert", tmp_path / "r.bag", tmp_path / "r.mcap").exit_code == 0
    assert imupipe("convert", tmp_path / "r.mcap", tmp_path / "r2.bag").exit_code == 0
    assert imupipe("convert", tmp_path / "r2.bag", tmp_path / "back.csv").exit_code == 0
    assert (tmp_path / "back.csv").read_bytes() == RAW_CSV.read_bytes()


def test_truncated_mcap_converts_to_a_clean_prefix(tmp_path, raw):
    physical_csv(tmp_path / "p.csv", 4000)
    for name in ("raw", "p"):
        imupipe("convert", tmp_path / f"{name}.csv", tmp_path / f"{name}.mcap")
        data = (tmp_path / f"{name}.mcap").read_bytes()
        (tmp_path / f"{name}-cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
        imupipe("convert", tmp_path / f"{name}.mcap", tmp_path / f"{name}-full.csv")
        r = imupipe("convert", tmp_path / f"{name}-cut.mcap", tmp_path / f"{name}-cut.csv")
        assert r.exit_code == 0, r.stderr
        assert "truncated" in r.stderr and "WARNING" in r.stderr
        full = (tmp_path / f"{name}-full.csv").read_text().splitlines()
        cut = (tmp_path / f"{name}-cut.csv").read_text().splitlines()
        assert 1 < len(cut) < len(full)
        assert cut == full[: len(cut)]
    raw_lines = RAW_CSV.read_text().splitlines()
    assert len((tmp_path / "raw-cut.csv").read_text().splitlines()) > 0.4 * len(raw_lines)


# ---------------------------------------------------------------- refusals


def test_refuses_to_overwrite_its_input(tmp_path, raw):
    r = imupipe("convert", raw, raw)
    assert r.exit_code == 2 and "refusing to overwrite the input" in r.stderr
    assert raw.read_bytes() == RAW_CSV.read_bytes()
    os.link(raw, tmp_path / "hard.csv")
    r = imupipe("convert", raw, tmp_path / "hard.csv")
    assert r.exit_code == 2 and "refusing to overwrite" in r.stderr
    assert imupipe("convert", raw, tmp_path / "b", "--to", "ros2").exit_code == 0
    for out, extra in ((tmp_path / "b", ["--to", "ros2"]), (tmp_path / "b" / "x.csv", [])):
        r = imupipe("convert", tmp_path / "b", out, *extra)
        assert r.exit_code == 2 and "refusing to overwrite" in r.stderr, out
    r = imupipe("convert", raw, tmp_path, "--to", "ros2")  # a folder holding the input
    assert r.exit_code == 2 and "refusing to overwrite" in r.stderr
    assert "Traceback" not in r.stderr


def test_usage_errors_exit_2(tmp_path, raw):
    r = imupipe("convert", raw, tmp_path / "out")
    assert r.exit_code == 2 and "give --to" in r.stderr
    r = imupipe("convert", raw, tmp_path / "o.mcap", "--to", "parquet")
    assert r.exit_code == 2 and "use one of csv, mcap, bag, ros2" in r.stderr
    r = imupipe("convert", tmp_path / "missing.mcap", tmp_path / "o.csv")
    assert r.exit_code == 2 and "no such file" in r.stderr
    (tmp_path / "mystery").write_bytes(b"\x00\x01garbage")
    r = imupipe("convert", tmp_path / "mystery", tmp_path / "o.csv")
    assert r.exit_code == 2 and "give --from" in r.stderr
    r = imupipe("convert", raw, tmp_path / "o.csv", "--fields", "accel,nope")
    assert r.exit_code == 2 and "'nope'" in r.stderr
    assert not (tmp_path / "o.csv").exists()
    r = imupipe("convert", raw, tmp_path / "o.csv", "--start", "soon")
    assert r.exit_code == 2 and "--start" in r.stderr


def test_no_imu_data_exits_1_and_names_the_topics(tmp_path):
    src = DATA / "mcap-conformance" / "OneMessage" / "OneMessage.mcap"
    r = imupipe("convert", src, tmp_path / "o.csv")
    assert r.exit_code == 1
    assert (
        r.stderr.strip()
        == f"imupipe: error: {src} holds no IMU data (its topics: example (Example))"
    )
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize("group", sorted({p.parent.name for p in CONFORMANCE}))
def test_conformance_files_convert_or_say_no_imu_data(tmp_path, group):
    files = [p for p in CONFORMANCE if p.parent.name == group]
    assert files
    for path in files:
        out = tmp_path / f"{path.stem}.csv"
        r = imupipe("convert", path, out)
        if r.exit_code == 0:
            assert out.exists()
            continue
        assert r.exit_code == 1, (path.name, r.stderr)
        assert "holds no IMU data" in r.stderr, (path.name, r.stderr)
        assert ("Traceback" not in r.stderr and r.exception is None) or isinstance(
            r.exception, SystemExit
        )
        assert list(tmp_path.iterdir()) == [], path.name


def test_a_few_real_subprocesses(cli, tmp_path, raw):
    r = cli("convert", "raw.csv", "r.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = cli("convert", "r.mcap", "back.csv", "--fields", "accel,gyro", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    header = (tmp_path / "back.csv").read_text().splitlines()[0]
    assert header == (
        "t_ns,accel_x [lsb],accel_y [lsb],accel_z [lsb],gyro_x [lsb],gyro_y [lsb],gyro_z [lsb]"
    )
    src = (
        DATA / "mcap-conformance" / "TenMessages" / "TenMessages-ch-chx-mx-pad-rch-rsh-st-sum.mcap"
    )
    r = cli("convert", str(src), "x.csv", cwd=tmp_path)
    assert r.returncode == 1 and "holds no IMU data" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.csv").exists()
    r = cli("info", str(src), "--json", cwd=tmp_path)
    assert r.returncode == 0 and json.loads(r.stdout)["messages"] == 10


# -------------------------------------------------------- trim, fields, formats


def test_start_end_in_seconds_and_absolute(tmp_path, raw):
    t = np.loadtxt(RAW_CSV, delimiter=",", skiprows=1, usecols=0, dtype=np.int64)
    r = imupipe("convert", raw, tmp_path / "a.csv", "--start", "10", "--end", "20.5")
    assert r.exit_code == 0, r.stderr
    got = np.loadtxt(tmp_path / "a.csv", delimiter=",", skiprows=1, usecols=0, dtype=np.int64)
    want = t[(t >= t[0] + 10 * 10**9) & (t < t[0] + 20_500_000_000)]
    assert got.tolist() == want.tolist() and len(got) > 500
    # absolute t_ns on a wall-clock recording
    physical_csv(tmp_path / "p.csv", 1000)  # 100 Hz from 1.7e18
    start, end = 1_700_000_000_100_000_000, 1_700_000_000_200_000_000
    r = imupipe("convert", tmp_path / "p.csv", tmp_path / "p.mcap", "--start", start, "--end", end)
    assert r.exit_code == 0, r.stderr
    imupipe("convert", tmp_path / "p.mcap", tmp_path / "pb.csv")
    got = np.loadtxt(tmp_path / "pb.csv", delimiter=",", skiprows=1, usecols=0, dtype=np.int64)
    assert got[0] == start and got[-1] == end - 10_000_000 and len(got) == 10


def test_fields_and_format_overrides(tmp_path, raw):
    shutil.copy(raw, tmp_path / "data.txt")  # no known suffix: sniffed from the content
    r = imupipe("convert", tmp_path / "data.txt", tmp_path / "out.dat")
    assert r.exit_code == 2 and "give --to" in r.stderr
    r = imupipe("convert", tmp_path / "data.txt", tmp_path / "out.dat", "--to", "mcap")
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "out.dat").read_bytes()[:8] == b"\x89MCAP0\r\n"
    r = imupipe("convert", tmp_path / "out.dat", tmp_path / "m.csv", "--fields", "mag,temp")
    assert r.exit_code == 0, r.stderr  # detected from the content
    header = (tmp_path / "m.csv").read_text().splitlines()[0]
    assert header == "t_ns,mag_x [lsb],mag_y [lsb],mag_z [lsb],temp [lsb]"
    # a binary signature wins over the name; --from wins over everything
    shutil.copy(tmp_path / "out.dat", tmp_path / "liar.csv")
    r = imupipe("convert", tmp_path / "liar.csv", tmp_path / "back.csv")
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "back.csv").read_bytes() == RAW_CSV.read_bytes()
    shutil.copy(raw, tmp_path / "text.mcap")
    r = imupipe("convert", tmp_path / "text.mcap", tmp_path / "t.bag")
    assert r.exit_code == 1 and "not an MCAP file" in r.stderr
    r = imupipe("convert", tmp_path / "text.mcap", tmp_path / "t.bag", "--from", "csv")
    assert r.exit_code == 0, r.stderr


def test_help_has_an_example():
    for command in ("convert", "info", "run", "validate"):
        r = imupipe(command, "--help")
        assert r.exit_code == 0 and "Example:" in r.stdout, command


def test_trim_time_forms():
    assert parse_time(None, "start") is None
    assert parse_time(12, "start") == ("rel", 12_000_000_000)
    assert parse_time(0.25, "start") == ("rel", 250_000_000)
    assert parse_time("1.5", "start") == ("rel", 1_500_000_000)
    assert parse_time(10**15, "start") == ("abs", 10**15)
    assert parse_time("1700000000000000001", "end") == ("abs", 1_700_000_000_000_000_001)
    for bad in (-1, "x", 1.7e18, float("nan"), True):
        with pytest.raises(ParamError):
            parse_time(bad, "start")


def test_trim_stage_half_open_and_checks(tmp_path):
    batch = make_batch(100, start_ns=1_000, period_ns=10_000_000)
    g = """
imupipe: 1
sources: {{imu: {{plugin: memory, data: d}}}}
stages: {{cut: {{plugin: trim, inputs: [imu], {p}}}}}
sinks: {{out: {{plugin: memory, inputs: [cut]}}}}
"""
    res = run_yaml(g.format(p="start: 0.1, end: 0.3"), tmp_path, data={"d": batch}, batch_size=7)
    out = res.output("out")
    assert out.t_ns.tolist() == batch.t_ns[10:30].tolist()
    assert res.report.node_stats["cut"] == {"kept": 20, "dropped": 80}
    res = run_yaml(g.format(p="end: 0.5"), tmp_path, data={"d": batch})
    assert len(res.output("out")) == 50
    from imupipe.errors import GraphError

    with pytest.raises(GraphError, match=r"end .* must come after start"):
        run_yaml(g.format(p="start: 2, end: 1"), tmp_path, data={"d": batch})
    assert schema_of(batch).names == ["accel", "gyro", "mag"]
    with pytest.raises(ConfigError):
        from imupipe.cli.convert import _number

        _number("12s", "--start")


def test_a_conversion_that_fails_midway_leaves_no_output(cli, tmp_path):
    lines = ["t_ns,accel_x [lsb],accel_y [lsb],accel_z [lsb]"]
    lines += [f"{i}," + ",".join(["1"] * 3) for i in range(10000)]
    lines.insert(9000, "9000,1,x,1")
    (tmp_path / "in.csv").write_text("\n".join(lines) + "\n")
    for out in ("out.csv", "out.mcap", "out.bag"):
        r = cli("convert", "in.csv", out, cwd=tmp_path)
        assert r.returncode == 1, r.stderr
        assert "in.csv:9001" in r.stderr
        assert not (tmp_path / out).exists()
        assert not [p for p in tmp_path.iterdir() if ".part" in p.name], list(tmp_path.iterdir())
