"""Robust DCM mode: the thesis DCM idea (algorithm.md §4.4) with what the best filters do.

Same state and conventions as the thesis kernel (:mod:`.dcm`): the DCM's columns I, J, K
are world north, west, up (NWU) in body axes, ``v_body = DCM · v_world``, the gyro is the
physical body rate (right-handed, rad/s) and the kernel applies the kinematic minus
itself, so :func:`~.angles.formula1` gives roll, pitch and yaw exactly as in thesis mode.
The ideas come from VQF (D. Laidig, T. Seel, "VQF: Highly accurate IMU orientation
estimation with bias estimation and magnetic disturbance rejection", Information Fusion
91, 2023) and are done in the DCM's terms (docs/accuracy.md says which and why):

1. **Exact gyro step.** I and K (and the accelerometer filter's state, below) turn by
   ``−(ω − b)·dt`` with Rodrigues' formula: no first-order error at 25 rad/s.
2. **Accelerometer low-passed in an almost-inertial frame.** The raw specific force
   (not its direction) goes through a second-order Butterworth low-pass (time constant
   ``tau_acc_s``) whose state vectors turn with the gyro step, i.e. the filter runs in
   the gyro's strapdown frame. Linear accelerations of a motion that comes back
   (translation, shaking, tapping) integrate to a velocity change, which the filter
   averages out, where a filter of the accelerometer's *direction* in body axes is
   pulled by them. K is then turned (about ``K × y``, by the exact angle) onto the
   filter output ``y``: the inclination correction. Until ``tau_acc_s`` has passed
   (start, or after a gap) the filter is a running mean, so the start-up converges
   without a special gain.
3. **Accelerometer gating with a recovery rule.** The filter input is the measurement
   only as far as ``| |a|/g − 1 |`` allows (full weight up to ``acc_accept``, none from
   ``acc_reject``, linear between; otherwise the gravity the state predicts, ``K·g``),
   so a sustained acceleration that changes ``|a|`` is not taken for gravity. A weight
   below one for longer than ``acc_max_reject_s`` (accumulated, decaying while
   accepted) ends the gating: the state must then be wrong. ``g`` is ``gravity`` or
   learnt (mean ``|a|`` of the init window, refined at rest).
4. **Heading from the magnetometer, rejecting disturbed fields** (VQF's rule). The
   heading error (angle between I and the horizontal part of the field) is removed with
   time constant ``tau_mag_s``; the correction turns about K only, so a magnetic
   disturbance never tilts the estimate. The norm and dip of the field (low-passed,
   ``mag_lp_tau_s``) are compared with references learnt while the field is accepted
   (``mag_ref_tau_s``): a relative norm deviation over ``mag_norm_th`` or a dip
   deviation over ``mag_dip_th_deg`` marks the field disturbed; it is undisturbed again
   after ``mag_min_undisturbed_s`` within the bounds. While disturbed the correction is
   off for at most ``mag_max_reject_s`` (then divided by ``mag_reject_factor``; the
   rejection time decays ``mag_reject_factor`` times faster than it builds). A new
   field that stays consistent for ``mag_new_s`` of motion (faster than
   ``mag_new_min_rate_rad_s``) becomes the reference: a permanent change of
   environment, or a magnet attached to the body, is accepted.
5. **Gyro bias**, VQF's Kalman filter. The bias covariance grows as time passes (the
   bias learnt at rest ages). At rest (gyro and accel deviations from their low-passes
   below thresholds for ``rest_min_s``) the low-passed gyro measures the bias; the gain
   falls as the rest goes on, so the bias averages the rest and the onset of motion at
   its end hardly moves it. In motion (``bias_tau_s``, off by default in 9D;
   ``bias_tau_6d_s``, VQF's 100 s, in 6D) the inclination correction rate measures it
   as the accelerometer low-pass saw it, through the low-passed rotation ``LP(R)``:
   an uncorrected bias makes the corrections settle at exactly that rate, and where the
   body turns within the filter's time constant the measurement is discounted.
6. **6D variant.** ``use_mag=False`` (or no magnetometer input): inclination only, the
   heading is the gyro's (free).
7. **Re-orthonormalisation** every step (:func:`~.kernel_steps.orthonormalise`).

All gains are time constants in seconds, evaluated from each sample's ``dt`` (to within
3e-4, :data:`_DT_TOL`), so the filter behaves the same at any sample rate and across
rate changes. After a gap (``dt > max_gap_s``) the gyro step is skipped and the start-up
convergence restarts.

Resumable: :class:`RobustState` carries everything between batches and every operation is
done sample by sample in stream order, so any batch split gives bit-identical results.
Two backends, ``numba`` (a compiled loop, ``cache=True``, compiled on first use) and
``python``, evaluate the same scalar code and give identical numbers.

Bad input never raises: a non-finite/zero accel or mag skips its correction, a
non-finite gyro skips the gyro step, ``dt ≤ 0`` holds the state; see
:data:`COUNTER_NAMES`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .dcm import InitAccumulator, _jit, resolve_backend
from .kernel_steps import (
    atan2_small,
    jitable,
    orthonormalise,
    rodrigues,
    rotation_axis,
    write_dcm,
)

__all__ = [
    "COUNTER_NAMES",
    "RobustDCM",
    "RobustParams",
    "RobustState",
    "propagate_robust",
    "run_robust",
]

#: Counters kept in :class:`RobustState`, in kernel order.
COUNTER_NAMES = (
    "samples",  # samples propagated (rows after DCM0)
    "bad_accel",  # accel NaN/inf/zero: no inclination correction
    "bad_mag",  # mag NaN/inf/zero or parallel to up: no heading correction (9D only)
    "bad_gyro",  # gyro NaN/inf: no gyro step
    "non_positive_dt",  # dt <= 0: state held
    "gaps",  # dt > max_gap_s: no gyro step, start-up convergence restarted
    "rejected",  # update not finite: previous state held
    "accel_gated",  # valid accel with weight 0 (|a| far from g)
    "mag_gated",  # valid mag while the field counts as disturbed
    "mag_new_field",  # times a new field became the reference
    "rest",  # samples detected at rest (bias learnt from the gyro)
)


@dataclass(frozen=True)
class RobustParams:
    """Parameters of the robust DCM mode (all times in seconds, rates in rad/s).

    Attributes
    ----------
    tau_acc_s
        Time constant of the accelerometer low-pass in the strapdown frame (second-order
        Butterworth, as VQF). Longer: less sensitive to linear acceleration, slower to
        remove gyro drift.
    tau_mag_s
        Time constant of the heading (magnetometer) correction (chosen by leave-one-out
        on BROAD, docs/accuracy.md; VQF uses 9 s: a gyro worse than BROAD's wants less).
    use_mag
        False: 6D (no magnetometer; inclination only, heading from the gyro alone).
    gravity
        ``|accel|`` at rest in the accel's unit (1.0 for g, 9.80665 for m/s², …). None:
        learnt as the mean ``|accel|`` of the init window, refined at rest.
    acc_accept, acc_reject
        Accelerometer gating on the sustained non-gravitational acceleration
        ``d = |ā − g·K| / g`` (``ā``: the accel low-passed in the strapdown frame with
        ``acc_gate_tau_s``): full weight for ``d ≤ acc_accept``, none for
        ``d ≥ acc_reject``, linear in between. None (default): no gating; on BROAD
        it costs accuracy (docs/accuracy.md): leaving samples out of the low-pass biases
        its average.
    acc_gate_tau_s
        Time constant of that short low-pass: accelerations that reverse faster (shaking,
        tapping, back-and-forth translation) average out and are not gated.
    acc_max_reject_s
        Gating ends after this much (weighted) rejection time; it builds while the
        weight is below one and decays while it is one.
    mag_norm_th
        The field is disturbed when its norm deviates from the reference by more than
        this fraction.
    mag_dip_th_deg
        … or its dip angle (between the field and the estimated horizontal plane) by more
        than this, degrees.
    mag_lp_tau_s
        Low-pass time constant of the norm and dip used for the disturbance test.
    mag_ref_tau_s
        The norm and dip references follow undisturbed measurements with this time
        constant.
    mag_min_undisturbed_s
        A disturbed field counts as undisturbed again after this long within the bounds.
    mag_max_reject_s
        Longest time the heading correction is off while disturbed; after it, the
        correction runs at ``1/mag_reject_factor`` of its gain.
    mag_reject_factor
        Gain divisor after ``mag_max_reject_s``; also how much faster the rejection time
        decays than it builds.
    mag_new_s
        A new field (consistent norm and dip) seen for this long while turning faster
        than ``mag_new_min_rate_rad_s`` becomes the reference.
    mag_new_min_rate_rad_s
        Smallest low-passed angular rate at which a new field gathers acceptance time.
    mag_rate_ref_rad_s
        Angular rate above which the heading gain falls as ``(ref/|ω − b|)²`` (a
        magnetometer that lags the gyro errs in proportion to the rate); None: off.
    bias_tau_s
        Motion bias estimation (9D): VQF's ``biasForgettingTime``, the time constant with
        which the bias follows the inclination correction rate in long motion (lower
        right after a rest). None or ``inf``: off, the default (chosen by leave-one-out
        on BROAD's total error, whose bias is learnt at rest; for streams without rest
        phases try 100–300 s). Keep it well above ``tau_acc_s``.
    bias_tau_6d_s
        ``bias_tau_s`` for 6D (``use_mag=False`` or no magnetometer), where the inclination
        is all there is to correct; default VQF's 100 s (``biasForgettingTime``), chosen by
        leave-one-out on BROAD's 6D inclination (docs/accuracy.md). None: off.
    bias_clip_rad_s
        Largest bias (per axis) that is estimated, largest correction rate fed to the
        bias, and largest low-passed rate that still counts as rest.
    rest_gyro_rad_s
        Rest: largest ``|ω − ω̄|`` (deviation from the low-passed gyro).
    rest_acc
        Rest: largest ``|a − ā|/g`` (deviation from the low-passed accel, relative to g).
    rest_min_s
        Rest is declared after the rest conditions held this long.
    rest_lp_tau_s
        Low-pass time constant of ``ω̄`` and ``ā`` for the rest detection.
    rest_bias_tau_s
        At rest, the learnt gravity follows ``|a|`` with this time constant (the bias
        follows the gyro with VQF's Kalman gain, ``_BIAS_SIGMA_REST``).
    init_samples
        DCM init window (thesis ``dcm_init``): DCM0 from the summed accel and mag of the
        first samples (:func:`~.dcm.initial_dcm`), emitted on the last of them.
    max_gap_s
        ``dt`` above this skips the gyro step and restarts the start-up convergence
        (None: no limit).
    """

    tau_acc_s: float = 3.0
    tau_mag_s: float = 45.0
    use_mag: bool = True
    gravity: float | None = None
    acc_accept: float | None = None
    acc_reject: float = 0.2
    acc_max_reject_s: float = 10.0
    acc_gate_tau_s: float = 1.0
    mag_norm_th: float = 0.1
    mag_dip_th_deg: float = 10.0
    mag_lp_tau_s: float = 0.05
    mag_ref_tau_s: float = 20.0
    mag_min_undisturbed_s: float = 0.5
    mag_max_reject_s: float = 60.0
    mag_reject_factor: float = 2.0
    mag_new_s: float = 20.0
    mag_new_min_rate_rad_s: float = math.radians(20.0)
    mag_rate_ref_rad_s: float | None = None
    bias_tau_s: float | None = 300.0
    bias_tau_6d_s: float | None = 100.0
    bias_clip_rad_s: float = math.radians(2.0)
    rest_gyro_rad_s: float = math.radians(2.0)
    rest_acc: float = 0.05
    rest_min_s: float = 1.5
    rest_lp_tau_s: float = 0.5
    rest_bias_tau_s: float = 2.0
    init_samples: int = 20
    max_gap_s: float | None = 1.0

    def __post_init__(self) -> None:
        def pos(name, allow_none=False, allow_inf=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
            ok = ok and (math.isfinite(v) or (allow_inf and v == math.inf))
            if not ok:
                raise ValueError(f"RobustParams.{name} must be > 0, got {v!r}")

        for name in ("tau_acc_s", "tau_mag_s", "acc_max_reject_s", "acc_gate_tau_s", "mag_norm_th",
                     "mag_dip_th_deg", "mag_lp_tau_s", "mag_ref_tau_s",
                     "mag_min_undisturbed_s", "mag_max_reject_s", "mag_new_s",
                     "mag_new_min_rate_rad_s", "bias_clip_rad_s", "rest_gyro_rad_s",
                     "rest_acc", "rest_min_s", "rest_lp_tau_s", "rest_bias_tau_s"):  # fmt: skip
            pos(name)
        pos("gravity", allow_none=True)
        pos("bias_tau_s", allow_none=True, allow_inf=True)
        pos("bias_tau_6d_s", allow_none=True, allow_inf=True)
        pos("max_gap_s", allow_none=True)
        pos("mag_rate_ref_rad_s", allow_none=True, allow_inf=True)
        if not (isinstance(self.mag_reject_factor, (int, float)) and self.mag_reject_factor >= 1
                and math.isfinite(self.mag_reject_factor)):  # fmt: skip
            raise ValueError(
                f"RobustParams.mag_reject_factor must be >= 1, got {self.mag_reject_factor!r}"
            )
        if not isinstance(self.use_mag, bool):
            raise ValueError(f"RobustParams.use_mag must be a bool, got {self.use_mag!r}")
        a, b = self.acc_accept, self.acc_reject
        if a is not None and not (0 <= a < b and math.isfinite(b)):
            raise ValueError(
                f"RobustParams: need 0 <= acc_accept < acc_reject, got {a!r}, {b!r}"
            )
        if int(self.init_samples) != self.init_samples or self.init_samples < 1:
            raise ValueError(f"RobustParams.init_samples must be >= 1, got {self.init_samples!r}")

    def replace(self, **changes) -> RobustParams:
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- state layout

# float state vector
_I = 0  # I (3)
_K = 3  # K (3)
_B = 6  # gyro bias (3)
_GLP = 9  # low-passed gyro for rest detection (3)
_ALP = 12  # low-passed accel for rest detection (3)
_LPOK = 15  # 1 once the rest low-passes are seeded
_REST_T = 16  # time the rest conditions have held
_T_SINCE = 17  # time since the start of (re)initialisation, for the start-up gains
_G_REF = 18  # gravity reference |a|
_MN_REF = 19  # mag norm reference
_MD_REF = 20  # mag dip reference (rad)
_MN_LP = 21  # low-passed mag norm
_MD_LP = 22  # low-passed mag dip
_MLPOK = 23  # 1 once the mag low-passes are seeded
_M_REJ_T = 24  # rejection time of the heading correction
_BOK = 25  # 1 once the bias has been seeded at a first rest
_S0 = 26  # accel low-pass state 1 (3), strapdown frame in body axes (running mean at start)
_S1 = 29  # accel low-pass state 2 (3)
_M_UND_T = 32  # time the field has been within the bounds
_M_DIST = 33  # 1 while the field counts as disturbed
_MC_N = 34  # candidate (new field) norm
_MC_D = 35  # candidate dip
_MC_T = 36  # candidate acceptance time
_A_REJ_T = 37  # accelerometer rejection time
_LP_ON = 38  # 1 once the accel low-pass left its running-mean start-up
_S2 = 39  # short accel low-pass for the gating (3), strapdown frame in body axes
_DTC = 42  # the time step the current gains are computed for
_BP = 43  # covariance P of the bias estimate (3 x 3 row-major), (rad/s)²
_RL0 = 52  # low-pass of R (rows I, J, K: 9) and of (R·b) x, y (2): state 1 (11)
_RL1 = 63  # … state 2 (11)
_RLY = 74  # … their outputs, LP(R) and LP(R·b) (11)
_NSTATE = 85

#: VQF's bias standard deviations (``biasSigmaInit``, ``biasSigmaMotion``,
#: ``biasSigmaRest``), rad/s: the bias before the first rest, the error of one motion
#: measurement, and the bias as known at rest. They schedule the motion bias gain.
_BIAS_SIGMA_INIT = math.radians(0.5)
_BIAS_SIGMA_MOTION = math.radians(0.1)
_BIAS_SIGMA_REST = math.radians(0.03)
#: VQF's ``biasForgettingTime`` (s): the bias variance grows from 0 to σ_motion² in this
#: time when ``bias_tau_s`` is None (motion bias estimate off).
_BIAS_FORGET_S = 100.0
#: VQF's ``biasVerticalForgettingFactor``: the vertical part of the motion measurement
#: (which the accelerometer cannot see) weighs this much of the horizontal part.
_BIAS_VERTICAL_FACTOR = 1e-4

#: The kernel's gains are quadratics in the time step, fitted through the exact gains at
#: ``dtc`` and ``dtc·(1 ± _DT_TOL)`` (:func:`_gain_poly`), refitted when a step leaves that
#: range: a jittery clock costs no libm calls per sample, and the gains stay within 3e-4
#: of exact (a constant step gets them exactly).
_DT_TOL = 0.25

# parameter vector
(_P_TA, _P_TM, _P_MAG, _P_GFIX, _P_AACC, _P_AREJ, _P_AMAX, _P_ASUS, _P_MNTH, _P_MDTH, _P_MLPT,
 _P_MREFT, _P_MUND, _P_MMAX, _P_MFAC, _P_MNEW, _P_MNEWR, _P_WRM, _P_KI, _P_BCLIP, _P_RG,
 _P_RA, _P_RMIN, _P_RLPT, _P_RBT, _NPARAM) = range(26)  # fmt: skip


def _param_vector(p: RobustParams) -> list[float]:
    v = [0.0] * _NPARAM
    v[_P_TA] = float(p.tau_acc_s)
    v[_P_TM] = float(p.tau_mag_s)
    v[_P_MAG] = 1.0 if p.use_mag else 0.0
    v[_P_GFIX] = 1.0 if p.gravity is not None else 0.0
    v[_P_AACC] = -1.0 if p.acc_accept is None else float(p.acc_accept)
    v[_P_AREJ] = float(p.acc_reject)
    v[_P_AMAX] = float(p.acc_max_reject_s)
    v[_P_ASUS] = float(p.acc_gate_tau_s)
    v[_P_MNTH] = float(p.mag_norm_th)
    v[_P_MDTH] = math.radians(p.mag_dip_th_deg)
    v[_P_MLPT] = float(p.mag_lp_tau_s)
    v[_P_MREFT] = float(p.mag_ref_tau_s)
    v[_P_MUND] = float(p.mag_min_undisturbed_s)
    v[_P_MMAX] = float(p.mag_max_reject_s)
    v[_P_MFAC] = float(p.mag_reject_factor)
    v[_P_MNEW] = float(p.mag_new_s)
    v[_P_MNEWR] = float(p.mag_new_min_rate_rad_s)
    v[_P_WRM] = math.inf if p.mag_rate_ref_rad_s is None else float(p.mag_rate_ref_rad_s)
    bt = p.bias_tau_s if p.use_mag else p.bias_tau_6d_s
    v[_P_KI] = 0.0 if bt is None or bt == math.inf else 1.0 / float(bt)
    v[_P_BCLIP] = float(p.bias_clip_rad_s)
    v[_P_RG] = float(p.rest_gyro_rad_s)
    v[_P_RA] = float(p.rest_acc)
    v[_P_RMIN] = float(p.rest_min_s)
    v[_P_RLPT] = float(p.rest_lp_tau_s)
    v[_P_RBT] = float(p.rest_bias_tau_s)
    return v


def _zero_counters() -> dict[str, int]:
    return dict.fromkeys(COUNTER_NAMES, 0)


@dataclass
class RobustState:
    """State of the robust propagation between batches.

    ``vector``: the kernel's float state (I, K, bias, filters, references; see the
    ``_I``… constants), None until DCM0. ``prev_t_ns``: time of the last row.
    ``init``: the DCM init window (:class:`~.dcm.InitAccumulator`) while it is filling,
    with the sums of ``|accel|`` / ``|mag|`` that seed the references.
    """

    vector: np.ndarray | None = None
    prev_t_ns: int | None = None
    counters: dict[str, int] = field(default_factory=_zero_counters)
    init: InitAccumulator | None = None
    norm_sums: list[float] = field(default_factory=lambda: [0.0, 0.0])  # Σ|a|, Σ|m|
    norm_counts: list[int] = field(default_factory=lambda: [0, 0])
    first_t_ns: int | None = None
    accel_only: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # 6D init

    @property
    def initialised(self) -> bool:
        return self.vector is not None

    @property
    def dcm(self) -> np.ndarray | None:
        """The last DCM (3, 3), or None."""
        if self.vector is None:
            return None
        i = self.vector[_I : _I + 3]
        k = self.vector[_K : _K + 3]
        j = np.cross(k, i)
        return np.stack([i, j, k], axis=1)

    @property
    def bias(self) -> np.ndarray | None:
        """Current gyro bias estimate (rad/s, body axes), or None."""
        return None if self.vector is None else self.vector[_B : _B + 3].copy()

    @property
    def gravity(self) -> float | None:
        """Current gravity reference (accel units), or None."""
        return None if self.vector is None else float(self.vector[_G_REF])

    @property
    def mag_reference(self) -> tuple[float, float] | None:
        """Current magnetometer reference ``(norm, dip_deg)``, or None."""
        if self.vector is None:
            return None
        return float(self.vector[_MN_REF]), math.degrees(float(self.vector[_MD_REF]))

    def copy(self) -> RobustState:
        init = None
        if self.init is not None:
            init = InitAccumulator(self.init.samples)
            init.__dict__.update(
                {k: (list(v) if isinstance(v, list) else v) for k, v in self.init.__dict__.items()}
            )
            if self.init.dcm0 is not None:
                init.dcm0 = self.init.dcm0.copy()
        return RobustState(
            None if self.vector is None else self.vector.copy(),
            self.prev_t_ns,
            dict(self.counters),
            init,
            list(self.norm_sums),
            list(self.norm_counts),
            self.first_t_ns,
            list(self.accel_only),
        )




# --------------------------------------------------------------------------- kernel steps
# Each step is a plain function on scalars and the flat state ``st`` (a list on the
# Python backend, an array under numba; :func:`~.kernel_steps.jitable` lets the compiled
# loop call them). ``cnt`` indices follow COUNTER_NAMES.


@jitable
def _ramp(d, lo, hi):
    """1 for ``d ≤ lo``, 0 for ``d ≥ hi``, linear between."""
    if d <= lo:
        return 1.0
    if d >= hi:
        return 0.0
    return (hi - d) / (hi - lo)


@jitable
def _gains(p, dt):
    """The per-step constants for a time step ``dt``: the Butterworth coefficients
    ``b0, a1, a2`` of the accelerometer low-pass (VQF's ``filterCoeffs``; ``b1 = 2·b0``,
    ``b2 = b0``) and the first-order fractions ``1 − exp(−dt/τ)`` of the heading
    correction, the rest low-passes, the rest bias, the mag low-pass and the mag
    references."""
    fc = math.sqrt(2.0) / (2.0 * math.pi) / p[_P_TA]
    c = math.tan(math.pi * fc * dt)
    d = c * c + math.sqrt(2.0) * c + 1.0
    b0 = c * c / d
    a1 = 2.0 * (c * c - 1.0) / d
    a2 = (1.0 - math.sqrt(2.0) * c + c * c) / d
    fm = 1.0 - math.exp(-dt / p[_P_TM])
    f_rest = 1.0 - math.exp(-dt / p[_P_RLPT])
    f_rb = 1.0 - math.exp(-dt / p[_P_RBT])
    f_mlp = 1.0 - math.exp(-dt / p[_P_MLPT])
    f_mref = 1.0 - math.exp(-dt / p[_P_MREFT])
    f_gate = 1.0 - math.exp(-dt / p[_P_ASUS])
    return b0, a1, a2, fm, f_rest, f_rb, f_mlp, f_mref, f_gate


@jitable
def _gain_poly(p, x, gw):
    """Fill ``gw`` (27) with the quadratic ``g0 + d·(g1 + d·g2)`` (``d = dt − x``) of each of
    :func:`_gains`'s nine values, through their exact values at ``x`` and ``x·(1 ± h)``."""
    h = _DT_TOL * x
    lo = _gains(p, x - h)
    mid = _gains(p, x)
    hi = _gains(p, x + h)
    for j in range(9):
        gw[3 * j] = mid[j]
        gw[3 * j + 1] = (hi[j] - lo[j]) / (2.0 * h)
        gw[3 * j + 2] = (hi[j] - 2.0 * mid[j] + lo[j]) / (2.0 * h * h)


@jitable
def _gain(gw, j, d):
    return gw[3 * j] + d * (gw[3 * j + 1] + d * gw[3 * j + 2])


@jitable
def _finite3(x, y, z):
    return math.isfinite(x) and math.isfinite(y) and math.isfinite(z)


@jitable
def _time_step(dns, gap_ns, st, cnt):
    """``(dt, gyro_step)`` of a sample: ``dt ≤ 0`` holds the state. A gap holds it too
    (no gyro step, and a time step that long means nothing to the filters) and restarts
    the start-up convergence and the rest timer: the next sample starts afresh."""
    if dns <= 0:
        cnt[4] += 1
        return 0.0, False
    if dns > gap_ns:
        cnt[5] += 1
        st[_T_SINCE] = 0.0
        st[_LP_ON] = 0.0
        st[_REST_T] = 0.0
        return 0.0, False
    return dns / 1e9, True


@jitable
def _rest_step(st, cnt, p, dt, f_rest, f_rb, gx, gy, gz, ax, ay, az, an2, bx, by, bz):
    """Rest detection (gyro and accel close to their low-passes for ``rest_min_s``) and
    the bias at rest. Returns ``(at_rest, bias)``."""
    if st[_LPOK] == 0.0:
        st[_GLP] = gx
        st[_GLP + 1] = gy
        st[_GLP + 2] = gz
        st[_ALP] = ax
        st[_ALP + 1] = ay
        st[_ALP + 2] = az
        st[_LPOK] = 1.0
    else:
        st[_GLP] = st[_GLP] + f_rest * (gx - st[_GLP])
        st[_GLP + 1] = st[_GLP + 1] + f_rest * (gy - st[_GLP + 1])
        st[_GLP + 2] = st[_GLP + 2] + f_rest * (gz - st[_GLP + 2])
        st[_ALP] = st[_ALP] + f_rest * (ax - st[_ALP])
        st[_ALP + 1] = st[_ALP + 1] + f_rest * (ay - st[_ALP + 1])
        st[_ALP + 2] = st[_ALP + 2] + f_rest * (az - st[_ALP + 2])
    dgx = gx - st[_GLP]
    dgy = gy - st[_GLP + 1]
    dgz = gz - st[_GLP + 2]
    dax = ax - st[_ALP]
    day = ay - st[_ALP + 1]
    daz = az - st[_ALP + 2]
    gref = st[_G_REF]
    r_g = p[_P_RG]
    r_a = p[_P_RA] * gref
    b_clip = p[_P_BCLIP]
    still = (
        dgx * dgx + dgy * dgy + dgz * dgz < r_g * r_g
        and dax * dax + day * day + daz * daz < r_a * r_a
        and abs(st[_GLP]) < b_clip
        and abs(st[_GLP + 1]) < b_clip
        and abs(st[_GLP + 2]) < b_clip
    )
    st[_REST_T] = st[_REST_T] + dt if still else 0.0
    v = _bias_variance_step(st, p, dt)
    if st[_REST_T] < p[_P_RMIN]:
        return False, bx, by, bz
    cnt[10] += 1
    if st[_BOK] == 0.0:  # first rest: start from the low-passed gyro
        bx = st[_GLP]
        by = st[_GLP + 1]
        bz = st[_GLP + 2]
        st[_BOK] = 1.0
    # VQF's rest update: the low-passed gyro measures the bias (variance σ_rest²), with
    # the Kalman gain of the bias covariance, which falls as the rest goes on: the bias
    # averages the whole rest, and the onset of motion at its end moves it little
    s2 = _BIAS_SIGMA_REST * _BIAS_SIGMA_REST
    w = s2 * s2 / v + s2
    bx, by, bz = _bias_kalman(st, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, w, w, w,
                              st[_GLP] - bx, st[_GLP + 1] - by, st[_GLP + 2] - bz, b_clip,
                              bx, by, bz)  # fmt: skip
    if p[_P_GFIX] == 0.0:  # refine gravity, within the accepted band only
        an = math.sqrt(an2)
        if abs(an / gref - 1.0) <= p[_P_RA]:
            st[_G_REF] = gref + f_rb * (an - gref)
    return True, bx, by, bz


@jitable
def _gyro_step(st, cnt, dt, wx, wy, wz, ix, iy, iz, kx, ky, kz, gated):
    """Predict: the world vectors I, K and the accelerometer filter's state (all in body
    axes) turn by ``−ω·dt`` (exact rotation). Returns the new I, K (unchanged, counted
    as ``rejected``, if the step is not finite)."""
    ux, uy, uz, c, s, omc = rotation_axis(-wx * dt, -wy * dt, -wz * dt)
    nix, niy, niz = rodrigues(ux, uy, uz, c, s, omc, ix, iy, iz)
    nkx, nky, nkz = rodrigues(ux, uy, uz, c, s, omc, kx, ky, kz)
    if not (_finite3(nix, niy, niz) and _finite3(nkx, nky, nkz)):
        cnt[6] += 1
        return ix, iy, iz, kx, ky, kz
    for o in (_S0, _S1, _S2):
        if o != _S2 or gated:
            vx, vy, vz = rodrigues(ux, uy, uz, c, s, omc, st[o], st[o + 1], st[o + 2])
            st[o] = vx
            st[o + 1] = vy
            st[o + 2] = vz
    return nix, niy, niz, nkx, nky, nkz


@jitable
def _accel_weight(st, cnt, p, dt, f_gate, ax, ay, az, kx, ky, kz):
    """Gating weight of the accelerometer from the sustained non-gravitational
    acceleration (short strapdown-frame low-pass minus ``g·K``, relative to g), with the
    recovery rule (rejection time over ``acc_max_reject_s`` ends the gating)."""
    st[_S2] = st[_S2] + f_gate * (ax - st[_S2])
    st[_S2 + 1] = st[_S2 + 1] + f_gate * (ay - st[_S2 + 1])
    st[_S2 + 2] = st[_S2 + 2] + f_gate * (az - st[_S2 + 2])
    gref = st[_G_REF]
    dx = st[_S2] - gref * kx
    dy = st[_S2 + 1] - gref * ky
    dz = st[_S2 + 2] - gref * kz
    w = _ramp(math.sqrt(dx * dx + dy * dy + dz * dz) / gref, p[_P_AACC], p[_P_AREJ])
    if w < 1.0:
        st[_A_REJ_T] = st[_A_REJ_T] + (1.0 - w) * dt
        if st[_A_REJ_T] > p[_P_AMAX]:
            w = 1.0
    elif st[_A_REJ_T] > 0.0:
        st[_A_REJ_T] = max(st[_A_REJ_T] - dt, 0.0)
    if w == 0.0:
        cnt[7] += 1
    return w


@jitable
def _hold_lowpass(st, w, b0, a2, px, py, pz):
    """Gating: pull the low-pass state towards the steady state of the predicted gravity
    ``p`` by ``1 − w``, so that a rejected stretch leaves no momentum in the filter (at
    ``w = 0`` its output is ``p``: the inclination is the gyro's)."""
    q = 1.0 - w
    s0 = 1.0 - b0
    s1 = b0 - a2
    st[_S0] = st[_S0] + q * (s0 * px - st[_S0])
    st[_S0 + 1] = st[_S0 + 1] + q * (s0 * py - st[_S0 + 1])
    st[_S0 + 2] = st[_S0 + 2] + q * (s0 * pz - st[_S0 + 2])
    st[_S1] = st[_S1] + q * (s1 * px - st[_S1])
    st[_S1 + 1] = st[_S1 + 1] + q * (s1 * py - st[_S1 + 1])
    st[_S1 + 2] = st[_S1 + 2] + q * (s1 * pz - st[_S1 + 2])


@jitable
def _accel_lowpass(st, p, dt, b0, a1, a2, xx, xy, xz):
    """One step of the strapdown-frame accelerometer low-pass; returns its output.
    Running mean until ``tau_acc_s`` has passed since the (re)start, then the
    second-order Butterworth started in the steady state of that mean (VQF's
    ``filterVec``)."""
    if st[_LP_ON] == 0.0:
        f = dt / st[_T_SINCE] if st[_T_SINCE] > dt else 1.0
        yx = st[_S0] + f * (xx - st[_S0])
        yy = st[_S0 + 1] + f * (xy - st[_S0 + 1])
        yz = st[_S0 + 2] + f * (xz - st[_S0 + 2])
        if st[_T_SINCE] >= p[_P_TA]:
            st[_LP_ON] = 1.0
            s0 = 1.0 - b0
            s1 = b0 - a2
            st[_S0] = s0 * yx
            st[_S0 + 1] = s0 * yy
            st[_S0 + 2] = s0 * yz
            st[_S1] = s1 * yx
            st[_S1 + 1] = s1 * yy
            st[_S1 + 2] = s1 * yz
        else:
            st[_S0] = yx
            st[_S0 + 1] = yy
            st[_S0 + 2] = yz
        return yx, yy, yz
    b1 = 2.0 * b0
    yx = b0 * xx + st[_S0]
    yy = b0 * xy + st[_S0 + 1]
    yz = b0 * xz + st[_S0 + 2]
    st[_S0] = b1 * xx - a1 * yx + st[_S1]
    st[_S0 + 1] = b1 * xy - a1 * yy + st[_S1 + 1]
    st[_S0 + 2] = b1 * xz - a1 * yz + st[_S1 + 2]
    st[_S1] = b0 * xx - a2 * yx
    st[_S1 + 1] = b0 * xy - a2 * yy
    st[_S1 + 2] = b0 * xz - a2 * yz
    return yx, yy, yz


@jitable
def _tilt_correction(ix, iy, iz, kx, ky, kz, yx, yy, yz, want_angle):
    """Turn the frame so that K lies along ``y`` (about ``K × y``, by the exact angle).
    Returns the rotation vector (body axes; zero unless ``want_angle``) and the new I,
    K."""
    n2 = yx * yx + yy * yy + yz * yz
    if not (n2 > 0.0 and math.isfinite(n2)):
        return 0.0, 0.0, 0.0, ix, iy, iz, kx, ky, kz
    s = 1.0 / math.sqrt(n2)
    k1x = s * yx
    k1y = s * yy
    k1z = s * yz
    cx = ky * k1z - kz * k1y
    cy = kz * k1x - kx * k1z
    cz = kx * k1y - ky * k1x
    sn = math.sqrt(cx * cx + cy * cy + cz * cz)
    if not sn > 0.0:
        return 0.0, 0.0, 0.0, ix, iy, iz, kx, ky, kz
    # cos and sin of the angle are K·y and |K × y|: no trigonometry for the step
    c = kx * k1x + ky * k1y + kz * k1z
    q = 1.0 / sn
    nix, niy, niz = rodrigues(q * cx, q * cy, q * cz, c, sn, 1.0 - c, ix, iy, iz)
    if want_angle:
        q = atan2_small(sn, c) / sn
        return q * cx, q * cy, q * cz, nix, niy, niz, k1x, k1y, k1z
    return 0.0, 0.0, 0.0, nix, niy, niz, k1x, k1y, k1z


@jitable
def _inclination_step(st, cnt, p, dt, b0, a1, a2, f_gate, ax, ay, az, ix, iy, iz, kx, ky,
                      kz):  # fmt: skip
    """The accelerometer's part: the (gated) specific force into the strapdown-frame
    low-pass, then K onto its output. Returns ``(weight, rotation vector, I, K)``."""
    wa = 1.0
    if p[_P_AACC] >= 0.0:
        wa = _accel_weight(st, cnt, p, dt, f_gate, ax, ay, az, kx, ky, kz)
    gref = st[_G_REF]
    xx = gref * kx + wa * (ax - gref * kx)
    xy = gref * ky + wa * (ay - gref * ky)
    xz = gref * kz + wa * (az - gref * kz)
    if wa < 1.0 and st[_LP_ON] != 0.0:
        _hold_lowpass(st, wa, b0, a2, gref * kx, gref * ky, gref * kz)
    yx, yy, yz = _accel_lowpass(st, p, dt, b0, a1, a2, xx, xy, xz)
    rx, ry, rz, ix, iy, iz, kx, ky, kz = _tilt_correction(ix, iy, iz, kx, ky, kz, yx, yy, yz,
                                                          p[_P_KI] > 0.0)  # fmt: skip
    return wa, rx, ry, rz, ix, iy, iz, kx, ky, kz


@jitable
def _mag_disturbance(st, cnt, p, dt, f_mlp, f_mref, mnorm, dip):
    """VQF's magnetic disturbance rule on the low-passed norm and dip. Returns the
    heading gain factor: 1 undisturbed, 0 while rejected, ``1/mag_reject_factor`` after
    ``mag_max_reject_s`` of rejection."""
    if st[_MLPOK] == 0.0:
        st[_MN_LP] = mnorm
        st[_MD_LP] = dip
        st[_MLPOK] = 1.0
    else:
        st[_MN_LP] = st[_MN_LP] + f_mlp * (mnorm - st[_MN_LP])
        st[_MD_LP] = st[_MD_LP] + f_mlp * (dip - st[_MD_LP])
    ln = st[_MN_LP]
    ld = st[_MD_LP]
    th_n = p[_P_MNTH]
    th_d = p[_P_MDTH]
    if abs(ln - st[_MN_REF]) < th_n * st[_MN_REF] and abs(ld - st[_MD_REF]) < th_d:
        st[_M_UND_T] = st[_M_UND_T] + dt
        if st[_M_UND_T] >= p[_P_MUND]:
            st[_M_DIST] = 0.0
            st[_MN_REF] = st[_MN_REF] + f_mref * (ln - st[_MN_REF])
            st[_MD_REF] = st[_MD_REF] + f_mref * (ld - st[_MD_REF])
    else:
        st[_M_UND_T] = 0.0
        st[_M_DIST] = 1.0
    # a new field, consistent while the sensor turns, becomes the reference
    if abs(ln - st[_MC_N]) < th_n * st[_MC_N] and abs(ld - st[_MC_D]) < th_d:
        wx = st[_GLP]
        wy = st[_GLP + 1]
        wz = st[_GLP + 2]
        if wx * wx + wy * wy + wz * wz >= p[_P_MNEWR] * p[_P_MNEWR]:
            st[_MC_T] = st[_MC_T] + dt
        st[_MC_N] = st[_MC_N] + f_mref * (ln - st[_MC_N])
        st[_MC_D] = st[_MC_D] + f_mref * (ld - st[_MC_D])
        if st[_M_DIST] != 0.0 and st[_MC_T] >= p[_P_MNEW]:
            st[_MN_REF] = st[_MC_N]
            st[_MD_REF] = st[_MC_D]
            st[_M_DIST] = 0.0
            st[_M_UND_T] = p[_P_MUND]
            cnt[9] += 1
    else:
        st[_MC_T] = 0.0
        st[_MC_N] = ln
        st[_MC_D] = ld
    fac = p[_P_MFAC]
    if st[_M_DIST] != 0.0:
        cnt[8] += 1
        if st[_M_REJ_T] <= p[_P_MMAX]:
            st[_M_REJ_T] = st[_M_REJ_T] + dt
            return 0.0
        return 1.0 / fac
    st[_M_REJ_T] = max(st[_M_REJ_T] - fac * dt, 0.0)
    return 1.0


@jitable
def _heading_error(mx, my, mz, mn2, ix, iy, iz, kx, ky, kz):
    """``(ok, |m|, dip, error)``: the field's norm, its dip below the estimated
    horizontal plane, and the angle about K from I to the field's horizontal part."""
    mnorm = math.sqrt(mn2)
    s = 1.0 / mnorm
    mnx = s * mx
    mny = s * my
    mnz = s * mz
    sk = min(1.0, max(-1.0, mnx * kx + mny * ky + mnz * kz))
    hx = mnx - sk * kx
    hy = mny - sk * ky
    hz = mnz - sk * kz
    if not hx * hx + hy * hy + hz * hz > 1e-12:
        return False, mnorm, 0.0, 0.0
    cx = iy * hz - iz * hy
    cy = iz * hx - ix * hz
    cz = ix * hy - iy * hx
    em = atan2_small(cx * kx + cy * ky + cz * kz, ix * hx + iy * hy + iz * hz)
    return True, mnorm, -math.asin(sk), em


@jitable
def _heading_step(st, cnt, p, dt, fm0, f_mlp, f_mref, mx, my, mz, mn2, rate2, ix, iy, iz, kx,
                  ky, kz):  # fmt: skip
    """Heading correction: turn I about K by a fraction of the heading error; the
    fraction is ``1 − exp(−dt/tau_mag)`` times the disturbance factor (and the rate
    weight ``(ref/|ω|)²``; ``rate2`` = ``|ω − b|²``, inf when unknown), at least the
    running-mean gain of the start-up. Returns ``(ok, weight, I)``."""
    ok, mnorm, dip, em = _heading_error(mx, my, mz, mn2, ix, iy, iz, kx, ky, kz)
    if not ok:
        return False, 0.0, ix, iy, iz
    wm = _mag_disturbance(st, cnt, p, dt, f_mlp, f_mref, mnorm, dip)
    wr_m = p[_P_WRM]
    if rate2 > wr_m * wr_m and rate2 < math.inf:
        wm = wm * (wr_m * wr_m / rate2)
    fm = wm * fm0
    su = dt / st[_T_SINCE]
    if wm > 0.0 and su > fm:  # start-up: running mean of the heading error
        fm = su
    hm = fm * em
    ux, uy, uz, c, s, omc = rotation_axis(hm * kx, hm * ky, hm * kz)
    ix, iy, iz = rodrigues(ux, uy, uz, c, s, omc, ix, iy, iz)
    return True, wm, ix, iy, iz


@jitable
def _bias_variance_step(st, p, dt):
    """VQF's bias covariance growth, once per step: each diagonal element of ``P`` grows by
    ``v = σ_m²·dt/T`` (up to ``σ_init²``; ``T`` = ``bias_tau_s``, or VQF's 100 s when the
    motion estimate is off): the bias learnt at rest ages. Returns ``v``."""
    ki = p[_P_KI]
    if not ki > 0.0:
        ki = 1.0 / _BIAS_FORGET_S
    v = _BIAS_SIGMA_MOTION * _BIAS_SIGMA_MOTION * dt * ki
    p0 = _BIAS_SIGMA_INIT * _BIAS_SIGMA_INIT
    for d in (_BP, _BP + 4, _BP + 8):
        if st[d] < p0:
            st[d] = st[d] + v
    return v


@jitable
def _bias_kalman(st, h00, h01, h02, h10, h11, h12, h20, h21, h22, w0, w1, w2, e0, e1, e2, lim,
                 bx, by, bz):  # fmt: skip
    """VQF's bias Kalman update ``K = P Hᵀ (W + H P Hᵀ)⁻¹``, ``b ← b + K e``,
    ``P ← P − K H P`` for the measurement matrix ``H`` (row-major ``h``), the measurement
    variances ``W = diag(w)`` and the error ``e`` (clipped to ``±lim`` per axis, as is the
    bias). ``P`` (symmetric) is ``st[_BP : _BP + 9]``."""
    p00 = st[_BP]
    p01 = st[_BP + 1]
    p02 = st[_BP + 2]
    p11 = st[_BP + 4]
    p12 = st[_BP + 5]
    p22 = st[_BP + 8]
    # Q = H P
    q00 = h00 * p00 + h01 * p01 + h02 * p02
    q01 = h00 * p01 + h01 * p11 + h02 * p12
    q02 = h00 * p02 + h01 * p12 + h02 * p22
    q10 = h10 * p00 + h11 * p01 + h12 * p02
    q11 = h10 * p01 + h11 * p11 + h12 * p12
    q12 = h10 * p02 + h11 * p12 + h12 * p22
    q20 = h20 * p00 + h21 * p01 + h22 * p02
    q21 = h20 * p01 + h21 * p11 + h22 * p12
    q22 = h20 * p02 + h21 * p12 + h22 * p22
    # S = Q Hᵀ + W (symmetric), and its adjugate
    s00 = q00 * h00 + q01 * h01 + q02 * h02 + w0
    s01 = q00 * h10 + q01 * h11 + q02 * h12
    s02 = q00 * h20 + q01 * h21 + q02 * h22
    s11 = q10 * h10 + q11 * h11 + q12 * h12 + w1
    s12 = q10 * h20 + q11 * h21 + q12 * h22
    s22 = q20 * h20 + q21 * h21 + q22 * h22 + w2
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    c22 = s00 * s11 - s01 * s01
    det = s00 * c00 + s01 * c01 + s02 * c02
    if not (det > 0.0 and math.isfinite(det)):
        return bx, by, bz
    z = 1.0 / det
    e0 = min(lim, max(-lim, e0))
    e1 = min(lim, max(-lim, e1))
    e2 = min(lim, max(-lim, e2))
    # b += Qᵀ S⁻¹ e
    u0 = z * (c00 * e0 + c01 * e1 + c02 * e2)
    u1 = z * (c01 * e0 + c11 * e1 + c12 * e2)
    u2 = z * (c02 * e0 + c12 * e1 + c22 * e2)
    bx = bx + q00 * u0 + q10 * u1 + q20 * u2
    by = by + q01 * u0 + q11 * u1 + q21 * u2
    bz = bz + q02 * u0 + q12 * u1 + q22 * u2
    # P -= Qᵀ S⁻¹ Q (column c of S⁻¹ Q: a)
    a00 = z * (c00 * q00 + c01 * q10 + c02 * q20)
    a10 = z * (c01 * q00 + c11 * q10 + c12 * q20)
    a20 = z * (c02 * q00 + c12 * q10 + c22 * q20)
    a01 = z * (c00 * q01 + c01 * q11 + c02 * q21)
    a11 = z * (c01 * q01 + c11 * q11 + c12 * q21)
    a21 = z * (c02 * q01 + c12 * q11 + c22 * q21)
    a02 = z * (c00 * q02 + c01 * q12 + c02 * q22)
    a12 = z * (c01 * q02 + c11 * q12 + c12 * q22)
    a22 = z * (c02 * q02 + c12 * q12 + c22 * q22)
    p00 = p00 - (q00 * a00 + q10 * a10 + q20 * a20)
    p01 = p01 - (q00 * a01 + q10 * a11 + q20 * a21)
    p02 = p02 - (q00 * a02 + q10 * a12 + q20 * a22)
    p11 = p11 - (q01 * a01 + q11 * a11 + q21 * a21)
    p12 = p12 - (q01 * a02 + q11 * a12 + q21 * a22)
    p22 = p22 - (q02 * a02 + q12 * a12 + q22 * a22)
    st[_BP] = p00
    st[_BP + 1] = p01
    st[_BP + 2] = p02
    st[_BP + 3] = p01
    st[_BP + 4] = p11
    st[_BP + 5] = p12
    st[_BP + 6] = p02
    st[_BP + 7] = p12
    st[_BP + 8] = p22
    return min(lim, max(-lim, bx)), min(lim, max(-lim, by)), min(lim, max(-lim, bz))


@jitable
def _lp1(st, i0, i1, x, b0, a1, a2, mode, f):
    """One element of a strapdown-frame low-pass with :func:`_accel_lowpass`'s start-up
    (``mode`` 0: running mean with fraction ``f``; 1: its last step, then the
    Butterworth's steady state; 2: the Butterworth). Returns the output."""
    if mode == 2:
        y = b0 * x + st[i0]
        st[i0] = 2.0 * b0 * x - a1 * y + st[i1]
        st[i1] = b0 * x - a2 * y
        return y
    y = st[i0] + f * (x - st[i0])
    if mode == 1:
        st[i0] = (1.0 - b0) * y
        st[i1] = (b0 - a2) * y
    else:
        st[i0] = y
    return y


@jitable
def _lp_mode(st, p, dt):
    """``(mode, f)`` of :func:`_lp1` for this step, as :func:`_accel_lowpass` will run."""
    if st[_LP_ON] != 0.0:
        return 2, 0.0
    f = dt / st[_T_SINCE] if st[_T_SINCE] > dt else 1.0
    return (1 if st[_T_SINCE] >= p[_P_TA] else 0), f


@jitable
def _rotation_lowpass(st, b0, a1, a2, mode, f, ix, iy, iz, jx, jy, jz, kx, ky, kz, bx, by,
                      bz):  # fmt: skip
    """VQF's low-passes of the rotation ``R`` (body to world: rows I, J, K) and of the
    horizontal part of ``R·b``, with the accelerometer's filter: the motion measurement
    sees the bias through them (:func:`_motion_bias`)."""
    y = _RLY
    st[y] = _lp1(st, _RL0, _RL1, ix, b0, a1, a2, mode, f)
    st[y + 1] = _lp1(st, _RL0 + 1, _RL1 + 1, iy, b0, a1, a2, mode, f)
    st[y + 2] = _lp1(st, _RL0 + 2, _RL1 + 2, iz, b0, a1, a2, mode, f)
    st[y + 3] = _lp1(st, _RL0 + 3, _RL1 + 3, jx, b0, a1, a2, mode, f)
    st[y + 4] = _lp1(st, _RL0 + 4, _RL1 + 4, jy, b0, a1, a2, mode, f)
    st[y + 5] = _lp1(st, _RL0 + 5, _RL1 + 5, jz, b0, a1, a2, mode, f)
    st[y + 6] = _lp1(st, _RL0 + 6, _RL1 + 6, kx, b0, a1, a2, mode, f)
    st[y + 7] = _lp1(st, _RL0 + 7, _RL1 + 7, ky, b0, a1, a2, mode, f)
    st[y + 8] = _lp1(st, _RL0 + 8, _RL1 + 8, kz, b0, a1, a2, mode, f)
    st[y + 9] = _lp1(st, _RL0 + 9, _RL1 + 9, ix * bx + iy * by + iz * bz, b0, a1, a2, mode, f)
    st[y + 10] = _lp1(st, _RL0 + 10, _RL1 + 10, jx * bx + jy * by + jz * bz, b0, a1, a2, mode,
                      f)  # fmt: skip


@jitable
def _motion_bias(st, p, dt, bx, by, bz, rx, ry, rz, ix, iy, iz, jx, jy, jz):
    """Bias in motion, VQF's way: an excess bias ``β − b`` turns the estimate by
    ``−(β − b)·dt``, so the correction rate ``r/dt`` that undoes it measures it, but as
    the accelerometer low-pass saw it: in world axes, ``R·r/dt + LP(R·b) ≈ LP(R)·β``
    (the vertical part, which the accelerometer cannot see, weighs
    ``_BIAS_VERTICAL_FACTOR``). A Kalman update with ``H = LP(R)`` follows it: where the
    body turns within the filter's time constant, ``LP(R)`` shrinks and the bias is not
    pulled by a direction the filter did not see. The gain is ``dt/bias_tau_s`` in long
    motion, about ten times lower after a rest, growing as the bias learnt at rest ages
    (:func:`_bias_variance_step`). Rate and bias clipped per axis."""
    s2 = _BIAS_SIGMA_MOTION * _BIAS_SIGMA_MOTION
    v = s2 * dt * p[_P_KI]
    w = s2 * s2 / v + s2
    y = _RLY
    q = 1.0 / dt
    e0 = q * (ix * rx + iy * ry + iz * rz) + st[y + 9] - (st[y] * bx + st[y + 1] * by
                                                          + st[y + 2] * bz)  # fmt: skip
    e1 = q * (jx * rx + jy * ry + jz * rz) + st[y + 10] - (st[y + 3] * bx + st[y + 4] * by
                                                           + st[y + 5] * bz)  # fmt: skip
    e2 = -(st[y + 6] * bx + st[y + 7] * by + st[y + 8] * bz)
    return _bias_kalman(st, st[y], st[y + 1], st[y + 2], st[y + 3], st[y + 4], st[y + 5],
                        st[y + 6], st[y + 7], st[y + 8], w, w, w / _BIAS_VERTICAL_FACTOR,
                        e0, e1, e2, p[_P_BCLIP], bx, by, bz)  # fmt: skip


# --------------------------------------------------------------------------- kernel


def _robust_loop(t, g, gscale, a, m, start, n, st, pt, cnt, p, gw, gap_ns, out, bias_out,
                 wa_out, wm_out, rest_out):  # fmt: skip
    """The robust recursion, one sample at a time: rest and bias at rest, gyro
    prediction, accelerometer low-pass and inclination correction, magnetometer
    disturbance test and heading correction, bias in motion, re-orthonormalisation,
    write-out.

    Plain Python on flat sequences (``g[3*i + c]``, ``out[9*i + 3*r + c]``): run as is on
    lists (``python`` backend) or compiled by numba on arrays (``numba``); both perform
    the same IEEE operations in the same order. ``st`` (float state), ``pt``
    ([prev_t_ns]) and ``cnt`` (counters) are updated in place.
    """
    use_mag = p[_P_MAG] != 0.0
    diag = len(wa_out) > 0  # the diagnostics are written only when asked for
    gated = p[_P_AACC] >= 0.0
    ki = p[_P_KI]
    ix = st[0]
    iy = st[1]
    iz = st[2]
    kx = st[3]
    ky = st[4]
    kz = st[5]
    bx = st[6]
    by = st[7]
    bz = st[8]
    tp = pt[0]
    _gain_poly(p, st[_DTC], gw)
    for i in range(start, n):
        b3 = 3 * i
        ti = t[i]
        dns = ti - tp
        tp = ti
        dt, gyro_step = _time_step(dns, gap_ns, st, cnt)
        gx = g[b3] * gscale
        gy = g[b3 + 1] * gscale
        gz = g[b3 + 2] * gscale
        gyro_ok = _finite3(gx, gy, gz)
        if not gyro_ok:
            cnt[3] += 1
        ax = a[b3]
        ay = a[b3 + 1]
        az = a[b3 + 2]
        an2 = ax * ax + ay * ay + az * az
        acc_ok = an2 > 0.0 and math.isfinite(an2)
        if not acc_ok:
            cnt[1] += 1
        mx = 0.0
        my = 0.0
        mz = 0.0
        mn2 = 0.0
        if use_mag:
            mx = m[b3]
            my = m[b3 + 1]
            mz = m[b3 + 2]
            mn2 = mx * mx + my * my + mz * mz
        mag_ok = use_mag and mn2 > 0.0 and math.isfinite(mn2)
        wa = 0.0
        wm = 0.0
        at_rest = False
        if dt > 0.0:
            # the gains for this dt (their fit's centre is state: split-proof; the
            # bilinear transform holds for dt well below 2·tau_acc)
            x = min(dt, p[_P_TA])
            dtc = st[_DTC]
            if abs(x - dtc) > _DT_TOL * dtc:
                dtc = x
                st[_DTC] = x
                _gain_poly(p, x, gw)
            d = x - dtc
            b0 = _gain(gw, 0, d)
            a1 = _gain(gw, 1, d)
            a2 = _gain(gw, 2, d)
            fm0 = _gain(gw, 3, d)
            f_rest = _gain(gw, 4, d)
            f_rb = _gain(gw, 5, d)
            f_mlp = _gain(gw, 6, d)
            f_mref = _gain(gw, 7, d)
            f_gate = _gain(gw, 8, d)
            st[_T_SINCE] = st[_T_SINCE] + dt
            if gyro_ok and acc_ok:
                at_rest, bx, by, bz = _rest_step(st, cnt, p, dt, f_rest, f_rb, gx, gy, gz,
                                                 ax, ay, az, an2, bx, by, bz)  # fmt: skip
            else:
                st[_REST_T] = 0.0
            if gyro_step and gyro_ok:
                ix, iy, iz, kx, ky, kz = _gyro_step(st, cnt, dt, gx - bx, gy - by, gz - bz,
                                                    ix, iy, iz, kx, ky, kz, gated)  # fmt: skip
            # inclination: low-pass of the (gated) accel in the strapdown frame
            rx = 0.0
            ry = 0.0
            rz = 0.0
            # (the frame after it, rows I and J of R, for the motion bias estimate)
            jx = 0.0
            jy = 0.0
            jz = 0.0
            cix = ix
            ciy = iy
            ciz = iz
            if acc_ok:
                mode, f_lp = _lp_mode(st, p, dt)
                wa, rx, ry, rz, ix, iy, iz, kx, ky, kz = _inclination_step(
                    st, cnt, p, dt, b0, a1, a2, f_gate, ax, ay, az, ix, iy, iz, kx, ky, kz
                )
                if ki > 0.0:
                    cix = ix
                    ciy = iy
                    ciz = iz
                    jx = ky * iz - kz * iy
                    jy = kz * ix - kx * iz
                    jz = kx * iy - ky * ix
                    _rotation_lowpass(st, b0, a1, a2, mode, f_lp, ix, iy, iz, jx, jy, jz, kx,
                                      ky, kz, bx, by, bz)  # fmt: skip
            # heading: magnetometer, disturbance rejected
            if mag_ok:
                rate2 = math.inf
                if gyro_ok:
                    rate2 = (gx - bx) * (gx - bx) + (gy - by) * (gy - by) + (gz - bz) * (gz - bz)
                mag_ok, wm, ix, iy, iz = _heading_step(st, cnt, p, dt, fm0, f_mlp, f_mref,
                                                       mx, my, mz, mn2, rate2,
                                                       ix, iy, iz, kx, ky, kz)  # fmt: skip
            # bias in motion, after the start-up
            if ki > 0.0 and acc_ok and gyro_ok and not at_rest and st[_LP_ON] != 0.0:
                bx, by, bz = _motion_bias(st, p, dt, bx, by, bz, rx, ry, rz, cix, ciy, ciz,
                                         jx, jy, jz)  # fmt: skip
            ok, ix, iy, iz, kx, ky, kz = orthonormalise(ix, iy, iz, kx, ky, kz)
            if not ok:  # cannot happen on finite data; keep the last good frame
                cnt[6] += 1
                ix = st[0]
                iy = st[1]
                iz = st[2]
                kx = st[3]
                ky = st[4]
                kz = st[5]
            st[0] = ix
            st[1] = iy
            st[2] = iz
            st[3] = kx
            st[4] = ky
            st[5] = kz
        if use_mag and not mag_ok:
            cnt[2] += 1
        cnt[0] += 1
        write_dcm(out, 9 * i, ix, iy, iz, ky * iz - kz * iy, kz * ix - kx * iz,
                  kx * iy - ky * ix, kx, ky, kz)  # fmt: skip
        if diag:
            bias_out[b3] = bx
            bias_out[b3 + 1] = by
            bias_out[b3 + 2] = bz
            wa_out[i] = wa
            wm_out[i] = wm
            rest_out[i] = 1.0 if at_rest else 0.0
    st[6] = bx
    st[7] = by
    st[8] = bz
    pt[0] = tp


# --------------------------------------------------------------------------- driver

_INT64_MAX = np.iinfo(np.int64).max
_GYRO_SCALE = {"rad/s": 1.0, "deg/s": math.pi / 180.0}


def _as_vectors(x, n: int, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {arr.shape}")
    return arr


def _vec_norm(v) -> float | None:
    x, y, z = v
    n2 = x * x + y * y + z * z
    if n2 > 0.0 and math.isfinite(n2):
        return math.sqrt(n2)
    return None


def _seed_vector(state: RobustState, dcm0: np.ndarray, params: RobustParams, accel_sum,
                 mag_sum) -> np.ndarray:  # fmt: skip
    """The kernel state at DCM0: frame, zero bias, references from the init window."""
    v = np.zeros(_NSTATE)
    v[_I : _I + 3] = dcm0[:, 0]
    v[_K : _K + 3] = dcm0[:, 2]
    if params.gravity is not None:
        v[_G_REF] = float(params.gravity)
    elif state.norm_counts[0]:
        v[_G_REF] = state.norm_sums[0] / state.norm_counts[0]
    else:
        v[_G_REF] = 1.0
    v[_MN_REF] = state.norm_sums[1] / state.norm_counts[1] if state.norm_counts[1] else 1.0
    dip = 0.0  # (seeded DCM0: set by the caller from the seed row's field)
    an = None if accel_sum is None else _vec_norm(accel_sum)
    mn = None if mag_sum is None else _vec_norm(mag_sum)
    if an and mn:
        s = sum(x * y for x, y in zip(accel_sum, mag_sum, strict=True)) / (an * mn)
        dip = -math.asin(max(-1.0, min(1.0, s)))
    _set_dip(v, dip)
    v[_MN_LP] = v[_MN_REF]
    v[_MC_N] = v[_MN_REF]
    v[_MLPOK] = 1.0
    v[_M_UND_T] = params.mag_min_undisturbed_s
    v[_S0 : _S0 + 3] = v[_G_REF] * dcm0[:, 2]  # the accel filters start at DCM0's up
    v[_S2 : _S2 + 3] = v[_S0 : _S0 + 3]
    v[_DTC] = 1e-3  # replaced by the first time step
    p0 = _BIAS_SIGMA_INIT * _BIAS_SIGMA_INIT
    v[_BP] = p0
    v[_BP + 4] = p0
    v[_BP + 8] = p0
    rows = dcm0.T.reshape(-1)  # R = DCM0ᵀ (rows I, J, K); R·b = 0 for b = 0
    v[_RL0 : _RL0 + 9] = rows
    v[_RLY : _RLY + 9] = rows
    return v


def _set_dip(v: np.ndarray, dip: float) -> None:
    v[_MD_REF] = dip
    v[_MD_LP] = dip
    v[_MC_D] = dip


def propagate_robust(
    state: RobustState,
    t_ns,
    gyro,
    accel,
    mag,
    params: RobustParams | None = None,
    *,
    gyro_unit: str = "rad/s",
    seed=None,
    backend: str = "auto",
    diagnostics: bool = False,
):
    """Robust-mode propagation of one batch. Returns ``(dcm, new_state)`` (``state`` is
    not modified), or ``(dcm, new_state, diag)`` with ``diagnostics=True``.

    Parameters
    ----------
    state
        From the previous batch, or a fresh ``RobustState()`` at the start of a stream.
    t_ns
        ``(n,)`` int64 stream time in nanoseconds.
    gyro
        ``(n, 3)`` physical body rate (right-handed, body axes) in ``gyro_unit``
        (``"rad/s"`` or ``"deg/s"``).
    accel
        ``(n, 3)`` specific force in any unit (g, m/s², LSB…): only its direction and
        ``|a|`` relative to ``params.gravity`` (or the learnt reference) are used.
    mag
        ``(n, 3)`` magnetic field in any unit, or None: 6D (as ``use_mag=False``).
    params
        :class:`RobustParams` (None: defaults).
    seed
        Optional ``(n, 3, 3)`` DCM column from a ``dcm_init`` stage (NaN where there is
        none), used instead of the internal init window while ``state`` is not
        initialised: its first finite row becomes DCM0 (output unchanged). The norm and
        dip references then come from the rows up to that one.
    backend
        ``"auto"`` | ``"numba"`` | ``"python"``; identical numbers.
    diagnostics
        Also return a dict of per-row arrays: ``bias`` (n, 3) rad/s, ``accel_weight``
        (n,), ``mag_weight`` (n,), ``rest`` (n,) bool (NaN/False before DCM0).

    Rows before DCM0 are NaN. The DCM rows are orthonormal to rounding.
    """
    params = RobustParams() if params is None else params
    t = np.ascontiguousarray(t_ns, dtype=np.int64).reshape(-1)
    n = len(t)
    if mag is None:
        params = params.replace(use_mag=False)
    g = _as_vectors(gyro, n, "gyro")
    if gyro_unit not in _GYRO_SCALE:
        raise ValueError(f"gyro_unit must be 'rad/s' or 'deg/s', got {gyro_unit!r}")
    gscale = _GYRO_SCALE[gyro_unit]  # applied in the kernel (the same IEEE product)
    a = _as_vectors(accel, n, "accel")
    m = None if mag is None else _as_vectors(mag, n, "mag")
    if params.max_gap_s is None:
        gap_ns = int(_INT64_MAX)
    else:
        gap_ns = int(min(round(float(params.max_gap_s) * 1e9), _INT64_MAX))
    which = resolve_backend(backend)

    new = state.copy()
    out = np.full((n, 3, 3), np.nan)
    # the per-row diagnostics are filled only when asked for (empty: not written)
    nd = n if diagnostics else 0
    bias = np.full((nd, 3), np.nan)
    wa = np.full(nd, np.nan)
    wm = np.full(nd, np.nan)
    rest = np.zeros(nd)
    start = 0
    if not new.initialised:
        start = _initialise(new, t, a, m, params, seed, out)
    if new.initialised and start < n:
        st = np.asarray(new.vector, dtype=np.float64).copy()
        pt = np.array([new.prev_t_ns], dtype=np.int64)
        cnt = np.array([new.counters.get(k, 0) for k in COUNTER_NAMES], dtype=np.int64)
        pv = np.array(_param_vector(params), dtype=np.float64)
        mk = m.reshape(-1) if (params.use_mag and m is not None) else np.empty(0)
        if which == "numba":
            flat = out.reshape(-1)
            bflat = bias.reshape(-1)
            _jit(_robust_loop)(
                t, g.reshape(-1), gscale, a.reshape(-1), mk, start, n, st, pt, cnt, pv,
                np.zeros(27), gap_ns, flat, bflat, wa, wm, rest,
            )  # fmt: skip
        else:
            stl = st.tolist()
            ptl = [int(new.prev_t_ns)]
            cntl = cnt.tolist()
            flat = out.reshape(-1).tolist()
            bflat = bias.reshape(-1).tolist()
            wal = wa.tolist()
            wml = wm.tolist()
            rl = rest.tolist()
            _robust_loop(
                t.tolist(), g.reshape(-1).tolist(), gscale, a.reshape(-1).tolist(),
                mk.tolist(), start, n, stl, ptl, cntl, pv.tolist(), [0.0] * 27, gap_ns,
                flat, bflat, wal, wml, rl,
            )  # fmt: skip
            out = np.array(flat, dtype=np.float64).reshape(n, 3, 3)
            bias = np.array(bflat, dtype=np.float64).reshape(nd, 3)
            wa = np.array(wal, dtype=np.float64)
            wm = np.array(wml, dtype=np.float64)
            rest = np.array(rl, dtype=np.float64)
            st = np.array(stl, dtype=np.float64)
            pt = np.array(ptl, dtype=np.int64)
            cnt = np.array(cntl, dtype=np.int64)
        new.vector = st
        new.prev_t_ns = int(pt[0])
        new.counters = {k: int(v) for k, v in zip(COUNTER_NAMES, cnt.tolist(), strict=True)}
    if diagnostics:
        return out, new, {"bias": bias, "accel_weight": wa, "mag_weight": wm, "rest": rest > 0}
    return out, new


def _initialise(new: RobustState, t, a, m, params: RobustParams, seed, out) -> int:
    """Fill the init window (in place on ``new``); returns the first row to propagate
    (``len(t)`` if DCM0 is not reached in this batch)."""
    n = len(t)
    if n == 0:
        return 0
    if new.first_t_ns is None:
        new.first_t_ns = int(t[0])
    if seed is not None:
        sd = np.asarray(seed, dtype=np.float64)
        if sd.shape != (n, 3, 3):
            raise ValueError(f"seed must have shape ({n}, 3, 3), got {sd.shape}")
        good = np.isfinite(sd.reshape(n, 9)).all(axis=1)
        k = int(np.argmax(good)) if good.any() else None
        stop = n if k is None else k + 1
    elif not params.use_mag:
        k = _accel_only_window(new, a, params.init_samples)
        stop = n if k is None else k + 1
    else:
        if new.init is None:
            new.init = InitAccumulator(params.init_samples)
        # feed the accumulator only the rows it needs (it works sample by sample, so
        # chunking changes nothing), not the whole batch
        k = None
        pos = 0
        while pos < n and k is None:
            size = max(new.init.samples - new.init.count, 64)
            before = new.init.count
            new.init.update(t[pos : pos + size], a[pos : pos + size], m[pos : pos + size])
            if new.init.done:
                k = pos + (new.init.index - before)
            pos += size
        stop = n if k is None else k + 1
    # norm statistics of the window, sample by sample in stream order (split invariant)
    alist = a[:stop].tolist()
    mlist = [(math.nan,) * 3] * stop if m is None else m[:stop].tolist()
    for i in range(stop):
        an = _vec_norm(alist[i])
        if an is not None:
            new.norm_sums[0] = new.norm_sums[0] + an
            new.norm_counts[0] += 1
        mn = _vec_norm(mlist[i])
        if mn is not None:
            new.norm_sums[1] = new.norm_sums[1] + mn
            new.norm_counts[1] += 1
    if k is None:
        return n
    if seed is not None:
        dcm0 = np.asarray(sd[k], dtype=np.float64)
        v = _seed_vector(new, dcm0, params, None, None)
        mn = _vec_norm(mlist[k])
        if mn is not None:  # dip reference from DCM0's up and the seed row's field
            s = sum(x * y for x, y in zip(mlist[k], dcm0[:, 2].tolist(), strict=True)) / mn
            _set_dip(v, -math.asin(max(-1.0, min(1.0, s))))
    elif not params.use_mag:
        dcm0 = _accel_only_dcm(new.accel_only[:3])
        v = _seed_vector(new, dcm0, params, None, None)
    else:
        dcm0 = new.init.dcm0
        v = _seed_vector(new, dcm0, params, new.init.accel_sum, new.init.mag_sum)
    out[k] = dcm0
    v[_T_SINCE] = max(0, int(t[k]) - int(new.first_t_ns)) / 1e9
    new.vector = v
    new.prev_t_ns = int(t[k])
    new.init = None
    return k + 1


def _accel_only_window(new: RobustState, a: np.ndarray, samples: int) -> int | None:
    """6D init window: sum the first ``samples`` valid accels (in place on ``new``);
    the row that completes it, or None."""
    acc = new.accel_only
    pos = 0
    while pos < len(a):  # only the rows it needs, in chunks (invalid rows do not count)
        size = max(samples - int(acc[3]), 64)
        for i, (x, y, z) in enumerate(a[pos : pos + size].tolist(), start=pos):
            if _vec_norm((x, y, z)) is None:
                continue
            acc[0] = acc[0] + x
            acc[1] = acc[1] + y
            acc[2] = acc[2] + z
            acc[3] += 1
            if acc[3] >= samples:
                return i
        pos += size
    return None


def _accel_only_dcm(accel_sum) -> np.ndarray:
    """DCM0 without a magnetometer: K along the mean accel, I the body x axis made
    horizontal (the body y axis if x is vertical): an arbitrary, fixed heading."""
    k = np.asarray(accel_sum, dtype=np.float64)
    k = k / np.linalg.norm(k)
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        i = axis - np.dot(axis, k) * k
        if np.linalg.norm(i) > 0.1:
            break
    i = i / np.linalg.norm(i)
    return np.stack([i, np.cross(k, i), k], axis=1)


def run_robust(
    t_ns,
    gyro,
    accel,
    mag,
    params: RobustParams | None = None,
    *,
    gyro_unit: str = "rad/s",
    backend: str = "auto",
    diagnostics: bool = False,
):
    """Whole stream at once (init window + robust propagation). Returns
    ``(dcm (n, 3, 3), final_state)`` (plus ``diag`` with ``diagnostics=True``).
    ``mag=None``: 6D."""
    return propagate_robust(
        RobustState(), t_ns, gyro, accel, mag, params,
        gyro_unit=gyro_unit, backend=backend, diagnostics=diagnostics,
    )  # fmt: skip


class RobustDCM:
    """Streaming wrapper: ``RobustDCM(params).update(t_ns, gyro, accel, mag) -> dcm``,
    batch after batch; :attr:`state` holds the :class:`RobustState`."""

    def __init__(self, params: RobustParams | None = None, *, gyro_unit: str = "rad/s",
                 backend: str = "auto") -> None:  # fmt: skip
        self.params = RobustParams() if params is None else params
        self.gyro_unit = gyro_unit
        self.backend = backend
        self.state = RobustState()

    def update(self, t_ns, gyro, accel, mag) -> np.ndarray:
        dcm, self.state = propagate_robust(
            self.state, t_ns, gyro, accel, mag, self.params,
            gyro_unit=self.gyro_unit, backend=self.backend,
        )  # fmt: skip
        return dcm
