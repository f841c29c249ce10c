"""The ``lowpass`` stage: a first-order low-pass filter on accel and gyro.

This module is the plugin: imupipe imports it through the entry point in
pyproject.toml (group ``imupipe``) and calls :func:`imupipe_register_plugins`.
Everything it needs comes from ``imupipe.api``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from pydantic import Field as P

from imupipe.api import FLOAT, Batch, Params, Schema, Stage, hookimpl


class LowpassParams(Params):
    """The stage's parameters: parsed, checked and documented from this model.

    ``imupipe plugins show lowpass`` prints each field's type, default and description;
    a graph with an unknown key or a bad value is refused before anything runs, with
    the file, line and column of the mistake.
    """

    time_constant_s: float = P(
        gt=0,
        description="time constant tau in seconds (cut-off frequency 1 / (2·pi·tau) Hz)",
    )
    fields: list[str] = P(
        default_factory=lambda: ["accel", "gyro"],
        min_length=1,
        description="fields to filter, in place (any float field; accel and gyro must be "
        "in physical units)",
    )


class Lowpass(Stage):
    """First-order low-pass, ``y += (1 − exp(−dt/tau)) · (x − y)`` per sample, with
    ``dt`` taken from the timestamps (so an uneven sample rate is handled exactly).
    The first sample initialises the filter. Rows where a field has no value pass
    through without one and leave the filter's state unchanged. The state carries
    over from batch to batch, so the result does not depend on the batch size."""

    name = "lowpass"
    summary = "First-order low-pass on accel/gyro (time constant in seconds)"
    Params = LowpassParams
    #: Filtering raw counts would work numerically, but this stage belongs after
    #: ``scale``: asking for physical units makes a graph that forgot it fail at build time.
    needs = {"accel": ("g", "m/s^2"), "gyro": ("deg/s", "rad/s")}

    def __init__(self, params: LowpassParams, ctx):
        super().__init__(params, ctx)
        self.tau_ns = params.time_constant_s * 1e9
        self.state: dict[str, tuple[int, np.ndarray]] = {}  # field -> (t_ns, y)
        self.samples = 0

    def required_fields(self) -> Mapping[str, tuple[str, ...]]:
        # What *this node* needs: the configured fields, with units where we know them.
        return {f: self.needs.get(f, ()) for f in self.params.fields}

    def output_schema(self, schema: Schema) -> Schema:
        # Same fields, same units; the values become float64.
        return schema.with_fields(
            *(schema[f].with_unit(schema[f].unit, FLOAT) for f in self.params.fields)
        )

    def process(self, batch: Batch) -> Batch:
        self.samples += len(batch)
        out = {f: self._filter(f, batch) for f in self.params.fields}
        # Masks are unchanged: a row without a value stays without one.
        return batch.with_columns(out, {f: batch.mask(f) for f in out})

    def _filter(self, name: str, batch: Batch) -> np.ndarray:
        x = np.asarray(batch[name], dtype=np.float64)
        flat = x.reshape(len(x), -1)
        y = np.full_like(flat, np.nan)
        mask = batch.mask(name)
        valid = np.isfinite(flat).all(axis=1)
        if mask is not None:
            valid &= mask
        t_last, y_last = self.state.get(name, (None, None))
        for i in np.flatnonzero(valid):
            t = int(batch.t_ns[i])
            if y_last is None:
                y_last = flat[i].copy()
            elif t > t_last:
                alpha = -math.expm1(-(t - t_last) / self.tau_ns)
                y_last = y_last + alpha * (flat[i] - y_last)
            else:  # a repeated timestamp: no time passed, the filter does not move
                t = t_last
            t_last = t
            y[i] = y_last
        if y_last is not None:
            self.state[name] = (t_last, y_last)
        return y.reshape(x.shape)

    def stats(self) -> dict:
        return {"samples": self.samples}


@hookimpl
def imupipe_register_plugins(register):
    """The hook imupipe calls: register every plugin class of this distribution."""
    register(Lowpass)
