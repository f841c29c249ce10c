"""Orientation accuracy against optical ground truth, the BROAD way.

BROAD (Berlin Robust Orientation Estimation Assessment Dataset; D. Laidig, M. Caruso,
A. Cereatti, T. Seel, *Data* 6(7), 2021, doi:10.3390/data6070072; data CC BY 4.0) scores
an orientation estimate as follows (``data/broad/README.md``; the dataset's own
``broad_utils.py`` does the same):

1. The estimate as a unit quaternion of the IMU relative to **ENU** (``v_enu = q ⊗ v_imu ⊗
   q*``). imupipe's DCM is NWU with ``v_body = DCM · v_world``, so its body-to-world
   matrix is ``DCMᵀ``; it is projected onto the nearest rotation matrix (SVD, which
   matters only for the thesis mode, whose I and K are not exactly perpendicular), turned
   into ``q_nwu`` and then into ENU with a +90° rotation about up:
   ``q_enu = [cos 45°, 0, 0, sin 45°] ⊗ q_nwu``.
2. Per sample, the error quaternion in the world frame ``e = q_est ⊗ q_truth⁻¹`` (both
   normalised), ``e = [w, x, y, z]``: total error ``2·acos(|w|)``, heading error
   ``2·atan(|z/w|)``, inclination error ``2·acos(√(w² + z²))``.
3. Root mean square of each, in degrees, over the samples with ``movement = 1``, leaving
   out samples whose truth (or estimate) is NaN (the dataset's ``nanmean``).

No alignment step: the dataset authors synchronised the truth with the IMU and aligned its
world frame to the magnetic north the IMU sees, so an estimate is scored as it is, without
any declination correction or heading-offset fit.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
from pathlib import Path

import numpy as np

from imupipe.algorithm.quaternion import (
    dcm_nwu_from_quat_enu,
    quat_enu_from_dcm_nwu,
    quat_from_rotmat,
    quat_mul,
    rotmat_from_quat,
)

__all__ = [
    "Q_NWU_TO_ENU",
    "dcm_to_quat_enu",
    "error_angles",
    "evaluate",
    "nearest_rotation",
    "orientation_errors",
    "quat_enu_to_dcm",
    "quat_from_rotmat",
    "quat_mul",
    "read_broad_trial",
    "rotmat_from_quat",
]

#: ``[cos 45°, 0, 0, sin 45°]``: +90° about up, ``q_enu = Q_NWU_TO_ENU ⊗ q_nwu``.
Q_NWU_TO_ENU = np.array([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])



# --------------------------------------------------------------------------- rotations


def nearest_rotation(m) -> np.ndarray:
    """The rotation matrix nearest (Frobenius) to each ``(..., 3, 3)`` matrix: ``U·Vᵀ``
    of its SVD with the sign fixed so that ``det = +1``. NaN rows stay NaN."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape
    a = m.reshape(-1, 3, 3)
    out = np.full_like(a, np.nan)
    ok = np.isfinite(a.reshape(len(a), 9)).all(axis=1)
    if ok.any():
        u, _, vt = np.linalg.svd(a[ok])
        d = np.sign(np.linalg.det(u @ vt))
        d[d == 0] = 1.0
        u[:, :, 2] *= d[:, None]
        out[ok] = u @ vt
    return out.reshape(shape)


def dcm_to_quat_enu(dcm, *, project: bool = True) -> np.ndarray:
    """imupipe NWU DCMs ``(n, 3, 3)`` (``v_body = DCM·v_world``) → quaternions of the body
    relative to ENU ``(n, 4)`` (``v_enu = q ⊗ v_body ⊗ q*``). ``project``: project onto
    the nearest rotation matrix first (BROAD step 1). NaN rows give NaN."""
    d = np.asarray(dcm, dtype=np.float64)
    if project:  # the nearest rotation of DCMᵀ, transposed back
        d = np.swapaxes(nearest_rotation(np.swapaxes(d, -1, -2)), -1, -2)
    return quat_enu_from_dcm_nwu(d)


