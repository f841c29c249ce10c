"""Quaternions (scalar first) and rotation matrices, row-wise on numpy arrays.

Shared by the peer estimators (imupipe.algorithm.peers) and the BROAD evaluation
(imupipe.evaluation.broad).
"""

from __future__ import annotations

import numpy as np

__all__ = ["quat_from_rotmat", "quat_mul", "rotmat_from_quat"]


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
    m = m[ok]
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    out = np.empty((len(m), 4))
    # case 0: w largest
    s = k == 0
    if s.any():
        t = np.sqrt(1.0 + tr[s]) * 2
        out[s] = np.stack(
            [
                0.25 * t,
                (m[s, 2, 1] - m[s, 1, 2]) / t,
                (m[s, 0, 2] - m[s, 2, 0]) / t,
                (m[s, 1, 0] - m[s, 0, 1]) / t,
            ],
            axis=1,
        )
    for axis in (1, 2, 3):
        s = k == axis
        if not s.any():
            continue
        i = axis - 1
        j = (i + 1) % 3
        kk = (i + 2) % 3
        t = np.sqrt(1.0 + m[s, i, i] - m[s, j, j] - m[s, kk, kk]) * 2
        v = np.empty((int(s.sum()), 4))
        v[:, 0] = (m[s, kk, j] - m[s, j, kk]) / t
        v[:, 1 + i] = 0.25 * t
        v[:, 1 + j] = (m[s, j, i] + m[s, i, j]) / t
        v[:, 1 + kk] = (m[s, kk, i] + m[s, i, kk]) / t
        out[s] = v
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1.0
    q[ok] = out
    return q.reshape(*shape, 4)
