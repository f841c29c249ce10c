"""The ``scale``, ``offset`` and ``axis_sign`` stages: per-field, per-axis affine maps.

algorithm.md §4.1. With ``preset: arduimu_v3`` they hold the thesis constants
(imupipe/presets/arduimu_v3.yaml); explicit keys override the preset's.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from pydantic import Field as P
from pydantic import model_validator

from imupipe.algorithm.calibration import (
    MeanOffsetEstimator,
    apply_axis_sign,
    apply_matrix,
    check_axis_signs,
    mag_ref_bad_rows,
    scale_affine,
    scale_with_ref,
    subtract_offset,
)
from imupipe.errors import DataError
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Stage
from imupipe.pipeline.schema import FLOAT, Schema
from imupipe.plugins._common import as_float, per_axis

SENSOR_FIELDS = ("accel", "gyro", "mag", "temp")
_WIDTH = {"accel": 3, "gyro": 3, "mag": 3, "temp": 1}
Vector = float | list[float]
Matrix = list[list[float]]
_PRESET_HELP = (
    "fill in a preset: a name (arduimu_v3) or a file (./my_board.yaml, relative to the "
    "graph; imupipe calibrate writes one)"
)
_MATRIX_HELP = (
    "optional 3x3 matrix (rows) applied to the per-axis result: the full model "
    "(misalignment, cross-axis scale, soft iron) that imupipe calibrate writes"
)


def _check_matrix(m: Matrix | None) -> Matrix | None:
    if m is None:
        return m
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (3, 3):
        raise ValueError(f"matrix: give 3 rows of 3 numbers (got shape {a.shape})")
    if not np.isfinite(a).all() or abs(np.linalg.det(a)) < 1e-9:
        raise ValueError("matrix: must be finite and invertible")
    return m


def _apply_matrix(x: np.ndarray, m: Matrix | None) -> np.ndarray:
    return x if m is None else apply_matrix(x, m)


# ------------------------------------------------------------------------- scale


class LinearScale(Params):
    lsb_per_unit: Vector = P(description="counts per unit; one value or one per axis")
    intercept: Vector = P(0.0, description="added after dividing (temperature: 36.53)")
    unit: str = P(description="unit of the result, e.g. g, deg/s, degC")
    matrix: Matrix | None = P(None, description=_MATRIX_HELP + "; before the intercept")

    @model_validator(mode="after")
    def _matrix_ok(self):
        _check_matrix(self.matrix)
        return self


class RefScale(Params):
    gain: Vector = P(description="per-axis gain; result = gain * raw / ref (HMC5883L)")
    ref_field: str = P("mag_ref", description="field holding the self-test reference reading")
    ref_limits: tuple[float, float] | None = P(
        None, description="self-test limits (every ref axis strictly inside), warned about"
    )
    unit: str = P("au", description="unit of the result")
    matrix: Matrix | None = P(None, description=_MATRIX_HELP)

    @model_validator(mode="after")
    def _matrix_ok(self):
        _check_matrix(self.matrix)
        return self


class ScaleParams(Params):
    preset: str | None = P(None, description=_PRESET_HELP)
    accel: LinearScale | None = P(None, description="accelerometer: lsb -> g or m/s^2")
    gyro: LinearScale | None = P(None, description="gyroscope: lsb -> deg/s or rad/s")
    mag: RefScale | LinearScale | None = P(None, description="magnetometer: ratio to mag_ref")
    temp: LinearScale | None = P(None, description="temperature: lsb -> degC")


class Scale(Stage):
    """Unit scaling of raw counts: ``raw / lsb_per_unit + intercept`` per axis, and for the
    magnetometer ``gain · raw / mag_ref`` (the HMC5883L self-test ratio). Fields that are
    not configured pass through unchanged."""

    name = "scale"
    summary = "Unit scaling of raw counts (accel, gyro, mag via mag_ref, temp)"
    Params = ScaleParams
    needs = {"accel": ("lsb",), "gyro": ("lsb",), "mag": ("lsb",), "temp": ("lsb",)}
    adds = {"accel": "g", "gyro": "deg/s", "mag": "au", "temp": "degC"}

    def __init__(self, params: ScaleParams, ctx):
        super().__init__(params, ctx)
        self.maps = {f: getattr(params, f) for f in SENSOR_FIELDS if getattr(params, f)}
        if not self.maps:
            raise ValueError(
                "scale: configure at least one of accel, gyro, mag, temp (or a preset)"
            )
        if getattr(self.maps.get("temp"), "matrix", None) is not None:
            raise ValueError("scale: temp has one axis; a matrix needs three")
        self.ref_out_of_limits = 0
        # The per-axis constants, checked once (not on every batch): (lsb, intercept) of a
        # linear map, the gain of a ref map.
        self.consts: dict[str, tuple[np.ndarray, ...]] = {}
        for name, m in self.maps.items():
            if isinstance(m, RefScale):
                self.consts[name] = (per_axis(m.gain, 3, "mag gain"),)
            else:
                w = _WIDTH[name]
                self.consts[name] = (
                    per_axis(m.lsb_per_unit, w, f"{name} lsb_per_unit"),
                    per_axis(m.intercept, w, f"{name} intercept"),
                )

    def required_fields(self) -> Mapping[str, tuple[str, ...]]:
        needs = {f: ("lsb",) for f in self.maps}
        mag = self.maps.get("mag")
        if isinstance(mag, RefScale):
            needs[mag.ref_field] = ("lsb",)
        return needs

    def output_schema(self, schema: Schema) -> Schema:
        fields = [schema[f].with_unit(m.unit, FLOAT) for f, m in self.maps.items()]
        out = schema.with_fields(*fields)
        mag = self.maps.get("mag")
        if isinstance(mag, RefScale) and mag.ref_limits is not None:
            out = out.with_metadata(mag_ref_limits=list(mag.ref_limits))
        return out

    def process(self, batch: Batch) -> Batch:
        cols = {}
        for name, m in self.maps.items():
            raw = batch.columns[name]
            if isinstance(m, RefScale):
                # float64 once: the division and the limit check both read it
                ref = np.asarray(batch.columns[m.ref_field], dtype=np.float64)
                cols[name] = _apply_matrix(scale_with_ref(raw, ref, *self.consts[name]), m.matrix)
                if m.ref_limits is not None:
                    self._check_ref(ref, m.ref_limits)
            else:
                lsb, icp = self.consts[name]
                if raw.ndim == 1:  # a one-axis field (temp): scalars
                    lsb, icp = lsb.reshape(()), icp.reshape(())
                if m.matrix is None:
                    cols[name] = scale_affine(raw, lsb, icp)
                else:
                    cols[name] = apply_matrix(scale_affine(raw, lsb, 0.0), m.matrix) + icp
        return batch.with_columns(cols)

    def _check_ref(self, ref: np.ndarray, limits: tuple[float, float]) -> None:
        bad = mag_ref_bad_rows(ref, limits)
        if bad and not self.ref_out_of_limits:
            self.ctx.log.warning(
                "mag_ref is outside the HMC5883L self-test limits %s on at least one axis "
                "(3-Axis Magnetometer: Error); the magnetometer scale is suspect",
                tuple(limits),
            )
        self.ref_out_of_limits += bad

    def stats(self) -> dict:
        return {"mag_ref_out_of_limits": self.ref_out_of_limits} if self.ref_out_of_limits else {}


# ------------------------------------------------------------------------- offset


class FieldOffset(Params):
    value: Vector | None = P(None, description="fixed offset, in the field's current units")
    mean_of_first: int | None = P(
        None, ge=1, description="estimate the offset as the mean of the first N samples"
    )
    unit: str | None = P(
        None, description="unit 'value' is in; the field must be in it (catches a wrong order)"
    )
    matrix: Matrix | None = P(
        None,
        description="optional 3x3 matrix (rows) applied after subtracting: "
        "x' = matrix (x - offset) (soft iron; imupipe calibrate writes it)",
    )
    per_degc: Vector | None = P(
        None,
        description="temperature drift: the offset is value + per_degc (temp - temp_ref); "
        "needs a temp field in degC",
    )
    temp_ref: float | None = P(None, description="temperature (degC) at which 'value' holds")

    @model_validator(mode="after")
    def _one_of(self):
        if (self.value is None) == (self.mean_of_first is None):
            raise ValueError("give exactly one of 'value' and 'mean_of_first'")
        if (self.per_degc is None) != (self.temp_ref is None):
            raise ValueError("give both 'per_degc' and 'temp_ref', or neither")
        if self.per_degc is not None and self.value is None:
            raise ValueError("'per_degc' needs a fixed 'value'")
        _check_matrix(self.matrix)
        return self


class OffsetParams(Params):
    preset: str | None = P(None, description=_PRESET_HELP)
    accel: FieldOffset | None = None
    gyro: FieldOffset | None = None
    mag: FieldOffset | None = None
    temp: FieldOffset | None = None


class Offset(Stage):
    """Subtracts an offset per axis: fixed, or the mean of the first N samples (the gyro's
    start-up calibration). An estimated offset is applied to every sample, the first N
    included, so the stage holds those N samples back until the mean is known."""

    name = "offset"
    summary = "Offset compensation: fixed, or the mean of the first N samples"
    Params = OffsetParams
    needs = {"accel": (), "gyro": (), "mag": (), "temp": ()}

    def __init__(self, params: OffsetParams, ctx):
        super().__init__(params, ctx)
        self.offsets = {f: getattr(params, f) for f in SENSOR_FIELDS if getattr(params, f)}
        if not self.offsets:
            raise ValueError("offset: configure at least one of accel, gyro, mag, temp")
        temp = self.offsets.get("temp")
        if temp is not None and (temp.matrix is not None or temp.per_degc is not None):
            raise ValueError("offset: temp takes neither a matrix nor per_degc")
        self.estimators = {
            f: MeanOffsetEstimator(o.mean_of_first, _WIDTH[f])
            for f, o in self.offsets.items()
            if o.mean_of_first is not None
        }
        self.held: list[Batch] = []
        self.seen = 0
        self.fixed = {  # checked once, not on every batch
            f: per_axis(o.value, _WIDTH[f], f"{f} offset")
            for f, o in self.offsets.items()
            if o.value is not None
        }

    def required_fields(self) -> Mapping[str, tuple[str, ...]]:
        needs = {f: (o.unit,) if o.unit else () for f, o in self.offsets.items()}
        if any(o.per_degc is not None for o in self.offsets.values()):
            needs.setdefault("temp", ("degC",))
        return needs

    def output_schema(self, schema: Schema) -> Schema:
        fields = [schema[f].with_unit(schema[f].unit, FLOAT) for f in self.offsets]
        estimated = {f: e.samples for f, e in self.estimators.items()}
        return schema.with_fields(*fields).with_metadata(offset_estimated=estimated)

    def _offset(self, name: str) -> np.ndarray:
        if name in self.estimators:
            return self.estimators[name].offset
        return self.fixed[name]

    def _apply(self, batch: Batch) -> Batch:
        cols = {}
        for name, o in self.offsets.items():
            x = batch.columns[name]
            if o.per_degc is not None:  # per-sample offset, (n, width)
                temp = as_float(batch, "temp").reshape(-1, 1)
                temp = np.where(np.isfinite(temp), temp, o.temp_ref)  # no reading: no drift
                drift = per_axis(o.per_degc, _WIDTH[name], f"{name} per_degc")
                off = self._offset(name) + (temp - o.temp_ref) * drift
                if x.ndim == 1:
                    off = off[:, 0]
            else:
                off = self._offset(name)
                if x.ndim == 1:
                    off = off[0]
            cols[name] = _apply_matrix(subtract_offset(x, off), o.matrix)
        return batch.with_columns(cols)

    def process(self, batch: Batch) -> Batch | None:
        self.seen += len(batch)
        pending = [e for e in self.estimators.values() if not e.ready]
        if not pending:
            return self._apply(batch)
        for name, est in self.estimators.items():
            est.update(as_float(batch, name).reshape(len(batch), -1))
        self.held.append(batch)
        if all(e.ready for e in self.estimators.values()):
            held, self.held = self.held, []
            return self._apply(Batch.concat(held))
        return None

    def finish(self) -> Batch | None:
        if self.held:
            need = max(e.samples for e in self.estimators.values())
            raise DataError(
                f"offset: the stream ended after {self.seen} samples, but estimating the "
                f"offset needs the first {need} (lower mean_of_first, or use a longer recording)"
            )
        return None

    def stats(self) -> dict:
        out = {}
        for name, est in self.estimators.items():
            if est.ready:
                out[f"{name}_offset"] = [round(float(v), 6) for v in est.offset]
        return out


# ------------------------------------------------------------------------- axis_sign


Signs = list[int]


class AxisSignParams(Params):
    preset: str | None = P(None, description=_PRESET_HELP)
    accel: Signs | None = P(None, description="+1 or -1 per axis")
    gyro: Signs | None = P(None, description="+1 or -1 per axis (gyro stays the physical rate)")
    mag: Signs | None = P(None, description="+1 or -1 per axis")

    @model_validator(mode="after")
    def _signs(self):
        for name in ("accel", "gyro", "mag"):
            s = getattr(self, name)
            if s is not None and (len(s) != 3 or any(v not in (1, -1) for v in s)):
                raise ValueError(f"{name}: give three signs, each +1 or -1 (got {s})")
        return self


class AxisSign(Stage):
    """Aligns sensor axes with the accelerometer's frame by a sign per axis. Note the
    convention split (docs/algorithm.md): ``gyro`` stays the physical body rate, so the
    firmware's gyro signs −1,−1,−1 are not applied here but as the kinematic minus in
    ``propagate``."""

    name = "axis_sign"
    summary = "Axis sign alignment (+1/-1 per axis)"
    Params = AxisSignParams
    needs = {"accel": (), "gyro": (), "mag": ()}

    def __init__(self, params: AxisSignParams, ctx):
        super().__init__(params, ctx)
        self.signs = {f: getattr(params, f) for f in ("accel", "gyro", "mag") if getattr(params, f)}
        if not self.signs:
            raise ValueError("axis_sign: configure at least one of accel, gyro, mag")
        # x · (+1, +1, +1) is x, bit for bit (-0.0 and NaN included), so such a field is
        # passed on as it is when it is a C-ordered float64 column (what the product would
        # be), without a copy.
        self.factors = {f: check_axis_signs(s) for f, s in self.signs.items()}
        self.identity = {f for f, s in self.signs.items() if all(v == 1 for v in s)}

    def required_fields(self) -> Mapping[str, tuple[str, ...]]:
        return {f: () for f in self.signs}

    def output_schema(self, schema: Schema) -> Schema:
        return schema.with_fields(*(schema[f].with_unit(schema[f].unit, FLOAT) for f in self.signs))

    def process(self, batch: Batch) -> Batch:
        cols = {}
        for f, s in self.factors.items():
            x = batch.columns[f]
            same = f in self.identity and x.dtype == np.float64 and x.flags.c_contiguous
            cols[f] = x if same else apply_axis_sign(x, s)
        return batch.with_columns(cols)


@hookimpl
def imupipe_register_plugins(register):
    register(Scale)
    register(Offset)
    register(AxisSign)
