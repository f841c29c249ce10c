"""The ``dcm_init``, ``propagate`` and ``angles`` stages (algorithm.md §4.3–4.5)."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field as P

from imupipe.algorithm.angles import extract_angles, formula1, formula2
from imupipe.algorithm.dcm import InitAccumulator, ThesisState, auto_backend, propagate_thesis
from imupipe.algorithm.declination import add_declination_to_yaw
from imupipe.algorithm.robust import RobustState, propagate_robust
from imupipe.errors import DataError
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Stage, require_fields
from imupipe.pipeline.schema import Field, Schema
from imupipe.plugins._common import as_float, orientation_mask
from imupipe.plugins._robust_params import RobustOptions, to_kernel

DCM = Field("dcm", (3, 3), "1")
ANGLES = Field("angles", (3,), "deg")
ANGLES2 = Field("angles2", (3,), "deg")
PHYSICAL_GYRO = ("deg/s", "rad/s")
#: Calibrated units only: a DCM from raw counts (unscaled, with offsets) is meaningless,
#: so a graph that skips ``scale`` is refused at build time.
PHYSICAL_ACCEL = ("g", "m/s^2")
PHYSICAL_MAG = ("gauss", "uT", "T", "au")


class DcmInitParams(Params):
    preset: str | None = P(None, description="take 'samples' from a preset")
    samples: int = P(20, ge=1, description="samples averaged for the initial DCM")


class DcmInit(Stage):
    """The initial DCM from the mean accel (up) and mag (north, Gram–Schmidt) over the
    first ``samples`` samples. DCM0 is emitted on the last of them; earlier samples carry
    no orientation (empty cells in CSV)."""

    name = "dcm_init"
    summary = "Initial DCM from the mean accel and mag of the first N samples"
    Params = DcmInitParams
    needs = {"accel": PHYSICAL_ACCEL, "mag": PHYSICAL_MAG}
    adds = {"dcm": "1"}

    def __init__(self, params: DcmInitParams, ctx):
        super().__init__(params, ctx)
        self.init = InitAccumulator(params.samples)
        self.seen = 0

    def output_schema(self, schema: Schema) -> Schema:
        return schema.with_fields(DCM).with_metadata(dcm_init_samples=self.params.samples)

    def process(self, batch: Batch) -> Batch:
        self.seen += len(batch)
        dcm = self.init.update(batch.t_ns, as_float(batch, "accel"), as_float(batch, "mag"))
        return batch.with_columns({"dcm": dcm}, {"dcm": np.isfinite(dcm[:, 0, 0])})

    def finish(self) -> None:
        if not self.init.done:
            raise DataError(
                f"dcm_init: the stream ended after {self.seen} samples, before the "
                f"{self.params.samples}-sample init window could form a DCM"
            )

    def stats(self) -> dict:
        out = {}
        if self.init.skipped_accel or self.init.skipped_mag:
            out = {"skipped_accel": self.init.skipped_accel, "skipped_mag": self.init.skipped_mag}
        return out


class Weights(Params):
    gyro: float = P(0.86, ge=0, description="Sg")
    accel: float = P(0.07, ge=0, description="Sa")
    mag: float = P(0.07, ge=0, description="Sm")


class PropagateParams(Params):
    preset: str | None = P(None, description="take mode and weights from a preset")
    mode: Literal["thesis", "robust"] = P(
        "thesis",
        description="thesis: the firmware's algorithm, bit for bit (no re-orthogonalisation); "
        "robust: exact rotation, accelerometer low-passed in the strapdown frame, magnetic "
        "disturbance rejection, gyro-bias estimation, rate-independent time constants "
        "(docs/accuracy.md); 6D (no magnetometer) when the input has no 'mag' field or "
        "robust.use_mag is false",
    )
    robust: RobustOptions | None = P(
        None, description="robust-mode parameters (time constants in s); defaults if omitted"
    )
    weights: Weights = P(default_factory=Weights, description="gyro/accel/mag weights")
    max_gap_s: float = P(
        1.0, gt=0, description="no gyro integration across a time step longer than this"
    )
    dt_mode: Literal["exact", "float_ms"] = P(
        "exact",
        description="thesis mode: exact: dt from integer ns; float_ms: the firmware's float ms "
        "clock",
    )
    backend: Literal["auto", "numba", "python"] = P(
        "auto",
        description="kernel: numba (fast) or pure Python, identical numbers; auto: numba "
        "unless the stream is short (under 50,000 samples), where its start-up costs more",
    )


class Propagate(Stage):
    """Weighted DCM propagation (thesis chapter 5, annex F ``get_new_values``): the gyro
    turns the last DCM by ``−ω·dt`` (the kinematic sign), the accel and mag pull K and I
    towards the measured frame, weighted Sg/Sa/Sm.

    Bad input never crashes or puts NaN into the DCM: a zero or NaN accel (free fall) or
    mag (dead magnetometer) skips that correction for the sample; ``dt ≤ 0`` or a gap
    longer than ``max_gap_s`` skips the gyro step. Each case is counted (run summary).

    ``mode: robust`` is a separate, named improvement beyond the thesis (the thesis mode
    is untouched): the same DCM idea with time constants in seconds, an exact Rodrigues
    step, re-orthonormalisation of I against K, online gyro-bias estimation, and
    the accelerometer low-passed in the strapdown frame (VQF's idea), magnetic
    disturbance rejection. Without a ``mag`` field (or with ``robust: {use_mag: false}``)
    it runs 6D: inclination only, heading from the gyro; it then needs no ``dcm`` field
    either (DCM0 from the mean accel, arbitrary heading). ``weights`` and ``dt_mode``
    apply to thesis mode only."""

    name = "propagate"
    summary = "Weighted gyro/accel/mag DCM propagation (mode: thesis or robust)"
    Params = PropagateParams
    needs = {"gyro": PHYSICAL_GYRO, "accel": PHYSICAL_ACCEL, "mag": PHYSICAL_MAG, "dcm": ()}
    adds = {"dcm": "1"}

    def __init__(self, params: PropagateParams, ctx):
        super().__init__(params, ctx)
        self.robust = params.mode == "robust"
        if self.robust:
            self.kernel_params = to_kernel(params.robust, max_gap_s=params.max_gap_s)
            self.state = RobustState()
        else:
            self.state = ThesisState()
        self.gyro_unit = "rad/s"
        self.seen = 0
        self.six_d = False
        self.seeded = True

    def required_fields(self):
        if not self.robust:
            return self.needs
        return {k: v for k, v in self.needs.items() if k not in ("mag", "dcm")}

    def output_schema(self, schema: Schema) -> Schema:
        self.gyro_unit = schema["gyro"].unit
        mode = self.params.mode
        if self.robust:
            if "mag" in schema:
                require_fields(schema, {"mag": PHYSICAL_MAG}, self.name)
            self.six_d = "mag" not in schema or not self.kernel_params.use_mag
            if self.six_d:
                self.kernel_params = self.kernel_params.replace(use_mag=False)
                mode = "robust_6d"
            self.seeded = "dcm" in schema
            if not self.seeded:
                schema = schema.with_fields(DCM)
        return schema.with_metadata(propagate_mode=mode)

    def process(self, batch: Batch) -> Batch:
        p = self.params
        self.seen += len(batch)
        backend = auto_backend(p.backend, expected=self.ctx.expected_samples, seen=self.seen)
        seed = None
        if not self.state.initialised and (self.seeded or not self.robust):
            seed = as_float(batch, "dcm")
        if self.robust:
            dcm, self.state = propagate_robust(
                self.state,
                batch.t_ns,
                as_float(batch, "gyro"),
                as_float(batch, "accel"),
                None if self.six_d else as_float(batch, "mag"),
                self.kernel_params,
                gyro_unit=self.gyro_unit,
                seed=seed,
                backend=backend,
            )
            return batch.with_columns({"dcm": dcm}, {"dcm": orientation_mask(dcm)})
        dcm, self.state = propagate_thesis(
            self.state,
            batch.t_ns,
            as_float(batch, "gyro"),
            as_float(batch, "accel"),
            as_float(batch, "mag"),
            (p.weights.gyro, p.weights.accel, p.weights.mag),
            gyro_unit=self.gyro_unit,
            max_gap_s=p.max_gap_s,
            dt_mode=p.dt_mode,
            seed=seed,
            backend=backend,
        )
        return batch.with_columns({"dcm": dcm}, {"dcm": orientation_mask(dcm)})

    def stats(self) -> dict:
        return {k: v for k, v in self.state.counters.items() if v}


class AnglesParams(Params):
    formulas: list[Literal[1, 2]] = P(
        [1, 2], description="1 -> field 'angles' (thesis fig. 6), 2 -> 'angles2' (annex F)"
    )


class Angles(Stage):
    """Roll, pitch and yaw in degrees from the DCM: formula 1 → ``angles``, formula 2 →
    ``angles2`` (reported as computed, branch included; see docs/algorithm.md). A
    declination placed on the DCM upstream (``declination`` with ``apply_to: dcm``) is
    added to both yaws, as the firmware prints them."""

    name = "angles"
    summary = "Roll/pitch/yaw from the DCM (formula 1 -> angles, formula 2 -> angles2)"
    Params = AnglesParams
    needs = {"dcm": ()}
    adds = {"angles": "deg", "angles2": "deg"}

    def __init__(self, params: AnglesParams, ctx):
        super().__init__(params, ctx)
        self.yaw_offset = 0.0
        self.seen = 0

    def output_schema(self, schema: Schema) -> Schema:
        self.yaw_offset = float(schema.metadata.get("yaw_declination_deg", 0.0))
        new = [f for f, k in ((ANGLES, 1), (ANGLES2, 2)) if k in self.params.formulas]
        return schema.with_fields(*new)

    def process(self, batch: Batch) -> Batch:
        dcm = as_float(batch, "dcm")
        mask = orientation_mask(dcm)
        self.seen += len(batch)
        backend = auto_backend(expected=self.ctx.expected_samples, seen=self.seen)
        wanted = self.params.formulas
        if 1 in wanted and 2 in wanted:  # both in one pass over the DCMs
            a1, a2 = extract_angles(dcm, backend=backend)
            found = {"angles": a1, "angles2": a2}
        else:
            found = {
                name: fn(dcm, backend=backend)
                for name, k, fn in (("angles", 1, formula1), ("angles2", 2, formula2))
                if k in wanted
            }
        cols: dict[str, np.ndarray] = {}
        for name, a in found.items():
            if self.yaw_offset:
                a = add_declination_to_yaw(a, self.yaw_offset)
            cols[name] = a
        return batch.with_columns(cols, dict.fromkeys(cols, mask))


@hookimpl
def imupipe_register_plugins(register):
    register(DcmInit)
    register(Propagate)
    register(Angles)
