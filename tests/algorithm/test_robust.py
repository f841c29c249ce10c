"""Robust DCM mode: batch-split invariance, backend equality, conventions, rate
independence, bias estimation, disturbance gating, synth-a and BROAD accuracy."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from imupipe.algorithm import (
    InitAccumulator,
    formula1,
    rotate_dcm_world,
    rotate_mag_about_up,
    run_thesis,
)
from imupipe.algorithm.robust import (
    COUNTER_NAMES,
    RobustDCM,
    RobustParams,
    RobustState,
    propagate_robust,
    run_robust,
)
from imupipe.evaluation import orientation_errors, read_broad_trial
from tests.algorithm.rotations import dcm_from_angles, expm

BROAD = Path(__file__).resolve().parents[1] / "data" / "broad"
SLOW = BROAD / "02_undisturbed_slow_rotation_B.60s"
FAST = BROAD / "07_undisturbed_fast_rotation_B.60s"


# --------------------------------------------------------------------------- helpers


def synth(angles=(5.0, 10.0, 30.0), *, rate_hz=100.0, seconds=20.0, omega=(0, 0, 0),
          moving_from_s=0.0, dip=60.0, g=9.81, noise=1e-4, gyro_bias=(0, 0, 0), seed=0):  # fmt: skip
    """Stationary, then (from ``moving_from_s``) a constant body rate ``omega``; returns
    t_ns, gyro, accel, mag and the true DCMs."""
    rng = np.random.default_rng(seed)
    n = round(rate_hz * seconds)
    t = np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    r0 = dcm_from_angles(*angles).T  # body -> world
    w = np.asarray(omega, dtype=np.float64)
    tm = np.clip(t / 1e9 - moving_from_s, 0.0, None)
    dcm = np.stack([(r0 @ expm(w * x)).T for x in tm])
    up = np.array([0.0, 0.0, 1.0])
    mw = np.array([math.cos(math.radians(dip)), 0.0, -math.sin(math.radians(dip))])
    accel = dcm @ up * g + rng.normal(0, noise * g, (n, 3))
    mag = dcm @ mw * 45.0 + rng.normal(0, noise * 45.0, (n, 3))
    # the rate of sample n acts over (t[n-1], t[n]]
    gyro = np.where((t / 1e9 > moving_from_s)[:, None], w, 0.0)
    gyro = gyro + np.asarray(gyro_bias) + rng.normal(0, noise, (n, 3))
    return t, gyro, accel, mag, dcm


def angle_error_deg(d_est, d_true) -> np.ndarray:
    """Rotation angle between estimated and true DCMs, degrees."""
    r = np.einsum("nij,nkj->nik", d_est, d_true)
    c = np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(c))


@pytest.fixture(scope="module")
def slow():
    return read_broad_trial(SLOW)


@pytest.fixture(scope="module")
def fast():
    return read_broad_trial(FAST)


def _args(tr, n=None):
    s = slice(None, n)
    return tr["t_ns"][s], tr["gyro"][s], tr["accel"][s], tr["mag"][s]


def _with_bad_input(tr, n):
    """An excerpt with every kind of bad sample the kernel must survive."""
    t, g, a, m = (np.array(x, copy=True) for x in _args(tr, n))
    a[300] = np.nan
    a[301] = 0.0
    m[400] = np.inf
    m[401] = 0.0
    g[500] = np.nan
    t[600:] += 2_000_000_000  # a 2 s gap
    t[700] = t[699]  # dt = 0
    return t, g, a, m


# --------------------------------------------------------------------------- resumability


@pytest.mark.parametrize("trial", ["slow", "fast"])
def test_batch_split_invariance(trial, request, backend):
    tr = request.getfixturevalue(trial)
    args = _with_bad_input(tr, 6000)
    whole, st_whole, diag_whole = run_robust(*args, backend=backend, diagnostics=True)
    rng = np.random.default_rng(1)
    cuts = np.unique(np.concatenate([[0, 1, 2, 7, 19, 20, 21, 600, 601],
                                     rng.integers(1, 6000, 25), [6000]]))  # fmt: skip
    st = RobustState()
    parts, biases = [], []
    for lo, hi in itertools.pairwise(cuts):
        d, st, diag = propagate_robust(
            st, *(x[lo:hi] for x in args), backend=backend, diagnostics=True
        )
        parts.append(d)
        biases.append(diag["bias"])
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    np.testing.assert_array_equal(np.concatenate(biases), diag_whole["bias"])
    np.testing.assert_array_equal(st.vector, st_whole.vector)
    assert st.counters == st_whole.counters
    assert st.prev_t_ns == st_whole.prev_t_ns


def test_streaming_wrapper_and_empty_batches(slow):
    args = _args(slow, 3000)
    whole, _ = run_robust(*args)
    r = RobustDCM()
    out = [r.update(*(x[lo:hi] for x in args)) for lo, hi in ((0, 0), (0, 5), (5, 5), (5, 3000))]
    np.testing.assert_array_equal(np.concatenate(out), whole)


def test_state_not_modified(slow):
    args = _args(slow, 500)
    _, st = run_robust(*(x[:300] for x in args))
    before = st.copy()
    propagate_robust(st, *(x[300:] for x in args))
    np.testing.assert_array_equal(st.vector, before.vector)
    assert st.counters == before.counters


# --------------------------------------------------------------------------- backends


def test_backends_identical(fast):
    pytest.importorskip("numba")
    args = _with_bad_input(fast, 8000)
    d_py, st_py, g_py = run_robust(*args, backend="python", diagnostics=True)
    d_nb, st_nb, g_nb = run_robust(*args, backend="numba", diagnostics=True)
    np.testing.assert_array_equal(d_py, d_nb)
    for k in g_py:
        np.testing.assert_array_equal(g_py[k], g_nb[k])
    np.testing.assert_array_equal(st_py.vector, st_nb.vector)
    assert st_py.counters == st_nb.counters


def test_bad_input_never_raises_or_writes_nan(fast):
    args = _with_bad_input(fast, 1000)
    d, st = run_robust(*args)
    init = RobustParams().init_samples
    assert np.isnan(d[: init - 1]).all()
    assert np.isfinite(d[init - 1 :]).all()
    c = st.counters
    assert set(c) == set(COUNTER_NAMES)
    assert c["bad_accel"] == 2
    assert c["bad_mag"] >= 2
    assert c["bad_gyro"] == 1
    assert c["gaps"] == 1
    assert c["non_positive_dt"] == 1
    assert c["samples"] == 1000 - init


def test_orthonormal(fast):
    d, _ = run_robust(*_args(fast, 8000))
    d = d[np.isfinite(d).all(axis=(1, 2))]
    err = np.abs(np.einsum("nij,nkj->nik", d, d) - np.eye(3)).max()
    assert err < 1e-12
    assert np.allclose(np.linalg.det(d), 1.0, atol=1e-12)


# --------------------------------------------------------------------------- conventions


@pytest.mark.parametrize("angles", [(5.0, 10.0, 30.0), (-20.0, 35.0, -120.0), (0.0, 0.0, 179.0)])
def test_known_static_orientation(angles):
    t, g, a, m, _ = synth(angles, seconds=5.0)
    d, _ = run_robust(t, g, a, m)
    got = formula1(d[-1])
    diff = got - np.array(angles)
    diff[2] = (diff[2] + 180) % 360 - 180
    assert np.abs(diff).max() < 0.5, got


def test_tracks_constant_rotation_and_units():
    """The gyro sign convention (physical body rate; the kernel applies the kinematic
    minus) and the exact step: a 3 rad/s rotation is followed closely; the accel unit
    does not matter."""
    t, g, a, m, truth = synth((10, -5, 40), rate_hz=200, seconds=8, omega=(1.0, -2.0, 2.0),
                              moving_from_s=2.0)  # fmt: skip
    d, _ = run_robust(t, g, a, m)
    ok = np.isfinite(d).all(axis=(1, 2))
    assert angle_error_deg(d[ok], truth[ok]).max() < 0.5
    d_g, _ = run_robust(t, g, a / 9.81, m, RobustParams(gravity=1.0))
    assert angle_error_deg(d_g[ok], d[ok]).max() < 1e-4
    d_dps, _ = run_robust(t, np.degrees(g), a, m, gyro_unit="deg/s")
    assert angle_error_deg(d_dps[ok], d[ok]).max() < 1e-4


def test_rate_independent_time_constant():
    """A 10° tilt error decays as the step response of the second-order Butterworth
    low-pass (cut-off ``√2/τ`` rad/s, damping ``1/√2``): at ``t = τ`` the error is
    ``10°·e⁻¹·(cos 1 + sin 1)``, at 50 Hz as at 400 Hz, with or without the
    magnetometer (where the tilted start also disturbs the heading, alike at both
    rates). The motion bias estimate is off: it would read the decaying error as a bias."""
    p = RobustParams(bias_tau_s=None, bias_tau_6d_s=None)
    errs = {}
    for rate in (50.0, 400.0):
        for use_mag in (False, True):
            t, g, a, m, truth = synth((0, 0, 0), rate_hz=rate, seconds=40.0, noise=0.0)
            k = int(30 * rate)  # seed after the start-up phase (30 s since the start)
            seed = np.full((len(t), 3, 3), np.nan)
            seed[k] = dcm_from_angles(10.0, 0.0, 0.0)
            d, _ = propagate_robust(RobustState(), t, g, a, m if use_mag else None, p, seed=seed)
            j = k + int(p.tau_acc_s * rate)
            errs[rate, use_mag] = angle_error_deg(d[j : j + 1], truth[j : j + 1])[0]
    expected = 10.0 * math.exp(-1.0) * (math.cos(1.0) + math.sin(1.0))
    assert errs[50.0, False] == pytest.approx(expected, abs=0.1)
    assert errs[400.0, False] == pytest.approx(expected, abs=0.1)
    assert errs[50.0, True] == pytest.approx(errs[400.0, True], abs=0.1)


def test_seed_path_matches_internal_init(slow):
    args = _args(slow, 4000)
    d_int, _ = run_robust(*args)
    init = InitAccumulator(20)
    seed = init.update(args[0], args[2], args[3])
    d_seed, _ = propagate_robust(RobustState(), *args, seed=seed)
    np.testing.assert_array_equal(d_seed[19], d_int[19])
    assert np.isnan(d_seed[:19]).all()
    assert angle_error_deg(d_seed[19:], d_int[19:]).max() < 0.05


def test_params_validation():
    with pytest.raises(ValueError):
        RobustParams(tau_acc_s=0)
    with pytest.raises(ValueError):
        RobustParams(acc_accept=0.3, acc_reject=0.2)
    with pytest.raises(ValueError):
        RobustParams(init_samples=0)
    with pytest.raises(ValueError):
        RobustParams(mag_reject_factor=0.5)
    with pytest.raises(ValueError):
        run_robust(np.zeros(3, np.int64), np.zeros((3, 3)), np.zeros((2, 3)), np.zeros((3, 3)))
    assert RobustParams().replace(tau_mag_s=5.0).tau_mag_s == 5.0


# --------------------------------------------------------------------------- robustness


def test_gyro_bias_learnt_at_rest():
    bias = np.array([0.01, -0.02, 0.005])
    t, g, a, m, truth = synth((0, 20, -60), rate_hz=100, seconds=30, omega=(0.5, 0.3, -0.8),
                              moving_from_s=10.0, gyro_bias=bias)  # fmt: skip
    d, _, diag = run_robust(t, g, a, m, diagnostics=True)
    assert diag["rest"][200:900].all()
    np.testing.assert_allclose(diag["bias"][999], bias, atol=2e-4)
    err = angle_error_deg(d[19:], truth[19:])
    assert err[1000:].max() < 0.6  # what the first 1.6 s of unknown bias left
    assert err[-100:].max() < 0.4
    no_bias = RobustParams(rest_min_s=1e9, bias_tau_s=None)
    d0, _ = run_robust(t, g, a, m, no_bias)
    assert angle_error_deg(d0[19:], truth[19:])[1000:].max() > 2.0


def test_gyro_bias_learnt_in_motion():
    """No rest at all: the motion bias estimate (correction rate low-passed) removes part
    of a constant bias and the error drops."""
    bias = np.array([0.01, -0.008, 0.006])
    t, g, a, m, truth = synth((0, 20, -60), rate_hz=50, seconds=180, omega=(0.2, 0.1, -0.3),
                              gyro_bias=bias)  # fmt: skip
    err = {}
    for bt in (None, 120.0):
        d, _, diag = run_robust(t, g, a, m, RobustParams(rest_min_s=1e9, bias_tau_s=bt),
                                diagnostics=True)  # fmt: skip
        assert not diag["rest"].any()
        e = angle_error_deg(d[19:], truth[19:])[3000:]
        err[bt] = float(np.sqrt(np.mean(e * e)))
    assert err[120.0] < 0.85 * err[None]
    assert np.dot(diag["bias"][-1], bias) > 0.3 * np.dot(bias, bias)


def _push(a, truth, lo, hi, acc_world):
    """Add a linear acceleration given in world (NWU) axes to the specific force."""
    a = a.copy()
    a[lo:hi] += np.einsum("nij,j->ni", truth[lo:hi], np.asarray(acc_world, dtype=float))
    return a


def test_constant_linear_acceleration_5s():
    """5 s of a constant 3 m/s² horizontal acceleration (a car pulling away; the naive
    accelerometer tilt is 17°) on a sensor turning slowly. The default filter (the
    strapdown-frame low-pass alone) follows it as a 3 s low-pass does; with the gate on
    the sustained acceleration (``acc_accept``) the inclination holds to a fraction of a
    degree, and it recovers once the acceleration ends. (The gate is off by default: on
    BROAD it costs more than it saves, docs/accuracy.md.)"""
    t, g, a, m, truth = synth((5, -10, 30), rate_hz=100, seconds=60, omega=(0.0, 0.0, 0.2),
                              moving_from_s=10.0)  # fmt: skip
    a = _push(a, truth, 3000, 3500, (3.0, 0.0, 0.0))
    naive = math.degrees(math.atan2(3.0, 9.81))
    gated = RobustParams(acc_accept=0.1, acc_reject=0.2)
    err = {}
    for name, p in (("default", None), ("gated", gated)):
        d, _st = run_robust(t, g, a, m, p)
        e = angle_error_deg(d, truth)
        err[name] = e[3000:3600].max()
        assert e[5000:].max() < 1.0  # recovered 15 s after the push (the heading last)
    assert err["gated"] < 1.5
    # the default follows as the low-pass's step response: 83 % of the way at t = 5/3 τ
    step = 1 - math.exp(-5 / 3) * (math.cos(5 / 3) + math.sin(5 / 3))
    assert err["default"] == pytest.approx(step * naive, abs=1.0)
    # a push that stops again (1 g for 0.5 s, then -1 g for 0.5 s: the velocity comes
    # back to zero) integrates to nothing in the strapdown-frame low-pass
    a0 = synth((5, -10, 30), rate_hz=100, seconds=60, omega=(0.0, 0.0, 0.2),
               moving_from_s=10.0)[2]  # fmt: skip
    a2 = _push(_push(a0, truth, 3000, 3050, (9.81, 0.0, 0.0)), truth, 3050, 3100,
               (-9.81, 0.0, 0.0))  # fmt: skip
    d, _ = run_robust(t, g, a2, m)
    e = angle_error_deg(d, truth)[3000:3600]
    assert e.max() < 0.1 * math.degrees(math.atan(1.0))


def test_translation_back_and_forth_averages_out():
    """A 1 Hz back-and-forth translation of ±8 m/s² (more than the BROAD fast
    translation trials): the strapdown-frame low-pass averages it out, so the
    inclination stays within a degree, where the accelerometer's direction swings by 39°."""
    t, g, a, m, truth = synth((0, 15, -40), rate_hz=200, seconds=60, omega=(0.1, 0.0, 0.3),
                              moving_from_s=5.0)  # fmt: skip
    s = t / 1e9
    lin = np.zeros((len(t), 3))
    on = s > 10
    lin[on, 0] = 8.0 * np.sin(2 * np.pi * s[on])
    lin[on, 1] = 4.0 * np.sin(2 * np.pi * 0.7 * s[on])
    a = a + np.einsum("nij,nj->ni", truth, lin)
    d, _ = run_robust(t, g, a, m)
    e = angle_error_deg(d, truth)
    assert e[2000:].max() < 3.0  # the start of the oscillation: a velocity step
    assert e[4000:].max() < 1.0


