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
