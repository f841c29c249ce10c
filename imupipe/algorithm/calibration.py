"""Per-field, per-axis affine maps of the ``scale``, ``offset`` and ``axis_sign`` stages
(algorithm.md §4.1), vectorised over ``(n, 3)`` columns (or ``(n,)`` for ``temp``).

Stage order and what each does with the ``arduimu_v3`` preset:

=========  =====================================================================
scale      accel ``raw / lsb_per_unit`` [g]; gyro ``raw / 131`` [deg/s];
           mag ``gain · raw / mag_ref`` [au] (HMC5883L z factor 1.16/1.08 folded
           into the z gain); temp ``raw / 340 + 36.53`` [degC]
offset     accel ``− offset_lsb / lsb_per_g`` [g]; gyro ``− mean of the first 200
           samples`` [deg/s], applied to every sample incl. those 200;
           mag ``− offset`` [au] (z offset × 1.16/1.08)
axis_sign  gyro (+1, +1, +1), accel (+1, +1, +1), mag (−1, −1, +1)
=========  =====================================================================

Every step is linear, so this equals the firmware's
``(raw − offset)·4096/scale`` (accel, up to the constant factor 4096 that the DCM does
not see) and ``(gain·raw/ref − offset)·sign·1.16/1.08`` (mag), up to float64 rounding
(about 1e-16 relative).
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = [
    "MeanOffsetEstimator",
    "apply_axis_sign",
    "apply_matrix",
    "check_axis_signs",
    "mag_ref_bad_rows",
    "mag_ref_ok",
    "scale_affine",
    "scale_by",
    "scale_with_ref",
    "subtract_offset",
]


def _fits(r: np.ndarray, other) -> bool:
    """True if ``r op other`` has ``r``'s shape, so the result may overwrite ``r``."""
    shape = np.shape(other)
    return not shape or r.shape[-len(shape) :] == shape


#: rows longer than this are not repeated (each kept copy is at most this big)
_ROW_COPY_MAX_BYTES = 512 << 10


@functools.lru_cache(maxsize=8)  # a few stages × batch lengths; at most 4 MiB in all
def _repeated_row(row: bytes, shape: tuple[int, int]) -> np.ndarray:
    """The float64 row with these bytes repeated to ``shape``, read-only (shared by
    every batch of that length)."""
    rows = np.ascontiguousarray(np.broadcast_to(np.frombuffer(row, np.float64), shape))
    rows.flags.writeable = False
    return rows


def _per_row(const, x) -> np.ndarray:
    """``const`` shaped to combine with ``x`` at full speed, same values.

    numpy combines an ``(n, 3)`` array with a ``(3,)`` row through an inner loop of 3
    elements, about seven times slower than two arrays of one shape. So a row whose
    entries are equal (bit for bit) becomes that one value, and any other row is repeated
    to ``x``'s shape (kept for later batches, read-only; batches too long to keep a copy
    for get the row as it is).
    """
    c = np.asarray(const, dtype=np.float64)
    shape = np.shape(x)
    if c.ndim != 1 or len(shape) != 2 or shape[1] != len(c) or shape[0] < 2:
        return c
    row = c.tobytes()
    if row == row[:8] * len(c):
        return c[0]
    if shape[0] * shape[1] * 8 > _ROW_COPY_MAX_BYTES:
        return c
    return _repeated_row(row, (shape[0], shape[1]))


# Each map allocates its result once: numpy casts integer counts to float64 inside the
# ufunc (exactly as ``np.asarray(raw, float64)`` would, without that copy), and a second
# step overwrites the first one's result in place.


def scale_by(raw, lsb_per_unit) -> np.ndarray:
    """``raw / lsb_per_unit`` (per axis if ``lsb_per_unit`` has 3 entries)."""
    return np.divide(raw, _per_row(lsb_per_unit, raw), dtype=np.float64)


def scale_affine(raw, lsb_per_unit, intercept=0.0) -> np.ndarray:
    """``raw / lsb_per_unit + intercept`` (the MPU-6000 temperature: ``/340 + 36.53``)."""
    r = scale_by(raw, lsb_per_unit)
    icp = _per_row(intercept, r)
    return np.add(r, icp, out=r if _fits(r, icp) else None, dtype=np.float64)


