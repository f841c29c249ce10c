"""The thesis kernel: resumability, backend identity, bad input, init window."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imupipe.algorithm import (
    COUNTER_NAMES,
    InitAccumulator,
    ThesisState,
    initial_dcm,
    propagate_thesis,
    resolve_backend,
    run_thesis,
)
from imupipe.algorithm.dcm import numba_available

needs_numba = pytest.mark.skipif(not numba_available(), reason="numba not installed")


def _batched(t, g, a, m, cuts, init_samples=20, backend="auto", **kw):
    """Run init + propagate batch by batch; cuts are the batch boundaries."""
    init = InitAccumulator(init_samples)
    state = ThesisState()
    outs = []
    bounds = [0, *sorted(set(cuts)), len(t)]
    for lo, hi in itertools.pairwise(bounds):
        if hi <= lo:
            continue
        sl = slice(lo, hi)
        seed = init.update(t[sl], a[sl], m[sl])
        out, state = propagate_thesis(
            state, t[sl], g[sl], a[sl], m[sl], seed=seed, backend=backend, **kw
        )
        outs.append(out)
    return np.concatenate(outs), state, init


def _random_stream(n, seed=0, bad=False):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.integers(15_000_000, 25_000_000, n)).astype(np.int64)
    g = rng.normal(0.0, 0.2, (n, 3))
    a = rng.normal(0.0, 0.05, (n, 3)) + np.array([0.0, 0.0, 1.0])
    m = rng.normal(0.0, 0.05, (n, 3)) + np.array([0.3, 0.0, -0.4])
    if bad:
        k = rng.choice(np.arange(30, n), size=n // 10, replace=False)
        a[k[0::6]] = 0.0
        a[k[1::6], 1] = np.nan
        m[k[2::6]] = np.nan
        m[k[3::6]] = a[k[3::6]] * 2.0  # parallel to up
        g[k[4::6], 2] = np.inf
        t[k[5::6]] = t[k[5::6] - 1]  # dt = 0
        t[n // 2 :] += 3_000_000_000  # a 3 s gap
    return t, g, a, m


# --------------------------------------------------------------------- resumability


def test_random_batch_splits_are_identical(calibrated, backend):
    c = calibrated
    args = (c["t_ns"], c["gyro"], c["accel"], c["mag"])
    whole, st_whole, init_whole = run_thesis(*args, backend=backend)
    rng = np.random.default_rng(42)
    n = len(c["t_ns"])
    for trial in range(8):
        k = int(rng.integers(1, 40))
        cuts = rng.choice(np.arange(1, n), size=k, replace=False).tolist()
        if trial == 0:
            cuts = [1, 2, 3, 18, 19, 20, 21, 22]  # around the DCM0 row
        out, st_b, init_b = _batched(*args, cuts, backend=backend)
        np.testing.assert_array_equal(out, whole)
        assert st_b.counters == st_whole.counters
        np.testing.assert_array_equal(st_b.K0, st_whole.K0)
        assert init_b.index == init_whole.index == 19


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.integers(min_value=1, max_value=299), max_size=12))
def test_batch_split_invariance_with_bad_data(cuts):
    t, g, a, m = _random_stream(300, seed=7, bad=True)
    whole, st_whole, _ = run_thesis(t, g, a, m, backend="python")
    out, st_b, _ = _batched(t, g, a, m, cuts, backend="python")
    np.testing.assert_array_equal(out, whole)
    assert st_b.counters == st_whole.counters


def test_batches_of_4096(backend):
    t, g, a, m = _random_stream(20_000, seed=3, bad=True)
    whole, st_whole, _ = run_thesis(t, g, a, m, backend=backend)
    out, st_b, _ = _batched(t, g, a, m, list(range(4096, 20_000, 4096)), backend=backend)
    np.testing.assert_array_equal(out, whole)
    assert st_b.counters == st_whole.counters


def test_state_is_not_mutated():
    t, g, a, m = _random_stream(100, seed=1)
    s0 = ThesisState.from_dcm(initial_dcm(a[:20].sum(0), m[:20].sum(0)), t[19])
    k0 = s0.K0.copy()
    _, s1 = propagate_thesis(s0, t[20:], g[20:], a[20:], m[20:], backend="python")
    np.testing.assert_array_equal(s0.K0, k0)
    assert s0.counters["samples"] == 0
    assert s1.counters["samples"] == 80
    assert s1.prev_t_ns == int(t[-1])
    np.testing.assert_array_equal(s1.dcm[:, 2], s1.K0)


# --------------------------------------------------------------------- backends


@needs_numba
def test_backends_identical_on_reference(calibrated):
    c = calibrated
    args = (c["t_ns"], c["gyro"], c["accel"], c["mag"])
    for dt_mode in ("exact", "float_ms"):
        d_nb, s_nb, _ = run_thesis(*args, backend="numba", dt_mode=dt_mode)
        d_py, s_py, _ = run_thesis(*args, backend="python", dt_mode=dt_mode)
        np.testing.assert_array_equal(d_nb, d_py)
        assert s_nb.counters == s_py.counters


@needs_numba
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_backends_identical_on_bad_random_data(seed):
    t, g, a, m = _random_stream(3000, seed=seed, bad=True)
    kw = {"weights": (0.5, 0.3, 0.2), "max_gap_s": 0.5}
    d_nb, s_nb, _ = run_thesis(t, g, a, m, backend="numba", **kw)
    d_py, s_py, _ = run_thesis(t, g, a, m, backend="python", **kw)
    np.testing.assert_array_equal(d_nb, d_py)
    assert s_nb.counters == s_py.counters
    assert np.isfinite(d_nb[19:]).all()


def test_resolve_backend(monkeypatch):
    monkeypatch.setenv("IMUPIPE_NO_NUMBA", "1")
    assert resolve_backend("auto") == "python"
    assert resolve_backend("python") == "python"
    monkeypatch.setenv("IMUPIPE_NO_NUMBA", "0")
    assert resolve_backend("auto") == ("numba" if numba_available() else "python")
    with pytest.raises(ValueError):
        resolve_backend("cuda")


def test_import_does_not_load_numba():
    code = "import sys, imupipe.algorithm; assert 'numba' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------- bad input


@pytest.fixture
def clean():
    t, g, a, m = _random_stream(200, seed=5)
    return t, g, a, m


def _run(t, g, a, m, backend, **kw):
    dcm, state, init = run_thesis(t, g, a, m, backend=backend, **kw)
    assert init.index == 19
    assert np.isfinite(dcm[19:]).all(), "NaN in the DCM"
    return dcm, state.counters


def _only(counters, **expected):
    want = dict.fromkeys(COUNTER_NAMES, 0)
    want["samples"] = counters["samples"]
    want.update(expected)
    assert counters == want


def test_zero_and_nan_accel(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    ref, _ = _run(t, g, a, m, backend)
    a[50] = 0.0
    a[60, 0] = np.nan
    a[70, 2] = np.inf
    dcm, cnt = _run(t, g, a, m, backend)
    _only(cnt, bad_accel=3)
    np.testing.assert_array_equal(dcm[:50], ref[:50])  # good samples unaffected


def test_nan_zero_and_parallel_mag(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    ref, _ = _run(t, g, a, m, backend)
    m[50] = np.nan
    m[60] = 0.0
    m[70] = -3.0 * a[70]  # anti-parallel to up
    dcm, cnt = _run(t, g, a, m, backend)
    _only(cnt, bad_mag=3)
    np.testing.assert_array_equal(dcm[:50], ref[:50])


def test_bad_accel_and_mag_and_gyro_together(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    a[80] = np.nan
    m[80] = np.nan
    g[80] = np.nan
    dcm, cnt = _run(t, g, a, m, backend)
    _only(cnt, bad_accel=1, bad_mag=1, bad_gyro=1)
    # nothing to correct with: the DCM stays (up to one renormalisation)
    assert np.abs(dcm[80] - dcm[79]).max() < 1e-15


def test_nan_gyro_skips_only_the_gyro_term(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    g[50, 1] = np.nan
    dcm, cnt = _run(t, g, a, m, backend)
    _only(cnt, bad_gyro=1)
    g0 = g.copy()
    g0[50] = 0.0
    dcm0, _ = _run(t, g0, a, m, backend)
    np.testing.assert_array_equal(dcm, dcm0)


def test_dt_zero(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    t[50] = t[49]
    _, cnt = _run(t, g, a, m, backend)
    _only(cnt, non_positive_dt=1)


def test_dt_negative(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    t[50] = t[49] - 5_000_000
    _, cnt = _run(t, g, a, m, backend)
    # sample 50 goes back in time; sample 51 then integrates from t[50] (a long dt)
    _only(cnt, non_positive_dt=1)


def test_gap_of_two_seconds(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    t[100:] += 2_000_000_000
    dcm, cnt = _run(t, g, a, m, backend)
    _only(cnt, gaps=1)
    # equal to integrating a zero rate over the gap
    g0 = g.copy()
    g0[100] = 0.0
    dcm0, cnt0 = _run(t, g0, a, m, backend, max_gap_s=None)
    _only(cnt0)
    np.testing.assert_array_equal(dcm, dcm0)
    # and a larger max_gap_s integrates it
    _, cnt1 = _run(t, g, a, m, backend, max_gap_s=3.0)
    _only(cnt1)


def test_absurd_gyro_is_rejected_not_nan(clean, backend):
    t, g, a, m = (x.copy() for x in clean)
    g[50] = [1e300, -1e300, 1e300]
    dcm, cnt = _run(t, g, a, m, backend)
    assert cnt["rejected"] == 1
    np.testing.assert_array_equal(dcm[50], dcm[49])


def test_no_seed_gives_nan_rows():
    t, g, a, m = _random_stream(50)
    out, s = propagate_thesis(ThesisState(), t, g, a, m, backend="python")
    assert np.isnan(out).all()
    assert not s.initialised


def test_bad_parameters():
    t, g, a, m = _random_stream(30)
    s0 = ThesisState.from_dcm(np.eye(3), 0)
    with pytest.raises(ValueError):
        propagate_thesis(s0, t, g, a, m, weights=(0, 0, 0))
    with pytest.raises(ValueError):
        propagate_thesis(s0, t, g, a, m, weights={"gyro": 1, "compass": 1})
    with pytest.raises(ValueError):
        propagate_thesis(s0, t, g, a, m, gyro_unit="rpm")
    with pytest.raises(ValueError):
        propagate_thesis(s0, t, g[:5], a, m)
    with pytest.raises(ValueError):
        propagate_thesis(s0, t, g, a, m, dt_mode="ms")


def test_weights_mapping_equals_tuple():
    t, g, a, m = _random_stream(100)
    d1, _, _ = run_thesis(t, g, a, m, weights=(0.86, 0.07, 0.07), backend="python")
    d2, _, _ = run_thesis(
        t, g, a, m, weights={"gyro": 0.86, "accel": 0.07, "mag": 0.07}, backend="python"
    )
    np.testing.assert_array_equal(d1, d2)


# --------------------------------------------------------------------- init window


def test_initial_dcm_is_orthonormal_and_follows_the_convention():
    # body = world: accel up (+z), field pointing north (+x) and down
    dcm = initial_dcm([0.0, 0.0, 20.0], [6.0, 0.0, -8.0])
    np.testing.assert_allclose(dcm, np.eye(3), atol=1e-15)
    # heading 30° east: body x turned clockwise seen from above, so north appears 30°
    # towards body +y (left); yaw (formula 1) = +30, and DCM = Rz(30°)
    y = np.radians(30.0)
    dcm = initial_dcm([0, 0, 1], [np.cos(y), np.sin(y), -0.5])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(dcm, rz, atol=1e-15)
    np.testing.assert_allclose(np.degrees(np.arctan2(-dcm[0, 1], dcm[0, 0])), 30.0)
    np.testing.assert_allclose(dcm.T @ dcm, np.eye(3), atol=1e-15)
    for bad in ([0, 0, 0], [np.nan, 0, 1]):
        with pytest.raises(ValueError):
            initial_dcm(bad, [1, 0, 0])
    with pytest.raises(ValueError):
        initial_dcm([0, 0, 1], [0, 0, -5])  # field parallel to up


def test_init_accumulator_skips_bad_samples():
    t, _, a, m = _random_stream(40, seed=2)
    a2 = a.copy()
    m2 = m.copy()
    a2[3] = np.nan
    m2[5] = 0.0
    acc = InitAccumulator(20)
    out = acc.update(t, a2, m2)
    assert acc.done and acc.index == 19 and acc.t0_ns == int(t[19])
    assert (acc.skipped_accel, acc.skipped_mag, acc.extended) == (1, 1, 0)
    ok_a = [i for i in range(20) if i != 3]
    ok_m = [i for i in range(20) if i != 5]
    expected = initial_dcm(a[ok_a].sum(0), m[ok_m].sum(0))
    np.testing.assert_allclose(out[19], expected, atol=1e-15)
    assert np.isnan(out[:19]).all() and np.isnan(out[20:]).all()
    assert acc.count == 40


def test_init_accumulator_extends_when_everything_is_bad():
    t, _, a, m = _random_stream(40, seed=2)
    a = a.copy()
    a[:25] = np.nan
    acc = InitAccumulator(20)
    out = acc.update(t, a, m)
    assert acc.index == 25 and acc.extended == 6
    assert np.isfinite(out[25]).all()
    assert np.isnan(np.delete(out, 25, axis=0)).all()
    with pytest.raises(ValueError):
        InitAccumulator(0)


def test_init_accumulator_state_seeds_propagation():
    t, g, a, m = _random_stream(60, seed=4)
    acc = InitAccumulator(20)
    acc.update(t[:20], a[:20], m[:20])
    out1, _ = propagate_thesis(acc.state(), t[20:], g[20:], a[20:], m[20:], backend="python")
    whole, _, _ = run_thesis(t, g, a, m, backend="python")
    np.testing.assert_array_equal(out1, whole[20:])
