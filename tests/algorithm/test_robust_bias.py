"""Robust mode: VQF's bias Kalman filter (rest and motion, 6D default) and the gains'
time-step fit."""

from __future__ import annotations

import math

import numpy as np

from imupipe.algorithm import robust
from imupipe.algorithm.robust import RobustParams, run_robust
from tests.algorithm.test_robust import synth


def test_six_d_learns_the_bias_in_motion_by_default():
    """6D, no rest at all: the default motion bias estimate (``bias_tau_6d_s``, VQF's
    100 s) removes part of a constant horizontal bias; switched off, it does not."""
    bias = np.array([0.01, -0.008, 0.006])
    t, g, a, _, truth = synth((0, 20, -60), rate_hz=50, seconds=180, omega=(0.2, 0.1, -0.3),
                              gyro_bias=bias)  # fmt: skip
    incl = {}
    for label, p in (("on", RobustParams(rest_min_s=1e9)),
                     ("off", RobustParams(rest_min_s=1e9, bias_tau_6d_s=None))):  # fmt: skip
        d, _, diag = run_robust(t, g, a, None, p, diagnostics=True)
        cos = np.einsum("ni,ni->n", d[3000:, :, 2], truth[3000:, :, 2])  # K: world up
        e = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        incl[label] = float(np.sqrt(np.mean(e * e)))
        if label == "on":
            assert np.dot(diag["bias"][-1], bias) > 0.3 * np.dot(bias, bias)
        else:
            np.testing.assert_array_equal(diag["bias"][-1], 0.0)
    assert incl["on"] < 0.85 * incl["off"]


def test_rest_bias_not_pulled_by_the_onset_of_motion():
    """The bias learnt over a 10 s rest stays within 0.005 °/s of the true one through
    the start of a brisk turn (the rest detector still holds for its first moments; the
    Kalman gain has fallen by then, so those samples hardly count)."""
    bias = np.array([0.004, -0.003, 0.002])
    t, g, a, m, _ = synth((0, 10, 30), rate_hz=200, seconds=14, omega=(0.0, 0.0, 0.6),
                          moving_from_s=10.0, gyro_bias=bias)  # fmt: skip
    _, _, diag = run_robust(t, g, a, m, diagnostics=True)
    k = int(10.0 * 200)
    assert diag["rest"][k - 200 : k].all()
    after = diag["bias"][k + 100]  # half a second into the turn
    assert np.abs(np.degrees(after - bias)).max() < 0.005


def test_gains_fit_the_time_step():
    """The kernel's gains for a jittery clock (±20 % about the fit's centre) are within
    3e-4 (relative) of the exact ones, and exact at the centre."""
    pv = robust._param_vector(RobustParams())
    for centre in (1 / 50, 1 / 285.7, 1 / 1000):
        gw = [0.0] * 27
        robust._gain_poly(pv, centre, gw)
        assert [robust._gain(gw, j, 0.0) for j in range(9)] == list(robust._gains(pv, centre))
        for f in np.linspace(0.8, 1.2, 21):
            exact = robust._gains(pv, centre * f)
            for j in range(9):
                got = robust._gain(gw, j, centre * f - centre)
                assert math.isclose(got, exact[j], rel_tol=3e-4), (centre, f, j)