def quat_enu_to_dcm(quat) -> np.ndarray:
    """Quaternions of the body relative to ENU ``(n, 4)`` (BROAD truth, VQF output) →
    imupipe NWU DCMs ``(n, 3, 3)``: ``DCM = (M·R(q))ᵀ`` with ``M`` the ENU → NWU
    coordinate change (north = y, west = −x, up = z). NaN quaternions give NaN rows."""
    return dcm_nwu_from_quat_enu(quat)


# --------------------------------------------------------------------------- metric


def error_angles(q_est, q_truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample BROAD errors in radians: ``(total, heading, inclination)`` of the world
    frame error quaternion ``e = q_est ⊗ q_truth⁻¹`` (both normalised)."""
    a = np.asarray(q_est, dtype=np.float64)
    b = np.asarray(q_truth, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = a / np.linalg.norm(a, axis=-1, keepdims=True)
        b = b / np.linalg.norm(b, axis=-1, keepdims=True)
        binv = b * np.array([1.0, -1.0, -1.0, -1.0])
        e = quat_mul(a, binv)
        e = e / np.linalg.norm(e, axis=-1, keepdims=True)
        w = e[..., 0]
        z = e[..., 3]
        total = 2 * np.arccos(np.clip(np.abs(w), 0.0, 1.0))
        heading = 2 * np.arctan(np.abs(z / w))
        incl = 2 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return total, heading, incl


def _rms_deg(x: np.ndarray) -> float:
    if len(x) == 0:
        return float("nan")
    return float(np.degrees(np.sqrt(np.mean(x * x))))


def orientation_errors(dcm_est, quat_truth, movement_mask=None) -> dict:
    """BROAD metric of an imupipe NWU DCM estimate against ENU truth quaternions.

    Parameters
    ----------
    dcm_est
        ``(n, 3, 3)`` NWU DCMs (``v_body = DCM·v_world``); NaN rows (no orientation yet)
        are left out.
    quat_truth
        ``(n, 4)`` truth quaternions of the IMU relative to ENU, scalar first; NaN rows
        (optical tracking lost) are left out.
    movement_mask
        ``(n,)`` bool (or 0/1): the samples that count; None: all.

    Returns a dict: ``total_rmse_deg``, ``heading_rmse_deg``, ``inclination_rmse_deg``
    (the BROAD scores), ``total_mean_deg``, ``total_max_deg``, ``samples`` (how many
    went in), ``skipped_truth_nan``, ``skipped_estimate_nan`` (masked rows left out).
    """
    d = np.asarray(dcm_est, dtype=np.float64)
    q = np.asarray(quat_truth, dtype=np.float64)
    if d.ndim != 3 or d.shape[1:] != (3, 3):
        raise ValueError(f"dcm_est must have shape (n, 3, 3), got {d.shape}")
    n = len(d)
    if q.shape != (n, 4):
        raise ValueError(f"quat_truth must have shape ({n}, 4), got {q.shape}")
    if movement_mask is None:
        mask = np.ones(n, dtype=bool)
    else:
        mask = np.asarray(movement_mask).reshape(-1).astype(bool)
        if mask.shape != (n,):
            raise ValueError(f"movement_mask must have shape ({n},), got {mask.shape}")
    truth_ok = np.isfinite(q).all(axis=1)
    est_ok = np.isfinite(d.reshape(n, 9)).all(axis=1)
    use = mask & truth_ok & est_ok
    q_est = dcm_to_quat_enu(d[use])
    total, heading, incl = error_angles(q_est, q[use])
    return {
        "total_rmse_deg": _rms_deg(total),
        "heading_rmse_deg": _rms_deg(heading),
        "inclination_rmse_deg": _rms_deg(incl),
        "total_mean_deg": float(np.degrees(total.mean())) if len(total) else float("nan"),
        "total_max_deg": float(np.degrees(total.max())) if len(total) else float("nan"),
        "samples": int(use.sum()),
        "skipped_truth_nan": int((mask & ~truth_ok).sum()),
        "skipped_estimate_nan": int((mask & truth_ok & ~est_ok).sum()),
    }


def _slerp_rows(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    with np.errstate(invalid="ignore", divide="ignore"):
        w0 = np.where(small, 1.0 - f, np.sin((1.0 - f) * theta) / s)
        w1 = np.where(small, f, np.sin(f * theta) / s)
    out = w0[:, None] * q0 + w1[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def evaluate(
    estimate_t_ns,
    dcm_est,
    truth_t_ns,
    quat_truth,
    movement=None,
    *,
    match: str = "nearest",
    tolerance_s: float | None = 0.05,
) -> dict:
    """BROAD metric for an estimate and a truth on different time bases.

    Errors are evaluated at the truth times. ``match="nearest"``: the estimate row
    nearest in time; ``"interp"``: spherical linear interpolation between the two
    estimate rows around the truth time (needs both to be finite). Truth rows farther
    than ``tolerance_s`` from any usable estimate row (for ``"interp"``: outside the
    estimate's time span, or next to a gap longer than ``2·tolerance_s``) are left out
    and counted in ``unmatched`` (None: no limit). ``estimate_t_ns`` must be
    non-decreasing. ``movement``: the truth rows that count (None: all).

    Returns the dict of :func:`orientation_errors` plus ``unmatched``.
    """
    te = np.asarray(estimate_t_ns, dtype=np.int64).reshape(-1)
    tt = np.asarray(truth_t_ns, dtype=np.int64).reshape(-1)
    d = np.asarray(dcm_est, dtype=np.float64)
    q = np.asarray(quat_truth, dtype=np.float64)
    if d.shape != (len(te), 3, 3):
        raise ValueError(f"dcm_est must have shape ({len(te)}, 3, 3), got {d.shape}")
    if q.shape != (len(tt), 4):
        raise ValueError(f"quat_truth must have shape ({len(tt)}, 4), got {q.shape}")
    if len(te) > 1 and np.any(np.diff(te) < 0):
        raise ValueError("estimate_t_ns must be non-decreasing")
    if match not in ("nearest", "interp"):
        raise ValueError(f"match must be 'nearest' or 'interp', got {match!r}")
    mask = (
        np.ones(len(tt), dtype=bool)
        if movement is None
        else np.asarray(movement).reshape(-1).astype(bool)
    )
    if mask.shape != (len(tt),):
        raise ValueError(f"movement must have shape ({len(tt)},), got {mask.shape}")
    tol_ns = None if tolerance_s is None else round(float(tolerance_s) * 1e9)

    # keep only finite estimate rows (NaN rows carry no orientation)
    good = np.isfinite(d.reshape(len(d), 9)).all(axis=1)
    te_g = te[good]
    d_g = d[good]
    aligned = np.full((len(tt), 3, 3), np.nan)
    matched = np.zeros(len(tt), dtype=bool)
    if len(te_g):
        if match == "nearest":
            j = np.searchsorted(te_g, tt)
            lo = np.clip(j - 1, 0, len(te_g) - 1)
            hi = np.clip(j, 0, len(te_g) - 1)
            pick = np.where(np.abs(te_g[hi] - tt) < np.abs(tt - te_g[lo]), hi, lo)
            dist = np.abs(te_g[pick] - tt)
            matched = np.ones(len(tt), dtype=bool) if tol_ns is None else dist <= tol_ns
            aligned[matched] = d_g[pick[matched]]
        else:
            j = np.searchsorted(te_g, tt, side="right")
            inside = (j >= 1) & (j <= len(te_g))
            lo = np.clip(j - 1, 0, len(te_g) - 1)
            hi = np.clip(j, 0, len(te_g) - 1)
            exact = inside & (te_g[lo] == tt)
            between = inside & ~exact & (j < len(te_g))
            if tol_ns is not None:
                between &= (te_g[hi] - te_g[lo]) <= 2 * tol_ns
            qe = dcm_to_quat_enu(d_g)
            out_q = np.full((len(tt), 4), np.nan)
            out_q[exact] = qe[lo[exact]]
            if between.any():
                span = (te_g[hi[between]] - te_g[lo[between]]).astype(np.float64)
                f = (tt[between] - te_g[lo[between]]).astype(np.float64) / span
                out_q[between] = _slerp_rows(qe[lo[between]], qe[hi[between]], f)
            matched = exact | between
            aligned[matched] = quat_enu_to_dcm(out_q[matched])
    res = orientation_errors(aligned, q, mask & matched)
    res["unmatched"] = int((mask & ~matched).sum())
    return res


# --------------------------------------------------------------------------- files


def _open_text(path: Path):
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    return open(path, encoding="utf-8", newline="")


def _read_columns(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    with _open_text(path) as fh:
        header = next(csv.reader([fh.readline()]))
        names = [h.split("[")[0].strip() for h in header]
        text = fh.read()
    rows = [ln for ln in text.splitlines() if ln.strip()]
    t = np.array([int(ln.split(",", 1)[0]) for ln in rows], dtype=np.int64)
    data = np.loadtxt(io.StringIO("\n".join(rows)), delimiter=",", ndmin=2, dtype=np.float64)
    return names, t, data


def _resolve(path: str | Path, kind: str) -> Path:
    """The ``kind`` (``imu``/``truth``) file of a trial given by prefix or by either file."""
    p = Path(path)
    stem = p
    for suffix in (".imu.csv.gz", ".truth.csv.gz", ".imu.csv", ".truth.csv"):
        if p.name.endswith(suffix):
            stem = p.with_name(p.name[: -len(suffix)])
            break
    for cand in (Path(f"{stem}.{kind}.csv"), Path(f"{stem}.{kind}.csv.gz")):
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"no BROAD {kind} file for {path!s} ({stem}.{kind}.csv[.gz])")


def read_broad_trial(path: str | Path) -> dict[str, np.ndarray]:
    """Read one BROAD trial in imupipe's CSV form (see ``data/broad/README.md``).

    ``path`` is the trial prefix (``…/02_undisturbed_slow_rotation_B``) or either of its
    files; ``.imu.csv``/``.truth.csv`` or their ``.gz`` versions are found next to it.
    Returns ``t_ns`` (n,) int64, ``accel`` [m/s²], ``gyro`` [rad/s], ``mag`` [µT] (n, 3),
    ``quat`` (n, 4) ENU truth (NaN where tracking was lost), ``movement`` (n,) bool.
    """
    imu_path = _resolve(path, "imu")
    truth_path = _resolve(path, "truth")
    names, t, data = _read_columns(imu_path)
    col = {n: i for i, n in enumerate(names)}

    def vec(field: str) -> np.ndarray:
        try:
            idx = [col[f"{field}_{c}"] for c in "xyz"]
        except KeyError as exc:
            raise ValueError(f"{imu_path}: missing column {exc.args[0]!r}") from None
        return np.ascontiguousarray(data[:, idx])

    tnames, tt, tdata = _read_columns(truth_path)
    tcol = {n: i for i, n in enumerate(tnames)}
    if len(tt) != len(t) or not np.array_equal(tt, t):
        raise ValueError(f"{truth_path}: t_ns differs from {imu_path}")
    try:
        quat = np.ascontiguousarray(tdata[:, [tcol[k] for k in ("q_w", "q_x", "q_y", "q_z")]])
        movement = tdata[:, tcol["movement"]] != 0
    except KeyError as exc:
        raise ValueError(f"{truth_path}: missing column {exc.args[0]!r}") from None
    return {
        "t_ns": t,
        "accel": vec("accel"),
        "gyro": vec("gyro"),
        "mag": vec("mag"),
        "quat": quat,
        "movement": movement,
    }
