"""The compiled CSV formatter prints exactly what ``repr``/``str`` print, and the same
bytes as the orjson path (imupipe/formats/csv_kernels.py, csv_codec.RowBlock)."""

from __future__ import annotations

import math
import sys
from decimal import Decimal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from imupipe.formats.csv_codec import RowBlock, format_rows
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.schema import Field, Schema

pytest.importorskip("numba")

ONE_FLOAT = Schema((Field("x", (), "1"),))


def rendered_cells(values: np.ndarray) -> list[str]:
    """The kernel's text of each value (one float column, t_ns = 0)."""
    values = np.ascontiguousarray(values, np.float64)
    batch = Batch(np.zeros(len(values), np.int64), {"x": values})
    text = bytes(RowBlock(batch, ONE_FLOAT).render()).decode("ascii")
    lines = text.split("\n")
    assert lines[-1] == ""
    return [line.removeprefix("0,") for line in lines[:-1]]


def assert_like_repr(values: np.ndarray) -> None:
    got = rendered_cells(values)
    want = [repr(v) for v in values.tolist()]
    bad = [(w, g) for w, g in zip(want, got, strict=True) if w != g]
    assert not bad, f"{len(bad)} of {len(want)} differ from repr, e.g. {bad[:5]}"


EDGES = [
    0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf,
    5e-324, -5e-324, 2.2250738585072014e-308, 2.225073858507201e-308, sys.float_info.max,
    1e-4, 9.999999999999999e-05, 1e-5, 1e16, 9999999999999998.0, 1e15, 0.1, 0.2, 0.3,
    1 / 3, 2.0**53, 2.0**53 + 2, 2.0**63, 2.0**64, 1e21, 1e22, 1e23, 5e-5, 1.5, 100.0,
    123456.0, 4.35, 0.001, 123.456, 2.5e-5, 1e100, 1e-100, 1.7976931348623157e308,
    -1.2345678901234567e-300, 9007199254740993.0,
]  # fmt: skip


def test_edge_cases_print_as_repr():
    powers = [10.0**k for k in range(-323, 309)] + [-(10.0**k) for k in range(-30, 30)]
    binary = [2.0**k for k in range(-1074, 1024)]
    p10 = np.array([10.0**k for k in range(-300, 300)])
    neighbours = np.concatenate([np.nextafter(p10, np.inf), np.nextafter(p10, -np.inf)])
    assert_like_repr(np.concatenate([EDGES, powers, binary, neighbours]))


def every_layout() -> np.ndarray:
    """Values for every place of the decimal point (``0.000ddd`` to ``d.ddde+16`` and
    beyond), each with 1 to 17 digits, and both signs: the layouts of write_float."""
    rng = np.random.default_rng(17)
    values = []
    for digits in range(1, 18):
        mantissas = rng.integers(10 ** (digits - 1), 10**digits, 8)
        mantissas[mantissas % 10 == 0] += 1  # exactly ``digits`` significant digits
        for point in range(-6, 20):
            values += [float(f"{m}e{point - digits}") for m in mantissas.tolist()]
    values = np.array(values)
    return np.concatenate([values, -values])


def test_every_decimal_point_place_and_digit_count_prints_as_repr():
    values = every_layout()
    shapes = set()
    for v in values.tolist():
        d = Decimal(repr(v)).normalize().as_tuple()
        shapes.add((len(d.digits), len(d.digits) + d.exponent))  # (digits, point)
    assert {(n, p) for n in range(1, 18) for p in range(-5, 20)} <= shapes
    assert_like_repr(values)


def test_subnormals_and_integral_values_print_as_repr():
    rng = np.random.default_rng(5)
    subnormal = rng.integers(1, 2**52, 50_000, dtype=np.uint64).view(np.float64)
    small_ints = np.arange(-1000, 1000, dtype=np.float64)
    near_integers = np.nextafter(small_ints, np.inf)
    assert_like_repr(np.concatenate([subnormal, small_ints, near_integers, 2.0 ** -np.arange(60)]))


