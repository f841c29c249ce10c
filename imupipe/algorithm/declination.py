"""Magnetic declination (algorithm.md §2.6, §4.2).

Sign convention: **east positive** (a West declination is negative), true heading =
magnetic heading + declination. The thesis value for Bucaramanga, 7°41′38″ W, is
``-0.134283693 rad`` = ``-7.693888866330437°``.

Two placements:

* ``apply_to: mag`` (default, before DCM init): :func:`rotate_mag_about_up` turns every
  magnetometer vector right-handedly about the measured up (the normalised accel of the
  same sample) by the declination, so that I points to true north.
* ``apply_to: dcm`` (after propagation): :func:`rotate_dcm_world` rotates the world frame
  of the DCM about K so that the formula-1 yaw becomes ``yaw + declination`` (roll and
  pitch unchanged, exactly: the K column is untouched). The firmware itself does not
  rotate anything: it prints ``yaw - 0.134283693·180/π`` for both formulas and the
  unrotated DCM; :func:`add_declination_to_yaw` reproduces that (it is what the reference
  ``synth-a.expected-decl.csv`` and ``synth-a.console.txt`` contain).
"""

from __future__ import annotations

import datetime as _dt
import functools
import math
import numbers
import re

import numpy as np

__all__ = [
    "THESIS_DECLINATION_DEG",
    "THESIS_DECLINATION_RAD",
    "add_declination_to_yaw",
    "parse_declination",
    "rotate_dcm_world",
    "rotate_mag_about_up",
    "wmm_declination",
]

#: The firmware's ``MAGNETIC_DECLINATION`` (Bucaramanga, West), east-positive, radians.
THESIS_DECLINATION_RAD = -0.134283693
#: The same in degrees, computed as the firmware does (``x*180/M_PI``).
THESIS_DECLINATION_DEG = THESIS_DECLINATION_RAD * 180 / math.pi

# --------------------------------------------------------------------------- parsing

_HEMISPHERES = {"e": 1.0, "east": 1.0, "este": 1.0, "w": -1.0, "west": -1.0, "oeste": -1.0}
_HEMI_WORDS = "east|west|este|oeste|e|w"
_TRAIL = re.compile(rf"(?i)(?<![a-z])\s*({_HEMI_WORDS})\.?\s*$")
_LEAD = re.compile(rf"(?i)^\s*({_HEMI_WORDS})(?![a-z])\.?\s*")
_FLOAT = re.compile(r"(?i)[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:e[+-]?\d+)?\s*(?:°|degrees?|deg)?")
_NUM = r"(?:\d+(?:\.\d*)?|\.\d+)"
_DMS = re.compile(
    rf"""(?ix)
    (?P<d>{_NUM})\s*(?P<dm>°|degrees?|deg|d)?
    (?:[\s:]*(?P<m>{_NUM})\s*(?P<mm>'|minutes?|min|m)?
       (?:[\s:]*(?P<s>{_NUM})\s*(?P<sm>"|seconds?|sec|s)?)?
    )?
    """
)
_UNICODE = {
    "\u2212": "-",  # minus sign
    "\u2013": "-",  # en dash
    "\u2032": "'",  # prime
    "\u2019": "'",  # right single quote
    "\u00b4": "'",  # acute accent
    "\u2033": '"',  # double prime
    "\u201d": '"',  # right double quote
    "\u00ba": "°",  # masculine ordinal (Spanish keyboards: 7º41')
    "\u02da": "°",  # ring above
}


