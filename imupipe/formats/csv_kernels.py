"""Compiled CSV row formatting: Python's ``repr()`` of float64 and ``str()`` of int64,
written straight into a byte buffer by one numba kernel that releases the GIL.

Why: writing the text is the largest cost of a CSV → CSV run (a million orientation rows
are 16 million numbers). orjson formats fast but holds the GIL, so it cannot overlap the
pipeline's own work; this kernel runs on the CSV sink's writer thread while the main
thread computes the next batch, and on a second core the formatting is almost free.

Floats are printed exactly as ``repr(float)`` prints them: the shortest digits that read
back to the same double (found with Ryū, Ulf Adams, "Ryū: fast float-to-string
conversion", PLDI 2018, here in its portable 64-bit form; the power-of-5 tables are
computed exactly with Python integers at import), laid out by CPython's rules (fixed
notation for 1e-4 <= |x| < 1e16 with at least one decimal, otherwise ``d.ddde±XX``;
``nan``, ``inf``, ``-inf``, ``-0.0``). tests/formats/test_csv_kernels.py compares it with
``repr`` on millions of doubles, edge cases included.

Imported only on the compiled path (it imports numba at import time).
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

__all__ = ["MAX_FLOAT_CHARS", "MAX_INT_CHARS", "format_rows_kernel", "ryu_tables"]

#: the longest ``repr`` of a float64 (``-2.2250738585072014e-308``) and ``str`` of an int64
MAX_FLOAT_CHARS = 24
MAX_INT_CHARS = 20

_POW5_INV_BITCOUNT = 125
_POW5_BITCOUNT = 125


def ryu_tables() -> tuple[np.ndarray, np.ndarray]:
    """Ryū's tables as (low, high) 64-bit words: ``inv[q] = ⌊2^(len(5^q) - 1 + 125) / 5^q⌋
    + 1`` for q < 342, and ``pow[i]`` = the top 125 bits of 5^i for i < 326."""
    mask = (1 << 64) - 1
    inv = np.zeros((342, 2), np.uint64)
    pow5 = np.zeros((326, 2), np.uint64)
    for i in range(342):
        p = 5**i
        v = (1 << (p.bit_length() - 1 + _POW5_INV_BITCOUNT)) // p + 1
        inv[i] = (v & mask, v >> 64)
    for i in range(326):
        p = 5**i
        shift = p.bit_length() - _POW5_BITCOUNT
        v = p >> shift if shift >= 0 else p << -shift
        pow5[i] = (v & mask, v >> 64)
    return inv, pow5


# The tables are module globals, which numba compiles in as constants: passing them as
# arguments down the helpers cost a reference-count update per call (~40 % of the time).
_INV, _POW5 = ryu_tables()

# numba types a mix of uint64 and int64 as float64: every constant below is a uint64.
_U0 = np.uint64(0)
_U1 = np.uint64(1)
_U2 = np.uint64(2)
_U4 = np.uint64(4)
_U5 = np.uint64(5)
_U10 = np.uint64(10)
_U50 = np.uint64(50)
_U100 = np.uint64(100)
_U32 = np.uint64(32)
_U64 = np.uint64(64)
_M32 = np.uint64(0xFFFFFFFF)
_M52 = np.uint64((1 << 52) - 1)
_HIDDEN = np.uint64(1 << 52)
_U52 = np.uint64(52)
_M11 = np.uint64(0x7FF)
_SIGN = np.uint64(63)
_ABS = np.uint64((1 << 63) - 1)


@register_jitable
def _umul128(a, b):
    """(low, high) 64-bit words of the 128-bit product a·b, from 32-bit halves."""
    a_lo = a & _M32
    a_hi = a >> _U32
    b_lo = b & _M32
    b_hi = b >> _U32
    b00 = a_lo * b_lo
    b01 = a_lo * b_hi
    b10 = a_hi * b_lo
    b11 = a_hi * b_hi
    mid1 = b10 + (b00 >> _U32)
    mid2 = b01 + (mid1 & _M32)
    high = b11 + (mid1 >> _U32) + (mid2 >> _U32)
    low = ((mid2 & _M32) << _U32) | (b00 & _M32)
    return low, high


@register_jitable
def _mul_shift64(m, mul_lo, mul_hi, j):
    """⌊m · mul / 2^j⌋ for a 128-bit ``mul``, 64 < j < 128."""
    low1, high1 = _umul128(m, mul_hi)
    _, high0 = _umul128(m, mul_lo)
    total = high0 + low1
    if total < high0:
        high1 += _U1
    dist = np.uint64(j - 64)
    if dist == _U0:
        return total
    return (high1 << (_U64 - dist)) | (total >> dist)


@register_jitable
def _pow5_factor(value):
    count = 0
    while value > _U0:
        q = value // _U5
        if value - _U5 * q != _U0:
            break
        value = q
        count += 1
    return count


@register_jitable
def _pow5bits(e):
    return ((e * 1217359) >> 19) + 1


@register_jitable
def _drop_digit(vr, vp, vm, last_removed, vr_trailing_zeros):
    """One digit off vr, vp, vm (the general case, tracking whether everything dropped
    from vr so far was zero)."""
    vr_trailing_zeros &= last_removed == _U0
    return vr // _U10, vp // _U10, vm // _U10, vr % _U10, vr_trailing_zeros


@register_jitable(inline="always")
def _interval(m2, e2, mm_shift):
    """Step 3 of Ryū: the interval ``[vm, vp]`` around ``vr = 4·m2``, scaled by 10^-e10.
    Returns (vr, vp, vm, e10, q)."""
    mv = _U4 * m2
    if e2 >= 0:
        q = ((e2 * 78913) >> 18) - (1 if e2 > 3 else 0)
        e10 = q
        shift = -e2 + q + _POW5_INV_BITCOUNT + _pow5bits(q) - 1
        lo = _INV[q, 0]
        hi = _INV[q, 1]
    else:
        q = ((-e2 * 732923) >> 20) - (1 if -e2 > 1 else 0)
        e10 = q + e2
        i = -e2 - q
        shift = q - (_pow5bits(i) - _POW5_BITCOUNT)
        lo = _POW5[i, 0]
        hi = _POW5[i, 1]
    vr = _mul_shift64(mv, lo, hi, shift)
    vp = _mul_shift64(mv + _U2, lo, hi, shift)
    vm = _mul_shift64(mv - _U1 - mm_shift, lo, hi, shift)
    return vr, vp, vm, e10, q


@register_jitable(inline="always")
def _dropped_digits_zero(m2, e2, q, mm_shift, even):
    """Are the digits the scaling dropped all zero? Only then can ties and bounds be
    exact. Returns (vm_trailing_zeros, vr_trailing_zeros, vp_decrement)."""
    mv = _U4 * m2
    vm_trailing_zeros = False
    vr_trailing_zeros = False
    vp_down = _U0
    if e2 >= 0:
        if q <= 21:
            if mv % _U5 == _U0:
                vr_trailing_zeros = _pow5_factor(mv) >= q
            elif even:
                vm_trailing_zeros = _pow5_factor(mv - _U1 - mm_shift) >= q
            elif _pow5_factor(mv + _U2) >= q:
                vp_down = _U1
    elif q <= 1:
        vr_trailing_zeros = True
        if even:
            vm_trailing_zeros = mm_shift == _U1
        else:
            vp_down = _U1
    elif q < 63:
        vr_trailing_zeros = (mv & ((_U1 << np.uint64(q)) - _U1)) == _U0
    return vm_trailing_zeros, vr_trailing_zeros, vp_down


@register_jitable(inline="always")
def _shortest_general(vr, vp, vm, vm_trailing_zeros, vr_trailing_zeros, even):
    """Step 4, the general case (rare): drop digits while tracking trailing zeros, for
    exact ties. Returns (digits, removed)."""
    removed = 0
    last_removed = _U0
    while vp // _U10 > vm // _U10:
        vm_trailing_zeros &= vm % _U10 == _U0
        vr, vp, vm, last_removed, vr_trailing_zeros = _drop_digit(
            vr, vp, vm, last_removed, vr_trailing_zeros
        )
        removed += 1
    if vm_trailing_zeros:
        while vm % _U10 == _U0:
            vr, vp, vm, last_removed, vr_trailing_zeros = _drop_digit(
                vr, vp, vm, last_removed, vr_trailing_zeros
            )
            removed += 1
    if vr_trailing_zeros and last_removed == _U5 and vr % _U2 == _U0:
        last_removed = _U4  # round half to even
    up = (vr == vm and (not even or not vm_trailing_zeros)) or last_removed >= _U5
    return vr + (_U1 if up else _U0), removed


@register_jitable(inline="always")
def _shortest_common(vr, vp, vm):
    """Step 4, the common case: no ties possible, drop digits two at a time first.
    Returns (digits, removed)."""
    removed = 0
    round_up = False
    if vp // _U100 > vm // _U100:
        round_up = vr % _U100 >= _U50
        vr //= _U100
        vp //= _U100
        vm //= _U100
        removed += 2
    while vp // _U10 > vm // _U10:
        round_up = vr % _U10 >= _U5
        vr //= _U10
        vp //= _U10
        vm //= _U10
        removed += 1
    return vr + (_U1 if (vr == vm or round_up) else _U0), removed


@register_jitable
def _shortest(bits):
    """Ryū's d2d: the shortest decimal ``digits · 10^exponent`` that reads back to the
    positive finite, non-zero double with these bits. Returns (digits, exponent).
    The steps follow ryu/d2d.c: decode, interval, trailing zeros, digit removal."""
    mantissa = bits & _M52
    exponent = np.int64((bits >> _U52) & _M11)
    if exponent == 0:
        e2 = 1 - 1023 - 52 - 2
        m2 = mantissa
    else:
        e2 = exponent - 1023 - 52 - 2
        m2 = _HIDDEN | mantissa
    even = (m2 & _U1) == _U0
    mm_shift = _U1 if (mantissa != _U0 or exponent <= 1) else _U0
    vr, vp, vm, e10, q = _interval(m2, e2, mm_shift)
    vm_trailing_zeros, vr_trailing_zeros, vp_down = _dropped_digits_zero(m2, e2, q, mm_shift, even)
    vp -= vp_down
    if vm_trailing_zeros or vr_trailing_zeros:
        output, removed = _shortest_general(vr, vp, vm, vm_trailing_zeros, vr_trailing_zeros, even)
    else:
        output, removed = _shortest_common(vr, vp, vm)
    return output, e10 + removed


#: "00", "01", ..., "99": two digits per division
_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), np.uint8).copy()
_POW10 = np.array([10**i for i in range(20)], np.uint64)


@register_jitable
def _write_digits(value, out, pos, count):
    """The ``count`` decimal digits of ``value`` (uint64) at ``out[pos:]``."""
    p = pos + count
    while value >= _U100:
        q = value // _U100
        r = np.int64(value - q * _U100) * 2
        p -= 2
        out[p] = _PAIRS[r]
        out[p + 1] = _PAIRS[r + 1]
        value = q
    if value >= _U10:
        r = np.int64(value) * 2
        out[p - 2] = _PAIRS[r]
        out[p - 1] = _PAIRS[r + 1]
    else:
        out[p - 1] = np.uint8(48 + value)
    return pos + count


@register_jitable
def _digit_count(value):
    # from the top: Ryū's digits are mostly 15 to 17 long
    n = 20
    while n > 1 and value < _POW10[n - 1]:
        n -= 1
    return n


@register_jitable
def write_int(v, out, pos):
    """``str(int(v))`` for an int64 ``v``; returns the new position."""
    if v < 0:
        out[pos] = 45
        pos += 1
        u = np.uint64(-(v + 1)) + _U1  # also right for -2**63
    else:
        u = np.uint64(v)
    return _write_digits(u, out, pos, _digit_count(u))


@register_jitable
def write_float(bits, out, pos):
    """``repr(x)`` for the float64 ``x`` with these bits (its uint64 view); returns the
    new position."""
    exponent = (bits >> _U52) & _M11
    if exponent == _M11 and bits & _M52:
        out[pos] = 110  # nan, whatever its sign
        out[pos + 1] = 97
        out[pos + 2] = 110
        return pos + 3
    if bits >> _SIGN:
        out[pos] = 45
        pos += 1
    if exponent == _M11:
        out[pos] = 105  # inf
        out[pos + 1] = 110
        out[pos + 2] = 102
        return pos + 3
    if bits & _ABS == _U0:
        out[pos] = 48
        out[pos + 1] = 46
        out[pos + 2] = 48
        return pos + 3
    digits, exp10 = _shortest(bits)
    n = _digit_count(digits)
    point = n + exp10  # the decimal point sits after this many digits
    if -4 < point <= 16:
        if point <= 0:
            out[pos] = 48
            out[pos + 1] = 46
            pos += 2
            for _ in range(-point):
                out[pos] = 48
                pos += 1
            return _write_digits(digits, out, pos, n)
        if point >= n:
            pos = _write_digits(digits, out, pos, n)
            for _ in range(point - n):
                out[pos] = 48
                pos += 1
            out[pos] = 46
            out[pos + 1] = 48
            return pos + 2
        # digits[:point] "." digits[point:]
        end = _write_digits(digits, out, pos + 1, n)
        for p in range(pos, pos + point):
            out[p] = out[p + 1]
        out[pos + point] = 46
        return end
    # d[.ddd]e±XX
    end = _write_digits(digits, out, pos + 1, n)
    out[pos] = out[pos + 1]
    if n > 1:
        out[pos + 1] = 46
    else:
        end = pos + 1
    out[end] = 101
    e = point - 1
    if e < 0:
        out[end + 1] = 45
        e = -e
    else:
        out[end + 1] = 43
    pos = end + 2
    if e < 10:
        out[pos] = 48  # at least two exponent digits, as C's %+.02d
        pos += 1
    ue = np.uint64(e)
    return _write_digits(ue, out, pos, _digit_count(ue))


def format_rows_kernel(t_ns, ints, floats, plan, present, out):  # pragma: no cover
    """CSV lines into ``out``: per row, ``t_ns`` then one cell per entry of ``plan``
    (``c >= 0``: float column ``floats[:, c]``, given as its uint64 view; ``c < 0``: int
    column ``ints[:, -1 - c]``), comma-separated, newline-terminated. A cell whose
    ``present[row, cell]`` is 0 is left empty (``present`` has no rows when every cell
    is present). Returns the length written."""
    n = t_ns.shape[0]
    masked = present.shape[0] > 0
    pos = 0
    for r in range(n):
        pos = write_int(t_ns[r], out, pos)
        for c in range(plan.shape[0]):
            out[pos] = 44
            pos += 1
            if masked and present[r, c] == 0:
                continue
            p = plan[c]
            if p >= 0:
                pos = write_float(floats[r, p], out, pos)
            else:
                pos = write_int(ints[r, -1 - p], out, pos)
        out[pos] = 10
        pos += 1
    return pos