def test_magnet_near_the_path_is_rejected_then_recovered():
    """The sensor passes a magnet for 20 s (its field grows and fades with the distance):
    the disturbance is detected (norm and dip off the learnt reference), the heading is
    the gyro's meanwhile, and the magnetometer is used again afterwards."""
    t, g, a, m, truth = synth((0, 0, 45), rate_hz=100, seconds=120, omega=(0, 0, 0.15),
                              moving_from_s=5.0, gyro_bias=(0, 0, 0.002))  # fmt: skip
    s = t / 1e9
    # a dipole passed at 10 cm, 5 cm/s: its field falls as the cube of the distance
    near = ((0.1 / np.hypot(0.1, 0.05 * (s - 50.0))) ** 3)[:, None]
    m_dist = m + near * np.einsum("nij,j->ni", truth, np.array([60.0, 40.0, 20.0]))
    # at VQF's heading time constant (9 s) a believed field would do real harm
    p = RobustParams(tau_mag_s=9.0)
    d, st = run_robust(t, g, a, m_dist, p)
    e = angle_error_deg(d, truth)
    believe = p.replace(mag_norm_th=10.0, mag_dip_th_deg=90.0)
    e_raw = angle_error_deg(run_robust(t, g, a, m_dist, believe)[0], truth)
    assert e_raw[4000:6000].max() > 10.0
    # what gets through is the fringe, where the norm and dip are still within bounds
    assert e[4000:6000].max() < 0.3 * e_raw[4000:6000].max()
    assert e[4000:6000].max() < 3.0
    assert st.counters["mag_gated"] > 300
    assert e[-1000:].max() < 0.6  # back on the magnetometer
    d_def, _ = run_robust(t, g, a, m_dist)  # the defaults (slower heading) do better still
    assert angle_error_deg(d_def, truth)[4000:6000].max() < e[4000:6000].max()


