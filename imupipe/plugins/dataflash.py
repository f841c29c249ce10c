"""The ``dataflash`` source: ArduPilot DataFlash logs (``.bin``), docs/formats.md.

One row per ``IMU`` record of the chosen instance (``IMU``/``IMU2``/``IMU3`` in older
logs, the ``I`` column of ``IMU`` in newer ones): ``accel`` from AccX..Z, ``gyro`` from
GyrX..Z, ``temp`` from the IMU's ``T`` (or BARO's ``Temp``); ``mag`` from MagX..Z of the
chosen ``MAG`` instance, held onto the IMU rows (:mod:`imupipe.pipeline.align`). FMTU's
units and MULT's multipliers are applied, then converted to imupipe's units; ``TimeUS``
(the autopilot's boot clock) becomes ``t_ns``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field as ParamField

from imupipe.formats import dataflash as df
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.align import AlignedInput, Aligner
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.plugin import Source
from imupipe.pipeline.schema import FLOAT, Field, Schema
from imupipe.pipeline.units import factor

#: the first bytes read at build time for the FMT records (ArduPilot writes them first)
HEADER_BYTES = 4 << 20

#: DataFlash unit labels (UNIT records) -> imupipe units
UNITS = {"rad/s": "rad/s", "m/s/s": "m/s^2", "Gauss": "gauss", "degC": "degC", "deg/s": "deg/s"}

#: field -> (message, columns, unit before the multiplier when FMTU does not say,
#: multiplier when FMTU does not say, imupipe unit)
SENSORS: dict[str, tuple[str, tuple[str, ...], str, float, str]] = {
    "accel": ("IMU", ("AccX", "AccY", "AccZ"), "m/s/s", 1.0, "m/s^2"),
    "gyro": ("IMU", ("GyrX", "GyrY", "GyrZ"), "rad/s", 1.0, "rad/s"),
    "mag": ("MAG", ("MagX", "MagY", "MagZ"), "Gauss", 1e-3, "gauss"),
    "temp_imu": ("IMU", ("T",), "degC", 1.0, "degC"),
    "temp_baro": ("BARO", ("Temp",), "degC", 1.0, "degC"),
}

#: instance 1, 2 of the older logs' message names
OLD_NAMES = {"IMU": ("IMU2", "IMU3"), "MAG": ("MAG2", "MAG3"), "BARO": ("BAR2", "BAR3")}


class DataFlashParams(Params):
    path: FilePath = ParamField(description="the .bin log (relative to the graph's folder)")
    imu: int = ParamField(0, ge=0, description="IMU instance (0: IMU, 1: IMU2 or I=1, ...)")
    mag: int | None = ParamField(
        0, ge=0, description="MAG instance joined as mag (null: no mag field)"
    )
    temp: Literal["imu", "baro", "none"] = ParamField(
        "imu", description="temp from the IMU's T column, from BARO's Temp, or none"
    )
    baro: int = ParamField(0, ge=0, description="BARO instance for temp: baro")
    max_age: float = ParamField(
        0.5, gt=0, description="seconds a held mag or baro value may be old before it is masked"
    )


def _message(formats: dict[str, df.MessageFormat], base: str, instance: int):
    """(format, instance value to select or None) of a sensor instance, or None."""
    fmt = formats.get(base)
    if fmt is not None and fmt.instance_field is not None:
        return fmt, instance
    if instance == 0:
        return (fmt, None) if fmt is not None else None
    names = OLD_NAMES.get(base, ())
    if instance - 1 < len(names) and names[instance - 1] in formats:
        return formats[names[instance - 1]], None
    return None


def column_scale(fmt: df.MessageFormat, column: str, unit: str, mult: float, to: str) -> float:
    """The factor from pymavlink's value of ``column`` to imupipe's unit: MULT's
    multiplier (unless the format character scales it already), then the unit's."""
    ch = fmt.format[fmt.columns.index(column)]
    label = fmt.units.get(column, unit)
    m = fmt.mults.get(column, mult) if ch not in "cCeEL" else 1.0
    if m == 0:  # '-': no multiplier
        m = 1.0
    src = UNITS.get(label)
    if src is None:
        raise ParamError("path", f"{fmt.name}.{column} is in {label!r}, which imupipe cannot use")
    return m * factor(src, to)


