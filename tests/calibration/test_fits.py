"""The fits of ``imupipe calibrate`` on simulated sessions with known constants
(tests/calibration/simulator.py; none of them the thesis's), with realistic noise."""

from __future__ import annotations

import numpy as np
import pytest

from imupipe.algorithm import calibration_fit as cf
from imupipe.calibrate.session import Options, analyse, recording_from_columns
from imupipe.presets import load_preset
from tests.calibration.simulator import SIX, Board, record, session, session_rotations

BASE = load_preset("arduimu_v3")


def as_recording(rec: dict, units: dict | None = None):
    units = units or dict.fromkeys(("accel", "gyro", "mag", "mag_ref", "temp"), "lsb")
    cols = {k: v for k, v in rec.items() if k not in ("t_ns", "dcm")}
    return recording_from_columns(rec["t_ns"], cols, {}, units, "simulated")


@pytest.fixture(scope="module")
def board():
    return Board()


@pytest.fixture(scope="module")
def cal(board):
    return analyse(as_recording(session(board)), Options(), BASE)


def test_static_segments_found_and_labelled(cal):
    faces = [s.face for s in cal.segments]
    assert faces[:6] == ["Z up", "Z down", "X up", "X down", "Y up", "Y down"]
    assert len(cal.segments) == 14  # six faces + eight tilted poses, nothing from the moves
    assert all(4.0 < s.duration_s < 5.0 for s in cal.segments)  # held 5 s, edges trimmed


def test_six_face_offsets_and_scales(cal, board):
    f = cal.faces
    assert np.abs(f.offset - board.accel_b).max() < 2.0  # LSB
    assert np.abs(f.scale / board.accel_k - 1).max() < 0.002


def test_full_accel_model(cal, board):
    a = cal.accel
    assert a.model == "full" and a.orientations == 14
    assert np.abs(a.offset - board.accel_b).max() < 2.0
    assert np.abs(a.scale / board.accel_k - 1).max() < 0.002
    # gain·S = identity: misalignment recovered (the lower-triangular convention)
    gain = a.matrix / a.scale
    assert np.abs(gain @ board.accel_s - np.eye(3)).max() < 2e-3
    assert a.residual_mg < a.per_axis_residual_mg


def test_gyro_bias_and_drift(cal, board):
    g = cal.gyro
    true_at_ref = board.gyro_bias + board.gyro_drift * (g.temp_ref - 30.0)
    assert np.abs(g.bias / 131 - true_at_ref).max() < 0.05  # deg/s
    assert g.drift is not None
    assert np.abs(g.drift / 131 - board.gyro_drift).max() < 0.005


def test_mag_hard_and_soft_iron(cal, board):
    fit = cal.mag.fit
    assert fit.model == "full"
    assert np.linalg.norm(fit.center - board.mag_h) < 0.01 * board.mag_counts
    truth = np.linalg.inv(board.mag_w)
    truth /= np.cbrt(np.linalg.det(truth))
    assert np.linalg.norm(fit.matrix - truth) / np.linalg.norm(truth) < 0.01
    assert cal.mag.coverage.fraction > 0.9
    assert cal.ok, cal.problems


def test_per_axis_mag_is_the_diagonal_special_case(board):
    b = Board(mag_w=np.diag([1.05, 0.96, 1.0]))
    cal = analyse(as_recording(session(b, tilted=0)), Options(mag_model="per-axis"), BASE)
    fit = cal.mag.fit
    assert fit.model == "per-axis"
    assert np.allclose(fit.matrix, np.diag(np.diag(fit.matrix)))
    truth = np.diag(1 / np.array([1.05, 0.96, 1.0]))
    truth /= np.cbrt(np.linalg.det(truth))
    assert np.linalg.norm(fit.matrix - truth) / np.linalg.norm(truth) < 0.01
    assert np.linalg.norm(fit.center - b.mag_h) < 0.01 * b.mag_counts
    assert cal.accel.model == "per-axis"  # six faces only: no full accel model


def test_two_orientations_refused_naming_the_faces():
    w, r = session_rotations(faces=SIX[:2], tilted=0)
    cal = analyse(as_recording(record(Board(), w, r)), Options(), BASE)
    assert not cal.ok
    text = " ".join(cal.problems)
    assert "2 orientations (Z down, Z up)" in text
    assert "missing: X up, X down, Y up, Y down" in text


@pytest.mark.parametrize("axis", ["z", "x"])
def test_rotation_about_one_axis_refused_naming_the_motion(axis):
    w, r = session_rotations(rotate_axes=axis, tilted=0)
    cal = analyse(as_recording(record(Board(), w, r)), Options(), BASE)
    assert not cal.ok
    (problem,) = cal.problems
    up = axis.upper()
    others = " and ".join(a for a in "XYZ" if a != up)
    assert problem.startswith("magnetometer: the data cover")
    assert f"turned about one axis only (near its {up} axis); turn it also about {others}" in (
        problem
    )
    assert cal.mag.coverage.fraction < 0.5


def test_physical_units_residual_errors():
    """A log in m/s^2, rad/s, uT with small residual errors (another IMU)."""
    g0 = 9.80665
    b = Board(
        accel_k=np.array([1.01, 0.992, 1.004]) * g0,
        accel_b=np.array([0.12, -0.08, 0.2]),
        accel_noise=0.02,
        gyro_bias=np.array([0.3, -0.2, 0.1]),
        gyro_drift=np.zeros(3),
        gyro_noise=0.05,
        mag_counts=40.0,
        mag_h=np.array([5.0, -3.0, 8.0]),
        mag_noise=0.15,
    )
    w, r = session_rotations()
    rec = record(b, w, r, gyro_per_dps=np.pi / 180, counts=False)
    units = {"accel": "m/s^2", "gyro": "rad/s", "mag": "uT", "temp": "degC"}
    cal = analyse(as_recording(rec, units), Options(), None)
    assert cal.ok, cal.problems
    a = cal.accel
    assert np.abs(a.offset - b.accel_b).max() < 0.01  # m/s^2
    assert np.abs(a.scale / b.accel_k - 1).max() < 0.002
    assert np.abs(cal.gyro.bias - np.radians(b.gyro_bias)).max() < np.radians(0.05)
    assert np.linalg.norm(cal.mag.fit.center - b.mag_h) < 0.01 * 40.0


def test_ellipsoid_fit_refuses_degenerate_points():
    t = np.linspace(0, 2 * np.pi, 200)
    circle = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
    fit = cf.fit_ellipsoid(circle)
    assert fit is None or fit.condition > 1e3
    assert cf.fit_ellipsoid(circle[:5]) is None
