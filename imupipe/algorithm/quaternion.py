"""Quaternions (scalar first), rotation matrices and the NWU/ENU world frames, row-wise
on numpy arrays: the one home of this maths.

Used by the peer estimators (imupipe.algorithm.peers), the BROAD evaluation
(imupipe.evaluation.broad), the ROS orientation fields (imupipe.formats.ros_codec) and
the transforms written for Foxglove (imupipe.formats.transforms).
"""

from __future__ import annotations

import numpy as np

from imupipe._jit import jit_kernel, numba_started

__all__ = [
    "ENU_TO_NWU",
    "dcm_nwu_from_quat_enu",
    "quat_enu_from_dcm_nwu",
    "quat_from_rotmat",
    "quat_mul",
    "rotmat_from_quat",
]

#: NWU coordinates from ENU coordinates (``v_nwu = ENU_TO_NWU · v_enu``): north = y_enu,
#: west = −x_enu, up = z_enu. imupipe's DCM is NWU; ROS (REP-103) and BROAD are ENU.
ENU_TO_NWU = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# column i of ENU_TO_NWU has one non-zero, ±1, in row k: (k, sign) per column
_ENU_TO_NWU_PERM = tuple(
    (int(np.flatnonzero(c)[0]), float(c[np.flatnonzero(c)[0]])) for c in ENU_TO_NWU.T
)


