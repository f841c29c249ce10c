"""Scalar steps shared by the DCM kernels (:mod:`.dcm`, :mod:`.robust`): one home each for
the Rodrigues rotation, the re-orthonormalisation and the DCM write-out.

The kernels are plain Python on flat sequences, run as is (``python`` backend) or compiled
by numba (``numba``). The helpers here are plain functions too; :func:`jitable` only
records them (:func:`imupipe._jit.jitable`), and the compiler wrapper registers them with
numba's ``register_jitable`` before the first compilation, the pattern
``formats/csv_kernels.py`` uses, so that a compiled kernel calls them as inlined numba
functions. Importing this module does not import numba (the Python path stays light).
"""

from __future__ import annotations

import math

from imupipe._jit import jitable

__all__ = [
    "atan2_small",
    "jitable",
    "orthonormalise",
    "rodrigues",
    "rotation_axis",
    "write_dcm",
]

#: Below this squared angle (0.05 rad) :func:`rotation_axis` uses the Taylor series of
#: sin and 1 − cos to four terms: the first term left out is below 1e-16 of the result.
_SERIES_MAX2 = 0.05 * 0.05


#: :func:`atan2_small` uses the series for ``|y/x|`` up to this: its first term left out,
#: ``r¹³/13``, is below 1e-16 of the result.
_ATAN_SERIES_MAX = 0.05


@jitable
def atan2_small(y, x):
    """``atan2(y, x)``; for a small angle (``x > 0``, ``|y| ≤ 0.05·x``, as the per-sample
    corrections of the robust kernel are) by the Taylor series of ``atan(y/x)``: exact to
    rounding and no libm call, which costs more than the rest of a correction step."""
    if x > 0.0 and abs(y) <= _ATAN_SERIES_MAX * x:
        r = y / x
        r2 = r * r
        tail = 1.0 / 7.0 - r2 * (1.0 / 9.0 - r2 / 11.0)
        return r * (1.0 - r2 * (1.0 / 3.0 - r2 * (0.2 - r2 * tail)))
    return math.atan2(y, x)


@jitable
def rotation_axis(rx, ry, rz):
    """Unit axis and ``(cos θ, sin θ, 1 − cos θ)`` of the rotation vector ``r`` (angle
    ``θ = |r|``). A zero (or non-finite) ``r`` gives the identity ``(0, 0, 0, 1, 0, 0)``,
    which :func:`rodrigues` applies as an exact no-op."""
    th2 = rx * rx + ry * ry + rz * rz
    if th2 > 0.0 and math.isfinite(th2):
        th = math.sqrt(th2)
        q = 1.0 / th
        if th2 < _SERIES_MAX2:  # Taylor series: exact to rounding here, and no libm calls
            omc = th2 * (0.5 - th2 * (1.0 / 24.0 - th2 * (1.0 / 720.0 - th2 * (1.0 / 40320.0))))
            s = th * (1.0 - th2 * (1.0 / 6.0 - th2 * (1.0 / 120.0 - th2 * (1.0 / 5040.0))))
            return q * rx, q * ry, q * rz, 1.0 - omc, s, omc
        c = math.cos(th)
        return q * rx, q * ry, q * rz, c, math.sin(th), 1.0 - c
    return 0.0, 0.0, 0.0, 1.0, 0.0, 0.0


@jitable
def rodrigues(ux, uy, uz, c, s, omc, vx, vy, vz):
    """``v`` rotated about the unit axis ``u`` (Rodrigues' formula,
    ``v·cos θ + (u × v)·sin θ + u (u·v)(1 − cos θ)``); see :func:`rotation_axis`."""
    d = (ux * vx + uy * vy + uz * vz) * omc
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    return vx * c + cx * s + ux * d, vy * c + cy * s + uy * d, vz * c + cz * s + uz * d


@jitable
def orthonormalise(ix, iy, iz, kx, ky, kz):
    """``K ← K/|K|``, ``I ← normalise(I − (I·K) K)``. Returns ``(ok, I, K)``; ``ok`` is
    False (and the input returned) when either norm is zero or not finite."""
    n2 = kx * kx + ky * ky + kz * kz
    if not (n2 > 0.0 and math.isfinite(n2)):
        return False, ix, iy, iz, kx, ky, kz
    s = 1.0 / math.sqrt(n2)
    nkx = s * kx
    nky = s * ky
    nkz = s * kz
    d = ix * nkx + iy * nky + iz * nkz
    nix = ix - d * nkx
    niy = iy - d * nky
    niz = iz - d * nkz
    n2i = nix * nix + niy * niy + niz * niz
    if not (n2i > 1e-12 and math.isfinite(n2i)):
        return False, ix, iy, iz, kx, ky, kz
    s = 1.0 / math.sqrt(n2i)
    return True, s * nix, s * niy, s * niz, nkx, nky, nkz


@jitable
def write_dcm(out, o, ix, iy, iz, jx, jy, jz, kx, ky, kz):
    """Store the DCM with columns I, J, K row-major at ``out[o : o + 9]``."""
    out[o] = ix
    out[o + 1] = jx
    out[o + 2] = kx
    out[o + 3] = iy
    out[o + 4] = jy
    out[o + 5] = ky
    out[o + 6] = iz
    out[o + 7] = jz
    out[o + 8] = kz
