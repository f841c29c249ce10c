"""The ``console`` sink: the thesis firmware's print format (algorithm.md §5), byte for byte."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from pydantic import Field as P

from imupipe.algorithm.calibration import mag_ref_ok
from imupipe.algorithm.console_format import format_blocks, format_header
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.plugin import Sink
from imupipe.pipeline.schema import Schema
from imupipe.plugins.csvfile import AtomicFile

THESIS_MAG_REF_LIMITS = (679.15, 1607.05)


class ConsoleParams(Params):
    header: bool = P(True, description="print the start-up header before the first block")
    every: int = P(1, ge=1, description="print every Nth block (DCM0 is block 1)")
    path: FilePath | None = P(None, description="write to this file instead of stdout")
    float32: bool = P(False, description="round through 32-bit floats first, as the AVR board does")


class Console(Sink):
    """Prints one block per DCM (DCM0 included): the matrix with 10 decimals and both
    angle formulas with 2, using Arduino's float printing and CRLF line endings. The
    header states the real checks: the gyro offset was estimated, and every ``mag_ref``
    axis of the first sample lies within the HMC5883L self-test limits."""

    name = "console"
    summary = "The thesis console print format (DCM + formula 1 and 2), on stdout or a file"
    Params = ConsoleParams
    needs = {"dcm": (), "angles": ("deg",), "angles2": ("deg",)}
    max_inputs = 1

    def __init__(self, params: ConsoleParams, ctx):
        super().__init__(params, ctx)
        self._file: AtomicFile | None = None
        self._header_due = params.header
        self.blocks = 0
        self.printed = 0

    def output_paths(self) -> list[Path]:
        return [Path(self.params.path)] if self.params.path else []

    def accept(self, schemas: Mapping[str, Schema]) -> None:
        super().accept(schemas)
        (schema,) = schemas.values()
        self.gyro_ok = "gyro" in schema.metadata.get("offset_estimated", {})
        self.limits = tuple(schema.metadata.get("mag_ref_limits", THESIS_MAG_REF_LIMITS))
        self.has_ref = "mag_ref" in schema

    def open(self) -> None:
        if self.params.path:
            self._file = AtomicFile(Path(self.params.path), log=self.ctx.log)

    def _emit(self, text: str) -> None:
        data = text.encode("ascii", "replace")
        if self._file is not None:
            self._file.handle.write(data)
        else:
            sys.stdout.buffer.write(data)
            sys.stdout.buffer.flush()

    def write(self, batch: Batch, input_id: str) -> None:
        dcm_mask = batch.mask("dcm")
        rows = np.arange(len(batch)) if dcm_mask is None else np.flatnonzero(dcm_mask)
        if len(rows) == 0:
            return
        if self._header_due:
            self._header_due = False
            mag_ok = True
            if self.has_ref:
                mag_ok = bool(mag_ref_ok(batch.columns["mag_ref"][rows[0]], self.limits))
            self._emit(format_header(gyro_ok=self.gyro_ok, mag_ok=mag_ok))
        index = self.blocks + np.arange(len(rows))
        self.blocks += len(rows)
        rows = rows[index % self.params.every == 0]
        if len(rows):
            self.printed += len(rows)
            self._emit(
                format_blocks(
                    batch.columns["dcm"][rows],
                    batch.columns["angles"][rows],
                    batch.columns["angles2"][rows],
                    float32=self.params.float32,
                )
            )

    def close(self) -> None:
        if self._file is not None:
            f, self._file = self._file, None
            f.commit()

    def fail(self) -> None:
        """A failed run: the earlier file stays; what was printed is kept beside it."""
        if self._file is not None:
            f, self._file = self._file, None
            if self.printed:
                f.keep(f"{self.printed:,} blocks")
            else:
                f.discard()

    def abort(self) -> None:
        if self._file is not None:
            f, self._file = self._file, None
            f.discard()

    def stats(self) -> dict:
        return {"blocks": self.blocks, "printed": self.printed}


@hookimpl
def imupipe_register_plugins(register):
    register(Console)
