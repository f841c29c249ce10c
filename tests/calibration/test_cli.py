"""``imupipe calibrate`` as a user runs it: offline on a recording, refusing poor data,
the preset it writes used by the thesis graph (``preset: ./board.yaml``), and the guided
live mode against ``imupipe emulate`` on a real pseudo-terminal."""

from __future__ import annotations

import csv
import select
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from imupipe.cli.app import app
from imupipe.presets import load_preset
from imupipe.presets.files import render_preset
from tests.calibration.simulator import (
    SIX,
    Board,
    record,
    session,
    session_rotations,
    trajectory_rotations,
    write_raw_csv,
)

TIMEOUT = 120  # generous: the machine is shared


def cli(*args, cwd: Path, input: str | None = None):
    import os

    old = os.getcwd()
    os.chdir(cwd)
    try:
        return CliRunner().invoke(app, [str(a) for a in args], input=input)
    finally:
        os.chdir(old)


@pytest.fixture(scope="module")
def board():
    return Board()


@pytest.fixture(scope="module")
def work(tmp_path_factory, board):
    d = tmp_path_factory.mktemp("calib")
    write_raw_csv(d / "session.csv", session(board))
    return d


@pytest.fixture(scope="module")
def calibrated(work):
    r = cli("calibrate", "session.csv", "-o", "board.yaml", cwd=work)
    assert r.exit_code == 0, r.output
    return r


def test_offline_report_and_preset(calibrated, work, board):
    out = calibrated.stdout
    assert "static segments (gyro < 3 deg/s, accel spread < 0.02 g, at least 2 s): 14" in out
    assert "accelerometer, six faces (thesis method), in lsb:" in out
    assert "accelerometer, full model (ellipsoid fit on 14 static segments" in out
    assert "|g| residual" in out and "|B| residual" in out and "coverage" in out
    assert "wrote board.yaml" in calibrated.stderr
    p = _read_yaml(work / "board.yaml")
    assert p["imupipe_preset"] == 1
    assert set(p) >= {"scale", "offset", "axis_sign", "declination", "dcm_init", "propagate"}
    k = np.array(p["scale"]["accel"]["lsb_per_unit"])
    assert np.abs(k / board.accel_k - 1).max() < 0.002
    assert np.array(p["scale"]["accel"]["matrix"]).shape == (3, 3)
    assert np.array(p["offset"]["mag"]["matrix"]).shape == (3, 3)
    assert p["offset"]["gyro"]["unit"] == "deg/s" and "per_degc" in p["offset"]["gyro"]
    assert p["axis_sign"] == load_preset("arduimu_v3")["axis_sign"]


def _read_yaml(path: Path) -> dict:
    from ruamel.yaml import YAML

    return YAML(typ="safe", pure=True).load(path.read_text())


def _graph(folder: Path, preset: str, log: str) -> Path:
    g = folder / "thesis.yaml"
    g.write_text(
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: csv, path: {log}}}}}\n"
        "stages:\n"
        f"  scale: {{plugin: scale, inputs: [imu], preset: {preset}}}\n"
        f"  offset: {{plugin: offset, inputs: [scale], preset: {preset}}}\n"
        f"  axis_sign: {{plugin: axis_sign, inputs: [offset], preset: {preset}}}\n"
        "  dcm_init: {plugin: dcm_init, inputs: [axis_sign], samples: 20}\n"
        "  propagate: {plugin: propagate, inputs: [dcm_init], mode: thesis,\n"
        "              weights: {gyro: 0.86, accel: 0.07, mag: 0.07}}\n"
        "sinks: {out: {plugin: csv, inputs: [propagate], path: out.csv}}\n"
    )
    return g


def _rmse_deg(folder: Path, truth: dict) -> float:
    rows = list(csv.reader((folder / "out.csv").open()))
    h = rows[0]
    idx = [h.index(f"dcm_{i}{j} [1]") for i in range(3) for j in range(3)]
    t = np.array([int(r[0]) for r in rows[1:]])
    dcm = np.array([[float(r[i]) if r[i] else np.nan for i in idx] for r in rows[1:]])
    ok = np.isfinite(dcm).all(axis=1)
    est = dcm[ok].reshape(-1, 3, 3)
    true = truth["dcm"][np.searchsorted(truth["t_ns"], t[ok])]
    rel = np.einsum("nij,nkj->nik", est, true)
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert len(ang) > 2900
    return float(np.sqrt(np.mean(ang**2)))


