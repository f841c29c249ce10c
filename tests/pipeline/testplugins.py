"""Small stages used to exercise the graph checks and the executor."""

from __future__ import annotations

import numpy as np
from pydantic import Field as ParamField

from imupipe.api import Batch, Field, Params, Schema, Stage, hookimpl


class FactorParams(Params):
    factor: float = ParamField(description="multiply accel by this")
    note: str = "x"


class Times(Stage):
    name = "times"
    summary = "multiply accel by a factor"
    Params = FactorParams
    needs = {"accel": ()}

    def process(self, batch: Batch) -> Batch:
        return batch.with_columns({"accel": batch["accel"] * self.params.factor})


class NeedsG(Stage):
    name = "needs_g"
    summary = "needs accel in g, adds accel_norm"
    needs = {"accel": ("g", "m/s^2")}
    adds = {"accel_norm": "g"}

    def output_schema(self, schema: Schema) -> Schema:
        return schema.with_fields(Field("accel_norm", (), "g"))

    def process(self, batch: Batch) -> Batch:
        return batch.with_columns({"accel_norm": np.linalg.norm(batch["accel"], axis=1)})


class Hoard(Stage):
    """Buffers everything and emits it at end of stream."""

    name = "hoard"
    summary = "emit everything at the end"

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.kept: list[Batch] = []

    def process(self, batch: Batch) -> None:
        self.kept.append(batch)

    def finish(self) -> Batch | None:
        return Batch.concat(self.kept) if self.kept else None


class Explode(Stage):
    name = "explode"
    summary = "fail on the second batch"

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.seen = 0

    def process(self, batch: Batch) -> Batch:
        self.seen += 1
        if self.seen == 2:
            raise ValueError("boom")
        return batch


@hookimpl
def imupipe_register_plugins(register):
    for cls in (Times, NeedsG, Hoard, Explode):
        register(cls)
