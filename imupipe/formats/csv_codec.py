"""Canonical CSV (interfaces.md §4): header layout, fast reading and exact writing.

Writing is exact and fast: floats use the shortest representation that reads back
to the same float64 (Python's ``repr``), produced in bulk by orjson and patched
row by row only where ``repr`` would differ (exponents, non-finite values,
missing cells). Reading parses whole chunks of lines with numpy's C parser and
falls back to a careful per-line parser, which also locates bad rows.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson

from imupipe.errors import DataError
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.schema import (
    CANONICAL_FIELDS,
    FLOAT,
    INT,
    Field,
    Schema,
    column_names,
)

TIME_COLUMN = "t_ns"
_HEADER_CELL = re.compile(r"^(?P<name>.*?)\s*(?:\[(?P<unit>[^\]]*)\])?\s*$")
_INT_TEXT = re.compile(r"^[+-]?\d+$")
_PATTERNS: tuple[tuple[str, ...], ...] = (
    ("x", "y", "z"),
    ("roll", "pitch", "yaw"),
    tuple(f"{r}{c}" for r in range(3) for c in range(3)),
)
#: Units of bracket-less canonical headers, unless the source's ``units:`` says otherwise.
DEFAULT_UNITS = {name: units[0] for name, (_, units) in CANONICAL_FIELDS.items()}


def split_header_cell(cell: str) -> tuple[str, str | None]:
    m = _HEADER_CELL.match(cell.strip())
    assert m is not None
    return m.group("name"), m.group("unit")


@dataclass(frozen=True)
class FieldColumns:
    field: Field
    columns: tuple[int, ...]  # indices into the CSV row


@dataclass(frozen=True)
class CsvLayout:
    """Which CSV columns make up ``t_ns`` and each field."""

    header: tuple[str, ...]
    time_column: int
    fields: tuple[FieldColumns, ...]

    @property
    def schema_fields(self) -> tuple[Field, ...]:
        return tuple(fc.field for fc in self.fields)


def group_columns(
    names: Sequence[tuple[str, str | None]],
) -> list[tuple[str, tuple[int, ...], str | None, tuple[int, ...]]]:
    """Group flattened column names into fields: (name, shape, unit, column indices)."""
    groups = []
    i = 0
    while i < len(names):
        name, unit = names[i]
        for pattern in _PATTERNS:
            suffix = "_" + pattern[0]
            if not name.endswith(suffix):
                continue
            base = name[: -len(suffix)]
            k = len(pattern)
            window = names[i : i + k]
            if len(window) == k and all(
                n == f"{base}_{s}" and u == unit for (n, u), s in zip(window, pattern, strict=True)
            ):
                shape = (3, 3) if k == 9 else (3,)
                groups.append((base, shape, unit, tuple(range(i, i + k))))
                i += k
                break
        else:
            groups.append((name, (), unit, (i,)))
            i += 1
    return groups


def layout_from_header(
    header: Sequence[str], dtypes: Sequence[np.dtype], units: dict[str, str]
) -> CsvLayout:
    """The canonical layout of a header row (``t_ns`` first, units in brackets)."""
    cells = [split_header_cell(c) for c in header]
    if not cells or cells[0][0] != TIME_COLUMN:
        first = header[0] if header else ""
        raise ValueError(
            f"not a canonical imupipe CSV: the first column is {first!r}, not 't_ns'; "
            "give the csv source a column map ('time:' and 'columns:') to read it"
        )
    fields = []
    seen = set()
    for name, shape, unit, cols in group_columns(cells[1:]):
        cols = tuple(c + 1 for c in cols)
        if name in seen:
            raise ValueError(f"field {name!r} appears twice in the header")
        seen.add(name)
        unit = unit if unit is not None else units.get(name, DEFAULT_UNITS.get(name, "1"))
        dtype = INT if all(dtypes[c] == INT for c in cols) else FLOAT
        fields.append(FieldColumns(Field(name, shape, unit, dtype), cols))
    return CsvLayout(tuple(header), 0, tuple(fields))


def sniff_dtypes(rows: Sequence[Sequence[str]], width: int) -> list[np.dtype]:
    """int64 for columns whose first non-empty cells are all integers, else float64."""
    dtypes: list[np.dtype | None] = [None] * width
    for row in rows:
        for j, cell in enumerate(row[:width]):
            cell = cell.strip()
            if not cell:
                continue
            if not _INT_TEXT.match(cell):
                dtypes[j] = FLOAT
            elif dtypes[j] is None:
                dtypes[j] = INT
    return [d if d is not None else FLOAT for d in dtypes]


# ---------------------------------------------------------------- reading


class ChunkParser:
    """Parse chunks of data lines into column arrays (n, width) per dtype."""

    def __init__(
        self,
        path: str,
        width: int,
        dtypes: Sequence[np.dtype],
        delimiter: str = ",",
        header: Sequence[str] = (),
    ):
        self.path = path
        self.header = list(header) or [f"#{j + 1}" for j in range(width)]
        self.width = width
        self.dtypes = list(dtypes)
        self.delimiter = delimiter
        self._struct = np.dtype([(f"c{j}", d) for j, d in enumerate(self.dtypes)])

    def parse(
        self, lines: list[str], first_line: int
    ) -> tuple[list[np.ndarray], np.ndarray | None]:
        """Columns (one array per CSV column) and a (n, width) presence mask or None."""
        try:
            table = np.loadtxt(
                lines, delimiter=self.delimiter, dtype=self._struct, comments=None, ndmin=1
            )
            if table.shape[0] == len(lines):
                return [table[f"c{j}"] for j in range(self.width)], None
        except ValueError:
            pass
        return self._parse_slow(lines, first_line)

    def _parse_slow(self, lines: list[str], first_line: int) -> tuple[list[np.ndarray], np.ndarray]:
        n = len(lines)
        values = [np.zeros(n, d) for d in self.dtypes]
        present = np.ones((n, self.width), bool)
        for i, line in enumerate(lines):
            lineno = first_line + i
            cells = next(csv.reader([line], delimiter=self.delimiter))
            if len(cells) != self.width:
                raise DataError(
                    f"{self.path}:{lineno}: expected {self.width} columns, got {len(cells)}"
                )
            for j, cell in enumerate(cells):
                cell = cell.strip()
                if not cell:
                    present[i, j] = False
                    continue
                try:
                    if self.dtypes[j] == INT:
                        values[j][i] = int(cell)
                    else:
                        values[j][i] = float(cell)
                except (ValueError, OverflowError):
                    kind = "an integer" if self.dtypes[j] == INT else "a number"
                    raise DataError(
                        f"{self.path}:{lineno}: column {j + 1} ({self.header[j]}) "
                        f"is not {kind}: {cell!r}"
                    ) from None
        return values, present


def iter_line_chunks(
    handle: io.TextIOBase, size: int, first_line: int
) -> Iterator[tuple[list[str], int, bool]]:
    """Yield (lines, line number of the first, ends_without_newline) chunks, skipping blanks."""
    lineno = first_line
    chunk: list[str] = []
    start = lineno
    last_unterminated = False
    for raw in handle:
        last_unterminated = not raw.endswith("\n")
        if raw.strip():
            if not chunk:
                start = lineno
            chunk.append(raw)
        lineno += 1
        if len(chunk) >= size:
            yield chunk, start, False
            chunk = []
    if chunk:
        yield chunk, start, last_unterminated


# ---------------------------------------------------------------- writing


def header_line(schema: Schema) -> str:
    cells = [TIME_COLUMN]
    for f in schema.fields:
        cells += [f"{name} [{f.unit}]" for name in column_names(f)]
    return ",".join(cells) + "\n"


def _py_cell(value, is_int: bool, present: bool) -> str:
    if not present:
        return ""
    return str(int(value)) if is_int else repr(float(value))


def _json_rows(block: np.ndarray) -> list[bytes]:
    text = orjson.dumps(np.ascontiguousarray(block), option=orjson.OPT_SERIALIZE_NUMPY)
    return text[2:-2].split(b"],[")


def format_rows(batch: Batch, schema: Schema) -> bytes:
    """The CSV data lines of ``batch`` (fields in ``schema`` order), as UTF-8 bytes."""
    n = len(batch)
    if n == 0:
        return b""
    # Flatten to one 2-D block per run of same-dtype columns, in column order.
    blocks: list[tuple[bool, list[np.ndarray]]] = [(True, [batch.t_ns.reshape(n, 1)])]
    special = np.zeros(n, bool)
    for f in schema.fields:
        col = batch.columns[f.name].reshape(n, -1)
        is_int = f.dtype.kind in "iu"
        mask = batch.present.get(f.name)
        if mask is not None:
            special |= ~mask
        if not is_int:
            a = np.abs(col)
            with np.errstate(invalid="ignore"):
                odd = ~np.isfinite(col) | ((a < 1e-4) & (a != 0)) | (a >= 1e16)
            special |= odd.any(axis=1)
        if blocks[-1][0] == is_int:
            blocks[-1][1].append(col)
        else:
            blocks.append((is_int, [col]))
    parts = []
    for is_int, cols in blocks:
        block = np.concatenate(cols, axis=1) if len(cols) > 1 else cols[0]
        if not is_int:
            block = np.where(np.isfinite(block), block, 0.0)  # patched below
        parts.append(_json_rows(block.astype(np.int64 if is_int else np.float64, copy=False)))
    rows = parts[0] if len(parts) == 1 else [b",".join(r) for r in zip(*parts, strict=True)]
    if special.any():
        for i in np.flatnonzero(special):
            rows[i] = _slow_row(batch, schema, int(i)).encode()
    return b"\n".join(rows) + b"\n"


def _slow_row(batch: Batch, schema: Schema, i: int) -> str:
    cells = [str(int(batch.t_ns[i]))]
    for f in schema.fields:
        mask = batch.present.get(f.name)
        here = True if mask is None else bool(mask[i])
        is_int = f.dtype.kind in "iu"
        for v in np.asarray(batch.columns[f.name][i]).reshape(-1).tolist():
            cells.append(_py_cell(v, is_int, here))
    return ",".join(cells)


def read_header(path: Path, delimiter: str = ",") -> tuple[list[str], list[list[str]]]:
    """The header row and up to 200 following rows (for dtype sniffing)."""
    with path.open(newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh, delimiter=delimiter)
        try:
            header = next(reader)
        except StopIteration:
            raise DataError(f"{path}: the file is empty (no header row)") from None
        sample = []
        for row in reader:
            if row:
                sample.append(row)
            if len(sample) >= 200:
                break
    return header, sample