def test_magnet_attached_to_the_body():
    """A magnet fixed to the sensor from 30 s on (a hard-iron offset in body axes): the
    field's norm and dip change with the orientation, the correction stays off, and the
    heading is held by the gyro instead of swinging with the offset."""
    t, g, a, m, truth = synth((0, 10, 0), rate_hz=100, seconds=90, omega=(0.3, -0.2, 0.6),
                              moving_from_s=5.0)  # fmt: skip
    m2 = m.copy()
    m2[3000:] += np.array([25.0, -15.0, 10.0])
    d, st = run_robust(t, g, a, m2)
    e = angle_error_deg(d, truth)
    d_raw, _ = run_robust(t, g, a, m2, RobustParams(mag_norm_th=10.0, mag_dip_th_deg=90.0))
    assert angle_error_deg(d_raw, truth)[3000:].max() > 10.0
    assert e[3000:].max() < 1.0
    assert st.counters["mag_gated"] > 4000


def test_new_field_is_accepted():
    """A permanent change of field (a new room, a steel desk) consistent while the sensor
    turns becomes the new reference after ``mag_new_s``."""
    t, g, a, m, truth = synth((0, 0, 45), rate_hz=100, seconds=120, omega=(0, 0, 0.5),
                              moving_from_s=5.0)  # fmt: skip
    m2 = m.copy()
    m2[3000:] *= 1.5  # same direction, 50 % stronger: heading still right
    p = RobustParams()
    d, st = run_robust(t, g, a, m2, p)
    assert st.counters["mag_new_field"] == 1
    assert st.mag_reference[0] == pytest.approx(1.5 * 45.0, rel=0.01)
    assert angle_error_deg(d, truth)[3000 + int(p.mag_new_s * 100) + 500 :].max() < 0.5


