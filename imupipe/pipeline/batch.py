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
    t_ns: np.ndarray
    columns: Mapping[str, np.ndarray]
    present: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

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


def check_batch(batch: Batch, schema: Schema) -> None:
    """Assert that ``batch`` conforms to ``schema`` (used by tests and imupipe.testing)."""
    n = len(batch)
    assert batch.t_ns.dtype == np.int64 and batch.t_ns.shape == (n,), "t_ns must be int64 (n,)"
    assert set(batch.columns) == set(schema.names), (
        f"batch fields {sorted(batch.columns)} != schema fields {sorted(schema.names)}"
    )
    for f in schema.fields:
        col = batch.columns[f.name]
        assert col.shape == (n, *f.shape), f"{f.name}: shape {col.shape} != {(n, *f.shape)}"
        assert col.dtype == f.dtype, f"{f.name}: dtype {col.dtype} != {f.dtype}"
        m = batch.present.get(f.name)
        assert m is None or (m.dtype == bool and m.shape == (n,)), f"{f.name}: bad mask"
