"""Peer orientation estimators behind imupipe's DCM convention: VQF and Madgwick.

Both return imupipe DCMs ``(n, 3, 3)`` in the NWU world frame of the thesis kernel
(columns I, J, K = world north, west, up in body axes, ``v_body = DCM · v_world``), so
:func:`imupipe.algorithm.formula1` gives roll/pitch/yaw with yaw the clockwise heading
(east positive) and :func:`imupipe.evaluation.orientation_errors` scores them.

Frame conversions (checked by ``tests/algorithm/test_peers.py`` on synthetic known
orientations):

* **VQF** (``vqf`` package, D. Laidig and T. Seel, *Information Fusion* 91, 2023): the
  output quaternion ``q`` maps sensor to earth coordinates (``v_E = q ⊗ v_S ⊗ q*``) and
  the 9D earth frame is **ENU** (x east, y north, z up; in 6D mode the heading is
  arbitrary). ``DCM = (M · R(q))ᵀ`` with ``M`` the ENU → NWU change of coordinates
  (north = y, west = −x, up = z): :func:`imupipe.evaluation.quat_enu_to_dcm`.
* **Madgwick** (``ahrs.filters.Madgwick``, ahrs 0.4): ``updateMARG`` propagates
  ``q̇ = ½ q ⊗ ω`` and compares the accelerometer with ``R(q)ᵀ·[0, 0, 1]`` and the field
  with ``R(q)ᵀ·[b_x, 0, b_z]``, so ``q`` maps sensor to earth coordinates and the earth
  frame is x = magnetic north, z = up, i.e. **NWU** (as in Madgwick's paper: the
  accelerometer's reaction to gravity, +1 g up, is matched against +z). ahrs 0.4's
  Madgwick has no ``frame`` option; its docstring speaks of NED, and its *batch*
  initialisation uses an NED e-compass, which is inconsistent with its own update
  equations; this module therefore sets the initial orientation itself and only calls
  ``updateMARG``. So ``DCM = R(q)ᵀ``.

The default Madgwick gain ``beta = 0.12`` is BROAD's "TAGP" value (the best common gain
over all 39 trials, dataset's ``results_madgwick_average_rmse.json``).

Initialisation: Madgwick starts from the thesis DCM0 (:func:`~.dcm.initial_dcm` of the
first ``init_samples`` accel/mag samples, emitted on the last of them; earlier rows are
NaN); VQF initialises itself and gives an orientation from the first sample.

Both have streaming variants (:class:`VQFStream`, :class:`MadgwickStream`) whose
``update(t_ns, gyro, accel, mag)`` returns the batch's DCMs; any batch split gives the
same numbers as one call. vqf and ahrs are optional: install ``imupipe[estimators]``.
"""

from __future__ import annotations

import math

import numpy as np

from imupipe.algorithm.quaternion import dcm_nwu_from_quat_enu, quat_from_rotmat, rotmat_from_quat

from .dcm import initial_dcm

__all__ = [
    "MADGWICK_BROAD_BETA",
    "MadgwickStream",
    "VQFStream",
    "madgwick_dcm",
    "vqf_dcm",
]

#: BROAD's best common Madgwick gain over all 39 trials (TAGP).
MADGWICK_BROAD_BETA = 0.12

_EXTRA_HINT = "install the optional dependencies with: pip install 'imupipe[estimators]'"

# NWU coordinates from ENU coordinates.


def _import(name: str):
    try:
        if name == "vqf":
            import vqf

            return vqf
        from ahrs.filters import Madgwick

        return Madgwick
    except ImportError as exc:
        pkg = "vqf" if name == "vqf" else "ahrs"
        raise ImportError(f"the {name} estimator needs the '{pkg}' package; {_EXTRA_HINT}") from exc


def _as_batch(t_ns, gyro, accel, mag, *, need_mag: bool):
    t = np.ascontiguousarray(t_ns, dtype=np.int64).reshape(-1)
    n = len(t)

    def vec(x, name):
        arr = np.ascontiguousarray(x, dtype=np.float64)
        if arr.shape != (n, 3):
            raise ValueError(f"{name} must have shape ({n}, 3), got {arr.shape}")
        return arr

    g = vec(gyro, "gyro")
    a = vec(accel, "accel")
    m = None if mag is None else vec(mag, "mag")
    if need_mag and m is None:
        raise ValueError("mag is required")
    return t, g, a, m