def test_rest_break_30s():
    """30 s at rest in the middle of a motion, with a gyro bias: the bias is learnt at
    rest, so even without the magnetometer (6D) the heading does not drift during the
    break, and the motion afterwards is tracked."""
    bias = np.array([0.004, -0.003, 0.006])  # 0.2-0.35 °/s
    n_rate = 100
    t1, g1, a1, _m1, tr1 = synth((10, -5, 20), rate_hz=n_rate, seconds=100,
                                omega=(0.2, 0.3, -0.4), gyro_bias=bias)  # fmt: skip
    # rest from 30 s to 60 s: hold the orientation reached at 30 s
    k0, k1 = 30 * n_rate, 60 * n_rate
    truth = tr1.copy()
    truth[k0:k1] = tr1[k0]
    up = np.array([0.0, 0.0, 1.0])
    a = a1.copy()
    a[k0:k1] = truth[k0:k1] @ up * 9.81
    g = g1.copy()
    g[k0:k1] = bias
    # after the break the motion continues from the held orientation
    w = np.array([0.2, 0.3, -0.4])
    for i in range(k1, len(t1)):
        truth[i] = (truth[k0].T @ expm(w * (t1[i] - t1[k1 - 1]) / 1e9)).T
    a[k1:] = truth[k1:] @ up * 9.81
    d6, _st6, diag = run_robust(t1, g, a, None, diagnostics=True)
    assert diag["rest"][k0 + 400 : k1].all()
    np.testing.assert_allclose(diag["bias"][k1 - 1], bias, atol=3e-4)
    j = k0 + 1000  # the inclination transient of the motion has settled
    rel = np.einsum("nji,njk->nik", d6[j:k1], d6[j : j + 1].repeat(k1 - j, 0))
    drift = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert drift.max() < 0.2  # 0.35 °/s for 20 s would be 7°
    incl = np.degrees(np.arccos(np.clip(np.einsum("nij,nij->n", d6[:, :, 2:], truth[:, :, 2:]), -1, 1)))
    assert incl[k1:].max() < 0.5


