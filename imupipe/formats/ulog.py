"""PX4 ULog files (``.ulg``), through pyulog (the PX4 project's own parser).

pyulog decodes a topic's messages into numpy arrays (one per field, flattened names
such as ``gyro_rad[0]``); this module opens a file with clear errors, picks a topic
instance (``multi_id``) and describes the IMU topics imupipe reads: which fields make
``accel``, ``gyro``, ``mag`` and ``temp`` and in which unit. PX4 time stamps are
microseconds of the autopilot's boot clock; ``t_ns`` is that times 1000.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MAGIC = b"ULog\x01\x12\x35"

#: sensor_combined: accel invalid for this row (uORB's RELATIVE_TIMESTAMP_INVALID)
RELATIVE_TIMESTAMP_INVALID = 2147483647


class ULogError(ValueError):
    """The file is not a ULog file, or pyulog cannot read it."""


@dataclass(frozen=True)
class Vector:
    """A 3-vector of a topic: its fields, unit, and the time-step field it divides by
    (vehicle_imu's delta_angle / delta_angle_dt), if any."""

    fields: tuple[str, str, str]
    unit: str
    per_dt: str | None = None


#: topic -> imupipe field -> how to read it (units are imupipe's, no conversion needed)
TOPICS: dict[str, dict[str, Vector]] = {
    "sensor_combined": {
        "gyro": Vector(("gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"), "rad/s"),
        "accel": Vector(
            ("accelerometer_m_s2[0]", "accelerometer_m_s2[1]", "accelerometer_m_s2[2]"), "m/s^2"
        ),
    },
    "vehicle_imu": {
        "gyro": Vector(
            ("delta_angle[0]", "delta_angle[1]", "delta_angle[2]"), "rad/s", "delta_angle_dt"
        ),
        "accel": Vector(
            ("delta_velocity[0]", "delta_velocity[1]", "delta_velocity[2]"),
            "m/s^2",
            "delta_velocity_dt",
        ),
    },
    "sensor_gyro": {"gyro": Vector(("x", "y", "z"), "rad/s")},
    "sensor_accel": {"accel": Vector(("x", "y", "z"), "m/s^2")},
    "vehicle_magnetometer": {
        "mag": Vector(("magnetometer_ga[0]", "magnetometer_ga[1]", "magnetometer_ga[2]"), "gauss")
    },
    "sensor_mag": {"mag": Vector(("x", "y", "z"), "gauss")},
}

#: PX4 < 1.9 logged the magnetometer on the sensor_combined rows
SENSOR_COMBINED_MAG = Vector(
    ("magnetometer_ga[0]", "magnetometer_ga[1]", "magnetometer_ga[2]"), "gauss"
)

#: topics with a temperature in degC, and its field
TEMPERATURE = {
    "vehicle_imu_status": "temperature_accel",
    "sensor_accel": "temperature",
    "sensor_baro": "temperature",
}


def load(path: Path, topics: list[str] | None = None) -> Any:
    """The file parsed by pyulog (only ``topics``, if given); ULogError if it is not one."""
    from pyulog import ULog

    with Path(path).open("rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        raise ULogError(f"{path}: not a ULog file (no ULog header)")
    try:
        return ULog(str(path), topics)
    except Exception as exc:  # pyulog raises plain exceptions for damaged files
        raise ULogError(f"{path}: pyulog cannot read it ({exc})") from None


def instances(ulog: Any) -> dict[str, list[int]]:
    """topic name -> the multi_ids present."""
    out: dict[str, list[int]] = {}
    for d in ulog.data_list:
        out.setdefault(d.name, []).append(d.multi_id)
    return {k: sorted(v) for k, v in out.items()}


def topic(ulog: Any, name: str, instance: int = 0) -> dict[str, np.ndarray] | None:
    """The field arrays of one topic instance (pyulog's ``data``), or None."""
    for d in ulog.data_list:
        if d.name == name and d.multi_id == instance:
            return d.data
    return None


def time_ns(data: dict[str, np.ndarray]) -> np.ndarray:
    """The sample time: ``timestamp_sample`` where the topic has it, else ``timestamp``."""
    us = data["timestamp_sample"] if "timestamp_sample" in data else data["timestamp"]
    return us.astype(np.int64) * 1000


def vector(data: dict[str, np.ndarray], v: Vector) -> tuple[np.ndarray, np.ndarray | None]:
    """The (n, 3) float64 values and a presence mask (None: all present)."""
    xyz = np.stack([data[f].astype(np.float64) for f in v.fields], axis=1)
    if v.per_dt is None:
        return xyz, None
    dt = data[v.per_dt].astype(np.float64) * 1e-6
    ok = dt > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        out = xyz / np.where(ok, dt, 1.0)[:, None]
    return out, None if ok.all() else ok


def summarize_ulog(path: Path) -> dict[str, Any]:
    """The ``imupipe info`` object for a ULog file: one entry per topic instance."""
    from imupipe.formats.mcap_info import GAP_FACTOR, topic_stats

    ulog = load(path)
    entries = []
    for d in sorted(ulog.data_list, key=lambda d: (d.name, d.multi_id)):
        name = d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"
        e = topic_stats(name, d.name, d.data["timestamp"].astype(np.int64) * 1000, encoding="ulog")
        entries.append(e)
    firsts = [t["first_ns"] for t in entries if t["first_ns"] is not None]
    lasts = [t["last_ns"] for t in entries if t["last_ns"] is not None]
    start, end = (min(firsts), max(lasts)) if firsts else (None, None)
    imu = {*TOPICS, *TEMPERATURE}
    return {
        "path": str(path),
        "format": "ulog",
        "messages": sum(t["count"] for t in entries),
        "topics": entries,
        "imu_topics": sorted(t["topic"] for t in entries if t["type"] in imu),
        "start_ns": start,
        "end_ns": end,
        "duration_s": None if start is None else (end - start) / 1e9,
        "size_bytes": Path(path).stat().st_size,
        "gap_factor": GAP_FACTOR,
        "info": {k: v for k, v in ulog.msg_info_dict.items() if isinstance(v, str | int)},
        "warnings": [f"dropouts: {len(ulog.dropouts)}"] if ulog.dropouts else [],
    }


__all__ = [
    "MAGIC",
    "TEMPERATURE",
    "TOPICS",
    "ULogError",
    "Vector",
    "instances",
    "load",
    "summarize_ulog",
    "time_ns",
    "topic",
    "vector",
]