# --------------------------------------------------------------------------- VQF


class VQFStream:
    """Resumable online VQF (``vqf.VQF``) giving imupipe NWU DCMs.

    Parameters
    ----------
    ts
        Sampling time in seconds (VQF assumes a constant rate). None: the median time step
        of the first batch with at least two samples (so pass ``ts`` if batches may hold
        a single sample).
    params
        VQF parameters overriding its defaults (``tauAcc``, ``tauMag``,
        ``magDistRejectionEnabled``, …; see ``VQFParams``), or None.
    use_mag
        True (default): 9D (heading from the magnetometer, earth frame ENU). False: 6D
        (gyro + accel only; heading relative to VQF's arbitrary start heading).

    Inputs to :meth:`update`: gyro in rad/s, accel in **m/s²** (VQF's rest detection
    thresholds are in m/s²), mag in any unit. All values must be finite.
    """

    def __init__(self, ts: float | None = None, params: dict | None = None, *, use_mag=True):
        self._vqf_mod = _import("vqf")
        self.ts = None if ts is None else float(ts)
        if self.ts is not None and not self.ts > 0:
            raise ValueError(f"ts must be > 0, got {ts!r}")
        self.params = dict(params or {})
        self.use_mag = bool(use_mag)
        self._filter = None
        self.samples = 0

    def _ensure(self, t: np.ndarray) -> None:
        if self._filter is not None:
            return
        if self.ts is None:
            if len(t) < 2:
                raise ValueError("VQFStream: pass ts, or give at least two samples first")
            dt = np.diff(t)
            if not (dt > 0).all():
                raise ValueError("VQFStream: t_ns must be strictly increasing")
            self.ts = float(np.median(dt)) / 1e9
        # vqf.VQF takes its parameters as keyword arguments (there is no params=)
        self._filter = self._vqf_mod.VQF(self.ts, **self.params)

    def update(self, t_ns, gyro, accel, mag=None) -> np.ndarray:
        """Process one batch; returns its ``(n, 3, 3)`` NWU DCMs."""
        t, g, a, m = _as_batch(t_ns, gyro, accel, mag, need_mag=self.use_mag)
        n = len(t)
        if n == 0:
            return np.empty((0, 3, 3))
        arrays = [g, a] + ([m] if self.use_mag else [])
        if not all(np.isfinite(x).all() for x in arrays):
            raise ValueError("VQFStream: gyro/accel/mag must be finite (VQF has no gap handling)")
        self._ensure(t)
        if self.use_mag:
            out = self._filter.updateBatch(g, a, m)
            q = out["quat9D"]
        else:
            q = self._filter.updateBatch(g, a)["quat6D"]
        self.samples += n
        return dcm_nwu_from_quat_enu(q)


def vqf_dcm(
    t_ns,
    gyro_rad_s,
    accel_m_s2,
    mag=None,
    *,
    ts: float | None = None,
    params: dict | None = None,
    offline: bool = False,
) -> np.ndarray:
    """VQF orientation of a whole recording as imupipe NWU DCMs ``(n, 3, 3)``.

    ``mag`` None → 6D VQF (arbitrary heading). ``ts``: sampling time in seconds (None:
    median step of ``t_ns``). ``params``: VQF parameter overrides. ``offline=True`` runs
    ``vqf.offlineVQF`` (acausal: uses future samples too; not for live streams).
    """
    if not offline:
        return VQFStream(ts, params, use_mag=mag is not None).update(
            t_ns, gyro_rad_s, accel_m_s2, mag
        )
    vqf = _import("vqf")
    t, g, a, m = _as_batch(t_ns, gyro_rad_s, accel_m_s2, mag, need_mag=False)
    if ts is None:
        if len(t) < 2:
            raise ValueError("vqf_dcm: pass ts, or give at least two samples")
        ts = float(np.median(np.diff(t))) / 1e9
    out = vqf.offlineVQF(g, a, m, float(ts), params or None)
    q = out["quat9D"] if m is not None else out["quat6D"]
    return dcm_nwu_from_quat_enu(q)


# --------------------------------------------------------------------------- Madgwick


