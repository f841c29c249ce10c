"""Compiled CSV reading of float columns: each cell's value is exactly Python's
``float()`` of its text, parsed straight from the file's bytes by one numba kernel.

Why a hand-written kernel: numpy's C reader (``loadtxt``), which read every float CSV
before, took 10.9 s of CPU for 1M rows × 21 columns (pyarrow 3.4 s). On a BROAD-like
file (1M rows, ``t_ns`` and 10 float columns of 17-digit ``repr`` text) the csv source
now reads in 0.63 s of CPU after the start-up (0.37 s wall, on the source's two parser
threads), against 1.07 s for pyarrow's streaming reader on one thread and 4.95 s with
``loadtxt`` (``python bench/run.py``'s float rows, same run, idle 2-core machine;
bench/README.md has the whole-process figures); the kernel itself is ~30 ns per cell.
No new dependency, the reader's blocks and memory bound are kept, and each value is
exactly ``float()``'s.

The digits become a double by the Eisel-Lemire algorithm (D. Lemire, "Number parsing at
a gigabyte per second", Software: Practice and Experience 51(8), 2021; the 128-bit
powers of five are computed exactly with Python integers at import), after Clinger's
exact fast path for short mantissas with small exponents. A cell it cannot decide
cheaply (more than 19 significant digits where the truncation matters, a subnormal or
overflowing result, an exponent out of range, or the product's rare ambiguous case) is
reported back as "hard", and the caller (``ChunkParser._parse_compiled``) converts it with
``float()`` itself: correctness first, the kernel only decides the easy cases.

Grammar, as ``float()`` takes it (and numpy's reader, where the two agree): an optional
sign, digits with an optional point (``1.``, ``.5``), an optional exponent, or
``nan``/``inf``/``infinity`` in any case; spaces and tabs around a cell are ignored; an
empty cell is missing (the presence mask, as the careful parser makes it). Integer
columns take ``[+-]digits`` (int64); the text columns of a foreign CSV's time take the
cell's bytes as they are (ASCII). Anything else (quotes, underscores, hex, blank lines, a
wrong column count, other whitespace, non-ASCII) refuses the whole block, which then
goes the way it went before: the caller's other parsers also give the error messages.

Imported only on the compiled path (it imports numba at import time).
"""

from __future__ import annotations

import sys

import numpy as np
from llvmlite import ir
from numba.core import types
from numba.cpython.unsafe.numbers import leading_zeros
from numba.extending import intrinsic, register_jitable

from imupipe.formats.csv_kernels import _umul128

__all__ = ["KIND_FLOAT", "KIND_INT", "KIND_TEXT", "TEXT_CHARS", "eisel_lemire_table", "parse_rows"]

#: column kinds (``kinds`` argument of :func:`parse_rows`)
KIND_INT = 0
KIND_FLOAT = 1
KIND_TEXT = 2
#: characters of a text cell (the reader's ``U64`` time text)
TEXT_CHARS = 64

_Q_MIN = -342  # 10^-342 · (2^64 - 1) rounds to zero
_Q_MAX = 308  # 10^309 overflows


def eisel_lemire_table() -> np.ndarray:
    """(high, low) 64-bit words of 5^q normalized to [2^127, 2^128), q in [-342, 308]:
    truncated for q >= 0; for q < 0 ⌊2^b / 5^-q⌋ + 1 (rounded up when exact in 128 bits,
    q >= -27, else computed with 2·128 bits and truncated), as Lemire's paper builds it."""
    mask = (1 << 64) - 1
    out = np.zeros((_Q_MAX - _Q_MIN + 1, 2), np.uint64)
    for q in range(_Q_MIN, _Q_MAX + 1):
        if q < 0:
            p = 5**-q
            z = (p - 1).bit_length()  # the least z with 2^z >= p
            if q >= -27:
                c = (1 << (z + 127)) // p + 1
            else:
                c = (1 << (2 * z + 128)) // p + 1
                c >>= max(0, c.bit_length() - 128)
        else:
            p = 5**q
            shift = p.bit_length() - 128
            c = p >> shift if shift >= 0 else p << -shift
        out[q - _Q_MIN] = (c >> 64, c & mask)
    return out


