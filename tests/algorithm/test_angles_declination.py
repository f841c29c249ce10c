"""Angle extraction and declination."""

from __future__ import annotations

import datetime
import math

import numpy as np
import pytest

from imupipe.algorithm import (
    THESIS_DECLINATION_DEG,
    add_declination_to_yaw,
    extract_angles,
    formula1,
    formula2,
    parse_declination,
    rotate_dcm_world,
    rotate_mag_about_up,
    wmm_declination,
)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _dcm(roll, pitch, yaw):
    """Ground truth generator of algorithm.md §3: DCM = Rx(roll)·Ry(pitch)·Rz(yaw)."""
    return _rx(math.radians(roll)) @ _ry(math.radians(pitch)) @ _rz(math.radians(yaw))


def _wrap(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def rpy():
    rng = np.random.default_rng(11)
    n = 500
    return np.stack(
        [rng.uniform(-179, 179, n), rng.uniform(-69, 69, n), rng.uniform(-179, 179, n)], axis=1
    )


def test_formula1_recovers_generator_angles(rpy, backend):
    dcm = np.stack([_dcm(*r) for r in rpy])
    np.testing.assert_allclose(formula1(dcm, backend=backend), rpy, atol=1e-9)


def test_formula2_equals_formula1_up_to_branch(rpy, backend):
    dcm = np.stack([_dcm(*r) for r in rpy])
    a2 = formula2(dcm, backend=backend)
    same = np.abs(_wrap(a2 - rpy)).max(axis=1) < 1e-8
    flipped = (
        (np.abs(_wrap(a2[:, 0] - rpy[:, 0] - 180)) < 1e-8)
        & (np.abs(_wrap(a2[:, 1] + rpy[:, 1] - 180)) < 1e-8)
        & (np.abs(_wrap(a2[:, 2] - rpy[:, 2] - 180)) < 1e-8)
    )
    assert (same | flipped).all()
    assert flipped.any()  # the branch is reported as computed, not "fixed"


def test_backends_and_numpy_agree(rpy):
    dcm = np.stack([_dcm(*r) for r in rpy])
    for f in (formula1, formula2):
        py = f(dcm, backend="python")
        np.testing.assert_allclose(f(dcm, backend="numpy"), py, atol=1e-12, rtol=0)
        np.testing.assert_array_equal(f(dcm, backend="auto"), py)


def test_angles_edge_cases(backend):
    # pitch argument slightly above 1 (non-orthonormal thesis DCM): clipped, no NaN
    d = np.eye(3)
    d[0, 2] = 1.0000000000000002
    assert formula1(d, backend=backend)[1] == 90.0
    nan_rows = np.full((2, 3, 3), np.nan)
    assert np.isnan(formula1(nan_rows, backend=backend)).all()
    assert np.isnan(formula2(nan_rows, backend=backend)).all()
    a, b = extract_angles(np.eye(3), backend=backend)
    assert a.shape == (3,) and b.shape == (3,)
    with pytest.raises(ValueError):
        formula1(np.zeros((4, 3)))


# ------------------------------------------------------------------ parse_declination


@pytest.mark.parametrize(
    ("text", "deg"),
    [
        (-7.6939, -7.6939),
        (3, 3.0),
        ("-7.6939", -7.6939),
        ("+7.6939", 7.6939),
        ("\u22127.6939", -7.6939),  # unicode minus
        ("7.6939W", -7.6939),
        ("7.6939 w", -7.6939),
        ("7.6939 West", -7.6939),
        ("7.6939E", 7.6939),
        ("7.6939 east", 7.6939),
        ("7.6939°W", -7.6939),
        ("W 7.6939", -7.6939),
        ("7°41'38\" W", -(7 + 41 / 60 + 38 / 3600)),
        ("7°41′38″W", -(7 + 41 / 60 + 38 / 3600)),
        ("7º41'38''", 7 + 41 / 60 + 38 / 3600),
        ("8 12 40 W", -(8 + 12 / 60 + 40 / 3600)),
        ("8:12:40 W", -(8 + 12 / 60 + 40 / 3600)),
        ("8d12m40s E", 8 + 12 / 60 + 40 / 3600),
        ("8°12.5' W", -(8 + 12.5 / 60)),
        ("-8°12'40\"", -(8 + 12 / 60 + 40 / 3600)),
        ("12 Oeste", -12.0),
        ("1.5e1", 15.0),
        ("0 W", 0.0),
        ("7 degrees", 7.0),
    ],
)
def test_parse_declination(text, deg):
    assert parse_declination(text) == pytest.approx(deg, abs=1e-12)


@pytest.mark.parametrize(
    "text",
    ["", "W", "East", "abc", "7 N", "7 S", "-7 W", "+7 E", "7 W E", "7°61'", "7°41'60\"",
     "181", "nan", "7.5°30'", "7 degrees W E", "7..5", True, None, [7.0], float("inf")],
)  # fmt: skip
def test_parse_declination_rejects_garbage(text):
    with pytest.raises(ValueError):
        parse_declination(text)


def test_thesis_declination_constant(preset):
    assert -0.134283693 * 180 / math.pi == THESIS_DECLINATION_DEG
    assert preset["declination"]["degrees"] == THESIS_DECLINATION_DEG
    # the thesis's DMS value agrees with its radians to 1e-7 degrees
    assert parse_declination("7°41'38\" W") == pytest.approx(THESIS_DECLINATION_DEG, abs=1e-7)


# ------------------------------------------------------------------ rotations


def test_rotate_mag_about_up_is_right_handed():
    up = np.array([[0.0, 0.0, 9.8]])
    north = np.array([[1.0, 0.0, 0.0]])
    out = rotate_mag_about_up(north, up, 90.0)
    np.testing.assert_allclose(out, [[0.0, 1.0, 0.0]], atol=1e-15)  # +x -> +y about +z


def test_rotate_mag_about_up_properties():
    rng = np.random.default_rng(2)
    mag = rng.normal(size=(100, 3))
    acc = rng.normal(size=(100, 3))
    deg = rng.uniform(-30, 30, 100)
    out = rotate_mag_about_up(mag, acc, deg)
    k = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(mag, axis=1))
    np.testing.assert_allclose((out * k).sum(1), (mag * k).sum(1), atol=1e-12)
    back = rotate_mag_about_up(out, acc, -deg)
    np.testing.assert_allclose(back, mag, atol=1e-12)
    # bad accel rows cannot be rotated: NaN (downstream skips that sample's mag)
    acc[3] = 0.0
    acc[4, 1] = np.nan
    out = rotate_mag_about_up(mag, acc, 5.0)
    assert np.isnan(out[[3, 4]]).all() and np.isfinite(np.delete(out, [3, 4], 0)).all()
    assert rotate_mag_about_up(mag[0], acc[0], 5.0).shape == (3,)


