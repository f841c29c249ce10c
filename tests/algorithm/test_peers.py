"""Peer estimators (VQF, Madgwick) behind imupipe's NWU DCM: frame conversions on
synthetic known orientations, gyro conventions, streaming, and a BROAD sanity check."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from imupipe.algorithm import formula1
from imupipe.evaluation import orientation_errors, quat_enu_to_dcm, read_broad_trial
from tests.algorithm.rotations import dcm_from_angles, expm

BROAD = Path(__file__).resolve().parents[1] / "data" / "broad"

needs_vqf = pytest.mark.skipif(
    __import__("importlib").util.find_spec("vqf") is None,
    reason="vqf is not installed (pip install 'imupipe[estimators]')",
)
needs_ahrs = pytest.mark.skipif(
    __import__("importlib").util.find_spec("ahrs") is None,
    reason="ahrs is not installed (pip install 'imupipe[estimators]')",
)


def synth(angles, *, rate_hz=100.0, seconds=20.0, omega=(0, 0, 0), dip=60.0, noise=1e-4,
          seed=0):  # fmt: skip
    """Known orientation ``angles`` (formula 1, degrees) turning at the constant body
    rate ``omega``: t_ns, gyro rad/s, accel m/s², mag µT, true NWU DCMs."""
    rng = np.random.default_rng(seed)
    n = round(rate_hz * seconds)
    t = np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    r0 = dcm_from_angles(*angles).T
    w = np.asarray(omega, dtype=np.float64)
    dcm = np.stack([(r0 @ expm(w * x / 1e9)).T for x in t])
    mw = np.array([math.cos(math.radians(dip)), 0.0, -math.sin(math.radians(dip))])
    accel = dcm @ np.array([0.0, 0.0, 9.81]) + rng.normal(0, noise * 9.81, (n, 3))
    mag = dcm @ mw * 45.0 + rng.normal(0, noise * 45, (n, 3))
    gyro = np.tile(w, (n, 1)) + rng.normal(0, noise, (n, 3))
    return t, gyro, accel, mag, dcm


def _wrapped(diff):
    d = np.array(diff, dtype=np.float64)
    d[..., 2] = (d[..., 2] + 180) % 360 - 180
    return d


def angle_error_deg(d_est, d_true) -> np.ndarray:
    r = np.einsum("nij,nkj->nik", d_est, d_true)
    c = np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(c))


ORIENTATIONS = [(0.0, 10.0, 30.0), (5.0, 10.0, 30.0), (-25.0, 15.0, -100.0), (10.0, -40.0, 170.0)]


# --------------------------------------------------------------------------- VQF


@needs_vqf
@pytest.mark.parametrize("angles", ORIENTATIONS)
def test_vqf_known_orientation(angles):
    from imupipe.algorithm.peers import vqf_dcm

    t, g, a, m, _ = synth(angles)
    d = vqf_dcm(t, g, a, m)
    assert np.abs(_wrapped(formula1(d[-1]) - np.array(angles))).max() < 0.5


@needs_vqf
def test_vqf_tracks_rotation_and_offline():
    from imupipe.algorithm.peers import vqf_dcm

    t, g, a, m, truth = synth((5, 10, 30), rate_hz=200, seconds=10, omega=(0.3, -0.2, 0.5))
    for offline in (False, True):
        d = vqf_dcm(t, g, a, m, offline=offline)
        assert angle_error_deg(d[1000:], truth[1000:]).max() < 0.5


@needs_vqf
def test_vqf_quaternion_frame_is_enu():
    """VQF's identity quaternion = body axes along east, north, up: in imupipe's NWU DCM
    body x points east (yaw +90°, clockwise from north)."""
    from imupipe.algorithm import peers

    d = peers.dcm_nwu_from_quat_enu(np.array([[1.0, 0, 0, 0]]))
    np.testing.assert_allclose(d[0], quat_enu_to_dcm(np.array([[1.0, 0, 0, 0]]))[0])
    np.testing.assert_allclose(formula1(d[0]), [0.0, 0.0, 90.0], atol=1e-12)
    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    d = peers.dcm_nwu_from_quat_enu(q)
    np.testing.assert_allclose(d, quat_enu_to_dcm(q), atol=1e-12)


@needs_vqf
def test_vqf_stream_split_invariant():
    from imupipe.algorithm.peers import VQFStream, vqf_dcm

    t, g, a, m, _ = synth((5, 10, 30), seconds=5, omega=(0.3, -0.2, 0.5))
    whole = vqf_dcm(t, g, a, m)
    s = VQFStream()
    parts = [
        s.update(t[lo:hi], g[lo:hi], a[lo:hi], m[lo:hi])
        for lo, hi in ((0, 2), (2, 3), (3, 400), (400, 500))
    ]
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    with pytest.raises(ValueError, match="ts"):
        VQFStream().update(t[:1], g[:1], a[:1], m[:1])
    with pytest.raises(ValueError, match="finite"):
        bad = a.copy()
        bad[3] = np.nan
        vqf_dcm(t, g, bad, m)


@needs_vqf
def test_vqf_stream_parameters_reach_vqf():
    """Parameters are VQF's keyword arguments; the stream equals the offline run with them."""
    import vqf

    from imupipe.algorithm import peers
    from imupipe.algorithm.peers import VQFStream, vqf_dcm

    t, g, a, m, _ = synth((5, 10, 30), seconds=5, omega=(0.3, -0.2, 0.5))
    params = {"tauAcc": 0.5, "magDistRejectionEnabled": False}
    s = VQFStream(params=params)
    got = s.update(t, g, a, m)
    assert s._filter.params["tauAcc"] == 0.5
    assert isinstance(s._filter, vqf.VQF)
    ts = float(np.median(np.diff(t))) / 1e9
    ref = vqf.VQF(ts, **params).updateBatch(
        *(np.ascontiguousarray(x, dtype=np.float64) for x in (g, a, m))
    )
    np.testing.assert_array_equal(got, peers.dcm_nwu_from_quat_enu(ref["quat9D"]))
    assert not np.array_equal(got, vqf_dcm(t, g, a, m))


