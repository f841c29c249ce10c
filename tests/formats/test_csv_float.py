"""The compiled float CSV reader (imupipe/formats/csv_float.py) gives exactly ``float()``
of each cell's text, and the same columns, masks and errors as the other parsers."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imupipe.errors import DataError
from imupipe.formats.csv_codec import FLOAT, INT, TIME_TEXT, ChunkParser

pytest.importorskip("numba")


def bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def parse(data: bytes, dtypes, *, compiled: bool = True):
    """All parts of a block, concatenated: (columns, mask or None)."""
    parser = ChunkParser("f.csv", len(dtypes), dtypes)
    parts = list(parser.parse_block(data, 2, compiled=compiled))
    cols = [np.concatenate([p[0][j] for p in parts]) for j in range(len(dtypes))]
    masks = [p[1] for p in parts]
    mask = None
    if any(m is not None for m in masks):
        mask = np.concatenate(
            [np.ones((len(p[0][0]), len(dtypes)), bool) if m is None else m
             for p, m in zip(parts, masks, strict=True)]
        )  # fmt: skip
    return cols, mask


def compiled_is_used(data: bytes, dtypes) -> bool:
    """Did the kernel take the block (rather than refuse it to the other parsers)?"""
    parser = ChunkParser("f.csv", len(dtypes), dtypes)
    return parser._parse_compiled(data, data.count(b"\n")) is not None


def read_texts(texts: list[str], width: int = 4) -> np.ndarray:
    """The cells as the compiled reader reads them (a t_ns column and ``width`` floats)."""
    texts = texts + ["0"] * (-len(texts) % width)
    rows = [
        ",".join([str(i), *texts[k : k + width]]) for i, k in enumerate(range(0, len(texts), width))
    ]
    data = ("\n".join(rows) + "\n").encode()
    dtypes = [INT] + [FLOAT] * width
    assert compiled_is_used(data, dtypes)
    cols, mask = parse(data, dtypes)
    assert mask is None
    assert cols[0].tolist() == list(range(len(rows)))
    return np.stack(cols[1:], axis=1).reshape(-1)


def assert_exact(texts: list[str]) -> None:
    got = read_texts(texts).view(np.uint64)[: len(texts)]
    want = np.array([bits(float(t)) for t in texts], np.uint64)
    bad = np.flatnonzero(got != want)
    assert not len(bad), [(texts[i], hex(got[i]), hex(want[i])) for i in bad[:5]]


def test_random_bit_patterns_written_by_repr():
    rng = np.random.default_rng(17)
    values = rng.integers(0, 2**64, 100_000, dtype=np.uint64).view(np.float64)
    assert_exact([repr(float(v)) for v in values])  # nan and inf included


def test_physical_values_and_repr_of_every_magnitude():
    rng = np.random.default_rng(2)
    values = rng.standard_normal(50_000) * 10.0 ** rng.integers(-30, 30, 50_000)
    texts = [repr(float(v)) for v in values] + ["1429446076.5849998", "0.08701728800383583"]
    assert_exact(texts)


def neighbours(x: float) -> list[float]:
    return [x, math.nextafter(x, 0.0), math.nextafter(x, math.inf)]


def test_powers_of_two_and_ten_their_neighbours_and_subnormals():
    values = []
    for e in range(-1074, 1024):
        values += neighbours(2.0**e)
    for e in range(-323, 309):
        values += neighbours(float(f"1e{e}"))
    values += [5e-324, 1e-323, 2.225073858507201e-308, 2.2250738585072014e-308]
    values += [1.7976931348623157e308, 9007199254740991.0, 9007199254740993.0]
    texts = [repr(v) for v in values]
    texts += [f"{v:.25e}" for v in values[::3]]  # more digits than repr: 26 digits
    texts += [f"{v:.17g}" for v in values[::3]]
    texts += [f"{m}e{e}" for e in range(-345, 312) for m in (1, 3, 7, 9)]
    assert_exact(texts)


def test_long_mantissas_and_halfway_cases():
    texts = [
        "123456789012345678901234567890",
        "0.000000000000000000000000000001234567890123456789012345",
        "9007199254740993",  # 2^53 + 1: halfway, to even
        "9007199254740993.0000000000000000000001",  # just above halfway
        "9007199254740992.9999999999999999999999",
        "2.4703282292062327e-324",  # half the smallest subnormal
        "2.4703282292062328e-324",
        "1.7976931348623158e308",  # rounds down to the largest double
        "1.7976931348623159e308",  # overflows to inf
        "1e400",
        "-1e400",
        "1e-400",
        "-1e-400",
        "4.9406564584124654e-324",
        "2.2250738585072011e-308",
        "0.1000000000000000055511151231257827021181583404541015625",
        "0.1000000000000000055511151231257827021181583404541015624",
        "1" * 40,
        "0." + "0" * 300 + "1" * 30,
        "1" * 30 + "e-330",
        "7.2057594037927933e16",
        "1e23",
        "8.41e21",
        "5.e-3",
        ".5",
        "1.",
        "00012.5000",
        "0e999999",
        "-0",
        "-0.0e-5",
        "+3.25E+2",
    ]
    assert_exact(texts)


def test_nan_and_infinity_in_any_case_with_signs():
    texts = ["nan", "NaN", "-nan", "+NAN", "inf", "-Inf", "+INF", "infinity", "-Infinity"]
    assert_exact(texts)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=60))
def test_property_repr_reads_back_exactly(values):
    assert_exact([repr(v) for v in values])


decimal_texts = st.builds(
    lambda sign, whole, frac, exp: (
        f"{sign}{whole}{'.' + frac if frac is not None else ''}"
        + (f"e{exp}" if exp is not None else "")
    ),
    st.sampled_from(["", "-", "+"]),
    st.text("0123456789", min_size=1, max_size=30),
    st.none() | st.text("0123456789", max_size=30),
    st.none() | st.integers(-400, 400),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(decimal_texts, min_size=1, max_size=40))
def test_property_any_decimal_text_reads_as_float_reads_it(texts):
    assert_exact(texts)


def test_many_hard_cells_in_one_block():
    """More cells left to float() than the kernel's list holds: still exact."""
    texts = [f"{i}.{'3' * 30}e-310" for i in range(1, 5000)]
    assert_exact(texts)


