"""The ``trim`` stage: keep the samples between two times (``imupipe convert --start/--end``).

A time is either

* a number below 10^15: **seconds from the stream start** (the ``t_ns`` of the first
  sample that reaches the stage), e.g. ``start: 12.5``; or
* an integer of at least 10^15: an **absolute** ``t_ns`` (10^15 ns is 11.6 days after the
  epoch, so no relative time in seconds is that large and no recorded wall-clock time
  is smaller), e.g. ``end: 1700000060000000000``.

The kept interval is half-open, ``start <= t_ns < end``, like a Python slice, so
``[0, 10)`` and ``[10, 20)`` split a log without losing or repeating a sample.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field as ParamField

from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Stage

ABSOLUTE_NS = 10**15


def parse_time(value: int | float | str | None, param: str) -> tuple[str, int] | None:
    """("abs", t_ns) or ("rel", ns after the first sample); None for no limit."""
    if value is None:
        return None
    if isinstance(value, str):
        text = value.strip()
        try:
            value = int(text)
        except ValueError:
            try:
                value = float(text)
            except ValueError:
                raise ParamError(
                    param, f"{param}: {text!r} is not a time (seconds, or absolute ns)"
                ) from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParamError(param, f"{param}: {value!r} is not a time")
    if value != value or value in (float("inf"), float("-inf")):
        raise ParamError(param, f"{param}: {value!r} is not a time")
    if value < 0:
        raise ParamError(
            param, f"{param}: {value!r} is negative (seconds from the start, or absolute ns)"
        )
    if value >= ABSOLUTE_NS:
        if isinstance(value, float) and not value.is_integer():
            raise ParamError(param, f"{param}: an absolute time is an integer t_ns")
        if isinstance(value, float):
            raise ParamError(
                param,
                f"{param}: write the absolute time {value!r} as an integer (t_ns), "
                "a float cannot hold it exactly",
            )
        return "abs", int(value)
    return "rel", round(value * 1e9)


class TrimParams(Params):
    start: int | float | str | None = ParamField(
        None,
        description="first time kept: seconds from the stream start, or absolute t_ns "
        "(an integer >= 1e15); default: the beginning",
    )
    end: int | float | str | None = ParamField(
        None,
        description="first time no longer kept (start <= t_ns < end), same forms; default: the end",
    )


class Trim(Stage):
    """Keeps the samples with start <= t_ns < end. start/end are seconds from the first
    sample of the stream (numbers below 1e15) or absolute t_ns (integers >= 1e15)."""

    name = "trim"
    summary = "Keep the samples between two times (seconds from the start, or absolute ns)"
    Params = TrimParams

    def __init__(self, params: TrimParams, ctx):
        super().__init__(params, ctx)
        self._start = parse_time(params.start, "start")
        self._end = parse_time(params.end, "end")
        s, e = self._start, self._end
        if s is not None and e is not None and s[0] == e[0] and e[1] <= s[1]:
            raise ParamError("end", f"end ({params.end}) must come after start ({params.start})")
        self._t0: int | None = None
        self.kept = 0
        self.dropped = 0

    def _bounds(self) -> tuple[int, int]:
        assert self._t0 is not None
        lo, hi = -(2**63), 2**63 - 1
        if self._start is not None:
            kind, v = self._start
            lo = v if kind == "abs" else self._t0 + v
        if self._end is not None:
            kind, v = self._end
            hi = v if kind == "abs" else self._t0 + v
        return lo, hi

    def process(self, batch: Batch) -> Batch | None:
        n = len(batch)
        if not n:
            return None
        if self._t0 is None:
            self._t0 = int(batch.t_ns[0])
        lo, hi = self._bounds()
        t = batch.t_ns
        i = int(np.searchsorted(t, lo, "left"))
        j = int(np.searchsorted(t, hi, "left"))
        if not (t[1:] >= t[:-1]).all():  # not sorted: fall back to a mask
            keep = (t >= lo) & (t < hi)
            self.kept += int(keep.sum())
            self.dropped += n - int(keep.sum())
            return batch.take(keep)
        self.kept += max(j - i, 0)
        self.dropped += n - max(j - i, 0)
        if i == 0 and j == n:
            return batch
        return batch.slice(i, max(i, j))

    def stats(self) -> dict[str, Any]:
        return {"kept": self.kept, "dropped": self.dropped}


@hookimpl
def imupipe_register_plugins(register):
    register(Trim)