# module globals are compiled in as constants (see csv_kernels)
_POW5 = eisel_lemire_table()
_POW10 = np.array([10.0**k for k in range(23)])  # exact doubles

_LITTLE = sys.byteorder == "little"  # the 8-digit step reads bytes as one word
_U0 = np.uint64(0)
_U1 = np.uint64(1)
_U3 = np.uint64(3)
_U9 = np.uint64(9)
_U10 = np.uint64(10)
_U48 = np.uint64(48)
_E8 = np.uint64(100_000_000)
_U4 = np.uint64(4)
_HI4 = np.uint64(0xF0F0F0F0F0F0F0F0)
_LO4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_SIX = np.uint64(0x0606060606060606)
_THREES = np.uint64(0x3333333333333333)
_U52 = np.uint64(52)
_U63 = np.uint64(63)
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
_MASK55 = np.uint64(0xFFFFFFFFFFFFFFFF >> 55)  # bits below the 52 + 3 needed
_HIDDEN = np.uint64(1 << 52)
_TWO53 = np.uint64(1 << 53)
_EXP_INF = np.uint64(0x7FF << 52)
_NAN = np.uint64(0x7FF8 << 48)

# what _float_cell found: the bits, a double (Clinger's path), or neither
OK = 0
VALUE = 1
HARD = 2
BAD = 3


@register_jitable
def _eisel_lemire(w, q):
    """Bits of the double nearest to w · 10^q (w > 0, q in [_Q_MIN, _Q_MAX]), and True;
    or (0, False) where the result is subnormal, overflows or the product is ambiguous."""
    lz = np.int64(leading_zeros(w))
    w <<= np.uint64(lz)
    k = q - _Q_MIN
    lo, hi = _umul128(w, _POW5[k, 0])
    if (hi & _MASK55) == _MASK55:
        _, hi2 = _umul128(w, _POW5[k, 1])
        lo += hi2
        if hi2 > lo:
            hi += _U1
    if lo == _ALL and (q < -27 or q > 55):
        return _U0, False  # the truncated table might have changed the rounding
    upper = np.int64(hi >> _U63)
    shift = np.uint64(upper + 9)
    mantissa = hi >> shift
    power2 = (((152170 + 65536) * q) >> 16) + 63 + upper - lz + 1023
    if power2 <= 0:
        return _U0, False  # subnormal: float() decides
    if lo <= _U1 and -4 <= q <= 23 and (mantissa & _U3) == _U1 and (mantissa << shift) == hi:
        mantissa &= ~_U1  # exactly halfway: round to even
    mantissa += mantissa & _U1
    mantissa >>= _U1
    if mantissa >= _TWO53:
        mantissa = _HIDDEN
        power2 += 1
    if power2 >= 0x7FF:
        return _U0, False  # overflow: float() gives inf
    return (mantissa & ~_HIDDEN) | (np.uint64(power2) << _U52), True


@register_jitable(inline="always")
def _lower(c):
    return c | 32  # ASCII letters to lower case (other bytes are compared as they are)


