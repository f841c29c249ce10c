"""Column maps of the ``csv`` source for foreign CSVs: a YAML file, or a named layout.

``imupipe convert --columns MAP`` and ``imupipe info --columns MAP`` take either a YAML
file with the csv source's ``time:`` and ``columns:`` parameters::

    time: {column: "Time (s)", unit: s}
    columns:
      gyro: {columns: ["Gyro X", "Gyro Y", "Gyro Z"], unit: deg/s}
      accel: {columns: ["Accel X", "Accel Y", "Accel Z"], unit: g}

or the name of one of :data:`LAYOUTS`, the exports whose headers are fixed by the tool
that writes them (the column names are taken from that tool's source):

- ``mavlogdump-imu``: ``mavlogdump.py --format csv --types IMU log.bin`` (pymavlink,
  ``tools/mavlogdump.py``: a ``timestamp`` column in seconds, then the ``FMT`` columns
  of ArduPilot's IMU message: GyrX..Z in rad/s, AccX..Z in m/s/s).
- ``ulog2csv-sensor_combined``: ``ulog2csv log.ulg`` -> ``*_sensor_combined_0.csv``
  (pyulog, ``pyulog/ulog2csv.py``: ``timestamp`` in microseconds, ``gyro_rad[i]``,
  ``accelerometer_m_s2[i]``).
- ``phyphox-accelerometer``, ``phyphox-gyroscope``, ``phyphox-magnetometer``: phyphox's
  CSV export, one file per sensor: ``"Time (s)"`` in seconds from the start, then
  ``"Acceleration x (m/s^2)"`` (the "Acceleration with g" sensor), ``"Gyroscope x
  (rad/s)"`` or ``"Magnetic field x (µT)"``.
- ``sensorlogger-totalacceleration``, ``sensorlogger-gyroscope``,
  ``sensorlogger-magnetometer``: Sensor Logger's zip export (Android and iOS), one file
  per sensor: ``time`` in ns since the epoch, ``seconds_elapsed``, ``z``, ``y``, ``x``;
  m/s², rad/s, µT (its UNITS.md). Its ``Accelerometer.csv`` has gravity removed, so it
  is not a specific force and has no layout here; Android's ``TotalAcceleration.csv`` is.

A phone writes each sensor to its own file at its own rate: read each with its layout
and align them with the ``join`` stage (``examples/phone_to_mcap.yaml``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from imupipe.errors import ConfigError

__all__ = ["LAYOUTS", "load_column_map"]


def _xyz(fmt: str) -> list[str]:
    return [fmt.format(a) for a in ("X", "Y", "Z")]


LAYOUTS: dict[str, dict[str, Any]] = {
    "mavlogdump-imu": {
        "time": {"column": "timestamp", "unit": "s"},
        "columns": {
            "accel": {"columns": _xyz("Acc{}"), "unit": "m/s^2"},
            "gyro": {"columns": _xyz("Gyr{}"), "unit": "rad/s"},
        },
    },
    **{
        f"phyphox-{sensor}": {
            "time": {"column": "Time (s)", "unit": "s"},
            "columns": {
                field: {"columns": [f"{label} {a} ({unit_text})" for a in "xyz"], "unit": unit}
            },
        }
        for sensor, field, label, unit_text, unit in (
            ("accelerometer", "accel", "Acceleration", "m/s^2", "m/s^2"),
            ("gyroscope", "gyro", "Gyroscope", "rad/s", "rad/s"),
            ("magnetometer", "mag", "Magnetic field", "\u00b5T", "uT"),
        )
    },
    **{
        f"sensorlogger-{sensor}": {
            "time": {"column": "time", "unit": "ns"},
            "columns": {field: {"columns": ["x", "y", "z"], "unit": unit}},
        }
        for sensor, field, unit in (
            ("totalacceleration", "accel", "m/s^2"),
            ("gyroscope", "gyro", "rad/s"),
            ("magnetometer", "mag", "uT"),
        )
    },
    "ulog2csv-sensor_combined": {
        "time": {"column": "timestamp", "unit": "us"},
        "columns": {
            "accel": {"columns": [f"accelerometer_m_s2[{i}]" for i in range(3)], "unit": "m/s^2"},
            "gyro": {"columns": [f"gyro_rad[{i}]" for i in range(3)], "unit": "rad/s"},
        },
    },
}


def load_column_map(value: str) -> dict[str, Any]:
    """``{"time": ..., "columns": ...}`` from a layout name or a YAML file."""
    if value in LAYOUTS:
        return LAYOUTS[value]
    path = Path(value)
    if not path.is_file():
        raise ConfigError(
            f"--columns {value!r}: neither a YAML file nor a named layout "
            f"({', '.join(sorted(LAYOUTS))})"
        )
    from ruamel.yaml import YAML, YAMLError

    try:
        if path.stat().st_size > 1 << 20:
            raise ConfigError(f"--columns {value}: a column map is not over 1 MiB")
        doc = YAML(typ="safe").load(path.read_text(encoding="utf-8"))
    except (YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--columns {value}: not YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict) or set(doc) != {"time", "columns"}:
        raise ConfigError(
            f"--columns {value}: give a mapping with exactly 'time:' and 'columns:' "
            "(the csv source's parameters)"
        )
    return doc