def test_thesis_graph_with_the_derived_preset(calibrated, work, board):
    """Orientation RMSE with the derived preset within 1.2x of the true constants'."""
    flight = work / "flight"
    flight.mkdir()
    truth = record(board, *trajectory_rotations(), seed=9)
    write_raw_csv(flight / "flight.csv", truth)
    (flight / "board.yaml").write_text((work / "board.yaml").read_text())
    base = load_preset("arduimu_v3")
    exact = board.true_preset()
    sections = {k: v for k, v in base.items() if k not in ("imupipe_preset", "name", "description")}
    sections["scale"]["accel"].update(exact["scale"]["accel"])
    sections["offset"].update(exact["offset"])
    text = render_preset(sections, name="true", description="the simulated board", header=[])
    (flight / "true.yaml").write_text(text)
    rmse = {}
    for name in ("true", "board"):
        g = _graph(flight, f"./{name}.yaml", "flight.csv")
        r = cli("run", g, cwd=work)  # from another folder: the preset is found by the graph
        assert r.exit_code == 0, r.output
        rmse[name] = _rmse_deg(flight, truth)
    r = cli("run", _graph(flight, "arduimu_v3", "flight.csv"), cwd=flight)
    assert r.exit_code == 0, r.output
    rmse["thesis"] = _rmse_deg(flight, truth)
    assert rmse["board"] <= 1.2 * rmse["true"], rmse
    assert rmse["thesis"] > 5 * rmse["board"], rmse  # another board's constants are wrong


def test_two_orientations_refused_and_nothing_written(tmp_path):
    w, r = session_rotations(faces=SIX[:2], tilted=0)
    write_raw_csv(tmp_path / "two.csv", record(Board(), w, r))
    res = cli("calibrate", "two.csv", "-o", "board.yaml", cwd=tmp_path)
    assert res.exit_code == 1
    assert "missing: X up, X down, Y up, Y down" in res.stderr
    assert "no preset written" in res.stderr
    assert not (tmp_path / "board.yaml").exists()


def test_rotation_about_one_axis_refused(tmp_path):
    w, r = session_rotations(rotate_axes="z", tilted=0)
    write_raw_csv(tmp_path / "flat.csv", record(Board(), w, r))
    res = cli("calibrate", "flat.csv", "-o", "board.yaml", cwd=tmp_path)
    assert res.exit_code == 1
    assert "turned about one axis only (near its Z axis); turn it also about X and Y" in res.stderr
    assert not (tmp_path / "board.yaml").exists()


def test_preset_file_errors_point_into_the_preset(calibrated, work, tmp_path):
    text = (work / "board.yaml").read_text()
    lines = text.splitlines()
    i = next(n for n, line in enumerate(lines) if "lsb_per_unit: 131" in line)
    lines[i] = lines[i].replace("131", "fast")
    j = next(n for n, line in enumerate(lines) if line.startswith("dcm_init:"))
    lines[j] = "dcm_inti:"
    sub = tmp_path / "graphs"
    sub.mkdir()
    (sub / "board.yaml").write_text("\n".join(lines) + "\n")
    _graph(sub, "./board.yaml", "x.csv")
    (sub / "x.csv").write_text((work / "session.csv").read_text())
    r = cli("validate", "graphs/thesis.yaml", cwd=tmp_path)
    assert r.exit_code == 2
    col = lines[i].index("fast") + 1
    assert f"graphs/board.yaml:{j + 1}:1: preset: unknown stage section 'dcm_inti'" in r.stderr
    assert "(did you mean 'dcm_init'?)" in r.stderr
    # with the section name fixed, the bad value is reported where the preset has it
    lines[j] = "dcm_init:"
    (sub / "board.yaml").write_text("\n".join(lines) + "\n")
    r = cli("validate", "graphs/thesis.yaml", cwd=tmp_path)
    assert r.exit_code == 2
    assert f"graphs/board.yaml:{i + 1}:{col}: stage 'scale' (plugin 'scale'): parameter " in (
        r.stderr
    )
    r = cli("validate", sub / "thesis.yaml", cwd=sub.parent.parent)  # from elsewhere
    assert f"board.yaml:{i + 1}:{col}: stage 'scale'" in r.stderr
    (sub / "board.yaml").unlink()
    r = cli("validate", "graphs/thesis.yaml", cwd=tmp_path)
    assert r.exit_code == 2
    assert "graphs/thesis.yaml:4:" in r.stderr and "no preset file" in r.stderr