def quat_mul(q1, q2) -> np.ndarray:
    """Hamilton product ``q1 ⊗ q2`` (scalar first), row-wise; either may be a single
    quaternion ``(4,)``."""
    a = np.asarray(q1, dtype=np.float64)
    b = np.asarray(q2, dtype=np.float64)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def rotmat_from_quat(q) -> np.ndarray:
    """Rotation matrix ``R`` with ``R·v = q ⊗ v ⊗ q*`` (q normalised first); ``(..., 4)`` →
    ``(..., 3, 3)``. NaN quaternions give NaN matrices."""
    q = np.asarray(q, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty((*q.shape[:-1], 3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_from_rotmat(r) -> np.ndarray:
    """Unit quaternion (scalar first, ``w ≥ 0``) of rotation matrices ``(..., 3, 3)``
    (Shepperd's method: the largest of the four diagonal combinations, so it is accurate
    for every rotation). NaN matrices give NaN quaternions."""
    r = np.asarray(r, dtype=np.float64)
    shape = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    n = len(m)
    q = np.full((n, 4), np.nan)
    ok = np.isfinite(m.reshape(n, 9)).all(axis=1)
    a = m[ok]
    out = np.empty((len(a), 4))
    if numba_started() and len(a):  # numba runs anyway: the cases row by row, same maths
        jit_kernel(_shepperd_rows)(np.ascontiguousarray(a), out)
        case = np.empty(0, np.int64)
    else:
        r00, r11, r22 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2]
        case = np.argmax(np.stack([r00 + r11 + r22, r00, r11, r22], axis=1), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        for c in range(4 if len(case) else 0):
            sel = case == c
            if not sel.any():
                continue
            b = a[sel]
            if c == 0:  # w largest
                t = np.sqrt(1.0 + b[:, 0, 0] + b[:, 1, 1] + b[:, 2, 2]) * 2.0  # 4w
                w, x = 0.25 * t, (b[:, 2, 1] - b[:, 1, 2]) / t
                y, z = (b[:, 0, 2] - b[:, 2, 0]) / t, (b[:, 1, 0] - b[:, 0, 1]) / t
            elif c == 1:  # x largest
                t = np.sqrt(1.0 + b[:, 0, 0] - b[:, 1, 1] - b[:, 2, 2]) * 2.0  # 4x
                w, x = (b[:, 2, 1] - b[:, 1, 2]) / t, 0.25 * t
                y, z = (b[:, 0, 1] + b[:, 1, 0]) / t, (b[:, 0, 2] + b[:, 2, 0]) / t
            elif c == 2:  # y largest
                t = np.sqrt(1.0 - b[:, 0, 0] + b[:, 1, 1] - b[:, 2, 2]) * 2.0  # 4y
                w, x = (b[:, 0, 2] - b[:, 2, 0]) / t, (b[:, 0, 1] + b[:, 1, 0]) / t
                y, z = 0.25 * t, (b[:, 1, 2] + b[:, 2, 1]) / t
            else:  # z largest
                t = np.sqrt(1.0 - b[:, 0, 0] - b[:, 1, 1] + b[:, 2, 2]) * 2.0  # 4z
                w, x = (b[:, 1, 0] - b[:, 0, 1]) / t, (b[:, 0, 2] + b[:, 2, 0]) / t
                y, z = (b[:, 1, 2] + b[:, 2, 1]) / t, 0.25 * t
            out[sel] = np.stack([w, x, y, z], axis=1)
        out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1.0
    q[ok] = out
    return q.reshape(*shape, 4)


def _shepperd_rows(a, out):  # pragma: no cover - numba
    """:func:`quat_from_rotmat`'s four cases, row by row (before the normalisation):
    the same operations in the same order as the array version, so the same bits."""
    for i in range(a.shape[0]):
        r00, r11, r22 = a[i, 0, 0], a[i, 1, 1], a[i, 2, 2]
        c, best = 0, r00 + r11 + r22  # np.argmax: the first of equal maxima
        if r00 > best:
            c, best = 1, r00
        if r11 > best:
            c, best = 2, r11
        if r22 > best:
            c = 3
        if c == 0:
            t = np.sqrt(1.0 + a[i, 0, 0] + a[i, 1, 1] + a[i, 2, 2]) * 2.0
            out[i, 0] = 0.25 * t
            out[i, 1] = (a[i, 2, 1] - a[i, 1, 2]) / t
            out[i, 2] = (a[i, 0, 2] - a[i, 2, 0]) / t
            out[i, 3] = (a[i, 1, 0] - a[i, 0, 1]) / t
        elif c == 1:
            t = np.sqrt(1.0 + a[i, 0, 0] - a[i, 1, 1] - a[i, 2, 2]) * 2.0
            out[i, 0] = (a[i, 2, 1] - a[i, 1, 2]) / t
            out[i, 1] = 0.25 * t
            out[i, 2] = (a[i, 0, 1] + a[i, 1, 0]) / t
            out[i, 3] = (a[i, 0, 2] + a[i, 2, 0]) / t
        elif c == 2:
            t = np.sqrt(1.0 - a[i, 0, 0] + a[i, 1, 1] - a[i, 2, 2]) * 2.0
            out[i, 0] = (a[i, 0, 2] - a[i, 2, 0]) / t
            out[i, 1] = (a[i, 0, 1] + a[i, 1, 0]) / t
            out[i, 2] = 0.25 * t
            out[i, 3] = (a[i, 1, 2] + a[i, 2, 1]) / t
        else:
            t = np.sqrt(1.0 - a[i, 0, 0] - a[i, 1, 1] + a[i, 2, 2]) * 2.0
            out[i, 0] = (a[i, 1, 0] - a[i, 0, 1]) / t
            out[i, 1] = (a[i, 0, 2] + a[i, 2, 0]) / t
            out[i, 2] = (a[i, 1, 2] + a[i, 2, 1]) / t
            out[i, 3] = 0.25 * t


def quat_enu_from_dcm_nwu(dcm) -> np.ndarray:
    """imupipe DCMs ``(..., 3, 3)`` (``v_body = DCM · v_nwu``) → quaternions (scalar
    first) of the body relative to ENU (``v_enu = q ⊗ v_body ⊗ q*``, as ROS and BROAD
    have them): ``R(q) = ENU_TO_NWUᵀ · DCMᵀ``. Non-finite rows give NaN."""
    d = np.asarray(dcm, dtype=np.float64)
    if d.size and (d != 0).all():
        # ENU_TO_NWU is a signed permutation, so every element of the product is one
        # element of DCM, negated or not, plus zeros: exactly what the matmul gives
        # (the sign of a zero could differ, hence only without zeros), at a copy's cost
        r = np.empty_like(d)
        for i, (k, sign) in enumerate(_ENU_TO_NWU_PERM):
            r[..., i, :] = d[..., :, k] if sign > 0 else -d[..., :, k]
        return quat_from_rotmat(r)
    return quat_from_rotmat(ENU_TO_NWU.T @ np.swapaxes(d, -1, -2))


def dcm_nwu_from_quat_enu(q) -> np.ndarray:
    """The inverse of :func:`quat_enu_from_dcm_nwu`: body-to-ENU quaternions (scalar
    first, normalised here) → imupipe NWU DCMs, ``DCM = (ENU_TO_NWU · R(q))ᵀ``."""
    return np.swapaxes(ENU_TO_NWU @ rotmat_from_quat(q), -1, -2)
