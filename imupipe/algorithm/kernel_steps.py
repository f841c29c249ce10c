"""Scalar steps shared by the DCM kernels (:mod:`.dcm`, :mod:`.robust`): one home each for
the Rodrigues rotation, the re-orthonormalisation and the DCM write-out.

The kernels are plain Python on flat sequences, run as is (``python`` backend) or compiled
by numba (``numba``). The helpers here are plain functions too; :func:`jitable` only
records them, and :func:`register_jitables` (called by the compiler wrapper before the
first compilation) registers them with numba's ``register_jitable``, the pattern
``formats/csv_kernels.py`` uses, so that a compiled kernel calls them as inlined numba
functions. Importing this module does not import numba (the Python path stays light).
"""

from __future__ import annotations

import math

__all__ = [
    "jitable",
    "orthonormalise",
    "register_jitables",
    "rodrigues",
    "rotation_axis",
    "write_dcm",
]

_PENDING: list = []
#: Below this squared angle (0.05 rad) :func:`rotation_axis` uses the Taylor series of
#: sin and 1 − cos to four terms: the first term left out is below 1e-16 of the result.
_SERIES_MAX2 = 0.05 * 0.05
_REGISTERED: set = set()


def jitable(func):
    """Mark ``func`` as a helper the numba kernels may call (registered lazily)."""
    _PENDING.append(func)
    return func


def register_jitables() -> None:
    """Register every :func:`jitable` helper with numba (idempotent)."""
    from numba.extending import register_jitable

    for func in _PENDING:
        if func not in _REGISTERED:
            # inlined at numba-IR level: a call per step (tuples returned through memory)
            # would cost more than most steps themselves
            register_jitable(inline="always")(func)
            _REGISTERED.add(func)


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
