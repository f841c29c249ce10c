"""The cheap first tests and in-place shortcuts of the per-batch maths (issue #17) say
what the slow, general forms say, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from imupipe.algorithm.angles import extract_angles, formula1, formula2
from imupipe.algorithm.calibration import (
    _per_row,
    apply_axis_sign,
    mag_ref_bad_rows,
    mag_ref_ok,
    scale_affine,
    subtract_offset,
)
from imupipe.algorithm.dcm import InitAccumulator
from imupipe.plugins._common import orientation_mask

LIMITS = (679.15, 1607.05)


def bits(a) -> bytes:
    return np.ascontiguousarray(a).tobytes()


@pytest.mark.parametrize(
    "bad", [None, (3, 1, 2, np.nan), (0, 0, 0, np.inf), (5, 2, 2, -np.inf), (1, 0, 0, 1e308)]
)
def test_orientation_mask_matches_the_per_row_test(bad):
    dcm = np.tile(np.eye(3), (8, 1, 1))
    if bad is not None:
        i, r, c, v = bad
        dcm[i, r, c] = v
        dcm[i + 1, r, c] = v  # 1e308 twice: a sum that overflows, every row finite
    per_row = np.isfinite(dcm.reshape(8, -1)).all(axis=1)
    got = orientation_mask(dcm)
    assert (got is None) == bool(per_row.all())
    if got is not None:
        assert got.tolist() == per_row.tolist()


@pytest.mark.parametrize("dtype", [np.int64, np.float64, np.float32])
def test_mag_ref_bad_rows_counts_what_mag_ref_ok_rejects(dtype):
    ref = np.full((6, 3), 1000, dtype=dtype)
    assert mag_ref_bad_rows(ref, LIMITS) == 0
    ref[1, 2] = 1607.05 if dtype != np.int64 else 2000
    ref[4, 0] = 679
    if dtype != np.int64:
        ref[5, 1] = np.nan
    expect = int((~mag_ref_ok(ref, LIMITS)).sum())
    assert mag_ref_bad_rows(ref, LIMITS) == expect == (2 if dtype == np.int64 else 3)
    assert mag_ref_bad_rows(np.empty((0, 3), dtype), LIMITS) == 0


def test_per_axis_rows_keep_the_sign_of_zero():
    x = np.array([[-0.0, -0.0, -0.0]] * 4)
    for off in ([0.0, -0.0, 0.0], [-0.0, -0.0, -0.0], [0.0, 0.0, 0.0]):
        want = x - np.asarray(off)  # numpy's broadcast: the reference
        assert bits(subtract_offset(x, off)) == bits(want)
    assert _per_row([2.0, 2.0, 2.0], x) == 2.0
    rows = _per_row([1.0, 2.0, 3.0], x)
    assert rows.shape == x.shape and not rows.flags.writeable


def test_maps_equal_the_broadcast_forms_on_strided_counts():
    rng = np.random.default_rng(3)
    block = rng.integers(-40_000, 40_000, (500, 14))
    raw = block[:, 1:4]  # a column group of a parsed block: not contiguous
    lsb, icp = np.array([4090.0, 4072.0, 4171.0]), np.array([0.5, -0.0, 36.53])
    assert bits(scale_affine(raw, lsb, icp)) == bits(raw.astype(np.float64) / lsb + icp)
    signs = np.array([-1.0, -1.0, 1.0])
    assert bits(apply_axis_sign(raw, signs)) == bits(raw.astype(np.float64) * signs)


def test_init_window_after_dcm0_shares_one_read_only_nan_column():
    init = InitAccumulator(2)
    up = np.tile([0.0, 0.0, 1.0], (4, 1))
    north = np.tile([1.0, 0.0, 0.3], (4, 1))
    first = init.update(np.arange(4), up, north)
    assert init.done and np.isfinite(first[1]).all() and first.flags.writeable
    later = [init.update(np.arange(4), up, north) for _ in range(2)]
    assert later[0] is later[1] and not later[0].flags.writeable
    assert np.isnan(later[0]).all() and init.count == 12


@pytest.mark.parametrize("backend", ["python", "numba"])
def test_both_formulas_in_one_pass_equal_each_alone(backend):
    if backend == "numba":
        pytest.importorskip("numba")
    rng = np.random.default_rng(7)
    dcm = np.linalg.qr(rng.standard_normal((50, 3, 3)))[0]
    dcm[3] = np.nan
    a1, a2 = extract_angles(dcm, backend=backend)
    assert bits(a1) == bits(formula1(dcm, backend=backend))
    assert bits(a2) == bits(formula2(dcm, backend=backend))
    one1, one2 = extract_angles(dcm[0], backend=backend)
    assert one1.shape == one2.shape == (3,)
