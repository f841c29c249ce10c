"""The thesis console format (annex G/I ``printdata``), algorithm.md §5.

Each block, for one DCM (``Serial.println`` ends a line with ``\\r\\n``)::

    \\t\\r\\n
    |d00\\td01\\td02|\\r\\n
    |d10\\td11\\td12|\\r\\n
    |d20\\td21\\td22|\\r\\n
    Formula 1:\\t[roll\\t\\tpitch\\t\\tyaw\\t]\\r\\n
    Formula 2:\\t[roll\\t\\tpitch\\t\\tyaw\\t]\\r\\n

DCM entries with 10 decimals, angles with 2, both with Arduino's float printing
(:mod:`imupipe.algorithm.arduino`). The yaw passed in is printed as is: the firmware
prints the declination-corrected yaw, so pass angles that already include it.
"""

from __future__ import annotations

import numpy as np

from .arduino import arduino_float, arduino_float_array

__all__ = ["format_block", "format_blocks", "format_header"]

DCM_DIGITS = 10
ANGLE_DIGITS = 2


def format_block(dcm, angles, angles2, *, float32: bool = False) -> str:
    """One ``printdata`` block for a (3, 3) DCM and two (3,) angle triples (degrees)."""
    d = np.asarray(dcm, dtype=np.float64)
    a1 = np.asarray(angles, dtype=np.float64).reshape(-1)
    a2 = np.asarray(angles2, dtype=np.float64).reshape(-1)
    if d.shape != (3, 3) or a1.shape != (3,) or a2.shape != (3,):
        raise ValueError("format_block needs dcm of shape (3, 3) and angles of shape (3,)")
    p = arduino_float
    rows = [
        "|" + "\t".join(p(float(d[r, c]), DCM_DIGITS, float32=float32) for c in range(3)) + "|"
        for r in range(3)
    ]
    f1 = "\t\t".join(p(float(v), ANGLE_DIGITS, float32=float32) for v in a1)
    f2 = "\t\t".join(p(float(v), ANGLE_DIGITS, float32=float32) for v in a2)
    return (
        "\t\r\n"
        + "\r\n".join(rows)
        + "\r\n"
        + f"Formula 1:\t[{f1}\t]\r\n"
        + f"Formula 2:\t[{f2}\t]\r\n"
    )


def format_blocks(dcm, angles, angles2, *, float32: bool = False) -> str:
    """Many blocks at once: ``dcm`` (n, 3, 3), ``angles``/``angles2`` (n, 3).

    Equal to ``"".join(format_block(...) for each row)``, but the number formatting is
    vectorised.
    """
    d = np.asarray(dcm, dtype=np.float64)
    a1 = np.asarray(angles, dtype=np.float64)
    a2 = np.asarray(angles2, dtype=np.float64)
    if d.ndim != 3 or d.shape[1:] != (3, 3) or a1.shape != (len(d), 3) or a2.shape != a1.shape:
        raise ValueError("format_blocks needs dcm (n, 3, 3) and angles, angles2 (n, 3)")
    n = len(d)
    if n == 0:
        return ""
    ds = arduino_float_array(d, DCM_DIGITS, float32=float32)
    s1 = arduino_float_array(a1, ANGLE_DIGITS, float32=float32)
    s2 = arduino_float_array(a2, ANGLE_DIGITS, float32=float32)
    parts: list[str] = []
    for i in range(n):
        q = ds[9 * i : 9 * i + 9]
        r1 = s1[3 * i : 3 * i + 3]
        r2 = s2[3 * i : 3 * i + 3]
        parts.append(
            f"\t\r\n|{q[0]}\t{q[1]}\t{q[2]}|\r\n|{q[3]}\t{q[4]}\t{q[5]}|\r\n"
            f"|{q[6]}\t{q[7]}\t{q[8]}|\r\n"
            f"Formula 1:\t[{r1[0]}\t\t{r1[1]}\t\t{r1[2]}\t]\r\n"
            f"Formula 2:\t[{r2[0]}\t\t{r2[1]}\t\t{r2[2]}\t]\r\n"
        )
    return "".join(parts)


def format_header(gyro_ok: bool = True, mag_ok: bool = True) -> str:
    """The start-up header printed before the first block (algorithm.md §5).

    Reproduces the firmware's line endings: ``println`` lines end with ``\\r\\n``, the two
    sensor status lines are ``print``-ed with a bare ``\\n``, and the magnetometer error
    line has no line ending at all (the first block's ``\\t\\r\\n`` ends it), exactly as
    the firmware prints it. ``mag_ok`` is the self-test check of all three ``mag_ref``
    axes (the firmware only reports the x axis, an if/else slip; see algorithm.md §5).

    The firmware has no gyroscope error message; for ``gyro_ok=False`` (the offset
    estimate could not be made) imupipe prints ``    3-Axis Gyroscope: Error`` followed by
    ``\\n``, so the next header line still starts on its own line.
    """
    gyro = "    3-Axis Gyroscope: ok!\n" if gyro_ok else "    3-Axis Gyroscope: Error\n"
    mag = "    3-Axis Magnetometer: ok!\n" if mag_ok else "    3-Axis Magnetometer: Error"
    return (
        "Inicio del programa\r\n"
        "Inicializacion del MPU6000:\r\n"
        f"{gyro}"
        "Inicializacion del HMC5883L:\r\n"
        f"{mag}"
    )