CASES = [
    # empty cells (missing), spaces around cells, CRLF line ends, nan and inf
    b"1,1.5,,3\n2, 2.5 ,-inf,\t4\r\n3,,nan,5\n",
    b"10,0.1,0.2,-7\n20,1e-5,1E+300,8\n",
    # things the kernel refuses: the other parsers decide, as before
    b'1,"1.5",2,3\n',
    b"1,1_000.5,2,3\n",
    b"1,0x10,2,3\n",
    b"1,1.5,2,3\n\n2,2.5,3,4\n",
    b"1,1.5,2,3.0\n",
    b"1,1.5,2\n",
    b"1,1.5,2,3,4\n",
    b"1,1.5e,2,3\n",
    b"1,.,2,3\n",
    b"1,--1,2,3\n",
    b"1,infinit,2,3\n",
    b"1,1.5,2,99999999999999999999\n",
    b"   \n1,1.5,2,3\n",
]


@pytest.mark.parametrize("data", CASES)
def test_the_same_columns_masks_and_errors_as_the_other_parsers(data):
    dtypes = [INT, FLOAT, FLOAT, INT]
    try:
        want = parse(data, dtypes, compiled=False)
    except DataError as exc:
        with pytest.raises(DataError, match=str(exc).replace("(", r"\(").replace(")", r"\)")):
            parse(data, dtypes)
        return
    got = parse(data, dtypes)
    for g, w in zip(got[0], want[0], strict=True):
        assert g.dtype == w.dtype
        assert (
            g.view(np.uint64 if g.dtype == FLOAT else g.dtype).tolist()
            == w.view(np.uint64 if w.dtype == FLOAT else w.dtype).tolist()
        )
    assert (got[1] is None) == (want[1] is None)
    if got[1] is not None:
        assert (got[1] == want[1]).all()


def test_missing_cells_are_zero_and_masked():
    assert compiled_is_used(CASES[0], [INT, FLOAT, FLOAT, INT])
    cols, mask = parse(CASES[0], [INT, FLOAT, FLOAT, INT])
    assert mask.tolist() == [[1, 1, 0, 1], [1, 1, 1, 1], [1, 0, 1, 1]]
    assert cols[1].tolist() == [1.5, 2.5, 0.0]
    assert cols[2][1] == -math.inf and math.isnan(cols[2][2])


def test_time_text_columns_are_read_as_numpy_reads_them():
    data = b"1700000000.25,1.5\n1700000000.5,-2\n2024-01-02T03:04:05Z,3e3\n"
    dtypes = [TIME_TEXT, FLOAT]
    assert compiled_is_used(data, dtypes)
    got, want = parse(data, dtypes), parse(data, dtypes, compiled=False)
    assert got[0][0].dtype == TIME_TEXT
    assert got[0][0].tolist() == want[0][0].tolist()
    assert got[0][1].tolist() == want[0][1].tolist() == [1.5, -2.0, 3000.0]
    # spaces around a time, an empty time or non-ASCII: the other parsers, as before
    for odd in (b" 1.5,2\n", b"1.5 ,2\n", b",2\n", "1.5\u00e9,2\n".encode()):
        assert not compiled_is_used(odd, dtypes)


def test_a_long_float_file_reads_the_same_by_either_parser(tmp_path, monkeypatch):
    """Through the csv source: the compiled reader (long files) and numpy's reader
    (short files) give the same batches."""
    import imupipe.plugins.csvfile as csvfile
    from imupipe.testing import run_yaml

    rng = np.random.default_rng(5)
    n = 20_000
    values = rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-5, 5, (n, 3))
    lines = [f"{i * 5_000_000},{a!r},{b!r},{c!r}" for i, (a, b, c) in enumerate(values.tolist())]
    lines[7] = "35000000,,,"  # a missing sample
    src = tmp_path / "in.csv"
    src.write_text("t_ns,gyro_x [rad/s],gyro_y [rad/s],gyro_z [rad/s]\n" + "\n".join(lines) + "\n")
    graph = """
imupipe: 1
sources: {{imu: {{plugin: csv, path: in.csv}}}}
sinks: {{out: {{plugin: csv, inputs: [imu], path: {dst}}}}}
"""
    outs = {}
    for backend in ("numba", "python"):
        monkeypatch.setattr(csvfile, "auto_backend", lambda *a, b=backend, **k: b)
        run_yaml(graph.format(dst=f"{backend}.csv"), tmp_path, batch_size=777)
        outs[backend] = (tmp_path / f"{backend}.csv").read_bytes()
    assert outs["numba"] == outs["python"] == src.read_bytes()
