"""Peer estimators as stages: ``vqf`` and ``madgwick`` (optional extra ``imupipe[estimators]``).

Each adds ``dcm`` in imupipe's convention (NWU world, v_body = DCM · v_world) and
formula-1 ``angles``, so a fan-out graph can compare them with ``propagate`` on the
same data (see examples/compare_estimators.yaml).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field as P

from imupipe.algorithm.angles import formula1
from imupipe.algorithm.peers import MADGWICK_BROAD_BETA, MadgwickStream, VQFStream
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Stage
from imupipe.pipeline.schema import Schema
from imupipe.pipeline.units import factor
from imupipe.plugins._common import as_float, orientation_mask
from imupipe.plugins.orientation import ANGLES, DCM, PHYSICAL_ACCEL, PHYSICAL_GYRO, PHYSICAL_MAG


class _PeerStage(Stage):
    needs = {"gyro": PHYSICAL_GYRO, "accel": PHYSICAL_ACCEL, "mag": PHYSICAL_MAG}
    adds = {"dcm": "1", "angles": "deg"}

    def output_schema(self, schema: Schema) -> Schema:
        self.gyro_factor = factor(schema["gyro"].unit, "rad/s")
        self.accel_factor = factor(schema["accel"].unit, "m/s^2")
        return schema.with_fields(DCM, ANGLES).with_metadata(estimator=self.name)

    def inputs(self, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (
            as_float(batch, "gyro") * self.gyro_factor,
            as_float(batch, "accel") * self.accel_factor,
            as_float(batch, "mag"),
        )

    def emit(self, batch: Batch, dcm: np.ndarray) -> Batch:
        mask = orientation_mask(dcm)
        return batch.with_columns(
            {"dcm": dcm, "angles": formula1(dcm)}, {"dcm": mask, "angles": mask}
        )


class VqfParams(Params):
    ts: float | None = P(None, gt=0, description="sampling time, s (default: median step)")
    use_mag: bool = P(True, description="9D (magnetometer heading); false: 6D")
    params: dict[str, float | bool] = P(
        default_factory=dict, description="VQF parameters, e.g. {tauAcc: 3, tauMag: 9}"
    )


class Vqf(_PeerStage):
    """The VQF filter (D. Laidig, T. Seel), the state of the art on BROAD. VQF reports
    relative to ENU; imupipe converts to its NWU DCM."""

    name = "vqf"
    summary = "VQF orientation filter (peer estimator; needs imupipe[estimators])"
    Params = VqfParams

    def __init__(self, params: VqfParams, ctx):
        super().__init__(params, ctx)
        try:
            self.filter = VQFStream(params.ts, dict(params.params), use_mag=params.use_mag)
        except ImportError as exc:
            raise ValueError(str(exc)) from None

    def process(self, batch: Batch) -> Batch:
        g, a, m = self.inputs(batch)
        return self.emit(batch, self.filter.update(batch.t_ns, g, a, m))


class MadgwickParams(Params):
    beta: float = P(MADGWICK_BROAD_BETA, gt=0, description="gain (0.12: BROAD's best common gain)")


class Madgwick(_PeerStage):
    """Madgwick's MARG filter from the ``ahrs`` package, converted to imupipe's NWU DCM."""

    name = "madgwick"
    summary = "Madgwick MARG filter from ahrs (peer estimator; needs imupipe[estimators])"
    Params = MadgwickParams

    def __init__(self, params: MadgwickParams, ctx):
        super().__init__(params, ctx)
        try:
            self.filter = MadgwickStream(params.beta)
        except ImportError as exc:
            raise ValueError(str(exc)) from None

    def process(self, batch: Batch) -> Batch:
        g, a, m = self.inputs(batch)
        return self.emit(batch, self.filter.update(batch.t_ns, g, a, m))


@hookimpl
def imupipe_register_plugins(register):
    register(Vqf)
    register(Madgwick)
