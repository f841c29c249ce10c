"""Acceptance: the synth-a reference vectors, from the raw CSV through
scale → offset → axis_sign → (declination) → dcm_init → propagate → angles."""

from __future__ import annotations

import numpy as np
import pytest

from imupipe.algorithm import (
    add_declination_to_yaw,
    format_block,
    format_blocks,
    formula1,
    formula2,
    rotate_dcm_world,
    rotate_mag_about_up,
    run_thesis,
)

DCM_TOL = 1e-9
ANGLE_TOL = 1e-7
INIT = 20


def _wrap(deg):
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def thesis_run(calibrated, preset):
    c = calibrated
    dcm, state, init = run_thesis(
        c["t_ns"],
        c["gyro"],
        c["accel"],
        c["mag"],
        init_samples=preset["dcm_init"]["samples"],
        weights=preset["propagate"]["weights"],
    )
    return dcm, state, init


def test_chain_reproduces_expected(thesis_run, calibrated, expected, backend):
    dcm, state, init = thesis_run
    # rows without orientation before DCM0, DCM0 at index M-1 = 19
    assert init.index == INIT - 1
    assert np.isnan(dcm[: INIT - 1]).all()
    assert np.isfinite(dcm[INIT - 1 :]).all()
    np.testing.assert_array_equal(calibrated["t_ns"][INIT - 1 :], expected["t_ns"])
    out = dcm[INIT - 1 :]
    assert np.abs(out - expected["dcm"]).max() < DCM_TOL
    a1 = formula1(out, backend=backend)
    a2 = formula2(out, backend=backend)
    assert np.abs(a1 - expected["angles"]).max() < ANGLE_TOL
    assert np.abs(a2 - expected["angles2"]).max() < ANGLE_TOL
    assert state.counters["samples"] == len(out) - 1
    assert sum(v for k, v in state.counters.items() if k != "samples") == 0


def test_chain_with_deg_s_gyro_is_the_same(calibrated, thesis_run):
    c = calibrated
    dcm_dps, _, _ = run_thesis(c["t_ns"], c["gyro_dps"], c["accel"], c["mag"], gyro_unit="deg/s")
    assert np.nanmax(np.abs(dcm_dps - thesis_run[0])) < 1e-14


def test_firmware_arithmetic_is_bit_exact(firmware_inputs, expected, backend):
    """With the firmware's own expressions for the inputs and its float millisecond clock
    the kernel reproduces the reference bit for bit (DCM and both formulas)."""
    f = firmware_inputs
    dcm, _, init = run_thesis(
        f["t_ns"],
        f["gyro_dps"],
        f["accel"],
        f["mag"],
        gyro_unit="deg/s",
        dt_mode="float_ms",
        backend=backend,
    )
    out = dcm[init.index :]
    np.testing.assert_array_equal(out, expected["dcm"])
    np.testing.assert_array_equal(formula1(out, backend=backend), expected["angles"])
    np.testing.assert_array_equal(formula2(out, backend=backend), expected["angles2"])


def test_declination_on_dcm(thesis_run, expected, expected_decl, preset):
    """apply_to: dcm — rotate the world frame about K after propagate."""
    deg = preset["declination"]["degrees"]
    out = rotate_dcm_world(thesis_run[0][INIT - 1 :], deg)
    a1 = formula1(out)
    assert np.abs(a1 - expected_decl["angles"]).max() < ANGLE_TOL
    # K (hence roll and pitch) untouched; I, J rotated: DCM' = DCM_ref · Rz(δ)
    assert np.abs(out[:, :, 2] - expected_decl["dcm"][:, :, 2]).max() < DCM_TOL
    d = np.radians(deg)
    rz = np.array([[np.cos(d), -np.sin(d), 0.0], [np.sin(d), np.cos(d), 0.0], [0.0, 0.0, 1.0]])
    assert np.abs(out - expected["dcm"] @ rz).max() < DCM_TOL
    # formula 2 reads I and J: equal up to its branch ambiguity (roll±180, yaw±180)
    a2 = formula2(out)
    same = np.abs(a2 - expected_decl["angles2"]).max(axis=1) < ANGLE_TOL
    flipped = (
        (np.abs(_wrap(a2[:, 0] - expected_decl["angles2"][:, 0] - 180.0)) < ANGLE_TOL)
        & (np.abs(_wrap(a2[:, 1] + expected_decl["angles2"][:, 1] - 180.0)) < ANGLE_TOL)
        & (np.abs(_wrap(a2[:, 2] - expected_decl["angles2"][:, 2] - 180.0)) < ANGLE_TOL)
    )
    assert (same | flipped).all()
    assert same.mean() > 0.9