def parse_declination(value: float | str) -> float:
    """A declination in degrees, east positive, from a number or a string.

    Accepted: numbers (degrees, east positive), and strings such as ``"-7.6939"``,
    ``"7.6939W"``, ``"7.6939 West"``, ``'7°41\\'38" W'``, ``"7°41′38″W"``, ``"7º41'38''"``,
    ``"8 12 40 W"``, ``"8:12:40 W"``, ``"W 8°12.67'"``, ``"8d12m40s E"``. Hemisphere words:
    E/W, East/West (also Spanish Este/Oeste), before or after the value, any case; W is
    negative. A sign together with a hemisphere, minutes or seconds outside [0, 60), a
    magnitude over 180°, N/S, or anything else raises ValueError.
    """
    if isinstance(value, bool):
        raise ValueError(f"declination must be a number or a string, got {value!r}")
    if isinstance(value, numbers.Real):
        v = float(value)
        return _check_range(v, value)
    if not isinstance(value, str):
        raise ValueError(f"declination must be a number or a string, got {value!r}")
    s = value
    for k, v in _UNICODE.items():
        s = s.replace(k, v)
    s = s.replace("''", '"').strip()
    if not s:
        raise ValueError("empty declination string")
    hemi = None
    m = _TRAIL.search(s)
    if m and m.start() > 0:
        hemi = _HEMISPHERES[m.group(1).lower()]
        s = s[: m.start()].strip()
    m = _LEAD.match(s)
    if m:
        if hemi is not None:
            raise ValueError(f"declination {value!r} names two hemispheres")
        hemi = _HEMISPHERES[m.group(1).lower()]
        s = s[m.end() :].strip()
    sign = 1.0
    if s[:1] in "+-" and s:
        if hemi is not None:
            raise ValueError(
                f"declination {value!r} has both a sign and a hemisphere (E/W); use one"
            )
        if s[0] == "-":
            sign = -1.0
        s = s[1:].strip()
    if not s:
        raise ValueError(f"cannot read a declination from {value!r}")
    if _FLOAT.fullmatch(s):
        num = re.sub(r"(?i)\s*(°|degrees?|deg)$", "", s)
        deg = float(num)
    else:
        mm = _DMS.fullmatch(s)
        if not mm:
            raise ValueError(
                f"cannot read a declination from {value!r}; use e.g. -7.6939, "
                "'7.6939 W' or '7°41\\'38\" W'"
            )
        d, mi, se = mm.group("d"), mm.group("m"), mm.group("s")
        if mi is not None and "." in d:
            raise ValueError(f"declination {value!r}: fractional degrees with minutes")
        if se is not None and "." in mi:
            raise ValueError(f"declination {value!r}: fractional minutes with seconds")
        minutes = float(mi) if mi is not None else 0.0
        seconds = float(se) if se is not None else 0.0
        if not (0.0 <= minutes < 60.0 and 0.0 <= seconds < 60.0):
            raise ValueError(f"declination {value!r}: minutes and seconds must be below 60")
        deg = float(d) + minutes / 60.0 + seconds / 3600.0
    result = sign * deg * (hemi if hemi is not None else 1.0)
    return _check_range(result, value)


def _check_range(v: float, original) -> float:
    if not math.isfinite(v) or abs(v) > 180.0:
        raise ValueError(f"declination {original!r} is not a finite angle within ±180°")
    return v + 0.0  # no negative zero


# --------------------------------------------------------------------------- rotations


def rotate_mag_about_up(mag, accel, degrees) -> np.ndarray:
    """Rotate each magnetometer vector right-handedly about up by ``degrees`` (§4.2).

    ``mag``, ``accel``: ``(n, 3)`` (or ``(3,)``); up is ``accel`` normalised per sample.
    ``degrees``: the east-positive declination (scalar or ``(n,)``). Rodrigues:
    ``v' = v cos δ + (k × v) sin δ + k (k·v)(1 − cos δ)``. Rows whose accel is zero or not
    finite cannot be rotated and come out NaN (so downstream stages skip that sample's
    magnetometer); NaN mag rows stay NaN.
    """
    v = np.asarray(mag, dtype=np.float64)
    a = np.asarray(accel, dtype=np.float64)
    single = v.shape == (3,)
    v2 = v.reshape(-1, 3)
    a2 = a.reshape(-1, 3)
    if v2.shape != a2.shape:
        raise ValueError(f"mag and accel must have the same shape, got {v.shape}, {a.shape}")
    delta = np.radians(np.asarray(degrees, dtype=np.float64))
    if delta.ndim:
        delta = delta.reshape(-1, 1)
    # Term by term, into as few arrays as possible, with the operations of
    # ``v*c + (k×v)*s + k*(k·v)*(1-c)`` (np.cross's, _row_dot's) in the same order; an
    # (n, 1) column is applied column by column, which numpy does much faster than
    # broadcasting it over (n, 3).
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        n2 = _row_dot(a2, a2)
        root = np.sqrt(n2)
        k = np.empty_like(a2)
        for j in range(3):
            np.divide(a2[:, j], root, out=k[:, j])
        c = np.cos(delta)
        s = np.sin(delta)
        kdv = _row_dot(k, v2)
        out = _cross(k, v2, np.empty_like(v2))
        out *= s
        out += v2 * c
        along = np.empty_like(k)
        for j in range(3):
            np.multiply(k[:, j], kdv, out=along[:, j])
        along *= 1.0 - c
        out += along
        # rows whose up is zero or not finite: usually none, which min and max tell
        if len(n2) and not (n2.min() > 0.0 and np.isfinite(n2.max())):
            out[~(np.isfinite(n2) & (n2 > 0.0))] = np.nan
    return out[0] if single else out


def _row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise ``a · b`` of ``(n, 3)`` arrays, summed in one fixed order,
    ``(a0*b0 + a2*b2) + a1*b1``, whatever the arrays' memory layout.

    Why not ``np.einsum("ij,ij->i")``, which this replaced: einsum's order depends on the
    layout (C-contiguous rows: the order above; Fortran order or a transposed view:
    ``(a0*b0 + a1*b1) + a2*b2``), so the same samples came out with a different last bit
    when an upstream stage handed over another layout (30 % of rows on random data). The
    order kept is the one einsum used on the C-contiguous arrays the stages make, so every
    output stays as it was (tests/algorithm/test_angles_declination.py)."""
    out = a[:, 0] * b[:, 0]
    out += a[:, 2] * b[:, 2]
    out += a[:, 1] * b[:, 1]
    return out


def _cross(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Row-wise ``a × b`` into ``out`` (``(n, 3)``), evaluated exactly as ``np.cross``
    (``a1*b2 - a2*b1``, ...), without its copies of both inputs."""
    tmp = np.empty(len(a))
    for i, j, m in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        np.multiply(a[:, j], b[:, m], out=out[:, i])
        np.multiply(a[:, m], b[:, j], out=tmp)
        out[:, i] -= tmp
    return out


