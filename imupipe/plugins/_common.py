"""Small helpers shared by the built-in stages (not a plugin module: leading underscore)."""

from __future__ import annotations

import numpy as np

from imupipe.pipeline.batch import Batch


def as_float(batch: Batch, name: str) -> np.ndarray:
    """The field as float64, with NaN in rows where it is absent."""
    col = np.asarray(batch.columns[name], dtype=np.float64)
    mask = batch.mask(name)
    if mask is None:
        return col
    col = col.copy()
    col[~mask] = np.nan
    return col


def per_axis(value: float | list[float], width: int, what: str) -> np.ndarray:
    """A scalar or a per-axis list, as an array of ``width`` values."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        return np.full(width, float(arr[0]))
    if arr.size != width:
        raise ValueError(f"{what} needs 1 or {width} values, got {arr.size}")
    return arr


def orientation_mask(dcm: np.ndarray) -> np.ndarray | None:
    """Presence mask of a DCM column: rows with a finite DCM; None if all are.

    A finite sum answers first (an inf or NaN anywhere would make it inf or NaN; a sum
    that merely overflows takes the exact path): one pass, where the per-row test is
    about twenty times slower (numpy reduces a 9-wide axis slowly). On a propagated
    stream it is nearly always the answer."""
    rows = dcm.reshape(len(dcm), -1)
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(rows.sum()):
            return None
    fin = np.isfinite(rows).all(axis=1)
    return None if fin.all() else fin
