"""The scale/offset/axis_sign maps and the arduimu_v3 preset."""

from __future__ import annotations

import math

import numpy as np
import pytest

from imupipe.algorithm.calibration import (
    MeanOffsetEstimator,
    apply_axis_sign,
    mag_ref_ok,
    scale_affine,
    scale_by,
    scale_with_ref,
    subtract_offset,
)
from imupipe.presets import available_presets, load_preset


def test_preset_structure_and_constants():
    assert "arduimu_v3" in available_presets()
    p = load_preset("arduimu_v3")
    for stage in ("scale", "offset", "axis_sign", "declination", "dcm_init", "propagate"):
        assert isinstance(p[stage], dict)
    sc, of = p["scale"], p["offset"]
    assert sc["accel"] == {"lsb_per_unit": [4090, 4072, 4171], "unit": "g"}
    assert sc["gyro"] == {"lsb_per_unit": 131, "unit": "deg/s"}
    assert sc["mag"]["gain"] == [1278.05, 1193.30, 1213.08 * 1.16 / 1.08]
    assert sc["mag"]["ref_field"] == "mag_ref"
    assert sc["mag"]["ref_limits"] == [679.15, 1607.05]
    assert sc["temp"] == {"lsb_per_unit": 340, "intercept": 36.53, "unit": "degC"}
    assert of["accel"]["value"] == [118 / 4090, -15 / 4072, -538 / 4171]
    assert of["gyro"] == {"mean_of_first": 200}
    assert of["mag"]["value"] == [-38.5, -120.25, -71.5 * 1.16 / 1.08]
    assert p["axis_sign"] == {"gyro": [1, 1, 1], "accel": [1, 1, 1], "mag": [-1, -1, 1]}
    assert p["declination"]["degrees"] == -0.134283693 * 180 / math.pi
    assert p["dcm_init"]["samples"] == 20
    assert p["propagate"]["weights"] == {"gyro": 0.86, "accel": 0.07, "mag": 0.07}


def test_preset_is_a_fresh_copy():
    p = load_preset("arduimu_v3")
    p["scale"]["gyro"]["lsb_per_unit"] = 1
    assert load_preset("arduimu_v3")["scale"]["gyro"]["lsb_per_unit"] == 131
    params = {**load_preset("arduimu_v3")["declination"], "degrees": -8.1}
    assert params == {"degrees": -8.1}
    with pytest.raises(ValueError, match="unknown preset"):
        load_preset("arduimu_v4")
    with pytest.raises(ValueError):
        load_preset("../etc/passwd")


def test_stage_chain_equals_firmware_formulas(raw, calibrated, firmware_inputs):
    """scale → offset → axis_sign with the preset equals the firmware's expressions
    (annex D/E) up to float64 rounding."""
    c, f = calibrated, firmware_inputs
    np.testing.assert_allclose(c["accel"], f["accel"], rtol=0, atol=1e-15)
    np.testing.assert_allclose(c["gyro_dps"], f["gyro_dps"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(c["mag"], f["mag"], rtol=1e-14, atol=1e-12)
    # the firmware's accel is in "LSB normalised to 4096/g": same direction
    fw = (raw["accel"] - [118, -15, -538]) * 4096 / np.array([4090, 4072, 4171])
    np.testing.assert_allclose(fw / 4096, c["accel"], atol=1e-15)
    np.testing.assert_allclose(c["temp"], raw["temp"] / 340.0 + 36.53)


def test_affine_helpers():
    np.testing.assert_array_equal(scale_by([[262, -131, 0]], 131), [[2.0, -1.0, 0.0]])
    np.testing.assert_array_equal(scale_by([[1, 2, 3]], [1, 2, 3]), [[1.0, 1.0, 1.0]])
    np.testing.assert_allclose(scale_affine([-340], 340, 36.53), [35.53])
    np.testing.assert_allclose(
        scale_with_ref([[10, 10, 10]], [[5, 2, 1]], [1, 2, 3]), [[2, 10, 30]]
    )
    out = scale_with_ref([[1, 1, 1]], [[0, 1, 1]], [1, 1, 1])
    assert not np.isfinite(out[0, 0])
    np.testing.assert_array_equal(subtract_offset([[1, 2, 3]], [1, 1, 1]), [[0, 1, 2]])
    np.testing.assert_array_equal(apply_axis_sign([[1, 2, 3]], [-1, -1, 1]), [[-1, -2, 3]])
    with pytest.raises(ValueError):
        apply_axis_sign([[1, 2, 3]], [2, 1, 1])


def test_mag_ref_ok(raw, preset):
    lim = preset["scale"]["mag"]["ref_limits"]
    assert mag_ref_ok(raw["mag_ref"], lim).all()
    assert mag_ref_ok([700, 1000, 1600], lim)
    assert not mag_ref_ok([700, 1000, 1607.05], lim)
    assert not mag_ref_ok([679.15, 1000, 1000], lim)
    assert not mag_ref_ok([1000, 1000, 2000], lim)  # z: the firmware would miss this


def test_mean_offset_estimator_is_resumable():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3))
    whole = MeanOffsetEstimator(200)
    assert whole.update(x) == 200
    assert whole.ready and whole.used == 200
    parts = MeanOffsetEstimator(200)
    taken = [parts.update(x[lo:hi]) for lo, hi in ((0, 7), (7, 150), (150, 199), (199, 300))]
    assert taken == [7, 143, 49, 1]
    np.testing.assert_array_equal(parts.offset, whole.offset)
    assert parts.update(x) == 0
    np.testing.assert_allclose(whole.offset, x[:200].mean(axis=0), rtol=1e-12)


def test_mean_offset_estimator_skips_nan_and_firmware_divisor():
    x = np.ones((10, 3))
    x[2] = np.nan
    e = MeanOffsetEstimator(5)
    e.update(x)
    assert e.used == 4
    np.testing.assert_array_equal(e.offset, [1.0, 1.0, 1.0])
    fw = MeanOffsetEstimator(200, divisor=201)  # the firmware's loop-counter slip
    fw.update(np.full((200, 3), 201.0))
    np.testing.assert_array_equal(fw.offset, [200.0, 200.0, 200.0])
    empty = MeanOffsetEstimator(3)
    empty.update(np.full((3, 3), np.nan))
    assert empty.used == 0
    np.testing.assert_array_equal(empty.offset, [0.0, 0.0, 0.0])
