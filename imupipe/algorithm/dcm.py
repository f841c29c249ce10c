"""The thesis DCM: initial DCM (annex F ``get_initial_values``) and the weighted
propagation (annex F ``get_new_values``), algorithm.md §4.3–§4.4.

Pure numerical code on columnar arrays: vectors are ``(n, 3)`` float64, DCMs
``(n, 3, 3)`` with ``DCM[r][c]``, columns I, J, K (world north, west, up) expressed in
body axes, ``v_body = DCM · v_world``. Rows that carry no orientation are NaN.

Everything is **resumable**: the state objects (:class:`InitAccumulator`,
:class:`ThesisState`) carry over between batches, so a stream processed in batches of any
size gives exactly the same numbers as the whole stream in one call.

Arithmetic
----------
The kernel performs the firmware's operations in the firmware's order, in float64:
``normalise(v) = v · (1 / sqrt((vx² + vy²) + vz²))`` (``Vector_Normalize``), the cross
products of ``Vector_Cross_Product``, the corrections converted to degrees
(``dθa = (180/π)·K0 × (K1 − K0)``, ``dθm`` alike, ``dθg = dt · W`` with ``W = −ω`` in
°/s), combined as ``dθ = (π/180)·(wm·dθm + (wg·dθg + wa·dθa))`` with
``w = S/(Sg+Sa+Sm)``, then ``K2 = normalise(K0 + dθ × K0)``,
``I2 = normalise(I0 + dθ × I0)``, ``J2 = normalise(K2 × I2)``. With gyro in °/s computed
as ``(1/131)·(raw − offset)`` and ``dt_mode="float_ms"`` this reproduces the project's
reference vectors bit for bit (see docs/algorithm.md).

Bad input (the kernel never raises on data and never writes NaN into a DCM):

* accel non-finite, zero, or with an overflowing norm → no accelerometer correction
  for that sample (``dθa = 0``), counted in ``bad_accel``;
* mag non-finite or zero, or (anti)parallel to up (sine of the angle below
  :data:`MAG_PARALLEL_TOL`) → ``dθm = 0``, counted in ``bad_mag``. When the accel of the
  sample is bad, the current estimate K0 is used as "up" for the magnetometer's
  Gram–Schmidt step, so the magnetometer correction still works;
* gyro non-finite → ``dθg = 0``, counted in ``bad_gyro``;
* ``dt ≤ 0`` → ``dθg = 0``, counted in ``non_positive_dt``; ``dt > max_gap_s`` (default
  1 s) → ``dθg = 0``, counted in ``gaps``. The previous time always becomes this
  sample's time (as the firmware's ``tiempo[0] = tiempo[1]``), so after a gap or a time
  jump integration resumes normally;
* the denominator ``Sg + Sa + Sm`` is never changed, so good samples are unaffected and
  a skipped term simply contributes nothing;
* should the update itself fail numerically (non-finite, e.g. an absurdly large but
  finite gyro value), the previous DCM is held and ``rejected`` is counted.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .kernel_steps import write_dcm

__all__ = [
    "AUTO_NUMBA_MIN_SAMPLES",
    "COUNTER_NAMES",
    "DEFAULT_WEIGHTS",
    "MAG_PARALLEL_TOL",
    "InitAccumulator",
    "ThesisState",
    "auto_backend",
    "initial_dcm",
    "jit_kernel",
    "numba_available",
    "numba_started",
    "propagate_thesis",
    "resolve_backend",
    "run_thesis",
]

#: Thesis filter weights Sg, Sa, Sm (gyro, accelerometer, magnetometer).
DEFAULT_WEIGHTS = (0.86, 0.07, 0.07)

#: Sine of the smallest angle between the (normalised) magnetic field and up for which
#: the magnetometer still defines north; closer to parallel, the sample's mag is skipped.
MAG_PARALLEL_TOL = 1e-6

#: Counters kept in :class:`ThesisState`, in kernel order.
COUNTER_NAMES = (
    "samples",  # samples propagated (rows after DCM0)
    "bad_accel",  # dθa skipped: accel NaN/inf/zero
    "bad_mag",  # dθm skipped: mag NaN/inf/zero or parallel to up
    "bad_gyro",  # dθg skipped: gyro NaN/inf
    "non_positive_dt",  # dθg skipped: dt <= 0
    "gaps",  # dθg skipped: dt > max_gap_s
    "rejected",  # update not finite: previous DCM held
)

_R2D = 180.0 / math.pi  # the firmware's 180.0/M_PI
_D2R = math.pi / 180.0  # the firmware's M_PI/180.0


# --------------------------------------------------------------------------- backend
# The numba plumbing lives in imupipe._jit (below every layer); the names stay
# importable from here for the kernels of this package.
from imupipe._jit import (  # noqa: E402
    AUTO_NUMBA_MIN_SAMPLES,
    _jit,
    auto_backend,
    jit_kernel,
    numba_available,
    numba_started,
    resolve_backend,
)

# --------------------------------------------------------------------------- helpers


def _valid_vector(x: float, y: float, z: float) -> bool:
    n2 = x * x + y * y + z * z
    return n2 > 0.0 and math.isfinite(n2)


def _add_valid(total: list[float], x: float, y: float, z: float) -> bool:
    """Add (x, y, z) to ``total`` (as the firmware: ``x + total[0]``, …) if it is a
    usable vector; False if it was skipped."""
    if not _valid_vector(x, y, z):
        return False
    total[0] = x + total[0]
    total[1] = y + total[1]
    total[2] = z + total[2]
    return True


def _normalise(v: Sequence[float]) -> list[float]:
    """Firmware ``Vector_Normalize``: ``v · (1/|v|)``, ``|v|² = (x² + y²) + z²``."""
    s = 1.0 / math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return [s * v[0], s * v[1], s * v[2]]


def _cross(a: Sequence[float], b: Sequence[float]) -> list[float]:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def initial_dcm(accel_sum, mag_sum) -> np.ndarray:
    """DCM0 from the summed accelerometer and magnetometer vectors (§4.3).

    ``K0 = normalise(Ta)``, ``m = normalise(Tm)``, ``I0 = normalise(m − K0·(K0·m))``,
    ``J0 = normalise(K0 × I0)``; DCM0 = [I0 J0 K0] as columns. Same operations in the same
    order as the firmware's ``get_initial_values``. Raises ValueError if a sum is zero or
    not finite or if the magnetic field is parallel to up.
    """
    ta = [float(v) for v in np.asarray(accel_sum, dtype=np.float64).reshape(3)]
    tm = [float(v) for v in np.asarray(mag_sum, dtype=np.float64).reshape(3)]
    if not _valid_vector(*ta):
        raise ValueError("initial_dcm: the accelerometer sum is zero or not finite")
    if not _valid_vector(*tm):
        raise ValueError("initial_dcm: the magnetometer sum is zero or not finite")
    k = _normalise(ta)
    m = _normalise(tm)
    err = k[0] * m[0] + k[1] * m[1] + k[2] * m[2]
    e = -1.0 * err
    p = [m[0] + e * k[0], m[1] + e * k[1], m[2] + e * k[2]]
    n2p = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
    if not (n2p > MAG_PARALLEL_TOL * MAG_PARALLEL_TOL and math.isfinite(n2p)):
        raise ValueError("initial_dcm: the magnetic field is parallel to up")
    i = _normalise(p)
    j = _normalise(_cross(k, i))
    return np.array([[i[0], j[0], k[0]], [i[1], j[1], k[1]], [i[2], j[2], k[2]]], dtype=np.float64)


# --------------------------------------------------------------------------- init


class InitAccumulator:
    """Resumable DCM init window (§4.3): sums accel and mag over the first ``samples``
    samples of a stream, across batches, and emits DCM0 on the last of them (stream index
    ``samples − 1``); earlier rows carry no orientation (NaN).

    Invalid samples (a vector with a NaN/inf component, all zeros, or a norm that
    overflows: the kernel's criterion) are left out of
    that field's sum and counted in ``skipped_accel`` / ``skipped_mag``; they still count
    towards the window, so on clean data DCM0 is always emitted at index ``samples − 1``
    and on data with a few bad samples it is the average direction of the good ones. If
    at the end of the window a sum is unusable (every sample bad, or the field parallel to
    up), the window is extended sample by sample until DCM0 can be formed; ``extended``
    tells by how many samples.

    Sums are taken sample by sample in stream order (as the firmware's ``Vector_Add``), so
    they do not depend on how the stream is split into batches.
    """

    def __init__(self, samples: int = 20) -> None:
        samples_i = int(samples)
        if samples_i != samples or samples_i < 1:
            raise ValueError(f"dcm_init samples must be a positive integer, got {samples!r}")
        self.samples = samples_i
        self.count = 0
        self.accel_sum = [0.0, 0.0, 0.0]
        self.mag_sum = [0.0, 0.0, 0.0]
        self.skipped_accel = 0
        self.skipped_mag = 0
        self.extended = 0
        self.dcm0: np.ndarray | None = None
        self.t0_ns: int | None = None
        self.index: int | None = None  # stream index of the DCM0 row
        self._no_rows = np.empty((0, 3, 3))

    @property
    def done(self) -> bool:
        return self.dcm0 is not None

    def update(self, t_ns, accel, mag) -> np.ndarray:
        """Feed one batch; returns its ``(n, 3, 3)`` DCM column: NaN except the DCM0 row."""
        t = np.asarray(t_ns).reshape(-1)
        n = len(t)
        if self.done or n == 0:
            self.count += n
            return self._no_orientation(n)
        out = np.full((n, 3, 3), np.nan)
        a = np.asarray(accel, dtype=np.float64).reshape(n, 3)
        m = np.asarray(mag, dtype=np.float64).reshape(n, 3)
        start = 0
        need = self.samples - self.count
        if need > 0:
            # The window's rows of this batch at once: np.add.accumulate adds in stream
            # order, so the sums are the sample-by-sample ones, bit for bit.
            k = min(n, need)
            for rows, total, what in (
                (a[:k], self.accel_sum, "accel"),
                (m[:k], self.mag_sum, "mag"),
            ):
                with np.errstate(over="ignore", invalid="ignore"):
                    n2 = rows[:, 0] * rows[:, 0] + rows[:, 1] * rows[:, 1] + rows[:, 2] * rows[:, 2]
                ok = (n2 > 0.0) & np.isfinite(n2)
                if ok.any():
                    seq = np.concatenate([np.array([total]), rows[ok]])
                    total[:] = np.add.accumulate(seq, axis=0)[-1].tolist()
                bad = int(k - np.count_nonzero(ok))
                if what == "accel":
                    self.skipped_accel += bad
                else:
                    self.skipped_mag += bad
            self.count += k
            if self.count < self.samples:
                return out
            try:
                dcm0 = initial_dcm(self.accel_sum, self.mag_sum)
            except ValueError:
                self.extended += 1
                start = k  # extend the window sample by sample
            else:
                self.dcm0 = dcm0
                self.t0_ns = int(t[k - 1])
                self.index = self.count - 1
                out[k - 1] = dcm0
                self.count += n - k
                return out
        alist = a[start:].tolist()
        mlist = m[start:].tolist()
        for j, i in enumerate(range(start, n)):
            self.count += 1
            if not _add_valid(self.accel_sum, *alist[j]):
                self.skipped_accel += 1
            if not _add_valid(self.mag_sum, *mlist[j]):
                self.skipped_mag += 1
            if self.count >= self.samples:
                try:
                    dcm0 = initial_dcm(self.accel_sum, self.mag_sum)
                except ValueError:
                    self.extended += 1
                    continue
                self.dcm0 = dcm0
                self.t0_ns = int(t[i])
                self.index = self.count - 1
                out[i] = dcm0
                self.count += n - i - 1
                break
        return out

    def _no_orientation(self, n: int) -> np.ndarray:
        """The all-NaN column of a batch without the DCM0 row: one read-only array per
        batch length, shared by the batches after DCM0 (instead of a new fill each)."""
        if len(self._no_rows) != n:
            self._no_rows = np.full((n, 3, 3), np.nan)
            self._no_rows.flags.writeable = False
        return self._no_rows

    def state(self) -> ThesisState:
        """A :class:`ThesisState` seeded with DCM0 (only once :attr:`done`)."""
        if self.dcm0 is None:
            raise RuntimeError("the DCM init window is not complete yet")
        return ThesisState.from_dcm(self.dcm0, self.t0_ns)


# --------------------------------------------------------------------------- state


def _zero_counters() -> dict[str, int]:
    return dict.fromkeys(COUNTER_NAMES, 0)


@dataclass
class ThesisState:
    """State of the thesis propagation between batches.

    ``I0``, ``J0``, ``K0``: the last DCM's columns (body axes), ``prev_t_ns``: its time.
    All ``None`` until the state is seeded with DCM0 (:meth:`from_dcm`, or the ``seed``
    argument of :func:`propagate_thesis`). ``counters``: see :data:`COUNTER_NAMES`.
    """

    I0: np.ndarray | None = None
    J0: np.ndarray | None = None
    K0: np.ndarray | None = None
    prev_t_ns: int | None = None
    counters: dict[str, int] = field(default_factory=_zero_counters)

    @property
    def initialised(self) -> bool:
        return self.K0 is not None

    @property
    def dcm(self) -> np.ndarray | None:
        """The last DCM, (3, 3), or None."""
        if not self.initialised:
            return None
        return np.stack([self.I0, self.J0, self.K0], axis=1)

    @classmethod
    def from_dcm(cls, dcm, t_ns: int, counters: Mapping[str, int] | None = None) -> ThesisState:
        d = np.asarray(dcm, dtype=np.float64).reshape(3, 3)
        if not np.isfinite(d).all():
            raise ValueError("ThesisState.from_dcm: the DCM is not finite")
        c = _zero_counters()
        if counters:
            c.update({k: int(v) for k, v in counters.items()})
        return cls(d[:, 0].copy(), d[:, 1].copy(), d[:, 2].copy(), int(t_ns), c)

    def copy(self) -> ThesisState:
        cp = None if self.I0 is None else self.I0.copy()
        return ThesisState(
            cp,
            None if self.J0 is None else self.J0.copy(),
            None if self.K0 is None else self.K0.copy(),
            self.prev_t_ns,
            dict(self.counters),
        )


# --------------------------------------------------------------------------- kernel


def _thesis_loop(t, g, a, m, start, n, st, pt, cnt, out, wg, wa, wm, gscale, gap_ns, fms, tol2):
    """The propagation recursion, one sample at a time.

    Plain Python on flat sequences (``g[3*i + c]``, ``out[9*i + 3*r + c]``): run as is on
    Python lists (the ``python`` backend) or compiled by numba on arrays (``numba``);
    both perform the same IEEE operations in the same order.
    ``st`` = [I0, J0, K0] (9 floats), ``pt`` = [prev_t_ns], ``cnt`` = counters; all three
    are updated in place.
    """
    r2d = 180.0 / math.pi
    d2r = math.pi / 180.0
    i0x = st[0]
    i0y = st[1]
    i0z = st[2]
    j0x = st[3]
    j0y = st[4]
    j0z = st[5]
    k0x = st[6]
    k0y = st[7]
    k0z = st[8]
    tp = pt[0]
    for i in range(start, n):
        b = 3 * i
        ti = t[i]
        # ---- measured up: K1 = normalise(accel); dθa = (180/π) K0 × (K1 − K0)
        ax = a[b]
        ay = a[b + 1]
        az = a[b + 2]
        n2 = ax * ax + ay * ay + az * az
        acc_ok = n2 > 0.0 and math.isfinite(n2)
        k1x = k0x
        k1y = k0y
        k1z = k0z
        dax = 0.0
        day = 0.0
        daz = 0.0
        if acc_ok:
            s = 1.0 / math.sqrt(n2)
            k1x = s * ax
            k1y = s * ay
            k1z = s * az
            ux = k1x + -1.0 * k0x
            uy = k1y + -1.0 * k0y
            uz = k1z + -1.0 * k0z
            dax = r2d * (k0y * uz - k0z * uy)
            day = r2d * (k0z * ux - k0x * uz)
            daz = r2d * (k0x * uy - k0y * ux)
        else:
            cnt[1] += 1
        # ---- measured north: I1 = normalise(m − K1 (K1·m)); dθm = (180/π) I0 × (I1 − I0)
        mx = m[b]
        my = m[b + 1]
        mz = m[b + 2]
        n2 = mx * mx + my * my + mz * mz
        mag_ok = False
        dmx = 0.0
        dmy = 0.0
        dmz = 0.0
        if n2 > 0.0 and math.isfinite(n2):
            s = 1.0 / math.sqrt(n2)
            mnx = s * mx
            mny = s * my
            mnz = s * mz
            e = -1.0 * (k1x * mnx + k1y * mny + k1z * mnz)
            px = mnx + e * k1x
            py = mny + e * k1y
            pz = mnz + e * k1z
            n2 = px * px + py * py + pz * pz
            if n2 > tol2 and math.isfinite(n2):
                s = 1.0 / math.sqrt(n2)
                ux = s * px + -1.0 * i0x
                uy = s * py + -1.0 * i0y
                uz = s * pz + -1.0 * i0z
                dmx = r2d * (i0y * uz - i0z * uy)
                dmy = r2d * (i0z * ux - i0x * uz)
                dmz = r2d * (i0x * uy - i0y * ux)
                mag_ok = True
        if not mag_ok:
            cnt[2] += 1
        # ---- gyro: dθg = dt · W, W = −ω (°/s): the kinematic minus (§2.5)
        dgx = 0.0
        dgy = 0.0
        dgz = 0.0
        gx = g[b]
        gy = g[b + 1]
        gz = g[b + 2]
        gyro_ok = True
        dns = ti - tp
        if dns <= 0:
            cnt[4] += 1
            gyro_ok = False
        elif dns > gap_ns:
            cnt[5] += 1
            gyro_ok = False
        if not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)):
            cnt[3] += 1
            gyro_ok = False
        if gyro_ok:
            # firmware float-ms clock, or the exact integer difference
            dt = (ti / 1e6 - tp / 1e6) / 1000.0 if fms else dns / 1e9
            dgx = dt * -(gscale * gx)
            dgy = dt * -(gscale * gy)
            dgz = dt * -(gscale * gz)
        tp = ti
        # ---- dθ = (π/180) (wm dθm + (wg dθg + wa dθa))   [rad]
        tx = d2r * (wm * dmx + (wg * dgx + wa * dax))
        ty = d2r * (wm * dmy + (wg * dgy + wa * day))
        tz = d2r * (wm * dmz + (wg * dgz + wa * daz))
        # ---- K2 = normalise(K0 + dθ × K0), I2 = normalise(I0 + dθ × I0)
        kx = k0x + (ty * k0z - tz * k0y)
        ky = k0y + (tz * k0x - tx * k0z)
        kz = k0z + (tx * k0y - ty * k0x)
        ix = i0x + (ty * i0z - tz * i0y)
        iy = i0y + (tz * i0x - tx * i0z)
        iz = i0z + (tx * i0y - ty * i0x)
        n2k = kx * kx + ky * ky + kz * kz
        n2i = ix * ix + iy * iy + iz * iz
        ok = n2k > 0.0 and math.isfinite(n2k) and n2i > 0.0 and math.isfinite(n2i)
        if ok:
            s = 1.0 / math.sqrt(n2k)
            kx = s * kx
            ky = s * ky
            kz = s * kz
            s = 1.0 / math.sqrt(n2i)
            ix = s * ix
            iy = s * iy
            iz = s * iz
            # ---- J2 = normalise(K2 × I2)
            jx = ky * iz - kz * iy
            jy = kz * ix - kx * iz
            jz = kx * iy - ky * ix
            n2j = jx * jx + jy * jy + jz * jz
            ok = n2j > 0.0 and math.isfinite(n2j)
            if ok:
                s = 1.0 / math.sqrt(n2j)
                i0x = ix
                i0y = iy
                i0z = iz
                j0x = s * jx
                j0y = s * jy
                j0z = s * jz
                k0x = kx
                k0y = ky
                k0z = kz
        if not ok:
            cnt[6] += 1
        cnt[0] += 1
        write_dcm(out, 9 * i, i0x, i0y, i0z, j0x, j0y, j0z, k0x, k0y, k0z)
    st[0] = i0x
    st[1] = i0y
    st[2] = i0z
    st[3] = j0x
    st[4] = j0y
    st[5] = j0z
    st[6] = k0x
    st[7] = k0y
    st[8] = k0z
    pt[0] = tp


_GYRO_SCALE = {"rad/s": _R2D, "deg/s": 1.0}
_INT64_MAX = np.iinfo(np.int64).max


def _normalised_weights(weights) -> tuple[float, float, float]:
    if isinstance(weights, Mapping):
        unknown = set(weights) - {"gyro", "accel", "mag"}
        if unknown:
            raise ValueError(f"unknown weight names {sorted(unknown)}; use gyro, accel, mag")
        sg = weights.get("gyro", DEFAULT_WEIGHTS[0])
        sa = weights.get("accel", DEFAULT_WEIGHTS[1])
        sm = weights.get("mag", DEFAULT_WEIGHTS[2])
    else:
        sg, sa, sm = weights
    sg, sa, sm = float(sg), float(sa), float(sm)
    total = sg + sa + sm  # the firmware's (Sg+Sa+Sm), left to right
    if not all(math.isfinite(w) and w >= 0.0 for w in (sg, sa, sm)) or not total > 0.0:
        raise ValueError(f"weights must be finite, >= 0 and not all zero, got {weights!r}")
    return sg / total, sa / total, sm / total


def _as_vectors(x, n: int, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {arr.shape}")
    return arr


def propagate_thesis(
    state: ThesisState,
    t_ns,
    gyro,
    accel,
    mag,
    weights=DEFAULT_WEIGHTS,
    *,
    gyro_unit: str = "rad/s",
    max_gap_s: float | None = 1.0,
    dt_mode: str = "exact",
    seed=None,
    backend: str = "auto",
) -> tuple[np.ndarray, ThesisState]:
    """Thesis-mode weighted propagation of one batch (§4.4). Returns ``(dcm, new_state)``.

    Parameters
    ----------
    state
        From the previous batch (or :meth:`ThesisState.from_dcm` / a fresh
        ``ThesisState()`` together with ``seed``). Not modified.
    t_ns
        ``(n,)`` int64 stream time in nanoseconds.
    gyro
        ``(n, 3)`` physical body angular rate (right-handed, body axes) in ``gyro_unit``
        (``"rad/s"`` or ``"deg/s"``). The kernel applies the kinematic minus itself.
    accel, mag
        ``(n, 3)`` in any consistent units (only directions are used).
    weights
        ``(Sg, Sa, Sm)`` or ``{"gyro":, "accel":, "mag":}``; thesis 0.86/0.07/0.07.
    max_gap_s
        Gyro integration is skipped where ``dt`` exceeds this (None: no limit).
    dt_mode
        ``"exact"`` (default): ``dt = (t_n − t_{n−1}) / 1e9`` from the exact integer
        difference. ``"float_ms"``: the firmware's float millisecond clock,
        ``dt = (t_n/1e6 − t_{n−1}/1e6) / 1000`` (bit-identical to the reference vectors;
        loses precision for epoch-sized timestamps).
    seed
        Optional ``(n, 3, 3)`` DCM column from ``dcm_init`` (NaN where there is none). Used
        only while ``state`` is not initialised: its first finite row becomes DCM0, is
        output unchanged, and propagation starts on the next row. Rows before it are NaN.
    backend
        ``"auto"`` | ``"numba"`` | ``"python"`` (see :func:`resolve_backend`); both give
        identical numbers.

    Rows without orientation (state not yet seeded) are NaN. No re-orthogonalisation
    (thesis mode). Bad input never raises; see the module docstring and ``counters``.
    """
    t = np.ascontiguousarray(t_ns, dtype=np.int64).reshape(-1)
    n = len(t)
    g = _as_vectors(gyro, n, "gyro")
    a = _as_vectors(accel, n, "accel")
    m = _as_vectors(mag, n, "mag")
    wg, wa, wm = _normalised_weights(weights)
    if gyro_unit not in _GYRO_SCALE:
        raise ValueError(f"gyro_unit must be 'rad/s' or 'deg/s', got {gyro_unit!r}")
    gscale = _GYRO_SCALE[gyro_unit]
    if dt_mode not in ("exact", "float_ms"):
        raise ValueError(f"dt_mode must be 'exact' or 'float_ms', got {dt_mode!r}")
    if max_gap_s is None:
        gap_ns = int(_INT64_MAX)
    else:
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s must be > 0 or None, got {max_gap_s!r}")
        gap_ns = int(min(round(float(max_gap_s) * 1e9), _INT64_MAX))
    which = resolve_backend(backend)

    new = state.copy()
    # The kernel writes every row from ``start`` on, so only the rows before it are
    # filled with NaN here (not the whole column first).
    out = np.empty((n, 3, 3))
    start = 0
    if not new.initialised:
        if seed is None:
            out.fill(np.nan)
            return out, new
        sd = np.asarray(seed, dtype=np.float64)
        if sd.shape != (n, 3, 3):
            raise ValueError(f"seed must have shape ({n}, 3, 3), got {sd.shape}")
        good = np.isfinite(sd.reshape(n, 9)).all(axis=1)
        if not good.any():
            out.fill(np.nan)
            return out, new
        k = int(np.argmax(good))
        new = ThesisState.from_dcm(sd[k], int(t[k]), new.counters)
        out[:k] = np.nan
        out[k] = sd[k]
        start = k + 1
    if start >= n:
        return out, new

    st = np.concatenate([new.I0, new.J0, new.K0]).astype(np.float64)
    pt = np.array([new.prev_t_ns], dtype=np.int64)
    cnt = np.array([new.counters.get(k, 0) for k in COUNTER_NAMES], dtype=np.int64)
    args_tail = (wg, wa, wm, float(gscale), int(gap_ns), dt_mode == "float_ms")
    tol2 = MAG_PARALLEL_TOL * MAG_PARALLEL_TOL
    if which == "numba":
        flat = out.reshape(-1)
        _jit(_thesis_loop)(
            t, g.reshape(-1), a.reshape(-1), m.reshape(-1), start, n, st, pt, cnt, flat,
            *args_tail, tol2,
        )  # fmt: skip
        out = flat.reshape(n, 3, 3)
    else:
        stl = st.tolist()
        ptl = [int(new.prev_t_ns)]
        cntl = cnt.tolist()
        flat = out.reshape(-1).tolist()
        _thesis_loop(
            t.tolist(), g.reshape(-1).tolist(), a.reshape(-1).tolist(), m.reshape(-1).tolist(),
            start, n, stl, ptl, cntl, flat, *args_tail, tol2,
        )  # fmt: skip
        out = np.array(flat, dtype=np.float64).reshape(n, 3, 3)
        st = np.array(stl, dtype=np.float64)
        pt = np.array(ptl, dtype=np.int64)
        cnt = np.array(cntl, dtype=np.int64)
    new.I0, new.J0, new.K0 = st[0:3].copy(), st[3:6].copy(), st[6:9].copy()
    new.prev_t_ns = int(pt[0])
    new.counters = {k: int(v) for k, v in zip(COUNTER_NAMES, cnt.tolist(), strict=True)}
    return out, new


def run_thesis(
    t_ns,
    gyro,
    accel,
    mag,
    *,
    init_samples: int = 20,
    weights=DEFAULT_WEIGHTS,
    gyro_unit: str = "rad/s",
    max_gap_s: float | None = 1.0,
    dt_mode: str = "exact",
    backend: str = "auto",
) -> tuple[np.ndarray, ThesisState, InitAccumulator]:
    """Whole stream at once: DCM init window + thesis propagation.

    Returns ``(dcm (n, 3, 3), final_state, init)``; rows before DCM0 are NaN.
    """
    init = InitAccumulator(init_samples)
    seed = init.update(t_ns, accel, mag)
    dcm, st = propagate_thesis(
        ThesisState(),
        t_ns,
        gyro,
        accel,
        mag,
        weights,
        gyro_unit=gyro_unit,
        max_gap_s=max_gap_s,
        dt_mode=dt_mode,
        seed=seed,
        backend=backend,
    )
    return dcm, st, init