class MadgwickStream:
    """Resumable Madgwick MARG filter (``ahrs.filters.Madgwick.updateMARG``) giving
    imupipe NWU DCMs.

    Parameters
    ----------
    beta
        Gradient-descent gain (rad/s); default 0.12, BROAD's best common value.
    init_samples
        Initial orientation: the thesis DCM0 (:func:`~.dcm.initial_dcm`) of the sums of
        the first ``init_samples`` accel and mag samples, emitted on the last of them
        (earlier rows NaN); the filter runs from the next sample on.
    max_gap_s
        Steps with ``dt ≤ 0`` or ``dt > max_gap_s`` hold the orientation (None: no
        limit). Samples with a non-finite or zero gyro/accel, or non-finite mag, also
        hold it (a zero mag falls back to ahrs's IMU update).

    Uses the true time step of every sample (``dt`` from ``t_ns``). Inputs: gyro rad/s,
    accel and mag in any unit (ahrs normalises both).
    """

    def __init__(self, beta: float = MADGWICK_BROAD_BETA, *, init_samples: int = 1,
                 max_gap_s: float | None = 1.0) -> None:  # fmt: skip
        madgwick_cls = _import("madgwick")
        if not (math.isfinite(beta) and beta > 0):
            raise ValueError(f"beta must be > 0, got {beta!r}")
        if int(init_samples) != init_samples or init_samples < 1:
            raise ValueError(f"init_samples must be a positive integer, got {init_samples!r}")
        self.beta = float(beta)
        self.init_samples = int(init_samples)
        self.max_gap_s = max_gap_s
        self._f = madgwick_cls(gain=self.beta, frequency=100.0)
        self._acc_sum = np.zeros(3)
        self._mag_sum = np.zeros(3)
        self._seen = 0
        self.q: np.ndarray | None = None
        self.prev_t_ns: int | None = None
        self.held = 0

    def update(self, t_ns, gyro, accel, mag) -> np.ndarray:
        """Process one batch; returns its ``(n, 3, 3)`` NWU DCMs (NaN before DCM0)."""
        t, g, a, m = _as_batch(t_ns, gyro, accel, mag, need_mag=True)
        n = len(t)
        out = np.full((n, 3, 3), np.nan)
        gap = math.inf if self.max_gap_s is None else float(self.max_gap_s)
        for i in range(n):
            if self.q is None:
                if np.isfinite(a[i]).all() and np.isfinite(m[i]).all():
                    self._acc_sum = self._acc_sum + a[i]
                    self._mag_sum = self._mag_sum + m[i]
                self._seen += 1
                if self._seen >= self.init_samples:
                    try:
                        dcm0 = initial_dcm(self._acc_sum, self._mag_sum)
                    except ValueError:
                        continue
                    self.q = quat_from_rotmat(dcm0.T)
                    self.prev_t_ns = int(t[i])
                    out[i] = dcm0
                continue
            dt = (int(t[i]) - self.prev_t_ns) / 1e9
            self.prev_t_ns = int(t[i])
            gi, ai, mi = g[i], a[i], m[i]
            ok = (
                0.0 < dt <= gap
                and np.isfinite(gi).all()
                and np.isfinite(ai).all()
                and np.isfinite(mi).all()
                and np.any(gi != 0.0)
                and np.any(ai != 0.0)
            )
            if ok:
                q = np.asarray(self._f.updateMARG(self.q, gi, ai, mi, dt=dt), dtype=np.float64)
                if np.isfinite(q).all():
                    self.q = q
                else:
                    self.held += 1
            else:
                self.held += 1
            out[i] = rotmat_from_quat(self.q).T
        return out


def madgwick_dcm(
    t_ns,
    gyro_rad_s,
    accel,
    mag,
    *,
    beta: float = MADGWICK_BROAD_BETA,
    init_samples: int = 1,
    max_gap_s: float | None = 1.0,
) -> np.ndarray:
    """Madgwick MARG orientation of a whole recording as imupipe NWU DCMs ``(n, 3, 3)``
    (see :class:`MadgwickStream`)."""
    return MadgwickStream(beta, init_samples=init_samples, max_gap_s=max_gap_s).update(
        t_ns, gyro_rad_s, accel, mag
    )
