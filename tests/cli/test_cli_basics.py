"""The command line as a user runs it: a real subprocess, real exit codes, stderr diagnostics."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from imupipe import __version__
from tests.waiting import wait_until

RAW_HEADER = "t_ns,accel_x [lsb],accel_y [lsb],accel_z [lsb]\n"


def test_version(cli):
    r = cli("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"imupipe {__version__}"


def test_help_lists_the_commands(cli):
    r = cli("--help")
    assert r.returncode == 0
    for command in ("run", "validate", "plugins"):
        assert command in r.stdout


def test_plugins_lists_third_party_and_all_adds_builtins(cli):
    r = cli("plugins")
    assert r.returncode == 0
    assert "accel_norm" in r.stdout and "imupipe-hello" in r.stdout and "0.3.0" in r.stdout
    assert "csv" not in r.stdout.split()
    r = cli("plugins", "--all")
    rows = [line.split()[:3] for line in r.stdout.splitlines()[1:]]
    assert ["csv", "source", "imupipe"] in rows and ["csv", "sink", "imupipe"] in rows
    assert ["ticker", "source", "imupipe-hello"] in rows


def test_plugins_show_generates_docs_from_the_schema(cli):
    r = cli("plugins", "show", "csv", "--kind", "sink")
    assert r.returncode == 0
    assert "fields: list[str] | None = None" in r.stdout
    assert "fields to write" in r.stdout
    r = cli("plugins", "show", "cvs")
    assert r.returncode == 2 and "did you mean 'csv'" in r.stderr


def test_third_party_plugin_runs_inside_a_graph(cli, tmp_path):
    (tmp_path / "g.yaml").write_text(
        "imupipe: 1\n"
        "sources: {tick: {plugin: ticker, count: 5, period_s: 0.001}}\n"
        "stages: {norm: {plugin: accel_norm, inputs: [tick]}}\n"
        "sinks: {out: {plugin: csv, inputs: [norm], path: out.csv}}\n"
    )
    r = cli("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "out.csv").read_text().splitlines()
    assert lines[0] == "t_ns,accel_x [g],accel_y [g],accel_z [g],accel_norm [g]"
    assert lines[1:] == [f"{i * 1_000_000},0.0,0.0,1.0,1.0" for i in range(5)]


def test_invalid_graph_exits_2_and_runs_nothing(cli, tmp_path):
    (tmp_path / "in.csv").write_text(RAW_HEADER + "1,2,3,4\n")
    (tmp_path / "g.yaml").write_text(
        "imupipe: 1\n"
        "sources: {imu: {plugin: csv, path: in.csv}}\n"
        "sinks: {out: {plugin: cvs, inputs: [imu], path: out.csv}}\n"
    )
    r = cli("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 2
    assert "g.yaml:3:23: sink 'out': unknown sink plugin 'cvs' (did you mean 'csv'?)" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out.csv").exists()


def test_runtime_failure_exits_1_with_one_clear_line(cli, tmp_path):
    (tmp_path / "in.csv").write_text(RAW_HEADER + "1,2,3,4\n2,2,oops,4\n")
    (tmp_path / "g.yaml").write_text(
        "imupipe: 1\n"
        "sources: {imu: {plugin: csv, path: in.csv}}\n"
        "sinks: {out: {plugin: csv, inputs: [imu], path: out.csv}}\n"
    )
    r = cli("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 1
    assert "node 'imu'" in r.stderr and "in.csv:3" in r.stderr and "Traceback" not in r.stderr
    assert "  imu: rows=" in r.stderr  # the run's counters are reported after a failure too
    r = cli("--debug", "run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" in r.stderr


def _part_lines(folder, n):
    def check():
        return any(p.read_bytes().count(b"\n") >= n for p in folder.glob(".out.csv.*.part"))

    return check


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_ctrl_c_exits_130_after_flushing_sinks(tmp_path, sig):
    """SIGINT, SIGTERM and SIGHUP: flush and close every sink, exit 128 + n."""
    (tmp_path / "g.yaml").write_text(
        "imupipe: 1\n"
        "sources: {tick: {plugin: ticker, period_s: 0.01}}\n"
        "sinks: {out: {plugin: csv, inputs: [tick], path: out.csv, fsync_interval: 0.05}}\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "imupipe", "run", "g.yaml"],
        cwd=tmp_path, stderr=subprocess.PIPE, text=True,
    )
    try:
        wait_until(_part_lines(tmp_path, 12), "12 lines in the .part file", 60.0)
    finally:
        os.kill(proc.pid, sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, stderr
    assert "Traceback" not in stderr
    assert f"interrupted by {signal.Signals(sig).name}" in stderr
    lines = (tmp_path / "out.csv").read_text().splitlines()
    assert len(lines) > 10
    assert all(line.endswith(",0.0,0.0,1.0") for line in lines[1:])
    assert not list(tmp_path.glob(".*.part"))


def test_debug_shows_imupipe_debug_lines_but_not_other_libraries():
    """``--debug`` turns on imupipe's debug records, not numba's (thousands of lines while
    it compiles)."""
    import logging

    from imupipe.cli.common import setup_logging

    root, own = logging.getLogger(), logging.getLogger("imupipe")
    handlers, level, own_level = list(root.handlers), root.level, own.level
    try:
        setup_logging(True)
        assert logging.getLogger("imupipe.node.imu").isEnabledFor(logging.DEBUG)
        assert not logging.getLogger("numba.core.ssa").isEnabledFor(logging.DEBUG)
        assert logging.getLogger("numba.core.ssa").isEnabledFor(logging.WARNING)
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
        own.setLevel(own_level)
