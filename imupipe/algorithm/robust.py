"""Robust DCM mode: the thesis DCM idea (algorithm.md §4.4), done right.

Same state and conventions as the thesis kernel (:mod:`.dcm`): the DCM's columns I, J, K
are world north, west, up (NWU) in body axes, ``v_body = DCM · v_world``, the gyro is the
physical body rate (right-handed, rad/s) and the kernel applies the kinematic minus
itself, so :func:`~.angles.formula1` gives roll, pitch and yaw (clockwise heading, east
positive) exactly as in thesis mode. What changes (each fixes a weakness listed in
algorithm.md §4.4):

1. **Rate-independent gains.** Corrections are first-order filters with time constants in
   seconds (``tau_acc_s``, ``tau_mag_s``): each step removes the fraction
   ``1 − exp(−dt/τ)`` of the measured error, whatever the sample rate. Just after DCM0
   the fraction is at least ``dt/(t + dt)`` (``t`` = time since the start of the init
   window): a running mean of the measured directions, so the start-up converges in a
   few samples without a special case.
2. **Exact rotation.** The gyro step rotates I and K by ``−(ω − b)·dt`` with Rodrigues'
   formula (no first-order error at 25 rad/s); the correction is a second exact rotation
   computed against the *predicted* state (predict, then correct), so the measurement
   and the state it is compared with belong to the same instant.
3. **Separated corrections.** The accelerometer corrects only the inclination (rotation
   about ``K × K_meas``, by the exact angle); the magnetometer corrects only the heading
   (rotation about K by the angle between I and the horizontal part of the field
   projected with the *estimated* up), so a magnetic disturbance never tilts the
   estimate and accelerometer noise never enters the heading.
4. **Re-orthonormalisation** every step: ``K ← K/|K|``, ``I ← normalise(I − (I·K)K)``,
   ``J = K × I``.
5. **Gyro bias estimation.** At rest (the deviation of gyro and accel from their
   low-passed values below thresholds for ``rest_min_s``, and ``|ω̄|`` below
   ``bias_clip_rad_s``) the bias is the low-passed gyro (``rest_bias_tau_s``; the first
   rest starts from the low-passed gyro itself). In motion the bias low-passes the
   correction rate (the correction rotation of the step divided by ``dt``, body axes)
   with time constant ``bias_tau_s``: an integral term, since an uncorrected bias makes
   the corrections settle at exactly that rate (inclination axes from the
   accelerometer, the vertical one from the magnetometer). The bias is clipped to
   ``±bias_clip_rad_s`` per axis.
6. **Disturbance gating.** The accelerometer weight falls linearly from 1 to 0 as
   ``| |a|/g − 1 |`` goes from ``acc_accept`` to ``acc_reject`` (``g`` = ``gravity`` or
   learnt: the mean ``|a|`` of the init window, refined at rest within the accepted
   band, so a sustained acceleration is not learnt as gravity). The magnetometer weight
   falls likewise with the relative deviation of the (lightly low-passed) ``|m|`` from its
   reference and of the dip angle from its reference. The references are the init
   window's mean norm and dip, followed slowly (``mag_ref_tau_s``) while the field is
   accepted; a field rejected for more than ``mag_new_field_s`` becomes the new
   reference (a permanent change of environment is eventually accepted).
7. **Trust the gyro when turning fast.** Both weights are also multiplied by
   ``min(1, (ω_ref/|ω − b|)²)`` (``acc_rate_ref_rad_s``, ``mag_rate_ref_rad_s``): the
   accelerometer's error from centripetal acceleration grows with ``|ω|²``, and the
   heading error from a magnetometer that lags the gyro by a few milliseconds (common:
   slower output rate, filtering) grows with ``|ω|``, while the gyro is at its most
   reliable over short, fast motions. On BROAD's fast-rotation trial this matters most
   (see docs/accuracy.md).

Resumable: :class:`RobustState` carries everything between batches and every operation is
done sample by sample in stream order, so any batch split gives bit-identical results.
Two backends, ``numba`` (a compiled loop, ``cache=True``, compiled on first use) and
``python``, evaluate the same scalar code and give identical numbers.

Bad input never raises: a non-finite/zero accel or mag skips its correction, a
non-finite gyro skips the gyro step, ``dt ≤ 0`` holds the state, ``dt > max_gap_s``
skips the gyro step and restarts the fast start-up convergence; see :data:`COUNTER_NAMES`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .dcm import InitAccumulator, _jit, resolve_backend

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
    "bad_mag",  # mag NaN/inf/zero or parallel to up: no heading correction
    "bad_gyro",  # gyro NaN/inf: no gyro step
    "non_positive_dt",  # dt <= 0: state held
    "gaps",  # dt > max_gap_s: no gyro step, start-up convergence restarted
    "rejected",  # update not finite: previous state held
    "accel_gated",  # valid accel with weight 0 (|a| far from g)
    "mag_gated",  # valid mag with weight 0 (norm or dip far from the reference)
    "mag_new_field",  # times a long-rejected field became the new reference
    "rest",  # samples detected at rest (bias learnt from the gyro)
)


@dataclass(frozen=True)
class RobustParams:
    """Parameters of the robust DCM mode (all times in seconds, rates in rad/s).

    Attributes
    ----------
    tau_acc_s
        Time constant of the inclination (accelerometer) correction. Longer: less
        sensitive to linear acceleration, slower to remove gyro drift.
    tau_mag_s
        Time constant of the heading (magnetometer) correction.
    gravity
        ``|accel|`` at rest in the accel's unit (1.0 for g, 9.80665 for m/s², …). None:
        learnt as the mean ``|accel|`` of the init window, refined at rest.
    acc_accept, acc_reject
        Accelerometer gating on ``d = | |a|/g − 1 |``: full weight for ``d ≤ acc_accept``,
        none for ``d ≥ acc_reject``, linear in between.
    mag_norm_accept, mag_norm_reject
        Magnetometer gating on the relative deviation of ``|m|`` from its reference.
    mag_dip_accept_deg, mag_dip_reject_deg
        Magnetometer gating on the deviation of the dip angle (between the field and the
        estimated horizontal plane) from its reference, degrees. The magnetometer weight
        is the product of the two ramps.
    mag_lp_tau_s
        Low-pass time constant of the norm and dip used for gating (sensor noise).
    mag_ref_tau_s
        The norm and dip references follow accepted measurements with this time constant.
    mag_new_field_s
        A field rejected for longer than this becomes the new reference.
    bias_tau_s
        Motion bias estimation: time constant with which the bias follows the correction
        rate (None or ``inf``: off). Keep it well above ``4·tau_acc_s`` (a
        well-damped loop).
    bias_clip_rad_s
        Largest bias (per axis) that is estimated; also the largest low-passed rate that
        still counts as rest.
    rest_gyro_rad_s
        Rest: largest ``|ω − ω̄|`` (deviation from the low-passed gyro).
    rest_acc
        Rest: largest ``|a − ā|/g`` (deviation from the low-passed accel, relative to g).
    rest_min_s
        Rest is declared after the rest conditions held this long.
    rest_lp_tau_s
        Low-pass time constant of ``ω̄`` and ``ā`` for the rest detection.
    rest_bias_tau_s
        At rest, bias (and learnt gravity) follow the gyro (``|a|``) with this time
        constant.
    acc_rate_ref_rad_s, mag_rate_ref_rad_s
        Angular rate above which the accelerometer / magnetometer weight falls as
        ``(ref/|ω − b|)²`` (None: no rate weighting).
    init_samples
        DCM init window (thesis ``dcm_init``): DCM0 from the summed accel and mag of the
        first samples (:func:`~.dcm.initial_dcm`), emitted on the last of them.
    max_gap_s
        ``dt`` above this skips the gyro step and restarts the start-up convergence
        (None: no limit).
    """

    tau_acc_s: float = 3.0
    tau_mag_s: float = 9.0
    gravity: float | None = None
    acc_accept: float = 0.05
    acc_reject: float = 0.25
    mag_norm_accept: float = 0.05
    mag_norm_reject: float = 0.15
    mag_dip_accept_deg: float = 5.0
    mag_dip_reject_deg: float = 15.0
    mag_lp_tau_s: float = 0.05
    mag_ref_tau_s: float = 20.0
    mag_new_field_s: float = 30.0
    bias_tau_s: float | None = 120.0
    bias_clip_rad_s: float = math.radians(2.0)
    rest_gyro_rad_s: float = math.radians(2.0)
    rest_acc: float = 0.05
    rest_min_s: float = 1.5
    rest_lp_tau_s: float = 0.5
    rest_bias_tau_s: float = 2.0
    acc_rate_ref_rad_s: float | None = 1.0
    mag_rate_ref_rad_s: float | None = 0.5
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

        for name in ("tau_acc_s", "tau_mag_s", "mag_lp_tau_s", "mag_ref_tau_s",
                     "mag_new_field_s", "bias_clip_rad_s", "rest_gyro_rad_s", "rest_acc",
                     "rest_lp_tau_s", "rest_bias_tau_s"):  # fmt: skip
            pos(name)
        pos("rest_min_s")
        pos("gravity", allow_none=True)
        pos("bias_tau_s", allow_none=True, allow_inf=True)
        pos("max_gap_s", allow_none=True)
        pos("acc_rate_ref_rad_s", allow_none=True, allow_inf=True)
        pos("mag_rate_ref_rad_s", allow_none=True, allow_inf=True)
        for lo, hi in (("acc_accept", "acc_reject"), ("mag_norm_accept", "mag_norm_reject"),
                       ("mag_dip_accept_deg", "mag_dip_reject_deg")):  # fmt: skip
            a, b = getattr(self, lo), getattr(self, hi)
            if not (0 <= a < b and math.isfinite(b)):
                raise ValueError(f"RobustParams: need 0 <= {lo} < {hi}, got {a!r}, {b!r}")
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
_T_SINCE = 17  # time since the start of (re)initialisation, for the start-up gain
_G_REF = 18  # gravity reference |a|
_MN_REF = 19  # mag norm reference
_MD_REF = 20  # mag dip reference (rad)
_MN_LP = 21  # low-passed mag norm
_MD_LP = 22  # low-passed mag dip
_MLPOK = 23  # 1 once the mag low-passes are seeded
_M_REJ_T = 24  # time the field has been rejected
_BOK = 25  # 1 once the bias has been seeded at a first rest
_NSTATE = 26

# parameter vector
(_P_TA, _P_TM, _P_GFIX, _P_AACC, _P_AREJ, _P_MNACC, _P_MNREJ, _P_MDACC, _P_MDREJ, _P_MLPT,
 _P_MREFT, _P_MNEW, _P_KI, _P_BCLIP, _P_RG, _P_RA, _P_RMIN, _P_RLPT, _P_RBT, _P_WRA,
 _P_WRM, _NPARAM) = range(22)  # fmt: skip


def _param_vector(p: RobustParams) -> list[float]:
    v = [0.0] * _NPARAM
    v[_P_TA] = float(p.tau_acc_s)
    v[_P_TM] = float(p.tau_mag_s)
    v[_P_GFIX] = 1.0 if p.gravity is not None else 0.0
    v[_P_AACC] = float(p.acc_accept)
    v[_P_AREJ] = float(p.acc_reject)
    v[_P_MNACC] = float(p.mag_norm_accept)
    v[_P_MNREJ] = float(p.mag_norm_reject)
    v[_P_MDACC] = math.radians(p.mag_dip_accept_deg)
    v[_P_MDREJ] = math.radians(p.mag_dip_reject_deg)
    v[_P_MLPT] = float(p.mag_lp_tau_s)
    v[_P_MREFT] = float(p.mag_ref_tau_s)
    v[_P_MNEW] = float(p.mag_new_field_s)
    bt = p.bias_tau_s
    v[_P_KI] = 0.0 if bt is None or bt == math.inf else 1.0 / float(bt)
    v[_P_BCLIP] = float(p.bias_clip_rad_s)
    v[_P_RG] = float(p.rest_gyro_rad_s)
    v[_P_RA] = float(p.rest_acc)
    v[_P_RMIN] = float(p.rest_min_s)
    v[_P_RLPT] = float(p.rest_lp_tau_s)
    v[_P_RBT] = float(p.rest_bias_tau_s)
    v[_P_WRA] = math.inf if p.acc_rate_ref_rad_s is None else float(p.acc_rate_ref_rad_s)
    v[_P_WRM] = math.inf if p.mag_rate_ref_rad_s is None else float(p.mag_rate_ref_rad_s)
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
        )


# --------------------------------------------------------------------------- kernel


def _robust_loop(t, g, a, m, start, n, st, pt, cnt, p, gap_ns, out, bias_out, wa_out, wm_out,
                 rest_out):  # fmt: skip
    """The robust recursion, one sample at a time.

    Plain Python on flat sequences (``g[3*i + c]``, ``out[9*i + 3*r + c]``): run as is on
    lists (``python`` backend) or compiled by numba on arrays (``numba``); both perform
    the same IEEE operations in the same order. ``st`` (float state), ``pt``
    ([prev_t_ns]) and ``cnt`` (counters) are updated in place.
    """
    tau_a = p[0]
    tau_m = p[1]
    g_fixed = p[2] != 0.0
    a_acc = p[3]
    a_rej = p[4]
    mn_acc = p[5]
    mn_rej = p[6]
    md_acc = p[7]
    md_rej = p[8]
    m_lp_tau = p[9]
    m_ref_tau = p[10]
    m_new_t = p[11]
    ki = p[12]
    b_clip = p[13]
    r_g = p[14]
    r_a = p[15]
    r_min = p[16]
    r_lp_tau = p[17]
    r_b_tau = p[18]
    wr_a = p[19]
    wr_m = p[20]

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
    for i in range(start, n):
        b3 = 3 * i
        ti = t[i]
        dns = ti - tp
        tp = ti
        dt = 0.0
        gyro_step = True
        if dns <= 0:
            cnt[4] += 1
            gyro_step = False
        elif dns > gap_ns:
            cnt[5] += 1
            gyro_step = False
            st[_T_SINCE] = 0.0  # restart the start-up convergence
            st[_REST_T] = 0.0
        else:
            dt = dns / 1e9
        gx = g[b3]
        gy = g[b3 + 1]
        gz = g[b3 + 2]
        gyro_ok = math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)
        if not gyro_ok:
            cnt[3] += 1
        ax = a[b3]
        ay = a[b3 + 1]
        az = a[b3 + 2]
        an2 = ax * ax + ay * ay + az * az
        acc_ok = an2 > 0.0 and math.isfinite(an2)
        if not acc_ok:
            cnt[1] += 1
        mx = m[b3]
        my = m[b3 + 1]
        mz = m[b3 + 2]
        mn2 = mx * mx + my * my + mz * mz
        mag_ok = mn2 > 0.0 and math.isfinite(mn2)

        wa = 0.0
        wm = 0.0
        at_rest = False
        if dt > 0.0:
            # ---------------- rest detection and bias at rest
            if gyro_ok and acc_ok:
                if st[_LPOK] == 0.0:
                    st[_GLP] = gx
                    st[_GLP + 1] = gy
                    st[_GLP + 2] = gz
                    st[_ALP] = ax
                    st[_ALP + 1] = ay
                    st[_ALP + 2] = az
                    st[_LPOK] = 1.0
                else:
                    f = 1.0 - math.exp(-dt / r_lp_tau)
                    st[_GLP] = st[_GLP] + f * (gx - st[_GLP])
                    st[_GLP + 1] = st[_GLP + 1] + f * (gy - st[_GLP + 1])
                    st[_GLP + 2] = st[_GLP + 2] + f * (gz - st[_GLP + 2])
                    st[_ALP] = st[_ALP] + f * (ax - st[_ALP])
                    st[_ALP + 1] = st[_ALP + 1] + f * (ay - st[_ALP + 1])
                    st[_ALP + 2] = st[_ALP + 2] + f * (az - st[_ALP + 2])
                dgx = gx - st[_GLP]
                dgy = gy - st[_GLP + 1]
                dgz = gz - st[_GLP + 2]
                dax = ax - st[_ALP]
                day = ay - st[_ALP + 1]
                daz = az - st[_ALP + 2]
                gref = st[_G_REF]
                still = (
                    dgx * dgx + dgy * dgy + dgz * dgz < r_g * r_g
                    and dax * dax + day * day + daz * daz < (r_a * gref) * (r_a * gref)
                    and abs(st[_GLP]) < b_clip
                    and abs(st[_GLP + 1]) < b_clip
                    and abs(st[_GLP + 2]) < b_clip
                )
                if still:
                    st[_REST_T] = st[_REST_T] + dt
                else:
                    st[_REST_T] = 0.0
                if st[_REST_T] >= r_min:
                    at_rest = True
                    cnt[10] += 1
                    if st[_BOK] == 0.0:  # first rest: start from the low-passed gyro
                        bx = st[_GLP]
                        by = st[_GLP + 1]
                        bz = st[_GLP + 2]
                        st[_BOK] = 1.0
                    f = 1.0 - math.exp(-dt / r_b_tau)
                    bx = bx + f * (gx - bx)
                    by = by + f * (gy - by)
                    bz = bz + f * (gz - bz)
                    if not g_fixed:  # refine gravity, within the accepted band only
                        an = math.sqrt(an2)
                        if abs(an / gref - 1.0) <= a_acc:
                            st[_G_REF] = gref + f * (an - gref)
            else:
                st[_REST_T] = 0.0
            # ---------------- gyro prediction: world vectors turn by -(w - b) dt (Rodrigues)
            if gyro_step and gyro_ok:
                rx = -(gx - bx) * dt
                ry = -(gy - by) * dt
                rz = -(gz - bz) * dt
                th2 = rx * rx + ry * ry + rz * rz
                if th2 > 0.0:
                    th = math.sqrt(th2)
                    ux = rx / th
                    uy = ry / th
                    uz = rz / th
                    c = math.cos(th)
                    s = math.sin(th)
                    omc = 1.0 - c
                    d = ux * ix + uy * iy + uz * iz
                    cx = uy * iz - uz * iy
                    cy = uz * ix - ux * iz
                    cz = ux * iy - uy * ix
                    nix = ix * c + cx * s + ux * d * omc
                    niy = iy * c + cy * s + uy * d * omc
                    niz = iz * c + cz * s + uz * d * omc
                    d = ux * kx + uy * ky + uz * kz
                    cx = uy * kz - uz * ky
                    cy = uz * kx - ux * kz
                    cz = ux * ky - uy * kx
                    nkx = kx * c + cx * s + ux * d * omc
                    nky = ky * c + cy * s + uy * d * omc
                    nkz = kz * c + cz * s + uz * d * omc
                    if (math.isfinite(nix) and math.isfinite(niy) and math.isfinite(niz)
                            and math.isfinite(nkx) and math.isfinite(nky)
                            and math.isfinite(nkz)):  # fmt: skip
                        ix = nix
                        iy = niy
                        iz = niz
                        kx = nkx
                        ky = nky
                        kz = nkz
                    else:
                        cnt[6] += 1
            # ---------------- angular-rate weights (gyro trusted during fast motion)
            wra = 1.0
            wrm = 1.0
            if gyro_ok:
                wx = gx - bx
                wy = gy - by
                wz = gz - bz
                rate = math.sqrt(wx * wx + wy * wy + wz * wz)
                if rate > wr_a:
                    q = wr_a / rate
                    wra = q * q
                if rate > wr_m:
                    q = wr_m / rate
                    wrm = q * q
            # ---------------- gains (rate independent; start-up running mean)
            tsn = st[_T_SINCE] + dt
            st[_T_SINCE] = tsn
            su = dt / tsn
            fa = 1.0 - math.exp(-dt / tau_a)
            if su > fa:
                fa = su
            fm = 1.0 - math.exp(-dt / tau_m)
            if su > fm:
                fm = su
            # ---------------- inclination error from the accelerometer
            eax = 0.0
            eay = 0.0
            eaz = 0.0
            if acc_ok:
                an = math.sqrt(an2)
                gref = st[_G_REF]
                dev = abs(an / gref - 1.0)
                if dev <= a_acc:
                    wa = wra
                elif dev < a_rej:
                    wa = wra * (a_rej - dev) / (a_rej - a_acc)
                if wa == 0.0:
                    cnt[7] += 1
                if wa > 0.0:
                    s = 1.0 / an
                    k1x = s * ax
                    k1y = s * ay
                    k1z = s * az
                    cx = ky * k1z - kz * k1y
                    cy = kz * k1x - kx * k1z
                    cz = kx * k1y - ky * k1x
                    sn = math.sqrt(cx * cx + cy * cy + cz * cz)
                    if sn > 0.0:
                        ang = math.atan2(sn, kx * k1x + ky * k1y + kz * k1z)
                        s = ang / sn
                        eax = s * cx
                        eay = s * cy
                        eaz = s * cz
            # ---------------- heading error from the magnetometer
            em = 0.0
            if mag_ok:
                mnorm = math.sqrt(mn2)
                s = 1.0 / mnorm
                mnx = s * mx
                mny = s * my
                mnz = s * mz
                sk = mnx * kx + mny * ky + mnz * kz
                if sk > 1.0:
                    sk = 1.0
                elif sk < -1.0:
                    sk = -1.0
                dip = -math.asin(sk)
                hx = mnx - sk * kx
                hy = mny - sk * ky
                hz = mnz - sk * kz
                hn2 = hx * hx + hy * hy + hz * hz
                if hn2 > 1e-12:
                    # gating on low-passed norm and dip
                    if st[_MLPOK] == 0.0:
                        st[_MN_LP] = mnorm
                        st[_MD_LP] = dip
                        st[_MLPOK] = 1.0
                    else:
                        f = 1.0 - math.exp(-dt / m_lp_tau)
                        st[_MN_LP] = st[_MN_LP] + f * (mnorm - st[_MN_LP])
                        st[_MD_LP] = st[_MD_LP] + f * (dip - st[_MD_LP])
                    dn = abs(st[_MN_LP] / st[_MN_REF] - 1.0)
                    dd = abs(st[_MD_LP] - st[_MD_REF])
                    w1 = 0.0
                    if dn <= mn_acc:
                        w1 = 1.0
                    elif dn < mn_rej:
                        w1 = (mn_rej - dn) / (mn_rej - mn_acc)
                    w2 = 0.0
                    if dd <= md_acc:
                        w2 = 1.0
                    elif dd < md_rej:
                        w2 = (md_rej - dd) / (md_rej - md_acc)
                    wm = w1 * w2
                    if wm > 0.0:
                        st[_M_REJ_T] = 0.0
                        f = wm * (1.0 - math.exp(-dt / m_ref_tau))
                        wm = wm * wrm
                        st[_MN_REF] = st[_MN_REF] + f * (st[_MN_LP] - st[_MN_REF])
                        st[_MD_REF] = st[_MD_REF] + f * (st[_MD_LP] - st[_MD_REF])
                        s = 1.0 / math.sqrt(hn2)
                        i1x = s * hx
                        i1y = s * hy
                        i1z = s * hz
                        cx = iy * i1z - iz * i1y
                        cy = iz * i1x - ix * i1z
                        cz = ix * i1y - iy * i1x
                        em = math.atan2(cx * kx + cy * ky + cz * kz,
                                        ix * i1x + iy * i1y + iz * i1z)  # fmt: skip
                    else:
                        cnt[8] += 1
                        st[_M_REJ_T] = st[_M_REJ_T] + dt
                        if st[_M_REJ_T] > m_new_t:
                            st[_MN_REF] = st[_MN_LP]
                            st[_MD_REF] = st[_MD_LP]
                            st[_M_REJ_T] = 0.0
                            cnt[9] += 1
                else:
                    mag_ok = False
            if not mag_ok:
                cnt[2] += 1
            # ---------------- correction: one exact rotation of the predicted frame
            eax = wa * eax
            eay = wa * eay
            eaz = wa * eaz
            emx = wm * em * kx
            emy = wm * em * ky
            emz = wm * em * kz
            rx = fa * eax + fm * emx
            ry = fa * eay + fm * emy
            rz = fa * eaz + fm * emz
            th2 = rx * rx + ry * ry + rz * rz
            if th2 > 0.0:
                th = math.sqrt(th2)
                ux = rx / th
                uy = ry / th
                uz = rz / th
                c = math.cos(th)
                s = math.sin(th)
                omc = 1.0 - c
                d = ux * ix + uy * iy + uz * iz
                cx = uy * iz - uz * iy
                cy = uz * ix - ux * iz
                cz = ux * iy - uy * ix
                nix = ix * c + cx * s + ux * d * omc
                niy = iy * c + cy * s + uy * d * omc
                niz = iz * c + cz * s + uz * d * omc
                d = ux * kx + uy * ky + uz * kz
                cx = uy * kz - uz * ky
                cy = uz * kx - ux * kz
                cz = ux * ky - uy * kx
                kx = kx * c + cx * s + ux * d * omc
                ky = ky * c + cy * s + uy * d * omc
                kz = kz * c + cz * s + uz * d * omc
                ix = nix
                iy = niy
                iz = niz
            # ---------------- bias in motion: low-pass of the correction rate
            # (an excess gyro bias β − b turns the estimate by −(β − b)·dt, so the
            # correction rate r/dt that undoes it converges to β − b: b follows it)
            if ki > 0.0 and not at_rest and su < fa and su < fm and gyro_ok:
                bx = bx + ki * rx
                by = by + ki * ry
                bz = bz + ki * rz
            if bx > b_clip:
                bx = b_clip
            elif bx < -b_clip:
                bx = -b_clip
            if by > b_clip:
                by = b_clip
            elif by < -b_clip:
                by = -b_clip
            if bz > b_clip:
                bz = b_clip
            elif bz < -b_clip:
                bz = -b_clip
            # ---------------- re-orthonormalise: K unit, I ⟂ K unit
            n2 = kx * kx + ky * ky + kz * kz
            s = 1.0 / math.sqrt(n2)
            nkx = s * kx
            nky = s * ky
            nkz = s * kz
            d = ix * nkx + iy * nky + iz * nkz
            nix = ix - d * nkx
            niy = iy - d * nky
            niz = iz - d * nkz
            n2i = nix * nix + niy * niy + niz * niz
            if n2 > 0.0 and math.isfinite(n2) and n2i > 1e-12 and math.isfinite(n2i):
                s = 1.0 / math.sqrt(n2i)
                ix = s * nix
                iy = s * niy
                iz = s * niz
                kx = nkx
                ky = nky
                kz = nkz
            else:  # cannot happen on finite data; keep the last good frame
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
        elif not mag_ok:
            cnt[2] += 1
        cnt[0] += 1
        # ---------------- output: DCM = [I J K], J = K × I
        jx = ky * iz - kz * iy
        jy = kz * ix - kx * iz
        jz = kx * iy - ky * ix
        o = 9 * i
        out[o] = ix
        out[o + 1] = jx
        out[o + 2] = kx
        out[o + 3] = iy
        out[o + 4] = jy
        out[o + 5] = ky
        out[o + 6] = iz
        out[o + 7] = jz
        out[o + 8] = kz
        bias_out[b3] = bx
        bias_out[b3 + 1] = by
        bias_out[b3 + 2] = bz
        wa_out[i] = wa
        wm_out[i] = wm
        rest_out[i] = 1.0 if at_rest else 0.0
    st[0] = ix
    st[1] = iy
    st[2] = iz
    st[3] = kx
    st[4] = ky
    st[5] = kz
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
    v[_MD_REF] = dip
    v[_MN_LP] = v[_MN_REF]
    v[_MD_LP] = dip
    v[_MLPOK] = 1.0
    return v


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
        ``(n, 3)`` magnetic field in any unit.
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
    g = _as_vectors(gyro, n, "gyro")
    if gyro_unit not in _GYRO_SCALE:
        raise ValueError(f"gyro_unit must be 'rad/s' or 'deg/s', got {gyro_unit!r}")
    if gyro_unit != "rad/s":
        g = np.ascontiguousarray(g * _GYRO_SCALE[gyro_unit])
    a = _as_vectors(accel, n, "accel")
    m = _as_vectors(mag, n, "mag")
    if params.max_gap_s is None:
        gap_ns = int(_INT64_MAX)
    else:
        gap_ns = int(min(round(float(params.max_gap_s) * 1e9), _INT64_MAX))
    which = resolve_backend(backend)

    new = state.copy()
    out = np.full((n, 3, 3), np.nan)
    bias = np.full((n, 3), np.nan)
    wa = np.full(n, np.nan)
    wm = np.full(n, np.nan)
    rest = np.zeros(n)
    start = 0
    if not new.initialised:
        start = _initialise(new, t, a, m, params, seed, out)
    if new.initialised and start < n:
        st = np.asarray(new.vector, dtype=np.float64).copy()
        pt = np.array([new.prev_t_ns], dtype=np.int64)
        cnt = np.array([new.counters.get(k, 0) for k in COUNTER_NAMES], dtype=np.int64)
        pv = np.array(_param_vector(params), dtype=np.float64)
        if which == "numba":
            flat = out.reshape(-1)
            bflat = bias.reshape(-1)
            _jit(_robust_loop)(
                t, g.reshape(-1), a.reshape(-1), m.reshape(-1), start, n, st, pt, cnt, pv,
                gap_ns, flat, bflat, wa, wm, rest,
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
                t.tolist(), g.reshape(-1).tolist(), a.reshape(-1).tolist(),
                m.reshape(-1).tolist(), start, n, stl, ptl, cntl, pv.tolist(), gap_ns, flat,
                bflat, wal, wml, rl,
            )  # fmt: skip
            out = np.array(flat, dtype=np.float64).reshape(n, 3, 3)
            bias = np.array(bflat, dtype=np.float64).reshape(n, 3)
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
    mlist = m[:stop].tolist()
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
            v[_MD_REF] = -math.asin(max(-1.0, min(1.0, s)))
            v[_MD_LP] = v[_MD_REF]
    else:
        dcm0 = new.init.dcm0
        v = _seed_vector(new, dcm0, params, new.init.accel_sum, new.init.mag_sum)
    out[k] = dcm0
    v[_T_SINCE] = max(0, int(t[k]) - int(new.first_t_ns)) / 1e9
    new.vector = v
    new.prev_t_ns = int(t[k])
    new.init = None
    return k + 1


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
    ``(dcm (n, 3, 3), final_state)`` (plus ``diag`` with ``diagnostics=True``)."""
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