def test_long_gap_restarts_convergence():
    """A 30 s gap in the stream during which the sensor was turned: the gyro step is
    skipped, the start-up convergence restarts, and the estimate is right again within a
    few seconds instead of a few time constants."""
    t, g, a, m, _truth = synth((0, 0, 0), rate_hz=100, seconds=20)
    t2, g2, a2, m2, truth2 = synth((40, -30, 120), rate_hz=100, seconds=20, seed=1)
    tt = np.concatenate([t, t2 + t[-1] + 30_000_000_000])
    d, st = run_robust(tt, np.concatenate([g, g2]), np.concatenate([a, a2]),
                       np.concatenate([m, m2]))  # fmt: skip
    assert st.counters["gaps"] == 1
    e = angle_error_deg(d[len(t) :], truth2)
    assert e[300:].max() < 0.5  # 3 s after the gap


def test_six_d_inclination_only():
    """No magnetometer: the inclination is right, the heading is the gyro's (fixed
    arbitrary start), and mag data, if given with ``use_mag=False``, is ignored."""
    t, g, a, m, truth = synth((20, -10, 70), rate_hz=100, seconds=30, omega=(0.3, 0.2, -0.5),
                              moving_from_s=5.0)  # fmt: skip
    d, st = run_robust(t, g, a, None)
    ok = np.isfinite(d).all(axis=(1, 2))
    assert ok.sum() == len(t) - 19
    incl = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", d[ok, :, 2], truth[ok, :, 2]), -1, 1)))
    assert incl.max() < 0.3
    assert st.counters["bad_mag"] == 0 and st.counters["mag_gated"] == 0
    d2, _ = run_robust(t, g, a, m * 0 + 1e6, RobustParams(use_mag=False))
    np.testing.assert_array_equal(d2, d)
    d_py, _ = run_robust(t[:3000], g[:3000], a[:3000], None, backend="python")
    np.testing.assert_array_equal(d_py, d[:3000])


