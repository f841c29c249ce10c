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
``repr`` on millions of doubles, edge cases and every place of the decimal point included.

Speed (``python bench/format_floats.py``: IMU-like values, 9 in [-1, 1] and 6 in
[-180, 180] of every 15): ~40 ns per float, against ~63 ns before the steps below (rounds
alternated in one process, 15M floats, on a loaded 2-core machine). The code is written
for speed where a measurement said so, each step saying why: Ryū's 128-bit products in
LLVM's 128-bit integers (:func:`_mul_shift64`, 22 → 17 ns for the digits alone); the
text written through a raw pointer, not the array (an atomic reference-count update per
call otherwise, ~11 ns); the digits padded to 17 and made as two 8-digit words by
multiplications, then each byte stored at its final place around the decimal point (no
digit moving, no branch on the point's place or on the sign, no loop for the digit count).

Imported only on the compiled path (it imports numba at import time).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba.core import types
from numba.cpython.unsafe.numbers import leading_zeros
from numba.extending import intrinsic, register_jitable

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


@intrinsic
def _mul_shift64(typingctx, m, mul_lo, mul_hi, j):
    """⌊m · mul / 2^j⌋ for a 128-bit ``mul`` = ``mul_hi``·2^64 + ``mul_lo``, 64 <= j < 128,
    in LLVM's 128-bit integers: two 64×64→128-bit multiplies. (numba has no 128-bit type;
    built from 32-bit halves with :func:`_umul128` it cost 8 multiplies, ~5 ns a float.)
    No overflow: Ryū's ``m`` < 2^55 and ``mul_hi`` < 2^61."""
    if not all(isinstance(a, types.Integer) for a in (m, mul_lo, mul_hi, j)):
        return None

    def codegen(context, builder, sig, args):
        i128 = ir.IntType(128)
        m128, lo, hi, shift = (builder.zext(a, i128) for a in args)
        low_product_top = builder.lshr(builder.mul(m128, lo), ir.Constant(i128, 64))
        total = builder.add(low_product_top, builder.mul(m128, hi))
        shifted = builder.lshr(total, builder.sub(shift, ir.Constant(i128, 64)))
        return builder.trunc(shifted, ir.IntType(64))

    return types.uint64(m, mul_lo, mul_hi, j), codegen


@intrinsic
def _data_pointer(typingctx, array):
    """The data of a C-contiguous uint8 array as a raw pointer, to write the text through:
    an array passed to a helper costs an atomic reference-count update per call (numba
    could not prune it here: ~11 ns a float), a pointer nothing; the array outlives it."""
    if not (isinstance(array, types.Array) and array.dtype == types.uint8):
        return None

    def codegen(context, builder, sig, args):
        return context.make_array(sig.args[0])(context, builder, args[0]).data

    return types.CPointer(types.uint8)(array), codegen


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


@register_jitable(inline="always")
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


_E4 = np.uint64(10_000)
_E8 = np.uint64(100_000_000)
_E16 = np.uint64(10**16)
_ASCII0 = np.uint64(0x3030303030303030)
_LANES_7F = np.uint64(0x0000007F0000007F)
_LANES_0F = np.uint64(0x000F000F000F000F)
_U8 = np.uint64(8)
_U16 = np.uint64(16)
_U20 = np.uint64(20)
_BYTE = np.uint64(0xFF)


@register_jitable(inline="always")
def _digit_count17(value):
    """The number of decimal digits of 0 < ``value`` < 10^17, from its bit length: no
    loop, so no mispredicted exit on digit counts that vary from value to value."""
    t = ((64 - leading_zeros(value)) * 1233) >> 12  # ⌊bit length · log10(2)⌋, or one more
    return t + np.int64(value >= _POW10[t])


@register_jitable(inline="always")
def _ascii8(value):
    """The 8 decimal digits of ``value`` < 10^8 (leading zeros included) as ASCII bytes
    in one uint64, the first digit in the low byte (SWAR: 4-, 2- and 1-digit lanes split
    in parallel by multiplications, instead of a chain of four divisions)."""
    high = value // _E4
    merged = high | ((value - high * _E4) << _U32)  # two 4-digit lanes
    top = ((merged * np.uint64(10486)) >> _U20) & _LANES_7F  # each lane // 100
    hundreds = ((merged - _U100 * top) << _U16) | top  # four 2-digit lanes
    tens = ((hundreds * np.uint64(103)) >> np.uint64(10)) & _LANES_0F  # each lane // 10
    return (tens | ((hundreds - _U10 * tens) << _U8)) + _ASCII0


@register_jitable(inline="always")
def _seventeen_digits(digits, n):
    """The ``n`` digits of ``digits`` padded with zeros to 17 (Ryū's never has more), as
    the first digit (a number) and two words of 8 ASCII digits: every digit then has a
    fixed place, the zeros of ``123.0`` come free, and the two words are two independent
    chains of multiplications instead of one chain of eight divisions by 100."""
    padded = digits * _POW10[17 - n]
    first = padded // _E16
    rest = padded - first * _E16
    middle = rest // _E8
    return first, _ascii8(middle), _ascii8(rest - middle * _E8)


@register_jitable(inline="always")
def _after(at, point):
    """1 if digit ``at`` comes after the decimal point at ``point``, else 0, without a
    branch (and without ``x if c else y``, which numba's inliner mishandles)."""
    return ((point - 1 - at) >> 63) & 1


@register_jitable(inline="always")
def _put8(out, base, point, text, at):
    """The 8 ASCII digits ``text`` as digits ``at`` to ``at + 7`` of :func:`_put_digits`."""
    out[base + at + _after(at, point)] = text & _BYTE
    out[base + at + 1 + _after(at + 1, point)] = (text >> _U8) & _BYTE
    out[base + at + 2 + _after(at + 2, point)] = (text >> _U16) & _BYTE
    out[base + at + 3 + _after(at + 3, point)] = (text >> np.uint64(24)) & _BYTE
    out[base + at + 4 + _after(at + 4, point)] = (text >> _U32) & _BYTE
    out[base + at + 5 + _after(at + 5, point)] = (text >> np.uint64(40)) & _BYTE
    out[base + at + 6 + _after(at + 6, point)] = (text >> np.uint64(48)) & _BYTE
    out[base + at + 7 + _after(at + 7, point)] = text >> np.uint64(56)


@register_jitable(inline="always")
def _put_digits(out, base, point, first, middle, last):
    """The 17 digits ``first`` (a number) and ``middle``, ``last`` (8 ASCII bytes each)
    at ``out[base:]``, with a gap for the decimal point after ``point`` >= 1 of them (17:
    no gap). Each byte goes straight to its place: no moving digits afterwards, and no
    branch on where the point is."""
    out[base] = np.uint8(48) + np.uint8(first)
    _put8(out, base, point, middle, 1)
    _put8(out, base, point, last, 9)


@register_jitable
def _write_exponent(e, buf, at):
    """``e±XX``: the exponent with a sign and at least two digits (C's ``%+.02d``)."""
    buf[at] = 101
    buf[at + 1] = 45 if e < 0 else 43
    u = np.uint64(-e if e < 0 else e)
    hundreds = 1 if u >= _U100 else 0
    buf[at + 2] = 48 + u // _U100  # overwritten by the next digit if e < 100
    r = np.int64(u % _U100) * 2
    buf[at + 2 + hundreds] = _PAIRS[r]
    buf[at + 3 + hundreds] = _PAIRS[r + 1]
    return at + 4 + hundreds


@register_jitable
def write_float(bits, out, pos):
    """``repr(x)`` for the float64 ``x`` with these bits (its uint64 view); returns the
    new position. Bytes past it, up to ``pos + MAX_FLOAT_CHARS``, may be overwritten."""
    exponent = (bits >> _U52) & _M11
    if exponent == _M11:
        if bits & _M52:
            out[pos] = 110  # nan, whatever its sign
            out[pos + 1] = 97
            out[pos + 2] = 110
            return pos + 3
        out[pos] = 45
        pos += np.int64(bits >> _SIGN)
        out[pos] = 105  # inf
        out[pos + 1] = 110
        out[pos + 2] = 102
        return pos + 3
    out[pos] = 45  # overwritten by the first digit if x >= 0
    pos += np.int64(bits >> _SIGN)
    if bits & _ABS == _U0:
        out[pos] = 48
        out[pos + 1] = 46
        out[pos + 2] = 48
        return pos + 3
    digits, exp10 = _shortest(bits)
    n = _digit_count17(digits)
    point = n + exp10  # the decimal point sits after this many digits
    first, middle_text, last_text = _seventeen_digits(digits, n)
    if 0 < point <= 16:  # ddd.ddd, ddd.0
        _put_digits(out, pos, point, first, middle_text, last_text)
        out[pos + point] = 46
        return pos + max(n, point + 1) + 1
    if -4 < point <= 0:  # 0.000ddd
        out[pos] = 48
        out[pos + 1] = 46
        out[pos + 2] = 48
        out[pos + 3] = 48
        out[pos + 4] = 48
        _put_digits(out, pos + 2 - point, 17, first, middle_text, last_text)
        return pos + 2 - point + n
    # d[.ddd]e±XX
    _put_digits(out, pos, 1, first, middle_text, last_text)
    out[pos + 1] = 46
    mantissa_end = pos + (n + 1 if n > 1 else 1)  # "1e-05" has no point
    return _write_exponent(point - 1, out, mantissa_end)


def format_rows_kernel(t_ns, ints, floats, plan, present, out):  # pragma: no cover
    """CSV lines into ``out``: per row, ``t_ns`` then one cell per entry of ``plan``
    (``c >= 0``: float column ``floats[:, c]``, given as its uint64 view; ``c < 0``: int
    column ``ints[:, -1 - c]``), comma-separated, newline-terminated. A cell whose
    ``present[row, cell]`` is 0 is left empty (``present`` has no rows when every cell
    is present). Returns the length written."""
    n = t_ns.shape[0]
    masked = present.shape[0] > 0
    pos = 0
    text = _data_pointer(out)
    for r in range(n):
        pos = write_int(t_ns[r], text, pos)
        for c in range(plan.shape[0]):
            text[pos] = 44
            pos += 1
            if masked and present[r, c] == 0:
                continue
            p = plan[c]
            if p >= 0:
                pos = write_float(floats[r, p], text, pos)
            else:
                pos = write_int(ints[r, -1 - p], text, pos)
        text[pos] = 10
        pos += 1
    return pos
