"""Time cells of foreign CSVs to integer nanoseconds, exactly from their digits.

``1429446076.5849998`` (seconds, as ``mavlogdump --format csv`` writes them) is not a
float64: parsed as one and scaled, it comes out 120-256 ns off. Here the decimal
digits are scaled as integers (``Decimal``), so ``1429446076.5849998`` s is
``1429446076584999800`` ns, whatever the unit (s, ms, us, ns); digits below 1 ns are
rounded half to even. ISO 8601 date-times (``2024-03-01T12:00:00.123456789Z``, also
with a space for the ``T``, an offset like ``+02:00``, or none: UTC) are read with
their full fraction.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation

import numpy as np

from imupipe.errors import DataError

__all__ = ["parse_time_cell", "parse_times"]

_SCALE = {"s": 10**9, "ms": 10**6, "us": 10**3, "ns": 1}
_ISO = re.compile(
    r"^(\d{4}-\d{2}-\d{2})[T ](\d{2}:\d{2}(?::\d{2})?)(?:[.,](\d+))?"
    r"\s*(Z|[+-]\d{2}(?::?\d{2})?)?$"
)
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def parse_time_cell(cell: str, unit: str = "s") -> int:
    """One time cell (a decimal number in ``unit``, or an ISO 8601 date-time) -> ns.

    Raises ValueError for anything else."""
    text = cell.strip()
    try:
        d = Decimal(text)
    except InvalidOperation:
        return _iso_ns(text)
    if not d.is_finite():
        raise ValueError(f"{cell!r} is not a time")
    return int((d * _SCALE[unit]).to_integral_value(rounding=ROUND_HALF_EVEN))


def _iso_ns(text: str) -> int:
    m = _ISO.match(text)
    if m is None:
        raise ValueError(f"{text!r} is neither a number nor an ISO 8601 date-time")
    date, clock, frac, tz = m.groups()
    if len(clock) == 5:
        clock += ":00"
    if tz is None or tz == "Z":
        tz = "+00:00"
    elif len(tz) == 3:
        tz += ":00"
    elif ":" not in tz:
        tz = f"{tz[:3]}:{tz[3:]}"
    try:
        when = datetime.fromisoformat(f"{date}T{clock}{tz}")
    except ValueError as exc:
        raise ValueError(f"{text!r}: {exc}") from None
    delta = when - _EPOCH
    whole = (delta.days * 86400 + delta.seconds) * 10**9
    ns = 0
    if frac:
        digits = (frac + "0" * 9)[:9]
        ns = int(digits)
        if len(frac) > 9 and frac[9] >= "5":  # below 1 ns: round half up
            ns += 1
    return whole + ns


def parse_times(cells: np.ndarray, unit: str, path: str = "", first_line: int = 0) -> np.ndarray:
    """A column of time cells (strings) -> int64 ns; a bad cell is a DataError that
    names the file and line."""
    out = np.empty(len(cells), np.int64)
    for i, cell in enumerate(cells.tolist()):
        try:
            out[i] = parse_time_cell(cell, unit)
        except (ValueError, OverflowError) as exc:
            where = f"{path}:{first_line + i}: " if path else ""
            raise DataError(f"{where}time cell: {exc}") from None
    return out