def scale_with_ref(raw, ref, gain) -> np.ndarray:
    """``gain · raw / ref``, evaluated as ``(gain·raw)/ref`` like the firmware
    (HMC5883L: ``ref`` is the self-test reading ``mag_ref``). A zero ``ref`` gives
    inf/NaN, which the DCM stages treat as a bad magnetometer sample."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.multiply(_per_row(gain, raw), raw, dtype=np.float64)
        return np.divide(r, ref, out=r if _fits(r, ref) else None, dtype=np.float64)


def subtract_offset(x, offset) -> np.ndarray:
    """``x − offset`` (offset in the field's units at this point of the pipeline)."""
    return np.subtract(x, _per_row(offset, x), dtype=np.float64)


def check_axis_signs(sign) -> np.ndarray:
    """``sign`` as a float64 array, after checking every entry is +1 or -1."""
    s = np.asarray(sign, dtype=np.float64)
    if not all(v in (1.0, -1.0) for v in s.reshape(-1).tolist()):
        raise ValueError(f"axis signs must be +1 or -1, got {sign!r}")
    return s


def apply_axis_sign(x, sign) -> np.ndarray:
    """``x · sign``, ``sign`` a ±1 per axis."""
    return np.multiply(x, _per_row(check_axis_signs(sign), x), dtype=np.float64)


def apply_matrix(x, matrix) -> np.ndarray:
    """``matrix · x`` for every row of ``x`` (``(n, 3)``): the optional full 3×3 models
    of ``scale`` and ``offset`` (misalignment, soft iron)."""
    return np.asarray(x, dtype=np.float64) @ np.asarray(matrix, dtype=np.float64).T


def mag_ref_ok(mag_ref, limits=(679.15, 1607.05)) -> np.ndarray:
    """HMC5883L self-test check per sample: every ``mag_ref`` axis strictly inside
    ``limits`` (the thesis's Min_Lim/Max_Lim). ``(n, 3)`` → ``(n,)`` bool; ``(3,)`` →
    bool."""
    lo, hi = float(limits[0]), float(limits[1])
    r = np.asarray(mag_ref)
    if r.dtype.kind not in "iu":  # counts compare in float64 as they are; float32 would not
        r = r.astype(np.float64, copy=False)
    ok = (r > lo) & (r < hi)
    return ok.all(axis=-1)


def mag_ref_bad_rows(mag_ref, limits=(679.15, 1607.05)) -> int:
    """How many ``(n, 3)`` rows fail :func:`mag_ref_ok`. Usually none: the column's
    minimum and maximum say so in two reductions (the float conversion is monotonic, and
    a NaN fails both tests), so the per-row test runs only when some row is bad."""
    r = np.asarray(mag_ref)
    if not r.size:
        return 0
    if float(limits[0]) < float(r.min()) and float(r.max()) < float(limits[1]):
        return 0
    return int(r.shape[0] - np.count_nonzero(mag_ref_ok(r, limits)))


class MeanOffsetEstimator:
    """Resumable start-up offset: the mean of the first ``samples`` samples of a stream.

    Feed batches with :meth:`update`; once :attr:`ready`, :attr:`offset` is the mean and
    must be applied to every sample, the first ``samples`` included (so a streaming stage
    holds those back until the window is complete). The sum is taken sample by sample in
    stream order, so it does not depend on the batch split. Rows with a non-finite value
    are left out of the mean (``used`` counts the rows that went in) but still count
    towards the window. If none was usable the offset is 0 and :attr:`used` is 0.

    The firmware divides the 200-sample sum by 201 (a loop-counter slip,
    ``mag_offset[i]/(i+1)`` after the loop); this is the true mean. ``divisor`` overrides
    the divisor for firmware emulation (``divisor=201``).
    """

    def __init__(self, samples: int = 200, width: int = 3, divisor: int | None = None) -> None:
        if int(samples) != samples or samples < 1:
            raise ValueError(f"offset samples must be a positive integer, got {samples!r}")
        self.samples = int(samples)
        self.width = int(width)
        self.divisor = divisor
        self.seen = 0
        self.used = 0
        self._sum = [0.0] * self.width
        self.offset: np.ndarray | None = None

    @property
    def ready(self) -> bool:
        return self.offset is not None

    def update(self, x) -> int:
        """Consume rows of ``x`` (``(n, width)``) until the window is full; returns how
        many rows of this batch belonged to the window."""
        if self.ready:
            return 0
        rows = np.asarray(x, dtype=np.float64).reshape(-1, self.width)
        take = min(len(rows), self.samples - self.seen)
        window = rows[:take]
        good = window[np.isfinite(window).all(axis=1)]
        if len(good):
            # np.add.accumulate adds strictly in order (no pairwise summation), so this
            # is the sample-by-sample sum, bit for bit, whatever the batch split.
            seq = np.concatenate([np.array([self._sum], dtype=np.float64), good])
            self._sum = np.add.accumulate(seq, axis=0)[-1].tolist()
            self.used += len(good)
        self.seen += take
        if self.seen >= self.samples:
            if self.used == 0:
                self.offset = np.zeros(self.width)
            else:
                div = float(self.divisor if self.divisor is not None else self.used)
                self.offset = np.array([v / div for v in self._sum], dtype=np.float64)
        return take
