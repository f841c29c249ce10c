"""Units of the canonical fields and conversions between them.

A unit belongs to a *dimension*; conversion is a pure scale factor within a
dimension. ``lsb`` (raw counts) and ``au`` (arbitrary units) convert to nothing:
turning counts into physics needs a calibration, which is the ``scale`` stage's job.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

STANDARD_GRAVITY = 9.80665  # m/s^2 per g (CGPM 1901)

# unit -> (dimension, factor to the dimension's SI base unit)
_UNITS: dict[str, tuple[str, float]] = {
    "g": ("acceleration", STANDARD_GRAVITY),
    "m/s^2": ("acceleration", 1.0),
    "deg/s": ("angular_rate", math.pi / 180.0),
    "rad/s": ("angular_rate", 1.0),
    "gauss": ("magnetic_field", 1e-4),
    "uT": ("magnetic_field", 1e-6),
    "T": ("magnetic_field", 1.0),
    "degC": ("temperature", 1.0),
    "deg": ("angle", math.pi / 180.0),
    "rad": ("angle", 1.0),
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "us": ("time", 1e-6),
    "ns": ("time", 1e-9),
}

#: Units that are not physical: no conversion to or from them exists.
OPAQUE_UNITS = frozenset({"lsb", "au", "1"})

#: Time units accepted for a foreign CSV's time column, as nanoseconds per unit.
TIME_UNITS_NS = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}


def units_like(unit: str) -> list[str]:
    """Every unit of ``unit``'s dimension (``[unit]`` for an opaque one)."""
    dim = dimension(unit)
    return [u for u, (d, _) in _UNITS.items() if d == dim] if dim else [unit]


def known_units() -> list[str]:
    return sorted([*_UNITS, *OPAQUE_UNITS])


def dimension(unit: str) -> str | None:
    entry = _UNITS.get(unit)
    return entry[0] if entry else None


def can_convert(src: str, dst: str) -> bool:
    if src == dst:
        return True
    a, b = _UNITS.get(src), _UNITS.get(dst)
    return a is not None and b is not None and a[0] == b[0]


def factor(src: str, dst: str) -> float:
    """The number to multiply a value in ``src`` by to get it in ``dst``."""
    if src == dst:
        return 1.0
    if not can_convert(src, dst):
        raise ValueError(f"cannot convert {src!r} to {dst!r}")
    return _UNITS[src][1] / _UNITS[dst][1]


def convert(values: Any, src: str, dst: str) -> np.ndarray:
    """``values`` in ``src`` converted to ``dst`` (float64).

    One multiplication or division, chosen so that a round trip through the SI unit is
    exact up to one rounding each way (~1e-16 relative): towards SI multiply by the
    source's factor, from SI divide by the target's, else multiply by their ratio.
    """
    arr = np.asarray(values, dtype=np.float64)
    if src == dst:
        return arr
    if not can_convert(src, dst):
        raise ValueError(f"cannot convert {src!r} to {dst!r}")
    f_from, f_to = _UNITS[src][1], _UNITS[dst][1]
    if f_to == 1.0:
        return arr * f_from
    if f_from == 1.0:
        return arr / f_to
    return arr * (f_from / f_to)