# --------------------------------------------------------------------------- accuracy


def test_synth_a_within_half_a_degree(calibrated, truth, preset):
    """The synthetic thesis recording (ArduIMU+ V3 at 50 Hz, LSB scaled with the
    arduimu_v3 preset). Truth is true north: apply the preset declination."""
    c = calibrated
    deg = preset["declination"]["degrees"]
    for place in ("dcm", "mag"):
        if place == "dcm":
            d, _ = run_robust(c["t_ns"], c["gyro"], c["accel"], c["mag"])
            d = rotate_dcm_world(d, deg)
        else:
            mag = rotate_mag_about_up(c["mag"], c["accel"], deg)
            d, _ = run_robust(c["t_ns"], c["gyro"], c["accel"], mag)
        ang = formula1(d)
        ok = np.isfinite(ang).all(axis=1)
        assert ok.sum() == len(ok) - 19
        err = ang[ok] - truth["angles"][ok]
        err[:, 2] = (err[:, 2] + 180) % 360 - 180
        assert np.abs(err).max() < 0.5, np.abs(err).max(axis=0)


def test_broad_excerpts_accuracy(slow, fast):
    """Default parameters, no per-trial tuning, no declination (BROAD README)."""
    res = {}
    for name, tr in (("slow", slow), ("fast", fast)):
        d, _ = run_robust(*_args(tr))
        res[name] = orientation_errors(d, tr["quat"], tr["movement"])
        th, _, _ = run_thesis(*_args(tr))
        thesis = orientation_errors(th, tr["quat"], tr["movement"])
        assert res[name]["total_rmse_deg"] < 0.5 * thesis["total_rmse_deg"]
        assert res[name]["skipped_estimate_nan"] == 0
    assert res["slow"]["total_rmse_deg"] < 1.2
    assert res["fast"]["total_rmse_deg"] < 3.0
    assert res["slow"]["heading_rmse_deg"] < 1.0


def test_broad_excerpt_other_sample_rates(slow):
    """The gains are time constants: the slow excerpt decimated to 95 Hz and 57 Hz still
    gives the same accuracy class."""
    for step in (3, 5):
        s = slice(None, None, step)
        d, _ = run_robust(*(x[s] for x in _args(slow)))
        res = orientation_errors(d, slow["quat"][s], slow["movement"][s])
        assert res["total_rmse_deg"] < 1.5