def test_rotate_dcm_world_shifts_formula1_yaw(rpy, backend):
    dcm = np.stack([_dcm(*r) for r in rpy])
    for deg in (-7.693888866330437, 25.0):
        a = formula1(rotate_dcm_world(dcm, deg), backend=backend)
        np.testing.assert_allclose(a[:, :2], rpy[:, :2], atol=1e-9)
        np.testing.assert_allclose(_wrap(a[:, 2] - rpy[:, 2] - deg), 0.0, atol=1e-9)
    # rotating a DCM that is not orthonormal: yaw still shifts exactly, K untouched
    skew = dcm.copy()
    skew[:, :, 0] *= 1.01
    out = rotate_dcm_world(skew, 10.0)
    np.testing.assert_array_equal(out[:, :, 2], skew[:, :, 2])
    np.testing.assert_allclose(
        _wrap(formula1(out)[:, 2] - formula1(skew)[:, 2] - 10.0), 0.0, atol=1e-9
    )
    assert rotate_dcm_world(np.eye(3), 1.0).shape == (3, 3)


def test_rotate_dcm_world_matches_mag_rotation_at_rest():
    """At rest, the two placements agree: rotating mag before init equals rotating the
    initial DCM's world frame."""
    from imupipe.algorithm import initial_dcm

    acc = np.array([0.1, -0.2, 1.0])
    mag = np.array([0.3, 0.1, -0.4])
    deg = -7.7
    d_mag = initial_dcm(acc, rotate_mag_about_up(mag, acc, deg))
    d_dcm = rotate_dcm_world(initial_dcm(acc, mag), deg)
    np.testing.assert_allclose(d_mag, d_dcm, atol=1e-14)


def test_add_declination_to_yaw():
    a = np.array([[1.0, 2.0, -175.0], [0.0, 0.0, 10.0]])
    out = add_declination_to_yaw(a, -7.5)
    np.testing.assert_array_equal(out, [[1.0, 2.0, -182.5], [0.0, 0.0, 2.5]])
    assert a[0, 2] == -175.0  # not modified in place
    np.testing.assert_allclose(add_declination_to_yaw(a, -7.5, wrap=True)[0, 2], 177.5)


# ------------------------------------------------------------------ WMM


def test_wmm_declination():
    pytest.importorskip("pygeomag")
    # pygeomag's documented values (Space Needle, Seattle)
    assert wmm_declination(47.6205, -122.3493, 2025.25) == pytest.approx(15.065629638512593)
    assert wmm_declination(47.6205, -122.3493, 2013.25) == pytest.approx(16.415602225952366)
    # Bucaramanga around the thesis: about 7.6° West
    d = wmm_declination(7.1193, -73.1227, datetime.date(2013, 6, 1))
    assert -8.0 < d < -7.3
    assert wmm_declination(7.1193, -73.1227, "2013-06-01") == d
    assert wmm_declination(7.1193, 286.8773, datetime.datetime(2013, 6, 1, 12)) == pytest.approx(d)
    for bad in ((95.0, 0.0, 2020.0), (0.0, 0.0, 1999.0), (0.0, 0.0, "yesterday")):
        with pytest.raises(ValueError):
            wmm_declination(*bad)


def test_declination_gives_the_same_bits_whatever_the_input_layout():
    """The rotation's dot products are summed in one fixed order: C-contiguous,
    Fortran-order and strided inputs give the same bits (np.einsum, used before, did
    not: its order follows the layout, and perhaps the machine's SIMD width)."""
    rng = np.random.default_rng(7)
    mag = rng.normal(size=(5000, 3)) * 300.0
    acc = rng.normal(size=(5000, 3))
    want = rotate_mag_about_up(mag, acc, -7.6939)
    layouts = {
        "fortran": (np.asfortranarray(mag), np.asfortranarray(acc)),
        "strided": (np.repeat(mag, 2, axis=0)[::2], np.repeat(acc, 2, axis=0)[::2]),
        "transposed view": (mag.T.copy().T, acc.T.copy().T),
    }
    for name, (m, a) in layouts.items():
        assert np.array_equal(rotate_mag_about_up(m, a, -7.6939), want), name

    from imupipe.algorithm.declination import _row_dot

    p = acc * mag
    assert np.array_equal(_row_dot(acc, mag), (p[:, 0] + p[:, 2]) + p[:, 1])