def test_declination_firmware_placement(thesis_run, expected_decl, preset):
    """The firmware's own placement (printed yaw − declination, DCM unchanged) is what the
    reference file holds, for every column."""
    deg = preset["declination"]["degrees"]
    out = thesis_run[0][INIT - 1 :]
    assert np.abs(out - expected_decl["dcm"]).max() < DCM_TOL
    a1 = add_declination_to_yaw(formula1(out), deg)
    a2 = add_declination_to_yaw(formula2(out), deg)
    assert np.abs(a1 - expected_decl["angles"]).max() < ANGLE_TOL
    assert np.abs(a2 - expected_decl["angles2"]).max() < ANGLE_TOL


def _console_inputs(thesis_run, preset, n=100):
    deg = preset["declination"]["degrees"]
    out = thesis_run[0][INIT - 1 : INIT - 1 + n]
    return (
        out,
        add_declination_to_yaw(formula1(out), deg),
        add_declination_to_yaw(formula2(out), deg),
    )


def test_console_format_byte_for_byte(thesis_run, preset, console_text):
    dcm, a1, a2 = _console_inputs(thesis_run, preset)
    text = "".join(format_block(dcm[i], a1[i], a2[i]) for i in range(len(dcm)))
    assert text.encode("ascii") == console_text


def test_console_format_vectorised_byte_for_byte(thesis_run, preset, console_text):
    dcm, a1, a2 = _console_inputs(thesis_run, preset)
    assert format_blocks(dcm, a1, a2).encode("ascii") == console_text


def test_declination_on_mag_before_init(calibrated, expected_decl, preset):
    """apply_to: mag — rotate mag about up before dcm_init: yaw within 0.1° of the
    firmware's declination-corrected yaw."""
    c = calibrated
    deg = preset["declination"]["degrees"]
    mag = rotate_mag_about_up(c["mag"], c["accel"], deg)
    dcm, _, init = run_thesis(c["t_ns"], c["gyro"], c["accel"], mag)
    a1 = formula1(dcm[init.index :])
    yaw_err = np.abs(_wrap(a1[:, 2] - expected_decl["angles"][:, 2]))
    assert yaw_err.max() < 0.1
    # the wrong sign would be off by about 2 × 7.69°
    mag_wrong = rotate_mag_about_up(c["mag"], c["accel"], -deg)
    dcm_w, _, _ = run_thesis(c["t_ns"], c["gyro"], c["accel"], mag_wrong)
    assert np.abs(_wrap(formula1(dcm_w[init.index :])[:, 2] - a1[:, 2])).max() > 10


def test_rmse_against_truth(thesis_run, calibrated, truth, preset):
    """Truth is true north: it matches the run with the declination, not without."""
    np.testing.assert_array_equal(truth["t_ns"], calibrated["t_ns"])
    deg = preset["declination"]["degrees"]
    out = thesis_run[0][INIT - 1 :]
    ref = truth["angles"][INIT - 1 :]

    def rmse(a):
        d = a - ref
        d[:, 2] = _wrap(d[:, 2])
        return np.sqrt(np.mean(d**2, axis=0))

    with_decl = rmse(formula1(rotate_dcm_world(out, deg)))
    firmware = rmse(add_declination_to_yaw(formula1(out), deg))
    c = calibrated
    mag = rotate_mag_about_up(c["mag"], c["accel"], deg)
    dcm_m, _, init = run_thesis(c["t_ns"], c["gyro"], c["accel"], mag)
    on_mag = rmse(formula1(dcm_m[init.index :]))
    without = rmse(formula1(out))
    print(
        "\nformula-1 RMSE vs truth [deg] (roll, pitch, yaw):"
        f"\n  declination on dcm : {np.array2string(with_decl, precision=4)}"
        f"\n  firmware yaw shift : {np.array2string(firmware, precision=4)}"
        f"\n  declination on mag : {np.array2string(on_mag, precision=4)}"
        f"\n  no declination     : {np.array2string(without, precision=4)}"
    )
    assert (with_decl < 0.5).all()
    assert (on_mag < 0.5).all()
    np.testing.assert_allclose(firmware, with_decl, atol=1e-9)
    assert without[2] > 5.0  # yaw would be off by the declination
