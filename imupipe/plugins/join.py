"""The ``join`` stage: several streams aligned on time into one.

The output has one row per sample of the ``rate`` input (its ``t_ns`` and fields kept
as they are); every other input's fields are sampled at those times by ``hold`` (the
last value at or before), ``nearest`` or ``linear`` interpolation
(:mod:`imupipe.pipeline.align`), and masked where no value is within ``max_gap``.

A row is emitted once every other input has passed its time (or ended), so the output
is exact whatever the batch sizes. Memory is bounded: when one input runs ahead of one
that stalls (a dead sensor, a file with another time base), at most ``max_buffer`` rows
wait per input, then the run stops with an error that names the stalled input.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import Field as ParamField

from imupipe.errors import SchemaMismatch
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.align import AlignedInput, Aligner, Method
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import MultiInputStage
from imupipe.pipeline.schema import FLOAT, Field, Schema


class JoinParams(Params):
    rate: str | None = ParamField(
        None, description="the input whose samples make the output rows (default: the first)"
    )
    method: Method = ParamField(
        "hold",
        description="how the other inputs are sampled at those times: hold (last value), "
        "nearest or linear",
    )
    methods: dict[str, Method] = ParamField(
        default_factory=dict, description="per-input method, input id -> method"
    )
    max_gap: float | None = ParamField(
        None,
        gt=0,
        description="seconds: hold/nearest: the value may be this old (or far); linear: "
        "the two samples may be this far apart; beyond it the value is masked (null: no limit)",
    )
    max_gaps: dict[str, float] = ParamField(
        default_factory=dict, description="per-input max_gap, input id -> seconds"
    )
    fields: dict[str, list[str]] = ParamField(
        default_factory=dict,
        description="fields taken from an input, input id -> [names] (default: all; two "
        "inputs may not give the same field)",
    )
    max_buffer: int = ParamField(
        1_000_000,
        ge=1,
        description="rows that may wait per input for a stalled input before the run stops",
    )


class JoinStage(MultiInputStage):
    """Aligns several streams on time into one: the rows (and rate) of the ``rate`` input,
    with the fields of every other input sampled at those times by hold-last, nearest or
    linear interpolation (per input), masked beyond ``max_gap``. Inputs must share a time
    base (t_ns). Linear interpolation gives float64 and is refused for integer (lsb)
    fields. A row waits until every other input has passed its time or ended; at most
    ``max_buffer`` rows wait per input, then the run stops naming the stalled input."""

    name = "join"
    summary = "Align several streams on time into one (hold, nearest or linear)"
    Params = JoinParams
    min_inputs = 2

    def __init__(self, params: JoinParams, ctx):
        super().__init__(params, ctx)
        ids = list(ctx.inputs)
        self.rate_id = params.rate or (ids[0] if ids else "")
        for param, keys in (
            ("methods", params.methods),
            ("max_gaps", params.max_gaps),
            ("fields", params.fields),
        ):
            for key in keys:
                if key not in ids:
                    raise ParamError(param, f"{param}: '{key}' is not an input of this node")
        if ids and self.rate_id not in ids:
            raise ParamError("rate", f"rate: '{self.rate_id}' is not an input ({', '.join(ids)})")
        self.taken: dict[str, list[str]] = {}
        self.out_schema: Schema | None = None
        self.aligner: Aligner | None = None

    def method(self, input_id: str) -> Method:
        return self.params.methods.get(input_id, self.params.method)

    def max_gap_ns(self, input_id: str) -> int | None:
        s = self.params.max_gaps.get(input_id, self.params.max_gap)
        return None if s is None else round(s * 1e9)

    def negotiate(self, schemas: Mapping[str, Schema]) -> Schema:  # type: ignore[override]
        fields: list[Field] = []
        owner: dict[str, str] = {}
        for input_id, schema in schemas.items():
            names = self.params.fields.get(input_id, schema.names)
            for name in names:
                f = schema.get(name)
                if f is None:
                    raise SchemaMismatch(
                        f"fields: input '{input_id}' has no field '{name}' "
                        f"(it has: {', '.join(schema.names) or 'no fields'})",
                        field=name,
                    )
                if name in owner:
                    raise SchemaMismatch(
                        f"inputs '{owner[name]}' and '{input_id}' both have field '{name}'; "
                        "choose with fields: {input: [names]}",
                        field=name,
                        param="fields",
                    )
                linear = input_id != self.rate_id and self.method(input_id) == "linear"
                if linear and f.dtype != FLOAT:
                    raise SchemaMismatch(
                        f"input '{input_id}': linear interpolation of the integer field "
                        f"'{name}' [{f.unit}]; use method hold or nearest for it",
                        field=name,
                    )
                owner[name] = input_id
                fields.append(f)
            self.taken[input_id] = list(names)
        rate = schemas[self.rate_id]
        ordered = [f for f in fields if owner[f.name] == self.rate_id] + [
            f for f in fields if owner[f.name] != self.rate_id
        ]
        self.out_schema = Schema(tuple(ordered), rate.metadata)
        self.aligner = Aligner(
            self.rate_id,
            {
                i: AlignedInput(schemas[i], self.taken[i], self.method(i), self.max_gap_ns(i))
                for i in schemas
            },
        )
        return self.out_schema

    def process(self, batch: Batch, input_id: str) -> Batch | None:  # type: ignore[override]
        assert self.aligner is not None
        self.aligner.add(input_id, batch)
        out = self.aligner.emit()
        self.aligner.check_bounds("join", self.params.max_buffer)
        return out

    def input_ended(self, input_id: str) -> Batch | None:
        assert self.aligner is not None
        self.aligner.end(input_id)
        return self.aligner.emit()

    def finish(self) -> Batch | None:
        assert self.aligner is not None
        for input_id in self.aligner.inputs:
            self.aligner.end(input_id)
        return self.aligner.emit()

    def stats(self) -> dict[str, Any]:
        return self.aligner.stats() if self.aligner is not None else {}


@hookimpl
def imupipe_register_plugins(register):
    register(JoinStage)
