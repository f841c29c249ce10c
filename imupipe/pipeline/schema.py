"""A stream's schema: its fields, each with a shape, a unit and a dtype.

The schema travels once, before any data (like GStreamer caps): every node
announces the schema it will emit when the graph is built, and a bad link is
refused then, not while samples flow. ``t_ns`` (int64 nanoseconds) is implicit
in every stream and is not listed as a field.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

INT = np.dtype(np.int64)
FLOAT = np.dtype(np.float64)


@dataclass(frozen=True)
class Field:
    """One named column group: ``accel`` is shape (3,), ``dcm`` (3, 3), ``temp`` ()."""

    name: str
    shape: tuple[int, ...] = ()
    unit: str = "1"
    dtype: np.dtype = FLOAT

    @property
    def width(self) -> int:
        """Number of scalar columns this field flattens to."""
        return int(np.prod(self.shape, dtype=np.int64)) if self.shape else 1

    def with_unit(self, unit: str, dtype: np.dtype | None = None) -> Field:
        return Field(self.name, self.shape, unit, self.dtype if dtype is None else dtype)

    def describe(self) -> str:
        shape = "x".join(map(str, self.shape)) if self.shape else "scalar"
        return f"{self.name} [{self.unit}] ({shape}, {self.dtype.name})"


#: The canonical fields of interfaces.md §1 and the units each may carry.
CANONICAL_FIELDS: dict[str, tuple[tuple[int, ...], tuple[str, ...]]] = {
    "accel": ((3,), ("lsb", "g", "m/s^2")),
    "gyro": ((3,), ("lsb", "deg/s", "rad/s")),
    "mag": ((3,), ("lsb", "gauss", "uT", "T", "au")),
    "mag_ref": ((3,), ("lsb",)),
    "temp": ((), ("lsb", "degC")),
    "dcm": ((3, 3), ("1",)),
    "angles": ((3,), ("deg",)),
    "angles2": ((3,), ("deg",)),
}

#: Fields that hold an orientation; absent (empty cells) before DCM init.
ORIENTATION_FIELDS = ("dcm", "angles", "angles2")

_ANGLE_SUFFIXES = ("roll", "pitch", "yaw")
_VECTOR_SUFFIXES = ("x", "y", "z")


def column_suffixes(f: Field) -> list[str]:
    """Suffixes of the flattened CSV columns (interfaces.md §4); [] for a scalar."""
    if not f.shape:
        return []
    if f.shape == (3,):
        return list(_ANGLE_SUFFIXES if f.name in ("angles", "angles2") else _VECTOR_SUFFIXES)
    if len(f.shape) == 2:
        return [f"{r}{c}" for r in range(f.shape[0]) for c in range(f.shape[1])]
    return [str(i) for i in range(f.width)]


def column_names(f: Field) -> list[str]:
    suffixes = column_suffixes(f)
    return [f"{f.name}_{s}" for s in suffixes] if suffixes else [f.name]


def canonical_field(name: str, unit: str) -> Field:
    """A canonical field in ``unit``; raw counts are integers, everything else float64."""
    shape = CANONICAL_FIELDS[name][0] if name in CANONICAL_FIELDS else ()
    return Field(name, shape, unit, INT if unit == "lsb" else FLOAT)


@dataclass(frozen=True)
class Schema:
    """An ordered set of fields plus free-form stream metadata."""

    fields: tuple[Field, ...] = ()
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names in schema: {names}")
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    def __contains__(self, name: object) -> bool:
        return any(f.name == name for f in self.fields)

    def __iter__(self) -> Iterator[Field]:
        return iter(self.fields)

    def __len__(self) -> int:
        return len(self.fields)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def get(self, name: str) -> Field | None:
        return next((f for f in self.fields if f.name == name), None)

    def __getitem__(self, name: str) -> Field:
        f = self.get(name)
        if f is None:
            raise KeyError(name)
        return f

    def with_fields(self, *new: Field) -> Schema:
        """Add or replace fields (a replaced field keeps its position)."""
        by_name = {f.name: f for f in new}
        kept = [by_name.pop(f.name, f) for f in self.fields]
        return Schema((*kept, *by_name.values()), self.metadata)

    def without(self, names: Iterable[str]) -> Schema:
        drop = set(names)
        return Schema(tuple(f for f in self.fields if f.name not in drop), self.metadata)

    def select(self, names: Iterable[str]) -> Schema:
        return Schema(tuple(self[n] for n in names), self.metadata)

    def with_metadata(self, **items: Any) -> Schema:
        return Schema(self.fields, {**self.metadata, **items})

    def describe(self) -> str:
        return ", ".join(f"{f.name} [{f.unit}]" for f in self.fields) or "(no fields)"