def test_write_float_writes_no_more_than_max_float_chars():
    """write_float may overwrite bytes past its text (the next cell's), but never past
    ``pos + MAX_FLOAT_CHARS``: the row buffer is sized for that."""
    numba = pytest.importorskip("numba")
    from imupipe.formats import csv_kernels as k

    @numba.njit
    def spill(bits, out):
        worst = 0
        for i in range(bits.shape[0]):
            out[:] = 255
            end = k.write_float(bits[i], out, 0)
            for j in range(out.shape[0] - 1, end - 1, -1):
                if out[j] != 255:
                    worst = max(worst, j + 1)
                    break
        return worst

    bits = np.concatenate([np.array(EDGES), every_layout()]).view(np.uint64)
    assert spill(bits, np.empty(k.MAX_FLOAT_CHARS + 16, np.uint8)) <= k.MAX_FLOAT_CHARS


def test_random_bit_patterns_print_as_repr():
    """Every exponent, subnormals, NaN payloads: 300,000 uniformly random doubles."""
    bits = np.random.default_rng(2026).integers(0, 2**64, 300_000, dtype=np.uint64)
    assert_like_repr(bits.view(np.float64))


def test_sensor_like_values_print_as_repr():
    rng = np.random.default_rng(7)
    assert_like_repr(
        np.concatenate(
            [
                rng.standard_normal(100_000),  # DCM entries
                rng.uniform(-180, 180, 100_000),  # angles
                rng.integers(-(10**17), 10**17, 20_000).astype(np.float64),  # integral
                np.round(rng.uniform(-1000, 1000, 20_000), 3),  # printed with few digits
            ]
        )
    )


def test_int64_columns_print_as_str():
    ints = np.array([0, 1, -1, 9, 10, -10, 99, 100, 2**31, -(2**31), 2**63 - 1, -(2**63)])
    schema = Schema((Field("c", (), "1", np.dtype(np.int64)),))
    batch = Batch(ints.copy(), {"c": ints})
    text = bytes(RowBlock(batch, schema).render()).decode()
    assert text == "".join(f"{v},{v}\n" for v in ints.tolist())


@settings(max_examples=60, deadline=None)
@given(
    floats=hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 30), st.just(3)),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=64),
    ),
    ints=st.integers(-(2**63), 2**63 - 1),
    t0=st.integers(-(2**62), 2**62),
    missing=st.lists(st.booleans(), min_size=1, max_size=30),
)
def test_same_bytes_as_the_orjson_path(floats, ints, t0, missing):
    n = len(floats)
    present = np.array((missing * n)[:n])
    batch = Batch(
        t0 + np.arange(n, dtype=np.int64),
        {"gyro": floats, "count": np.full(n, ints), "angles": floats[:, ::-1].copy()},
        {"gyro": present},
    )
    schema = Schema(
        (
            Field("gyro", (3,), "rad/s"),
            Field("count", (), "1", np.dtype(np.int64)),
            Field("angles", (3,), "deg"),
        )
    )
    assert format_rows(batch, schema, compiled=True) == format_rows(batch, schema)


def test_the_block_owns_its_arrays():
    """render() may run after the batch's arrays change (it runs on the writer thread)."""
    x = np.array([0.5, 1.5])
    batch = Batch(np.array([1, 2]), {"x": x})
    block = RowBlock(batch, ONE_FLOAT)
    x[:] = 7.0
    assert bytes(block.render()) == b"1,0.5\n2,1.5\n"


def test_uint64_fields_fall_back_to_the_exact_python_path():
    schema = Schema((Field("c", (), "1", np.dtype(np.uint64)),))
    big = np.array([2**64 - 1], np.uint64)
    assert not RowBlock.supports(schema)
    assert format_rows(Batch(np.array([0]), {"c": big}), schema, compiled=True) == (
        b"0,18446744073709551615\n"
    )
