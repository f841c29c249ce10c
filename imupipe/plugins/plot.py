"""The ``plot`` sink: draws the stream to an image when it ends (matplotlib, optional).

It keeps a decimated copy of what it receives (every N-th sample, at most
``max_points`` per series, so memory is bounded whatever the length of the input)
and draws it once, when the sink is closed: orientation (roll, pitch, yaw; formula 1
and 2 together) and the sensors (accel, gyro, mag, temp), each on its own panel, with
units on the axes. See :mod:`imupipe.plotting`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import Field as P

from imupipe.errors import SchemaMismatch
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.plugin import Sink
from imupipe.pipeline.schema import Schema
from imupipe.plotting import (
    DEFAULT_MAX_POINTS,
    Decimator,
    Series,
    component_labels,
    image_format,
    make_figure,
    matplotlib_available,
    missing_matplotlib_message,
    save_figure,
    select_fields,
)


class PlotParams(Params):
    path: FilePath = P(
        description="output image: .png, .svg or .pdf (written atomically when the stream ends)"
    )
    fields: list[str] | None = P(
        None,
        description="fields to draw, in this order (default: those of angles, angles2, accel, "
        "gyro, mag, temp that are present)",
    )
    max_points: int = P(
        DEFAULT_MAX_POINTS,
        ge=100,
        description="at most this many samples per series (longer streams are decimated by "
        "a stride)",
    )
    title: str | None = P(None, description="figure title (default: the input's file name)")
    dpi: int = P(100, ge=10, le=1200, description="resolution of raster images")


class PlotSink(Sink):
    """Draws the stream when it ends: roll, pitch and yaw (``angles`` and ``angles2``
    together), then one panel per sensor field, each y label with its unit and time in
    seconds on x. Needs matplotlib (``pip install 'imupipe[plot]'``). Memory stays
    bounded: at most ``max_points`` samples per series are kept, evenly spaced."""

    name = "plot"
    summary = "Draw orientation and sensors over time to a PNG/SVG/PDF (needs imupipe[plot])"
    Params = PlotParams
    max_inputs = 1

    def __init__(self, params: PlotParams, ctx):
        super().__init__(params, ctx)
        if not matplotlib_available():
            raise ParamError("path", missing_matplotlib_message())
        self.path = Path(params.path)
        try:
            image_format(self.path)
        except Exception as exc:
            raise ParamError("path", str(exc)) from None
        self.names: list[str] = []
        self.schema_in: Schema | None = None
        self.buffer: Decimator | None = None
        self.samples = 0
        self.kept = 0
        self.stride = 1
        #: the figure drawn at close (kept for tests and for callers building graphs in code)
        self.figure: Any = None

    def output_paths(self) -> list[Path]:
        return [self.path]

    def accept(self, schemas: Mapping[str, Schema]) -> None:
        (schema,) = schemas.values()
        try:
            self.names = select_fields(schema, self.params.fields)
        except ValueError as exc:
            raise SchemaMismatch(str(exc), param="fields" if self.params.fields else None) from None
        self.schema_in = schema

    def open(self) -> None:
        self.buffer = Decimator(self.names, self.params.max_points)

    def write(self, batch: Batch, input_id: str) -> None:
        assert self.buffer is not None
        self.buffer.add(batch.t_ns, batch.columns, batch.present)
        self.samples += len(batch)

    def close(self) -> None:
        if self.buffer is None or self.schema_in is None:
            return
        buf, self.buffer = self.buffer, None
        schema = self.schema_in
        series = [
            Series(n, schema[n].unit, buf.values(n), component_labels(schema, n))
            for n in self.names
        ]
        title = self.params.title
        if title is None and "source" in schema.metadata:
            title = Path(str(schema.metadata["source"])).name
        self.figure = make_figure(buf.t_ns(), series, title=title)
        save_figure(self.figure, self.path, dpi=self.params.dpi)
        self.kept, self.stride = len(buf), buf.stride

    def fail(self) -> None:
        """A failed run draws nothing: an earlier image stays as it was."""
        self.buffer = None

    def stats(self) -> dict:
        out: dict[str, Any] = {"samples": self.samples, "path": str(self.path)}
        if self.stride > 1:
            out.update(points=self.kept, stride=self.stride)
        return out


@hookimpl
def imupipe_register_plugins(register):
    register(PlotSink)
