"""BROAD evaluation: frame conversions, the error metric on constructed cases, time
alignment, and the CSV reader on the bundled excerpts."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from imupipe.algorithm import formula1
from imupipe.evaluation import (
    dcm_to_quat_enu,
    error_angles,
    evaluate,
    nearest_rotation,
    orientation_errors,
    quat_enu_to_dcm,
    quat_from_rotmat,
    quat_mul,
    read_broad_trial,
    rotmat_from_quat,
)

BROAD = Path(__file__).resolve().parents[1] / "data" / "broad"
SLOW = BROAD / "02_undisturbed_slow_rotation_B.60s"


def random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def axis_angle_quat(axis, deg):
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    h = math.radians(deg) / 2
    return np.concatenate([[math.cos(h)], math.sin(h) * axis])


def same_rotation(q1, q2, atol=1e-12):
    """q and −q are the same rotation."""
    d = np.minimum(np.abs(q1 - q2).max(axis=-1), np.abs(q1 + q2).max(axis=-1))
    return bool((d < atol).all())


# --------------------------------------------------------------------------- frames


def test_quaternion_matrix_round_trip():
    q = random_quats(2000)
    r = rotmat_from_quat(q)
    np.testing.assert_allclose(
        np.einsum("nij,nkj->nik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    assert same_rotation(quat_from_rotmat(r), q)
    assert (quat_from_rotmat(r)[:, 0] >= 0).all()
    # R·v = q ⊗ v ⊗ q*
    v = np.array([0.3, -1.2, 0.7])
    qv = quat_mul(quat_mul(q, np.concatenate([[0.0], v])), q * [1, -1, -1, -1])
    np.testing.assert_allclose(qv[:, 1:], r @ v, atol=1e-12)


def test_enu_quaternion_to_nwu_dcm():
    """Identity ENU quaternion: body x east, y north, z up. In NWU: body x = −west, so
    DCM row 0 (body x in world) is (0, −1, 0) and formula 1 yaw is +90° (east)."""
    d = quat_enu_to_dcm(np.array([[1.0, 0.0, 0.0, 0.0]]))[0]
    np.testing.assert_allclose(d, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(formula1(d), [0.0, 0.0, 90.0], atol=1e-12)
    # +90° about up from ENU identity: body x north -> yaw 0
    d = quat_enu_to_dcm(axis_angle_quat([0, 0, 1], 90.0)[None])[0]
    np.testing.assert_allclose(d, np.eye(3), atol=1e-15)
    # v_body = DCM · v_world for the up vector: K column
    q = random_quats(100, 1)
    d = quat_enu_to_dcm(q)
    up_body = np.einsum("nji,j->ni", rotmat_from_quat(q), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(d[:, :, 2], up_body, atol=1e-12)


def test_dcm_enu_round_trip_and_nwu_offset():
    q = random_quats(500, 2)
    d = quat_enu_to_dcm(q)
    assert same_rotation(dcm_to_quat_enu(d), q)
    # the README's step 1: q_enu = [cos 45°, 0, 0, sin 45°] ⊗ q_nwu, q_nwu of DCMᵀ
    q_nwu = quat_from_rotmat(np.swapaxes(d, 1, 2))
    assert same_rotation(quat_mul(axis_angle_quat([0, 0, 1], 90.0), q_nwu), q)


def test_projection_of_a_non_orthogonal_dcm():
    q = random_quats(50, 4)
    d = quat_enu_to_dcm(q)
    skewed = d.copy()
    skewed[:, :, 0] += 1e-3 * d[:, :, 2]  # I tilted towards K (thesis mode drift)
    skewed[:, :, 0] /= np.linalg.norm(skewed[:, :, 0], axis=1, keepdims=True)
    p = nearest_rotation(skewed)
    np.testing.assert_allclose(
        np.einsum("nij,nkj->nik", p, p), np.broadcast_to(np.eye(3), p.shape), atol=1e-12
    )
    assert np.allclose(np.linalg.det(p), 1.0)
    err = orientation_errors(skewed, q)
    assert err["total_rmse_deg"] < 0.05
    nan = np.full((1, 3, 3), np.nan)
    assert np.isnan(nearest_rotation(nan)).all() and np.isnan(dcm_to_quat_enu(nan)).all()


# --------------------------------------------------------------------------- metric


@pytest.mark.parametrize(
    ("axis", "deg", "total", "heading", "incl"),
    [
        ([0, 0, 1], 3.0, 3.0, 3.0, 0.0),  # about up: pure heading error
        ([1, 0, 0], 2.0, 2.0, 0.0, 2.0),  # about east: pure inclination error
        ([0, 1, 1], 5.0, 5.0, None, None),
    ],
)
def test_known_constant_error(axis, deg, total, heading, incl):
    """Estimate = e ⊗ truth with a constant world-frame error e: known RMSE."""
    q_truth = random_quats(300, 5)
    e = axis_angle_quat(axis, deg)
    d_est = quat_enu_to_dcm(quat_mul(e, q_truth))
    res = orientation_errors(d_est, q_truth)
    assert res["total_rmse_deg"] == pytest.approx(total, abs=1e-9)
    if heading is not None:
        # (a zero error component is only ~1e-6° exact: acos near 1 in the formula)
        assert res["heading_rmse_deg"] == pytest.approx(heading, abs=1e-5)
        assert res["inclination_rmse_deg"] == pytest.approx(incl, abs=1e-5)
    else:  # w, z of e: heading 2·atan(|z/w|), inclination 2·acos(√(w²+z²))
        w, z = e[0], e[3]
        assert res["heading_rmse_deg"] == pytest.approx(
            math.degrees(2 * math.atan(abs(z / w))), abs=1e-9
        )
        assert res["inclination_rmse_deg"] == pytest.approx(
            math.degrees(2 * math.acos(math.hypot(w, z))), abs=1e-9
        )
    assert res["samples"] == 300


def test_rmse_of_mixed_errors_mask_and_nan():
    q_truth = random_quats(400, 6)
    errs = np.where(np.arange(400) % 2 == 0, 3.0, 4.0)
    q_est = np.stack(
        [quat_mul(axis_angle_quat([0, 0, 1], x), q) for x, q in zip(errs, q_truth, strict=True)]
    )
    d_est = quat_enu_to_dcm(q_est)
    res = orientation_errors(d_est, q_truth)
    assert res["total_rmse_deg"] == pytest.approx(math.sqrt((9 + 16) / 2), abs=1e-9)
    assert res["total_mean_deg"] == pytest.approx(3.5, abs=1e-9)
    assert res["total_max_deg"] == pytest.approx(4.0, abs=1e-9)
    # movement mask: only the 3° samples; NaN truth and NaN estimate rows are left out
    mask = errs == 3.0
    q_truth2 = q_truth.copy()
    q_truth2[1] = np.nan  # masked out anyway
    q_truth2[2] = np.nan
    d_est2 = d_est.copy()
    d_est2[4] = np.nan
    res = orientation_errors(d_est2, q_truth2, mask)
    assert res["total_rmse_deg"] == pytest.approx(3.0, abs=1e-9)
    assert res["samples"] == 198
    assert res["skipped_truth_nan"] == 1
    assert res["skipped_estimate_nan"] == 1


def test_error_angles_match_rotation_matrix_angle():
    """Independent check of the total error: the angle of R_est·R_truthᵀ."""
    a = random_quats(300, 7)
    b = random_quats(300, 8)
    total, heading, incl = error_angles(a, b)
    r = rotmat_from_quat(a) @ np.swapaxes(rotmat_from_quat(b), 1, 2)
    ang = np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(total, ang, atol=1e-7)
    assert (heading <= total + 1e-12).all() and (incl <= total + 1e-12).all()


def test_shape_errors():
    with pytest.raises(ValueError):
        orientation_errors(np.zeros((3, 3)), np.zeros((1, 4)))
    with pytest.raises(ValueError):
        orientation_errors(np.zeros((2, 3, 3)), np.zeros((3, 4)))


# --------------------------------------------------------------------------- time alignment


def _trajectory(t_s):
    """A smooth trajectory: rotation about a fixed tilted axis at 0.5 rad/s."""
    return np.stack([axis_angle_quat([0.2, -0.4, 1.0], math.degrees(0.5 * x)) for x in t_s])


def test_evaluate_nearest_and_interp():
    tt = np.arange(0, 2_000_000_000, 10_000_000, dtype=np.int64)  # truth at 100 Hz
    q_truth = _trajectory(tt / 1e9)
    te = np.arange(0, 2_000_000_000, 20_000_000, dtype=np.int64) + 5_000_000  # 50 Hz, offset
    d_est = quat_enu_to_dcm(_trajectory(te / 1e9))
    near = evaluate(te, d_est, tt, q_truth)
    # nearest is at most 5 ms … 15 ms away at 0.5 rad/s
    assert 0.1 < near["total_rmse_deg"] < 0.5
    interp = evaluate(te, d_est, tt, q_truth, match="interp")
    assert interp["total_rmse_deg"] < 1e-6
    assert interp["unmatched"] == 2  # the first/last truth rows are outside the estimate
    # identical time bases: same as orientation_errors
    d_same = quat_enu_to_dcm(q_truth)
    assert evaluate(tt, d_same, tt, q_truth)["total_rmse_deg"] < 1e-6
    # tolerance: truth rows far from any estimate are unmatched
    res = evaluate(te[:10], d_est[:10], tt, q_truth, tolerance_s=0.02)
    assert res["unmatched"] > 150
    with pytest.raises(ValueError):
        evaluate(te[::-1], d_est, tt, q_truth)


def test_evaluate_skips_nan_estimates():
    tt = np.arange(0, 1_000_000_000, 10_000_000, dtype=np.int64)
    q = _trajectory(tt / 1e9)
    d = quat_enu_to_dcm(q)
    d[:20] = np.nan  # no orientation before DCM0
    res = evaluate(tt, d, tt, q, tolerance_s=0.005)
    assert res["unmatched"] == 20
    assert res["samples"] == 80


# --------------------------------------------------------------------------- files


def test_read_excerpt():
    tr = read_broad_trial(SLOW)
    n = len(tr["t_ns"])
    assert n == 17_143
    assert tr["t_ns"].dtype == np.int64 and tr["t_ns"][1] == 3_500_000
    for k in ("accel", "gyro", "mag"):
        assert tr[k].shape == (n, 3) and np.isfinite(tr[k]).all()
    assert tr["quat"].shape == (n, 4)
    assert tr["movement"].dtype == bool
    first_move = int(np.argmax(tr["movement"]))
    assert tr["t_ns"][first_move] == pytest.approx(40.07e9, abs=0.01e9)
    assert np.isnan(tr["quat"][0]).all()
    ok = np.isfinite(tr["quat"]).all(axis=1)
    np.testing.assert_allclose(np.linalg.norm(tr["quat"][ok], axis=1), 1.0, atol=1e-6)
    assert np.linalg.norm(tr["accel"][:100], axis=1).mean() == pytest.approx(9.82, abs=0.05)
    # the file names work too
    tr2 = read_broad_trial(BROAD / "02_undisturbed_slow_rotation_B.60s.imu.csv.gz")
    np.testing.assert_array_equal(tr2["gyro"], tr["gyro"])
    with pytest.raises(FileNotFoundError):
        read_broad_trial(BROAD / "nope")


def test_truth_frame_agrees_with_the_sensors():
    """The truth is ENU with the magnetic north: at rest, up in body axes (from the truth)
    is the accelerometer direction, and north is the horizontal field."""
    tr = read_broad_trial(SLOW)
    ok = np.isfinite(tr["quat"]).all(axis=1) & ~tr["movement"]
    d = quat_enu_to_dcm(tr["quat"][ok])
    a = tr["accel"][ok] / np.linalg.norm(tr["accel"][ok], axis=1, keepdims=True)
    tilt = np.degrees(np.arccos(np.clip(np.sum(a * d[:, :, 2], axis=1), -1, 1)))
    assert np.median(tilt) < 1.0
    m = tr["mag"][ok]
    m_world = np.einsum("nji,nj->ni", d, m).mean(axis=0)  # DCMᵀ · m: NWU
    decl = math.degrees(math.atan2(-m_world[1], m_world[0]))  # east positive
    assert abs(decl) < 3.0
    assert m_world[2] < 0  # northern hemisphere: the field points down
