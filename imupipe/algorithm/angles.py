"""Angle extraction (algorithm.md §3, §4.5): formula 1 → ``angles``, formula 2 →
``angles2``; roll, pitch, yaw in degrees.

Formula 1 (thesis figure 6)::

    pitch = asin(DCM[0][2])            (argument clipped to [-1, 1])
    roll  = atan2(-DCM[1][2], DCM[2][2])
    yaw   = atan2(-DCM[0][1], DCM[0][0])   (clockwise compass heading, east positive)

Formula 2 (annex F ``get_Tait_Bryan2``)::

    λ = atan2(DCM[2][1] - DCM[1][0], DCM[1][1] + DCM[2][0])
    σ = atan2(DCM[2][1] + DCM[1][0], DCM[1][1] - DCM[2][0])
    roll = (σ + λ)/2,  yaw = (σ - λ)/2
    pitch = atan2(DCM[0][2], cos(roll)·DCM[2][2] - sin(roll)·DCM[1][2])

Formula 2 often lands on the equivalent branch (roll ± 180°, pitch → ±180° − pitch,
yaw ± 180°); it is reported as computed. Radians become degrees as ``x · (180/π)``
(Python's ``math.degrees``). Past about 70° of pitch roll and yaw lose meaning (gimbal
lock, thesis §6). NaN DCM rows give NaN angles.

Backends: ``"numba"`` and ``"python"`` evaluate the same scalar code with the C library's
``asin``/``atan2``/``sin``/``cos`` and give identical results (those of the reference
vectors, bit for bit); ``"numpy"`` is vectorised numpy, fast without numba but it differs
in the last bit for a few percent of values (numpy has its own SIMD ``arctan2``).
``"auto"``: numba if available, else python.
"""

from __future__ import annotations

import math

import numpy as np

from .dcm import _jit, resolve_backend

__all__ = ["extract_angles", "formula1", "formula2"]


def _angles_loop(d, n, out1, out2, which):
    """``d``: flat DCMs (9 per row); ``out1``/``out2``: flat formula 1/2 angles (3 per
    row); ``which``: 1, 2, or 3 for both in one pass over ``d``."""
    r2d = 180.0 / math.pi
    for i in range(n):
        o = 9 * i
        if which != 2:
            s = d[o + 2]
            if s > 1.0:
                s = 1.0
            elif s < -1.0:
                s = -1.0
            pitch = math.asin(s)
            roll = math.atan2(-d[o + 5], d[o + 8])
            yaw = math.atan2(-d[o + 1], d[o])
            out1[3 * i] = roll * r2d
            out1[3 * i + 1] = pitch * r2d
            out1[3 * i + 2] = yaw * r2d
        if which != 1:
            lam = math.atan2(d[o + 7] - d[o + 3], d[o + 4] + d[o + 6])
            sig = math.atan2(d[o + 7] + d[o + 3], d[o + 4] - d[o + 6])
            roll = (sig + lam) / 2
            pitch = math.atan2(d[o + 2], math.cos(roll) * d[o + 8] - math.sin(roll) * d[o + 5])
            yaw = (sig - lam) / 2
            out2[3 * i] = roll * r2d
            out2[3 * i + 1] = pitch * r2d
            out2[3 * i + 2] = yaw * r2d


def _numpy_angles(d: np.ndarray, which: int) -> np.ndarray:
    r2d = 180.0 / math.pi
    with np.errstate(invalid="ignore"):
        if which == 1:
            pitch = np.arcsin(np.clip(d[:, 0, 2], -1.0, 1.0))
            roll = np.arctan2(-d[:, 1, 2], d[:, 2, 2])
            yaw = np.arctan2(-d[:, 0, 1], d[:, 0, 0])
        else:
            lam = np.arctan2(d[:, 2, 1] - d[:, 1, 0], d[:, 1, 1] + d[:, 2, 0])
            sig = np.arctan2(d[:, 2, 1] + d[:, 1, 0], d[:, 1, 1] - d[:, 2, 0])
            roll = (sig + lam) / 2
            pitch = np.arctan2(d[:, 0, 2], np.cos(roll) * d[:, 2, 2] - np.sin(roll) * d[:, 1, 2])
            yaw = (sig - lam) / 2
    return np.stack([roll * r2d, pitch * r2d, yaw * r2d], axis=1)


def _extract(dcm, which: int, backend: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Formula 1 and/or 2 (``which``: 1, 2 or 3 for both); an angle array for each asked
    for, None for the other."""
    d = np.ascontiguousarray(dcm, dtype=np.float64)
    single = d.shape == (3, 3)
    if single:
        d = d.reshape(1, 3, 3)
    if d.ndim != 3 or d.shape[1:] != (3, 3):
        raise ValueError(f"dcm must have shape (n, 3, 3) or (3, 3), got {d.shape}")
    n = len(d)
    if backend == "numpy":
        res = [_numpy_angles(d, k) if which & k else None for k in (1, 2)]
    else:
        sizes = [3 * n if which & k else 0 for k in (1, 2)]  # an unused output stays empty
        if resolve_backend(backend) == "numba":
            out1, out2 = np.empty(sizes[0]), np.empty(sizes[1])
            _jit(_angles_loop)(d.reshape(-1), n, out1, out2, which)
        else:
            l1, l2 = [0.0] * sizes[0], [0.0] * sizes[1]
            _angles_loop(d.reshape(-1).tolist(), n, l1, l2, which)
            out1, out2 = np.array(l1, dtype=np.float64), np.array(l2, dtype=np.float64)
        res = [o.reshape(n, 3) if which & k else None for k, o in ((1, out1), (2, out2))]
    if single:
        res = [None if r is None else r[0] for r in res]
    return res[0], res[1]


def formula1(dcm, *, backend: str = "auto") -> np.ndarray:
    """Formula 1 roll, pitch, yaw (degrees): ``(n, 3)`` from ``(n, 3, 3)``."""
    return _extract(dcm, 1, backend)[0]


def formula2(dcm, *, backend: str = "auto") -> np.ndarray:
    """Formula 2 roll, pitch, yaw (degrees), branch as computed: ``(n, 3)``."""
    return _extract(dcm, 2, backend)[1]


def extract_angles(dcm, *, backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """``(angles, angles2)``: formula 1 and formula 2, in one pass over the DCMs."""
    return _extract(dcm, 3, backend)
