"""Columnar batches: the unit of data that flows between nodes.

A batch is ``t_ns`` (int64, shape (n,)) plus one numpy array per field, shaped
``(n, *field.shape)``. A field may carry a ``present`` mask (bool, shape (n,)):
rows where it is False have no value (e.g. orientation before DCM init, written
as empty CSV cells). Batches are treated as immutable: a stage returns a new
batch (sharing the arrays it did not change), because with fan-out the same
batch goes to several nodes.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from imupipe.pipeline.schema import Schema


@dataclass(frozen=True)
class Batch:
    """``t_ns`` (int64 nanoseconds, shape ``(n,)``) plus one array per field, shaped
    ``(n, *field.shape)``, and optional presence masks (``present[name]``: bool ``(n,)``,
    False where a row has no value).

    Treat a batch as immutable: return a new one with :meth:`with_columns` (with
    fan-out the same batch reaches several nodes). The executor checks every batch a
    node emits against the schema the node declared, and names the node on a mismatch.
    """

    t_ns: np.ndarray
    columns: Mapping[str, np.ndarray]
    present: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_ns)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def mask(self, name: str) -> np.ndarray | None:
        """The presence mask of ``name``, or None when every row has a value."""
        return self.present.get(name)

    def with_columns(
        self,
        columns: Mapping[str, np.ndarray],
        present: Mapping[str, np.ndarray | None] | None = None,
    ) -> Batch:
        """A new batch with ``columns`` added or replaced (masks: None clears one)."""
        masks = dict(self.present)
        for name in columns:
            masks.pop(name, None)
        for name, m in (present or {}).items():
            if m is None or bool(m.all()):
                masks.pop(name, None)
            else:
                masks[name] = m
        return Batch(self.t_ns, {**self.columns, **columns}, masks)

    def select(self, names: Iterable[str]) -> Batch:
        names = list(names)
        return Batch(
            self.t_ns,
            {n: self.columns[n] for n in names},
            {n: m for n, m in self.present.items() if n in names},
        )

    def slice(self, start: int, stop: int | None = None) -> Batch:
        s = np.s_[start:stop]
        return Batch(
            self.t_ns[s],
            {n: a[s] for n, a in self.columns.items()},
            {n: m[s] for n, m in self.present.items()},
        )

    def take(self, rows: np.ndarray) -> Batch:
        """Rows by index or boolean mask."""
        return Batch(
            self.t_ns[rows],
            {n: a[rows] for n, a in self.columns.items()},
            {n: m[rows] for n, m in self.present.items()},
        )

    @staticmethod
    def empty(schema: Schema) -> Batch:
        return Batch(
            np.empty(0, np.int64),
            {f.name: np.empty((0, *f.shape), f.dtype) for f in schema.fields},
        )

    @staticmethod
    def concat(batches: Sequence[Batch]) -> Batch:
        if len(batches) == 1:
            return batches[0]
        first = batches[0]
        masked = {n for b in batches for n in b.present}
        present = {}
        for n in masked:
            present[n] = np.concatenate([b.present.get(n, np.ones(len(b), bool)) for b in batches])
        return Batch(
            np.concatenate([b.t_ns for b in batches]),
            {n: np.concatenate([b.columns[n] for b in batches]) for n in first.columns},
            present,
        )


def batch_mismatch(batch: Batch, schema: Schema) -> str | None:
    """Why ``batch`` does not match ``schema`` (field set, per-row shape, length, dtype
    kind, masks), or None when it does. Cheap: a few comparisons per field, no data
    pass; the executor runs it on every batch a node emits."""
    t = batch.t_ns
    if not isinstance(t, np.ndarray) or t.ndim != 1 or t.dtype.kind != "i":
        return "t_ns must be a 1-D int64 array"
    n = len(t)
    cols = batch.columns
    # as many columns as fields, and each field found: the same set (names are unique)
    if len(cols) != len(schema.fields):
        return _field_set_problem(cols, schema)
    for f in schema.fields:
        if f.name not in cols:
            return _field_set_problem(cols, schema)
    for f in schema.fields:
        col = cols[f.name]
        if not isinstance(col, np.ndarray):
            return f"field '{f.name}' is a {type(col).__name__}, not a numpy array"
        if col.shape[:1] != (n,):
            return f"field '{f.name}' has {col.shape[0] if col.ndim else 0} rows, t_ns has {n}"
        if col.shape[1:] != f.shape:
            return f"field '{f.name}' has shape {col.shape[1:]} per row, declared {f.shape}"
        if col.dtype.kind != f.dtype.kind:
            return f"field '{f.name}' has dtype {col.dtype}, declared {f.dtype}"
        m = batch.present.get(f.name)
        if m is not None and (m.dtype != bool or m.shape != (n,)):
            return f"the mask of field '{f.name}' must be bool of shape ({n},)"
    return None


def _field_set_problem(cols: Mapping[str, np.ndarray], schema: Schema) -> str:
    """The message of :func:`batch_mismatch` when the field names differ."""
    extra = sorted(set(cols) - set(schema.names))
    missing = sorted(set(schema.names) - set(cols))
    parts = [f"missing {missing}" if missing else "", f"undeclared {extra}" if extra else ""]
    return "fields differ from the declared schema: " + ", ".join(p for p in parts if p)


def check_batch(batch: Batch, schema: Schema) -> None:
    """Raise ``AssertionError`` if ``batch`` does not match ``schema`` (for tests)."""
    problem = batch_mismatch(batch, schema)
    assert problem is None, problem