def scaled(fmt: df.MessageFormat, rec: np.ndarray, column: str, scale: float) -> np.ndarray:
    """pymavlink's value times ``scale``, rounded like DFReader's own multipliers
    (dividing by 1/scale when scale < 1)."""
    v = df.values(fmt, rec, column).astype(np.float64)
    if scale == 1.0:
        return v
    if 0.0 < scale < 1.0:
        return v / (1 / scale)
    return v * scale


def time_ns(fmt: df.MessageFormat, rec: np.ndarray) -> np.ndarray:
    if "TimeUS" in fmt.columns:
        return rec["TimeUS"].astype(np.int64) * 1000
    if "TimeMS" in fmt.columns:
        return rec["TimeMS"].astype(np.int64) * 1_000_000
    raise ParamError("path", f"{fmt.name} has no TimeUS or TimeMS column")


class DataFlashSource(Source):
    """Reads ArduPilot DataFlash logs (.bin) with a vectorised reader (the values are
    pymavlink DFReader's, tested record for record): one row per IMU record of the
    chosen instance; accel [m/s^2], gyro [rad/s], temp [degC] from the IMU (or BARO),
    mag [gauss] from the chosen MAG instance held onto the rows (masked once older than
    max_age). t_ns is TimeUS, the autopilot's time since boot. Bad bytes are skipped
    like DFReader does (counted in the run summary); a cut-off last record is dropped."""

    name = "dataflash"
    summary = "Read IMU, MAG and BARO records from an ArduPilot DataFlash log (.bin)"
    Params = DataFlashParams

    def __init__(self, params: DataFlashParams, ctx):
        super().__init__(params, ctx)
        self.path = Path(params.path)
        self._schema: Schema | None = None
        self._plan: dict[str, Any] = {}
        self._log: df.DataFlashLog | None = None
        self.rows = 0
        self.aligner: Aligner | None = None

    def input_paths(self) -> list[Path]:
        return [self.path]

    def _open(self) -> df.DataFlashLog:
        if not self.path.is_file():
            raise ParamError("path", f"no such file: {self.path}")
        try:
            return df.DataFlashLog(self.path)
        except df.DataFlashError as exc:
            raise ParamError("path", str(exc)) from None

    def _header_formats(self) -> dict[str, df.MessageFormat]:
        """The FMT records (with FMTU's units): those of the first HEADER_BYTES, where
        ArduPilot writes them; the whole file if the IMU's is not among them."""
        for end in (HEADER_BYTES, None):
            log = self._open()
            try:
                for _ in log.rounds({"FMTU", "UNIT", "MULT"}, end=end):
                    pass
                if "IMU" in log.by_name or end is None or len(log.buf) <= HEADER_BYTES:
                    return dict(log.by_name)
            finally:
                log.close()
        raise AssertionError("unreachable")

    def schema(self) -> Schema:
        if self._schema is not None:
            return self._schema
        p = self.params
        formats = self._header_formats()
        imu = _message(formats, "IMU", p.imu)
        if imu is None:
            have = sorted(n for n in formats if n.startswith("IMU")) or ["none"]
            raise ParamError(
                "imu", f"{self.path}: no IMU instance {p.imu} (IMU messages: {', '.join(have)})"
            )
        plan: dict[str, Any] = {"imu": imu}
        fields = [Field("accel", (3,), "m/s^2", FLOAT), Field("gyro", (3,), "rad/s", FLOAT)]
        if p.mag is not None:
            mag = _message(formats, "MAG", p.mag)
            if mag is None:
                raise ParamError(
                    "mag", f"{self.path}: no MAG instance {p.mag} (set mag: null to read none)"
                )
            plan["mag"] = mag
            fields.append(Field("mag", (3,), "gauss", FLOAT))
        if p.temp == "imu":
            if "T" not in imu[0].columns:
                raise ParamError("temp", f"{imu[0].name} has no T column; use temp: baro or none")
            fields.append(Field("temp", (), "degC", FLOAT))
        elif p.temp == "baro":
            baro = _message(formats, "BARO", p.baro)
            if baro is None:
                raise ParamError("baro", f"{self.path}: no BARO instance {p.baro}")
            plan["baro"] = baro
            fields.append(Field("temp", (), "degC", FLOAT))
        self._plan = plan
        self._schema = Schema(tuple(fields), {"source": "dataflash", "path": str(self.path)})
        return self._schema

    def _rows(self, log: df.DataFlashLog, key: str, offsets: np.ndarray) -> Batch | None:
        fmt, instance = self._plan[key]
        rec = log.records(log.formats[fmt.type], offsets)
        fmt = log.formats[fmt.type]  # with FMTU's units by now
        if instance is not None:
            rec = rec[rec[fmt.instance_field] == instance]
        if len(rec) == 0:
            return None
        cols: dict[str, np.ndarray] = {}
        wanted = {"imu": ["accel", "gyro"], "mag": ["mag"], "baro": ["temp_baro"]}[key]
        if key == "imu" and self.params.temp == "imu":
            wanted.append("temp_imu")
        for name in wanted:
            _, columns, unit, mult, to = SENSORS[name]
            parts = [scaled(fmt, rec, c, column_scale(fmt, c, unit, mult, to)) for c in columns]
            out = "temp" if name.startswith("temp") else name
            cols[out] = parts[0] if len(parts) == 1 else np.stack(parts, axis=1)
        return Batch(time_ns(fmt, rec), cols)

    def batches(self, batch_size: int) -> Iterator[Batch]:
        schema = self.schema()
        plan = self._plan
        by_type = {key: fmt.type for key, (fmt, _) in plan.items()}
        inputs = {
            key: AlignedInput(
                schema.select(["accel", "gyro", *(["temp"] if self.params.temp == "imu" else [])])
                if key == "imu"
                else schema.select(["mag" if key == "mag" else "temp"]),
                [],
                "hold",
                round(self.params.max_age * 1e9),
            )
            for key in plan
        }
        for inp in inputs.values():
            inp.fields = inp.schema.names
        self.aligner = aligner = Aligner("imu", inputs)
        self._log = log = self._open()
        names = {fmt.name for fmt, _ in plan.values()}
        for found in log.rounds(names):
            for key, t in by_type.items():
                if t in found.offsets:
                    b = self._rows(log, key, found.offsets[t])
                    if b is not None:
                        aligner.add(key, b)
            out = aligner.emit()
            if out is not None:
                yield from self._cut(out, batch_size)
        for key in plan:
            aligner.end(key)
        out = aligner.emit()
        if out is not None:
            yield from self._cut(out, batch_size)
        if log.skipped:
            self.ctx.log.warning("%s: skipped %d bad bytes", self.path, log.skipped)
        if log.truncated:
            self.ctx.log.warning("%s: the last record is cut off (dropped)", self.path)

    def _cut(self, batch: Batch, batch_size: int) -> Iterator[Batch]:
        for start in range(0, len(batch), batch_size):
            part = batch.slice(start, start + batch_size)
            self.rows += len(part)
            yield part

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rows": self.rows}
        if self._log is not None:
            if self._log.skipped:
                out["skipped_bytes"] = self._log.skipped
            if self._log.truncated:
                out["truncated"] = True
        if self.aligner is not None:
            out.update({k: v for k, v in self.aligner.stats().items() if k != "rows"})
        return out

    def close(self) -> None:
        if self._log is not None:
            self._log.close()


@hookimpl
def imupipe_register_plugins(register):
    register(DataFlashSource)