@intrinsic
def _load8(typingctx, arr, idx):
    """The 8 bytes at ``arr[idx:]`` as one little-endian uint64, in one unaligned load
    (numba would otherwise make eight loads of it)."""

    def codegen(context, builder, sig, args):
        ary = context.make_array(sig.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        return builder.load(builder.bitcast(ptr, ir.IntType(64).as_pointer()), align=1)

    return types.uint64(arr, idx), codegen


@register_jitable(inline="always")
def _eight_digits(buf, i):
    """The 8 bytes at ``buf[i:]`` as a number if all are digits, else 2^64 - 1 (SWAR:
    three multiplications instead of a chain of eight)."""
    v = _load8(buf, i)
    if ((v & _HI4) | (((v + _SIX) & _HI4) >> _U4)) != _THREES:
        return _ALL
    v = ((v & _LO4) * np.uint64(2561)) >> np.uint64(8)
    v = ((v & np.uint64(0x00FF00FF00FF00FF)) * np.uint64(6553601)) >> np.uint64(16)
    return ((v & np.uint64(0x0000FFFF0000FFFF)) * np.uint64(42949672960001)) >> np.uint64(32)


@register_jitable
def _long_mantissa(buf, i):
    """The first 19 significant digits of the digits (and point) at ``buf[i:]`` as
    (w, the power of ten they are scaled by, whether a non-zero digit was dropped)."""
    w = _U0
    nd = 0  # digits in w
    exp10 = 0
    trunc = False
    point = False
    while True:
        c = buf[i]
        if c == 46 and not point:
            point = True
            i += 1
            continue
        d = np.uint64(c) - _U48
        if d > _U9:
            break
        if nd < 19:
            if w != _U0 or d != _U0:
                w = w * _U10 + d
                nd += 1
            if point:
                exp10 -= 1
        else:
            if not point:
                exp10 += 1
            trunc |= d != _U0
        i += 1
    return w, exp10, trunc


@register_jitable(inline="always")
def _float_cell(buf, i, n):
    """Parse the number at ``buf[i:]`` (the buffer ends in a newline, which stops every
    scan): (bits, value, OK (the bits) | VALUE (the value) | HARD | BAD, index after
    it)."""
    c = buf[i]
    neg = c == 45
    if neg or c == 43:
        i += 1
    sign = np.uint64(1 << 63) if neg else _U0
    start = i
    w = _U0
    # the digits before and after the point: the same loop twice (a helper would cost
    # a call per cell), 8 digits at a time, then one by one; w wraps past 19 digits
    while _LITTLE and i + 8 <= n:
        e = _eight_digits(buf, i)
        if e == _ALL:
            break
        w = w * _E8 + e
        i += 8
    while True:
        d = np.uint64(buf[i]) - _U48
        if d > _U9:
            break
        w = w * _U10 + d
        i += 1
    nd = i - start
    exp10 = 0
    if buf[i] == 46:
        i += 1
        f = i
        while _LITTLE and i + 8 <= n:
            e = _eight_digits(buf, i)
            if e == _ALL:
                break
            w = w * _E8 + e
            i += 8
        while True:
            d = np.uint64(buf[i]) - _U48
            if d > _U9:
                break
            w = w * _U10 + d
            i += 1
        exp10 = f - i
        nd += i - f
    digits = nd > 0
    trunc = False
    if nd > 19:  # w overflowed: count again, without the leading zeros
        w, exp10, trunc = _long_mantissa(buf, start)
    if not digits:
        if i != start:
            return _U0, 0.0, BAD, i  # a lone point
        # nan, inf, infinity (any case), as float() reads them
        # (the final newline stops each comparison before the buffer's end)
        if _lower(buf[i]) == 110 and _lower(buf[i + 1]) == 97 and _lower(buf[i + 2]) == 110:
            return sign | _NAN, 0.0, OK, i + 3
        if _lower(buf[i]) == 105 and _lower(buf[i + 1]) == 110 and _lower(buf[i + 2]) == 102:
            j = i + 3
            if (
                _lower(buf[j]) == 105
                and _lower(buf[j + 1]) == 110
                and _lower(buf[j + 2]) == 105
                and _lower(buf[j + 3]) == 116
                and _lower(buf[j + 4]) == 121
            ):
                j += 5  # "infinity"
            return sign | _EXP_INF, 0.0, OK, j
        return _U0, 0.0, BAD, i
    if buf[i] == 101 or buf[i] == 69:
        i += 1
        eneg = buf[i] == 45
        if eneg or buf[i] == 43:
            i += 1
        e = 0
        f = i
        while True:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            if e < 100000:
                e = e * 10 + d
            i += 1
        if i == f:
            return _U0, 0.0, BAD, i
        exp10 += -e if eneg else e
    if w == _U0:
        return sign, 0.0, OK, i  # ±0.0, whatever the exponent
    if not trunc and w <= _TWO53 and -22 <= exp10 <= 22:
        # Clinger: both operands exact, one correctly rounded operation
        v = np.float64(w)
        v = v * _POW10[exp10] if exp10 >= 0 else v / _POW10[-exp10]
        return _U0, -v if neg else v, VALUE, i
    if exp10 < _Q_MIN or exp10 > _Q_MAX:
        return _U0, 0.0, HARD, i
    bits, ok = _eisel_lemire(w, exp10)
    if not ok:
        return _U0, 0.0, HARD, i
    if trunc:
        # the value lies between w and w + 1 (times 10^exp10): decided if both agree
        bits1, ok1 = _eisel_lemire(w + _U1, exp10)
        if not ok1 or bits1 != bits:
            return _U0, 0.0, HARD, i
    return sign | bits, 0.0, OK, i


def parse_rows(buf, kinds, slot, delim, floats, bits, ints, texts, present, hard, counts):
    """Parse whole CSV lines (``buf``, bytes ending in ``\n``) into (rows, width)
    tables: float cells into ``floats`` (float64) or as their bits into ``bits`` (a uint64
    view of the same array), int cells into ``ints[row, slot[col]]``, text cells as code
    points into the zeroed ``texts[row, slot[col]]``; an empty cell gets 0 and
    ``present[row, col]`` 0. Cells left to ``float()`` go into ``hard`` as (row, col,
    start, end) rows. Returns the row count, or -1 for anything the kernel does not take
    (the caller then parses the block another way), or -2 when ``hard`` is full.
    ``counts`` receives (hard cells, empty cells)."""
    n = len(buf)
    if n == 0 or buf[n - 1] != 10:
        return -1  # the scans below stop at the final newline
    width = len(kinds)
    limit = 9223372036854775807
    row = 0
    col = 0
    i = 0
    nhard = 0
    nempty = 0
    while i < n:
        while i < n and (buf[i] == 32 or buf[i] == 9):
            i += 1
        if i >= n or row >= present.shape[0]:
            return -1
        start = i
        c = buf[i]
        kind = kinds[col]
        if c == delim or c == 10 or c == 13:
            if (c != delim and col == 0) or kind == KIND_TEXT:
                return -1  # a blank line, or an empty time: the careful way
            present[row, col] = 0
            nempty += 1
            if kind == KIND_FLOAT:
                bits[row, col] = _U0
            else:
                ints[row, slot[col]] = 0
        elif kind == KIND_FLOAT:
            b, v, status, i = _float_cell(buf, i, n)
            if status == VALUE:
                floats[row, col] = v
            elif status == OK:
                bits[row, col] = b
            elif status == BAD:
                return -1
            if status == HARD:
                if nhard >= hard.shape[0]:
                    return -2
                hard[nhard, 0] = row
                hard[nhard, 1] = col
                hard[nhard, 2] = start
                hard[nhard, 3] = i
                nhard += 1
        elif kind == KIND_INT:
            neg = False
            if c == 45 or c == 43:
                neg = c == 45
                i += 1
            iv = 0
            digits = 0
            while i < n:
                d = np.int64(buf[i]) - 48
                if d < 0 or d > 9:
                    break
                if digits >= 18 and (digits >= 19 or iv > (limit - d) // 10):
                    return -1
                iv = iv * 10 + d
                digits += 1
                i += 1
            if digits == 0:
                return -1
            ints[row, slot[col]] = -iv if neg else iv
        else:
            # text, taken as numpy's reader takes it (no spaces around: those go the
            # careful way, which strips them)
            s = slot[col]
            k = 0
            while i < n:
                c = buf[i]
                if c == delim or c == 10 or c == 13:
                    break
                if c >= 128 or c == 34 or c == 32 or c == 9 or k >= texts.shape[2]:
                    return -1
                texts[row, s, k] = c
                k += 1
                i += 1
            if start > 0 and (buf[start - 1] == 32 or buf[start - 1] == 9):
                return -1
        while i < n and (buf[i] == 32 or buf[i] == 9):
            if kind == KIND_TEXT:
                return -1
            i += 1
        if i >= n:
            return -1
        c = buf[i]
        i += 1
        if c == delim:
            col += 1
            if col >= width:
                return -1
        elif c == 10 or c == 13:
            if c == 13:
                if i >= n or buf[i] != 10:
                    return -1
                i += 1
            if col != width - 1:
                return -1
            row += 1
            col = 0
        else:
            return -1
    counts[0] = nhard
    counts[1] = nempty
    return row
