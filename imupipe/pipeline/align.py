"""Sampling one time series at the times of another: hold-last, nearest or linear.

The one home of this maths: the ``join`` stage aligns streams with it, and the ``ulog``
and ``dataflash`` sources put a slower topic (magnetometer, temperature) onto the IMU
rows with it. Times are int64 nanoseconds, non-decreasing; ``max_gap_ns`` bounds how far
a value may be carried (``None``: no bound). A row with no usable value is masked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from imupipe.errors import DataError
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.schema import Schema

Method = Literal["hold", "nearest", "linear"]
METHODS: tuple[Method, ...] = ("hold", "nearest", "linear")


@dataclass(frozen=True)
class Alignment:
    """Where each output time takes its value from, for one input.

    ``lo``/``hi``: indices of the samples used (``lo == hi`` for hold and nearest);
    ``frac``: the linear weight of ``hi`` (None unless linear); ``ok``: rows with a value.
    """

    lo: np.ndarray
    hi: np.ndarray
    frac: np.ndarray | None
    ok: np.ndarray


def align(
    t_src: np.ndarray, t_out: np.ndarray, method: Method, max_gap_ns: int | None = None
) -> Alignment:
    """Which samples of ``t_src`` give the value at each of ``t_out``.

    hold: the last sample at or before t (masked if older than max_gap).
    nearest: the closest sample, the earlier one on a tie (masked beyond max_gap).
    linear: between the samples around t (exact at a sample; masked outside the series
    and where the two samples are more than max_gap apart); no extrapolation.
    """
    n = len(t_src)
    after = np.searchsorted(t_src, t_out, side="right")  # first sample > t
    prev = after - 1
    has_prev = prev >= 0
    prev_c = np.clip(prev, 0, max(n - 1, 0))
    if method == "hold":
        ok = has_prev.copy()
        if max_gap_ns is not None and n:
            ok &= (t_out - t_src[prev_c]) <= max_gap_ns
        return Alignment(prev_c, prev_c, None, ok)
    nxt = np.searchsorted(t_src, t_out, side="left")  # first sample >= t
    has_next = nxt < n
    next_c = np.clip(nxt, 0, max(n - 1, 0))
    if method == "nearest":
        if n == 0:
            z = np.zeros(len(t_out), np.intp)
            return Alignment(z, z, None, np.zeros(len(t_out), bool))
        d_prev = np.where(has_prev, t_out - t_src[prev_c], np.iinfo(np.int64).max)
        d_next = np.where(has_next, t_src[next_c] - t_out, np.iinfo(np.int64).max)
        use_next = d_next < d_prev
        idx = np.where(use_next, next_c, prev_c)
        ok = has_prev | has_next
        if max_gap_ns is not None:
            ok &= np.minimum(d_prev, d_next) <= max_gap_ns
        return Alignment(idx, idx, None, ok)
    if method != "linear":
        raise ValueError(f"unknown alignment method {method!r} (use {', '.join(METHODS)})")
    # linear: lo = last sample <= t, hi = first sample >= t (the same one at a sample)
    ok = has_prev & has_next
    lo, hi = prev_c, next_c
    if n:
        at_sample = ok & (t_src[lo] == t_out)
        hi = np.where(at_sample, lo, hi)
        span = t_src[hi] - t_src[lo]
        if max_gap_ns is not None:
            ok &= span <= max_gap_ns
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(span > 0, (t_out - t_src[lo]) / np.where(span > 0, span, 1), 0.0)
    else:
        frac = np.zeros(len(t_out))
    return Alignment(lo, hi, frac.astype(np.float64), ok)


def sample(values: np.ndarray, a: Alignment) -> np.ndarray:
    """The values at the aligned rows (float64 for linear, the input dtype otherwise);
    rows that are not ``a.ok`` hold an arbitrary value and must be masked."""
    if len(values) == 0:
        return np.zeros((len(a.ok), *values.shape[1:]), values.dtype)
    if a.frac is None:
        return values[a.lo]
    v0 = values[a.lo].astype(np.float64, copy=False)
    v1 = values[a.hi].astype(np.float64, copy=False)
    w = a.frac.reshape((-1,) + (1,) * (values.ndim - 1))
    return v0 + (v1 - v0) * w


def present(a: Alignment, mask: np.ndarray | None) -> np.ndarray:
    """Rows with a value: aligned, and the sample(s) used present in the source."""
    if mask is None or len(mask) == 0:
        return a.ok
    return a.ok & mask[a.lo] & mask[a.hi]


@dataclass
class AlignedInput:
    """One input of an :class:`Aligner`: its schema, the fields taken and how."""

    schema: Schema
    fields: list[str]
    method: Method = "hold"
    max_gap_ns: int | None = None
    # run-time state: buffered samples (chunks, joined on demand) and progress
    chunks: list[Batch] = field(default_factory=list)
    rows: int = 0
    latest: int | None = None
    ended: bool = False

    def joined(self) -> Batch:
        if not self.chunks:
            return Batch.empty(self.schema)
        if len(self.chunks) > 1:
            self.chunks = [Batch.concat(self.chunks)]
        return self.chunks[0]

    def drop_before(self, index: int) -> None:
        """Forget samples before ``index`` of :meth:`joined` (no later row needs them)."""
        if index <= 0:
            return
        b = self.joined()
        self.chunks = [b.slice(index)] if index < len(b) else []
        self.rows = len(b) - index


class Aligner:
    """Streams in, one stream out at the rows of ``rate``: the other inputs sampled at
    its times. A row is emitted once every other input has a sample after it (or has
    ended), so the result does not depend on how the inputs were cut into batches."""

    def __init__(self, rate: str, inputs: dict[str, AlignedInput]):
        self.rate = rate
        self.inputs = inputs
        self.rows_out = 0
        self.masked: dict[str, int] = {}

    def add(self, input_id: str, batch: Batch) -> None:
        inp = self.inputs[input_id]
        t = batch.t_ns
        if len(t) == 0:
            return
        if (inp.latest is not None and t[0] < inp.latest) or (
            len(t) > 1 and bool((t[1:] < t[:-1]).any())
        ):
            raise DataError(f"input '{input_id}' goes back in time near t_ns {int(t[0])}")
        inp.chunks.append(batch)
        inp.rows += len(batch)
        inp.latest = int(t[-1])

    def end(self, input_id: str) -> None:
        self.inputs[input_id].ended = True

    def _cutoff(self) -> int | None:
        """Rate rows strictly before this time are ready (None: all of them)."""
        cut: int | None = None
        for input_id, inp in self.inputs.items():
            if input_id == self.rate or inp.ended:
                continue
            if inp.latest is None:
                return int(np.iinfo(np.int64).min)
            cut = inp.latest if cut is None else min(cut, inp.latest)
        return cut

    def emit(self) -> Batch | None:
        """The rows that are complete now, or None."""
        rate = self.inputs[self.rate]
        if rate.rows == 0:
            return None
        cut = self._cutoff()
        if cut is not None and rate.chunks[0].t_ns[0] >= cut:
            return None  # nothing ready: do not join the waiting chunks
        pending = rate.joined()
        n = len(pending) if cut is None else int(np.searchsorted(pending.t_ns, cut, "left"))
        if n == 0:
            return None
        rows = pending.slice(0, n)
        t_out = rows.t_ns
        columns = {name: rows.columns[name] for name in rate.fields}
        masks: dict[str, np.ndarray | None] = {name: rows.mask(name) for name in rate.fields}
        for input_id, inp in self.inputs.items():
            if input_id == self.rate:
                continue
            src = inp.joined()
            a = align(src.t_ns, t_out, inp.method, inp.max_gap_ns)
            for name in inp.fields:
                columns[name] = sample(src.columns[name], a)
                m = present(a, src.mask(name))
                masks[name] = m
                self.masked[name] = self.masked.get(name, 0) + int((~m).sum())
            # later rows are at or after t_out[-1]: keep from the last sample before it
            inp.drop_before(int(np.searchsorted(src.t_ns, t_out[-1], "right")) - 1)
        rate.drop_before(n)
        self.rows_out += n
        return Batch(t_out, {}, {}).with_columns(columns, masks)

    def check_bounds(self, who: str, limit: int) -> None:
        """Raise a DataError naming the stalled input once an input holds over ``limit``
        rows that wait for it."""
        for input_id, inp in self.inputs.items():
            if inp.rows <= limit:
                continue
            others = [(i, o) for i, o in self.inputs.items() if i != input_id]
            waiting = [(i, o) for i, o in others if not o.ended] or others
            stalled, s = min(waiting, key=lambda io: -1 if io[1].latest is None else io[1].latest)
            at = "before its first sample" if s.latest is None else f"at t_ns {s.latest}"
            ahead = "" if inp.latest is None else f" (up to t_ns {inp.latest})"
            raise DataError(
                f"{who}: input '{stalled}' stalled {at}: {inp.rows:,} rows of input "
                f"'{input_id}'{ahead} wait for it, more than max_buffer ({limit:,}); check "
                "that the inputs share a time base, or raise max_buffer"
            )

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rows": self.rows_out}
        out.update({f"{k}_masked": v for k, v in self.masked.items() if v})
        return out


__all__ = [
    "METHODS",
    "AlignedInput",
    "Aligner",
    "Alignment",
    "Method",
    "align",
    "present",
    "sample",
]