@needs_vqf
def test_vqf_6d_has_a_good_inclination():
    from imupipe.algorithm.peers import vqf_dcm

    t, g, a, _, truth = synth((20, -10, 75))
    d = vqf_dcm(t, g, a, None)
    np.testing.assert_allclose(d[-1][:, 2], truth[-1][:, 2], atol=5e-3)  # K: up in body


# --------------------------------------------------------------------------- Madgwick


@needs_ahrs
@pytest.mark.parametrize("angles", ORIENTATIONS)
def test_madgwick_known_orientation(angles):
    from imupipe.algorithm.peers import madgwick_dcm

    t, g, a, m, _ = synth(angles, seconds=3)
    d = madgwick_dcm(t, g, a, m)
    assert np.abs(_wrapped(formula1(d[-1]) - np.array(angles))).max() < 0.5


@needs_ahrs
def test_madgwick_tracks_rotation():
    """The gyro convention (ahrs: q̇ = ½ q ⊗ ω, q body → NWU): a perfect gyro keeps the
    filter on the truth while turning."""
    from imupipe.algorithm.peers import madgwick_dcm

    t, g, a, m, truth = synth((5, 10, 30), rate_hz=100, seconds=5, omega=(0.3, -0.2, 0.5))
    d = madgwick_dcm(t, g, a, m)
    assert angle_error_deg(d, truth).max() < 0.5
    # a mirrored gyro sign would be far off
    d_bad = madgwick_dcm(t, -g, a, m)
    assert angle_error_deg(d_bad, truth).max() > 5


@needs_ahrs
def test_madgwick_stream_split_invariant_and_init():
    from imupipe.algorithm.peers import MADGWICK_BROAD_BETA, MadgwickStream, madgwick_dcm

    assert MADGWICK_BROAD_BETA == 0.12
    t, g, a, m, _ = synth((5, 10, 30), seconds=2, omega=(0.3, -0.2, 0.5))
    whole = madgwick_dcm(t, g, a, m, init_samples=5)
    assert np.isnan(whole[:4]).all() and np.isfinite(whole[4:]).all()
    s = MadgwickStream(init_samples=5)
    parts = [
        s.update(t[lo:hi], g[lo:hi], a[lo:hi], m[lo:hi])
        for lo, hi in ((0, 3), (3, 4), (4, 90), (90, 200))
    ]
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    # bad samples hold the orientation
    g2 = g.copy()
    g2[50] = np.nan
    s = MadgwickStream()
    d = s.update(t, g2, a, m)
    np.testing.assert_array_equal(d[50], d[49])
    assert s.held == 1
    with pytest.raises(ValueError):
        MadgwickStream(beta=0)


# --------------------------------------------------------------------------- BROAD


@needs_vqf
@needs_ahrs
def test_peers_on_broad_excerpt():
    """Frame sanity on real data: both peers score like themselves (BROAD north is the
    magnetic north, no declination)."""
    from imupipe.algorithm.peers import madgwick_dcm, vqf_dcm

    tr = read_broad_trial(BROAD / "02_undisturbed_slow_rotation_B.60s")
    n = 13_000  # 40 s rest, then 5 s of movement
    args = (tr["t_ns"][:n], tr["gyro"][:n], tr["accel"][:n], tr["mag"][:n])
    for fn, bound in ((vqf_dcm, 1.5), (madgwick_dcm, 2.5)):
        res = orientation_errors(fn(*args), tr["quat"][:n], tr["movement"][:n])
        assert res["samples"] > 1000
        assert res["total_rmse_deg"] < bound, (fn.__name__, res)


def test_missing_extra_names_the_extra(monkeypatch):
    import sys

    from imupipe.algorithm import peers

    monkeypatch.setitem(sys.modules, "vqf", None)
    with pytest.raises(ImportError, match=r"imupipe\[estimators\]"):
        peers.VQFStream()
    monkeypatch.setitem(sys.modules, "ahrs.filters", None)
    with pytest.raises(ImportError, match=r"'ahrs'.*imupipe\[estimators\]"):
        peers.MadgwickStream()
