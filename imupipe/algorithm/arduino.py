"""Arduino ``Print::printFloat`` (``Serial.print(float, digits)``), reproduced exactly.

The Arduino core prints a float like this (``Print.cpp``)::

    if (isnan(number)) return print("nan");
    if (isinf(number)) return print("inf");          // also for -inf: no sign
    if (number > 4294967040.0) return print("ovf");
    if (number < -4294967040.0) return print("ovf");
    if (number < 0.0) { print('-'); number = -number; }   // -0.0 is not < 0
    double rounding = 0.5;
    for (i = 0; i < digits; ++i) rounding /= 10.0;
    number += rounding;
    unsigned long int_part = (unsigned long)number;
    double remainder = number - (double)int_part;
    print(int_part);
    if (digits > 0) print('.');
    while (digits-- > 0) {
        remainder *= 10.0;
        unsigned int toPrint = (unsigned int)remainder;
        print(toPrint);
        remainder -= toPrint;
    }

So it rounds by adding ``0.5·10^-digits`` and truncating, prints a minus sign for
every negative value (``-0.001`` at 2 digits prints ``-0.00``), and extracts the digits
one at a time by repeated ``×10``, which in binary floating point is not the same as
correct decimal rounding (e.g. ``0.125`` at 2 digits prints ``0.13``).

On the AVR (ATmega328) ``double`` is a 32-bit float. The reference console file of the
project (``synth-a.console.txt``) was, however, produced with this algorithm carried out
in **64-bit** arithmetic: every one of its 900 ten-decimal DCM entries matches the
float64 computation and 300 lines differ under float32. Hence the default here is
float64; ``float32=True`` emulates the real AVR (value and every intermediate rounded to
float32), for comparing against logs captured from a device.
"""

from __future__ import annotations

import numpy as np

__all__ = ["OVF_LIMIT", "arduino_float", "arduino_float_array"]

#: ``Print::printFloat`` prints ``ovf`` beyond this magnitude (2**32 - 256).
OVF_LIMIT = 4294967040.0


def arduino_float(x: float, digits: int = 2, *, float32: bool = False) -> str:
    """Format ``x`` exactly as Arduino ``Serial.print(x, digits)`` does.

    ``float32=False`` (default) carries the algorithm out in float64, as the reference
    console output does; ``float32=True`` emulates the AVR, whose ``double`` is 32-bit.
    """
    digits = _check_digits(digits)
    f = np.float32 if float32 else np.float64
    with np.errstate(over="ignore", invalid="ignore"):
        number = f(x)
        if np.isnan(number):
            return "nan"
        if np.isinf(number):
            return "inf"
        if number > f(OVF_LIMIT) or number < f(-OVF_LIMIT):
            return "ovf"
        sign = ""
        if number < f(0.0):
            sign = "-"
            number = -number
        rounding = f(0.5)
        for _ in range(digits):
            rounding = f(rounding / f(10.0))
        number = f(number + rounding)
        int_part = int(number)  # truncation, as the C cast to unsigned long
        remainder = f(number - f(int_part))
        out = [sign, str(int_part)]
        if digits > 0:
            out.append(".")
        for _ in range(digits):
            remainder = f(remainder * f(10.0))
            to_print = int(remainder)
            out.append(str(to_print))
            remainder = f(remainder - f(to_print))
    return "".join(out)


def arduino_float_array(x, digits: int = 2, *, float32: bool = False) -> list[str]:
    """Vectorised :func:`arduino_float`: the same strings for every element of ``x``.

    Returns a flat list (in C order) of ``x.size`` strings. Every intermediate step is
    the same IEEE operation as in the scalar version, so the results are identical.
    """
    digits = _check_digits(digits)
    dt = np.float32 if float32 else np.float64
    with np.errstate(over="ignore", invalid="ignore"):
        v = np.asarray(x, dtype=dt).reshape(-1)
        nan = np.isnan(v)
        inf = np.isinf(v)
        ovf = ~nan & ~inf & ((v > dt(OVF_LIMIT)) | (v < dt(-OVF_LIMIT)))
        special = nan | inf | ovf
        neg = v < dt(0.0)
        number = np.where(special, dt(0.0), np.where(neg, -v, v)).astype(dt)
        rounding = dt(0.5)
        for _ in range(digits):
            rounding = dt(rounding / dt(10.0))
        number = (number + rounding).astype(dt)
        int_part = np.trunc(number).astype(np.uint64)
        remainder = (number - int_part.astype(dt)).astype(dt)
        digit_cols = []
        for _ in range(digits):
            remainder = (remainder * dt(10.0)).astype(dt)
            d = np.trunc(remainder).astype(np.uint64)
            digit_cols.append(d)
            remainder = (remainder - d.astype(dt)).astype(dt)
    if digits:
        dmat = np.stack(digit_cols, axis=1)
        if (dmat > 9).any():  # cannot happen for remainders in [0, 1); keep it exact anyway
            frac = ["".join(str(int(c)) for c in row) for row in dmat.tolist()]
        else:
            frac = (
                (dmat.astype(np.uint8) + ord("0")).view(f"S{digits}").reshape(-1).astype(str)
            ).tolist()
    ints = int_part.tolist()
    out: list[str] = []
    for i in range(v.size):
        if special[i]:
            out.append("nan" if nan[i] else ("inf" if inf[i] else "ovf"))
            continue
        s = ("-" if neg[i] else "") + str(ints[i])
        if digits:
            s += "." + frac[i]
        out.append(s)
    return out


def _check_digits(digits: int) -> int:
    d = int(digits)
    if d != digits or not 0 <= d <= 255:
        raise ValueError(f"digits must be an integer 0..255 (uint8_t), got {digits!r}")
    return d