def rotate_dcm_world(dcm, degrees) -> np.ndarray:
    """Rotate the DCM's world frame about K by the east-positive declination (§4.2,
    ``apply_to: dcm``): ``DCM' = DCM · Rz(δ)``, i.e. ``I' = I cos δ + J sin δ``,
    ``J' = J cos δ − I sin δ``, ``K' = K``.

    The formula-1 yaw of the result is ``yaw + degrees`` (wrapped to ±180° by atan2),
    roll and pitch are unchanged (exactly: K is untouched). Formula 2, which also reads
    the I and J columns, may land on its other branch. ``dcm``: ``(n, 3, 3)`` or
    ``(3, 3)``; ``degrees``: scalar or ``(n,)``. NaN rows stay NaN.
    """
    d = np.asarray(dcm, dtype=np.float64)
    single = d.shape == (3, 3)
    d3 = d.reshape(-1, 3, 3)
    delta = np.radians(np.asarray(degrees, dtype=np.float64))
    c = np.cos(delta)
    s = np.sin(delta)
    if np.ndim(delta):
        c = c.reshape(-1, 1)
        s = s.reshape(-1, 1)
    i_col = d3[:, :, 0]
    j_col = d3[:, :, 1]
    out = d3.copy()
    out[:, :, 0] = i_col * c + j_col * s
    out[:, :, 1] = j_col * c - i_col * s
    return out[0] if single else out


def add_declination_to_yaw(angles, degrees, *, wrap: bool = False) -> np.ndarray:
    """The firmware's placement: ``yaw + degrees`` on an ``(n, 3)`` roll/pitch/yaw array
    (formula 1 or 2), DCM untouched. Not wrapped (the firmware prints e.g. −185.3) unless
    ``wrap=True`` (then into [−180, 180))."""
    a = np.array(angles, dtype=np.float64, copy=True)
    a[..., 2] = a[..., 2] + np.asarray(degrees, dtype=np.float64)
    if wrap:
        a[..., 2] = (a[..., 2] + 180.0) % 360.0 - 180.0
    return a


# --------------------------------------------------------------------------- WMM


@functools.lru_cache(maxsize=8)
def _geomag(coefficients_year: int):
    from pygeomag import GeoMag

    return GeoMag(base_year=coefficients_year)


def wmm_declination(lat_deg: float, lon_deg: float, date, altitude_km: float = 0.0) -> float:
    """Declination (degrees, east positive) from the World Magnetic Model (beyond the
    thesis), via the optional package ``pygeomag``.

    ``date``: ``datetime.date``/``datetime.datetime``, an ISO date string
    (``"2024-05-01"``), or a decimal year (``2024.33``). ``altitude_km`` above the WGS-84
    ellipsoid. Raises ImportError if pygeomag is missing and ValueError outside the
    models' range (2010–2029) or for a bad position.
    """
    try:
        import pygeomag
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "wmm_declination needs the optional package 'pygeomag' (pip install pygeomag)"
        ) from exc
    if isinstance(date, str):
        try:
            date = _dt.date.fromisoformat(date.strip()[:10])
        except ValueError as exc:
            raise ValueError(f"wmm_declination: cannot read the date {date!r}") from exc
    if isinstance(date, _dt.date):
        year = float(pygeomag.decimal_year_from_date(date))
    elif isinstance(date, numbers.Real) and not isinstance(date, bool):
        year = float(date)
    else:
        raise ValueError(f"wmm_declination: date must be a date or a decimal year, got {date!r}")
    lat, lon, alt = float(lat_deg), float(lon_deg), float(altitude_km)
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise ValueError(f"wmm_declination: latitude {lat_deg!r} is not within ±90°")
    if not (math.isfinite(lon) and -180.0 <= lon <= 360.0):
        raise ValueError(f"wmm_declination: longitude {lon_deg!r} is not within ±180°")
    if lon > 180.0:
        lon -= 360.0
    if not math.isfinite(year) or not 2010.0 <= year < 2030.0:
        raise ValueError(f"wmm_declination: no World Magnetic Model for the year {year:.2f}")
    try:
        gm = _geomag(int(year))
        res = gm.calculate(glat=lat, glon=lon, alt=alt, time=year)
    except ValueError as exc:
        raise ValueError(f"wmm_declination: {exc}") from exc
    return float(res.d)
