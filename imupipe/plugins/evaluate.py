"""The ``evaluate`` sink: orientation error of one or more estimates against a truth."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field as P

from imupipe.errors import SchemaMismatch
from imupipe.evaluation.report import Series, format_table, score, write_json
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.plugin import Sink
from imupipe.pipeline.schema import Schema
from imupipe.plugins._common import as_float


class EvaluateParams(Params):
    truth: str = P(description="id of the input that carries the ground truth")
    truth_field: Literal["quat_enu", "dcm"] = P(
        "quat_enu", description="truth as ENU quaternions (w, x, y, z; BROAD) or an imupipe DCM"
    )
    movement_field: str | None = P(
        "movement", description="truth field marking the samples that count (if present)"
    )
    match: Literal["nearest", "interp"] = P("nearest", description="time alignment")
    tolerance_s: float = P(0.05, gt=0, description="largest time offset for a match, s")
    path: FilePath | None = P(None, description="also write the results as JSON here")


class Evaluate(Sink):
    """BROAD's metric (total, heading and inclination RMSE in degrees, over the samples
    marked as movement) for every estimate input against the ``truth`` input. It keeps
    each estimate's DCMs until the end of the run (72 bytes per sample), prints a table
    on stderr and optionally writes JSON."""

    name = "evaluate"
    summary = "Orientation error (BROAD metric) of estimates against a ground truth"
    Params = EvaluateParams

    def accept(self, schemas: Mapping[str, Schema]) -> None:
        p = self.params
        if p.truth not in schemas:
            raise SchemaMismatch(
                f"'truth: {p.truth}' is not one of its inputs ({', '.join(schemas)})",
                param="truth",
            )
        if len(schemas) < 2:
            raise SchemaMismatch("needs the truth and at least one estimate as inputs")
        if p.truth_field not in schemas[p.truth]:
            raise SchemaMismatch(
                f"its truth input '{p.truth}' has no field '{p.truth_field}'", param="truth_field"
            )
        for name, schema in schemas.items():
            if name != p.truth and "dcm" not in schema:
                raise SchemaMismatch(f"its estimate input '{name}' has no 'dcm' field")
        self.movement = p.movement_field if p.movement_field in schemas[p.truth] else None
        self.series = {name: Series() for name in schemas}
        self.results: dict[str, dict] = {}

    def output_paths(self) -> list[Path]:
        return [Path(self.params.path)] if self.params.path else []

    def write(self, batch: Batch, input_id: str) -> None:
        if input_id == self.params.truth:
            move = batch.columns[self.movement] != 0 if self.movement else None
            self.series[input_id].add(batch.t_ns, as_float(batch, self.params.truth_field), move)
        else:
            self.series[input_id].add(batch.t_ns, as_float(batch, "dcm"))

    def fail(self) -> None:
        """A failed run scores nothing: an earlier report stays as it was."""

    def close(self) -> None:
        if not hasattr(self, "series") or self.results:
            return
        truth = self.series[self.params.truth]
        if not truth.t:
            return
        for name, s in self.series.items():
            if name != self.params.truth and s.t:
                self.results[name] = score(
                    s, truth, match=self.params.match, tolerance_s=self.params.tolerance_s
                )
        sys.stderr.write(format_table(self.results))
        if self.params.path:
            write_json(Path(self.params.path), self.results)

    def stats(self) -> dict:
        return {
            name: round(r["total_rmse_deg"], 3)
            for name, r in getattr(self, "results", {}).items()
            if np.isfinite(r["total_rmse_deg"])
        }


@hookimpl
def imupipe_register_plugins(register):
    register(Evaluate)
