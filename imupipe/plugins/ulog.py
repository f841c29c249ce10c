"""The ``ulog`` source: PX4 ULog files (``.ulg``) through pyulog, docs/formats.md.

One row per message of the IMU topic (``sensor_combined``, ``vehicle_imu`` or the raw
``sensor_gyro`` with ``sensor_accel``), with ``mag`` (``vehicle_magnetometer`` or
``sensor_mag``) and ``temp`` (the IMU's temperature or ``sensor_baro``) held onto its
rows (:mod:`imupipe.pipeline.align`). Units are already imupipe's (m/s^2, rad/s, gauss,
degC); ``t_ns`` is the PX4 boot clock (``timestamp_sample``, else ``timestamp``, in µs)
times 1000.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field as ParamField

from imupipe.formats import ulog as ul
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.align import AlignedInput, Aligner
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.plugin import Source
from imupipe.pipeline.schema import FLOAT, Field, Schema

ImuTopic = Literal["auto", "sensor_combined", "vehicle_imu", "sensor"]
#: what "auto" tries, in order ("sensor" is sensor_gyro + sensor_accel)
IMU_ORDER = ("sensor_combined", "vehicle_imu", "sensor")
MAG_ORDER = ("vehicle_magnetometer", "sensor_mag")


class ULogParams(Params):
    path: FilePath = ParamField(description="the .ulg file (relative to the graph's folder)")
    imu_topic: ImuTopic = ParamField(
        "auto",
        description="rows from sensor_combined, vehicle_imu (delta angle/velocity over their "
        "dt) or sensor (sensor_gyro rows, sensor_accel joined); auto: the first present",
    )
    instance: int = ParamField(
        0, ge=0, description="instance (multi_id) of vehicle_imu / sensor_gyro / sensor_accel"
    )
    mag_topic: Literal["auto", "vehicle_magnetometer", "sensor_mag", "sensor_combined", "none"] = (
        ParamField(
            "auto",
            description="mag from this topic (sensor_combined: its magnetometer_ga, PX4 < 1.9); "
            "auto: the first present, none: no mag",
        )
    )
    mag_instance: int = ParamField(0, ge=0, description="instance of the mag topic")
    temp: Literal["auto", "imu", "baro", "none"] = ParamField(
        "auto",
        description="temp from the IMU (vehicle_imu_status.temperature_accel or "
        "sensor_accel.temperature), from sensor_baro, or none; auto: imu, else baro",
    )
    baro_instance: int = ParamField(0, ge=0, description="instance of sensor_baro for temp")
    max_age: float = ParamField(
        0.5, gt=0, description="seconds a held mag (or sensor_accel) value may be old, else masked"
    )
    temp_max_age: float = ParamField(
        5.0, gt=0, description="seconds a held temp may be old (PX4 logs it slowly), else masked"
    )


#: every topic the source may read
_TOPICS = [
    "sensor_combined",
    "vehicle_imu",
    "vehicle_imu_status",
    "sensor_gyro",
    "sensor_accel",
    "vehicle_magnetometer",
    "sensor_mag",
    "sensor_baro",
]


class ULogSource(Source):
    """Reads PX4 ULog files with pyulog: one row per message of the IMU topic
    (sensor_combined's gyro time stamp, vehicle_imu's or sensor_gyro's timestamp_sample);
    accel [m/s^2], gyro [rad/s]; mag [gauss] and temp [degC] from their topics, held
    onto the rows (masked once older than max_age). sensor_combined rows whose
    accelerometer_timestamp_relative is invalid have accel masked; vehicle_imu's deltas
    are divided by their dt (masked where dt is 0). Every instance (multi_id) can be
    chosen. pyulog holds the chosen topics in memory (about 100 bytes per message)."""

    name = "ulog"
    summary = "Read IMU, magnetometer and temperature topics from a PX4 ULog file (.ulg)"
    Params = ULogParams

    def __init__(self, params: ULogParams, ctx):
        super().__init__(params, ctx)
        self.path = Path(params.path)
        self._ulog: Any = None
        self._schema: Schema | None = None
        self._parts: dict[str, tuple[Batch, str, str]] = {}
        self.rows = 0
        self.aligner: Aligner | None = None

    def input_paths(self) -> list[Path]:
        return [self.path]

    def _load(self) -> Any:
        if self._ulog is None:
            if not self.path.is_file():
                raise ParamError("path", f"no such file: {self.path}")
            try:
                self._ulog = ul.load(self.path, _TOPICS)
            except ul.ULogError as exc:
                raise ParamError("path", str(exc)) from None
        return self._ulog

    def _need(self, name: str, instance: int, param: str) -> dict[str, np.ndarray]:
        data = ul.topic(self._load(), name, instance)
        if data is None:
            have = ul.instances(self._load()).get(name)
            what = f"instances {have}" if have else "no such topic"
            raise ParamError(param, f"{self.path}: no {name} instance {instance} ({what})")
        return data

    def _imu(self) -> tuple[str, Batch]:
        p = self.params
        present = ul.instances(self._load())
        choice = p.imu_topic
        if choice == "auto":
            found = [
                c
                for c in IMU_ORDER
                if (c == "sensor" and "sensor_gyro" in present and "sensor_accel" in present)
                or c in present
            ]
            if not found:
                raise ParamError(
                    "imu_topic", f"{self.path}: no IMU topic ({', '.join(IMU_ORDER)}) in the log"
                )
            choice = found[0]
        instance = 0 if choice == "sensor_combined" else p.instance
        if choice == "sensor":
            gyro = self._need("sensor_gyro", instance, "instance")
            accel = self._need("sensor_accel", instance, "instance")
            g, _ = ul.vector(gyro, ul.TOPICS["sensor_gyro"]["gyro"])
            a, _ = ul.vector(accel, ul.TOPICS["sensor_accel"]["accel"])
            self._parts["accel"] = (Batch(ul.time_ns(accel), {"accel": a}), "nearest", "accel")
            return choice, Batch(ul.time_ns(gyro), {"gyro": g})
        data = self._need(choice, instance, "instance")
        cols, masks = {}, {}
        for name, v in ul.TOPICS[choice].items():
            cols[name], masks[name] = ul.vector(data, v)
        if choice == "sensor_combined":
            rel = data["accelerometer_timestamp_relative"]
            ok = rel != ul.RELATIVE_TIMESTAMP_INVALID
            masks["accel"] = None if ok.all() else ok
            t = data["timestamp"].astype(np.int64) * 1000
            self._inline = dict(data)  # PX4 < 1.9 also logged mag and baro here
        else:
            t = ul.time_ns(data)
        return choice, Batch(t, {}, {}).with_columns(cols, masks)

    def _secondary(self, imu: str) -> None:
        p = self.params
        present = ul.instances(self._load())
        inline = getattr(self, "_inline", {})
        mag = p.mag_topic
        if mag == "auto":
            mag = next((m for m in MAG_ORDER if m in present), "none")
            if mag == "none" and "magnetometer_ga[0]" in inline:
                mag = "sensor_combined"
        if mag == "sensor_combined":  # the row's own (held by PX4), no join needed
            m, _ = ul.vector(inline, ul.SENSOR_COMBINED_MAG)
            ok = inline["magnetometer_timestamp_relative"] != ul.RELATIVE_TIMESTAMP_INVALID
            self._rows = self._rows.with_columns({"mag": m}, {"mag": ok})
        elif mag != "none":
            data = self._need(mag, p.mag_instance, "mag_instance")
            m, _ = ul.vector(data, ul.TOPICS[mag]["mag"])
            self._parts["mag"] = (Batch(ul.time_ns(data), {"mag": m}), "hold", "mag")
        temp = None
        if p.temp in ("auto", "imu"):
            topic, inst = ("sensor_accel", p.instance)
            if imu == "vehicle_imu":
                status = ul.topic(self._load(), "vehicle_imu_status", p.instance)
                if status is not None and ul.TEMPERATURE["vehicle_imu_status"] in status:
                    topic = "vehicle_imu_status"
            elif imu == "sensor_combined":
                inst = 0
            data = ul.topic(self._load(), topic, inst)
            if data is not None and ul.TEMPERATURE[topic] in data:
                temp = (topic, data)
            elif p.temp == "imu":
                raise ParamError("temp", f"{self.path}: no IMU temperature ({topic} {inst})")
        if temp is None and p.temp in ("auto", "baro"):
            data = ul.topic(self._load(), "sensor_baro", p.baro_instance)
            if data is not None:
                temp = ("sensor_baro", data)
            elif "baro_temp_celcius" in inline:  # PX4 < 1.9: on the sensor_combined rows
                ok = inline["baro_timestamp_relative"] != ul.RELATIVE_TIMESTAMP_INVALID
                if ok.any():  # (a log without a baro marks every row invalid: no temp)
                    values = inline["baro_temp_celcius"].astype(np.float64)
                    self._rows = self._rows.with_columns({"temp": values}, {"temp": ok})
                return
            elif p.temp == "baro":
                self._need("sensor_baro", p.baro_instance, "baro_instance")
        if temp is not None:
            topic, data = temp
            values = data[ul.TEMPERATURE[topic]].astype(np.float64)
            self._parts["temp"] = (Batch(ul.time_ns(data), {"temp": values}), "hold", "temp")

    def schema(self) -> Schema:
        if self._schema is None:
            imu, self._rows = self._imu()
            self._secondary(imu)
            self.imu_topic = imu
            fields = [Field("accel", (3,), "m/s^2", FLOAT), Field("gyro", (3,), "rad/s", FLOAT)]
            if "mag" in self._parts or "mag" in self._rows.columns:
                fields.append(Field("mag", (3,), "gauss", FLOAT))
            if "temp" in self._parts or "temp" in self._rows.columns:
                fields.append(Field("temp", (), "degC", FLOAT))
            meta = {"source": "ulog", "path": str(self.path), "imu_topic": imu}
            self._schema = Schema(tuple(fields), meta)
        return self._schema

    def total_hint(self) -> int | None:
        self.schema()
        return len(self._rows)

    def batches(self, batch_size: int) -> Iterator[Batch]:
        schema = self.schema()
        gap = round(self.params.max_age * 1e9)
        rate_fields = list(self._rows.columns)
        inputs = {"imu": AlignedInput(schema.select(rate_fields), rate_fields)}
        for key, (_, method, name) in self._parts.items():
            age = round(self.params.temp_max_age * 1e9) if key == "temp" else gap
            inputs[key] = AlignedInput(schema.select([name]), [name], method, age)  # type: ignore[arg-type]
        self.aligner = aligner = Aligner("imu", inputs)
        for key, (b, _, _) in self._parts.items():
            aligner.add(key, b)
            aligner.end(key)
        rows = self._rows
        order = [f.name for f in schema.fields]
        for start in range(0, len(rows), batch_size):
            aligner.add("imu", rows.slice(start, start + batch_size))
            if start + batch_size >= len(rows):
                aligner.end("imu")
            out = aligner.emit()
            if out is not None:
                out = out.select(order)
                self.rows += len(out)
                yield out

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rows": self.rows}
        if self._schema is not None:
            out["imu_topic"] = self.imu_topic
        if self.aligner is not None:
            out.update({k: v for k, v in self.aligner.stats().items() if k != "rows"})
        return out

    def close(self) -> None:
        self._ulog = None
        self._parts = {}


@hookimpl
def imupipe_register_plugins(register):
    register(ULogSource)