def test_physical_units_log_gets_an_offset_preset(tmp_path):
    g0 = 9.80665
    b = Board(
        accel_k=np.array([1.01, 0.992, 1.004]) * g0,
        accel_b=np.array([0.12, -0.08, 0.2]),
        accel_noise=0.02,
        gyro_drift=np.zeros(3),
        mag_counts=40.0,
        mag_h=np.array([5.0, -3.0, 8.0]),
        mag_noise=0.15,
    )
    w, r = session_rotations()
    rec = record(b, w, r, gyro_per_dps=np.pi / 180, counts=False)
    units = {"accel": "m/s^2", "gyro": "rad/s", "mag": "uT", "temp": "degC"}
    write_raw_csv(tmp_path / "imu.csv", {k: v for k, v in rec.items() if k != "dcm"}, units)
    res = cli("calibrate", "imu.csv", "-o", "imu_cal.yaml", cwd=tmp_path)
    assert res.exit_code == 0, res.output
    p = _read_yaml(tmp_path / "imu_cal.yaml")
    assert list(p) == ["imupipe_preset", "name", "description", "offset"]
    assert p["offset"]["accel"]["unit"] == "m/s^2" and p["offset"]["gyro"]["unit"] == "rad/s"
    (tmp_path / "g.yaml").write_text(
        "imupipe: 1\n"
        "sources: {imu: {plugin: csv, path: imu.csv}}\n"
        "stages: {cal: {plugin: offset, inputs: [imu], preset: ./imu_cal.yaml}}\n"
        "sinks: {out: {plugin: csv, inputs: [cal], path: out.csv}}\n"
    )
    res = cli("run", "g.yaml", cwd=tmp_path)
    assert res.exit_code == 0, res.output
    rows = list(csv.reader((tmp_path / "out.csv").open()))
    h = rows[0]
    acc = np.array([[float(r[h.index(f"accel_{a} [m/s^2]")]) for a in "xyz"] for r in rows[1:]])
    gyr = np.array([[float(r[h.index(f"gyro_{a} [rad/s]")]) for a in "xyz"] for r in rows[1:]])
    still = slice(20, 220)  # the first face, at rest
    assert abs(np.linalg.norm(acc[still], axis=1).mean() - g0) < 0.005
    assert np.abs(np.degrees(gyr[still].mean(axis=0))).max() < 0.05

    # the same log as MCAP (sensor_msgs topics) through the mcap source
    res = cli("convert", "imu.csv", "imu.mcap", cwd=tmp_path)
    assert res.exit_code == 0, res.output
    res = cli("calibrate", "imu.mcap", "-o", "from_mcap.yaml", cwd=tmp_path)
    assert res.exit_code == 0, res.output
    q = _read_yaml(tmp_path / "from_mcap.yaml")["offset"]
    for f in ("accel", "gyro"):
        assert q[f]["unit"] == p["offset"][f]["unit"]
        np.testing.assert_allclose(q[f]["value"], p["offset"][f]["value"], rtol=1e-6, atol=1e-9)
    assert "mag" in q


# ------------------------------------------------------------------ guided, live


def _emulator(log: Path, cwd: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "imupipe", "emulate", str(log), "--fast"],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready, _, _ = select.select([proc.stdout.fileno()], [], [], TIMEOUT)
    assert ready, "the emulator printed no port"
    return proc, proc.stdout.readline().strip()


@pytest.mark.parametrize("scripted", ["enter", "yes"])
def test_guided_session_against_the_emulator(work, board, tmp_path, scripted):
    proc, port = _emulator(work / "session.csv", tmp_path)
    try:
        args = ["calibrate", "--port", port, "-o", "live.yaml", "--save", "live.csv"]
        args += ["--samples", "150"]  # the simulated faces are held 5 s
        if scripted == "yes":
            r = cli(*args, "--yes", cwd=tmp_path)
        else:
            r = cli(*args, cwd=tmp_path, input="\n" * 7)  # Enter at every prompt
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=TIMEOUT)
    assert r.exit_code == 0, r.output
    err = r.stderr
    for i, face in enumerate(("Z up", "Z down", "X up", "X down", "Y up", "Y down"), 1):
        assert f"[{i}/6] {face}: put the board" in err
        assert f"{face}: done" in err
    assert "samples to go" in err and "still" in err
    assert "[rotation] turn the board slowly" in err and "coverage" in err
    assert ("press Enter" in err) == (scripted == "enter")
    assert "wrote live.yaml" in err
    p = _read_yaml(tmp_path / "live.yaml")
    k = np.array(p["scale"]["accel"]["lsb_per_unit"])
    assert np.abs(k / board.accel_k - 1).max() < 0.002
    bias = np.array(p["offset"]["gyro"]["value"])
    assert (
        np.abs(
            bias - board.gyro_bias - board.gyro_drift * (p["offset"]["gyro"]["temp_ref"] - 30)
        ).max()
        < 0.05
    )
    # the saved session calibrates offline to the same preset
    r2 = cli("calibrate", "live.csv", "-o", "again.yaml", cwd=tmp_path)
    assert r2.exit_code == 0, r2.output
    strip = [
        ln
        for ln in (tmp_path / "again.yaml").read_text().splitlines()
        if not ln.startswith("#") and "description" not in ln
    ]
    want = [
        ln
        for ln in (tmp_path / "live.yaml").read_text().splitlines()
        if not ln.startswith("#") and "description" not in ln
    ]
    assert strip[2:] == want[2:]
