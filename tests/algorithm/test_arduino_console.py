"""Arduino float printing and the thesis console format."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imupipe.algorithm import (
    arduino_float,
    arduino_float_array,
    format_block,
    format_blocks,
    format_header,
)


def _reference_print_float(number: float, digits: int) -> str:
    """Print::printFloat transcribed line by line with Python floats (IEEE doubles)."""
    if math.isnan(number):
        return "nan"
    if math.isinf(number):
        return "inf"
    if number > 4294967040.0 or number < -4294967040.0:
        return "ovf"
    out = ""
    if number < 0.0:
        out += "-"
        number = -number
    rounding = 0.5
    for _ in range(digits):
        rounding /= 10.0
    number += rounding
    int_part = int(number)
    remainder = number - float(int_part)
    out += str(int_part)
    if digits > 0:
        out += "."
    for _ in range(digits):
        remainder *= 10.0
        to_print = int(remainder)
        out += str(to_print)
        remainder -= to_print
    return out


@pytest.mark.parametrize(
    ("x", "digits", "text"),
    [
        (float("nan"), 2, "nan"),
        (float("inf"), 2, "inf"),
        (float("-inf"), 2, "inf"),  # Arduino prints no sign for -inf
        (4294967040.0, 2, "4294967040.00"),
        (4294967041.0, 2, "ovf"),
        (-4294967041.0, 2, "ovf"),
        (1e10, 10, "ovf"),
        (0.0, 2, "0.00"),
        (-0.0, 2, "0.00"),  # -0.0 < 0 is false
        (-0.001, 2, "-0.00"),
        (-0.004, 2, "-0.00"),
        (-0.005, 2, "-0.01"),
        (1.999, 2, "2.00"),
        (0.125, 2, "0.13"),  # adds 0.005 then truncates: half up, not half even
        (2.675, 2, "2.67"),  # 2.675 is 2.67499999999999982... in binary
        (0.005, 2, "0.01"),
        (2.5, 0, "3"),
        (0.49, 0, "0"),
        (-0.4, 0, "-0"),
        (123456.789, 2, "123456.79"),
        (37.70470358363667, 2, "37.70"),
        (-90.18549225699562, 2, "-90.19"),
        (0.7911727935007169, 10, "0.7911727935"),
        (-0.0002950100127086372, 10, "-0.0002950100"),
        (0.9999992806547534, 10, "0.9999992807"),
    ],
)
def test_arduino_float_cases(x, digits, text):
    assert arduino_float(x, digits) == text
    assert arduino_float_array([x], digits) == [text]
    assert _reference_print_float(x, digits) == text


@pytest.mark.parametrize(
    ("x", "digits", "text"),
    [
        (0.7911727935007169, 10, "0.7911727905"),  # float32 has ~7 significant digits
        (0.125, 2, "0.12"),
        (0.1, 2, "0.10"),
        (4294967041.0, 2, "4294967040.00"),  # rounds to 2**32 - 256 in float32
        (-0.001, 2, "-0.00"),
        (float("nan"), 2, "nan"),
        (1e39, 2, "inf"),  # overflows float32
    ],
)
def test_arduino_float_avr_float32(x, digits, text):
    assert arduino_float(x, digits, float32=True) == text
    assert arduino_float_array([x], digits, float32=True) == [text]


def test_default_digits_and_bad_digits():
    assert arduino_float(3.14159) == "3.14"
    with pytest.raises(ValueError):
        arduino_float(1.0, -1)
    with pytest.raises(ValueError):
        arduino_float(1.0, 2.5)


@settings(max_examples=300, deadline=None)
@given(
    x=st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(min_value=-1e4, max_value=1e4),
        st.floats(min_value=-1.0, max_value=1.0),
    ),
    digits=st.integers(min_value=0, max_value=12),
)
def test_vectorised_equals_scalar_equals_transcription(x, digits):
    s = arduino_float(x, digits)
    assert arduino_float_array(np.array([x, x]), digits) == [s, s]
    assert s == _reference_print_float(x, digits)


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(allow_nan=True, allow_infinity=True, width=32),
    digits=st.integers(min_value=0, max_value=10),
)
def test_vectorised_equals_scalar_float32(x, digits):
    assert arduino_float_array([x], digits, float32=True) == [
        arduino_float(x, digits, float32=True)
    ]


def test_reference_console_is_float64(thesis_dcm_first):
    """The reference console was produced with float64 arithmetic, not AVR float32."""
    dcm, a1, a2, text = thesis_dcm_first
    assert format_blocks(dcm, a1, a2).encode() == text
    assert format_blocks(dcm, a1, a2, float32=True).encode() != text


@pytest.fixture
def thesis_dcm_first(expected_decl, console_text):
    n = 100
    return (
        expected_decl["dcm"][:n],
        expected_decl["angles"][:n],
        expected_decl["angles2"][:n],
        console_text,
    )


def test_format_block_layout():
    text = format_block(np.eye(3), [0.0, -0.001, 180.0], [1.5, float("nan"), -2.0])
    assert text == (
        "\t\r\n"
        "|1.0000000000\t0.0000000000\t0.0000000000|\r\n"
        "|0.0000000000\t1.0000000000\t0.0000000000|\r\n"
        "|0.0000000000\t0.0000000000\t1.0000000000|\r\n"
        "Formula 1:\t[0.00\t\t-0.00\t\t180.00\t]\r\n"
        "Formula 2:\t[1.50\t\tnan\t\t-2.00\t]\r\n"
    )
    assert format_blocks(np.eye(3)[None], [[0.0, -0.001, 180.0]], [[1.5, np.nan, -2.0]]) == text
    assert format_blocks(np.empty((0, 3, 3)), np.empty((0, 3)), np.empty((0, 3))) == ""
    with pytest.raises(ValueError):
        format_block(np.eye(2), [0, 0, 0], [0, 0, 0])


def test_header():
    assert format_header(True, True) == (
        "Inicio del programa\r\n"
        "Inicializacion del MPU6000:\r\n"
        "    3-Axis Gyroscope: ok!\n"
        "Inicializacion del HMC5883L:\r\n"
        "    3-Axis Magnetometer: ok!\n"
    )
    assert format_header(True, False).endswith(
        "Inicializacion del HMC5883L:\r\n    3-Axis Magnetometer: Error"
    )
    assert "    3-Axis Gyroscope: Error\n" in format_header(False, True)
    # header + first block, as the firmware's serial output would look with an error
    full = format_header(True, False) + format_block(np.eye(3), [0, 0, 0], [0, 0, 0])
    assert "    3-Axis Magnetometer: Error\t\r\n|1.0000000000" in full
