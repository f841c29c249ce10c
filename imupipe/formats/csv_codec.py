"""Canonical CSV (interfaces.md §4): header layout, fast reading and exact writing.

Writing is exact and fast: floats use the shortest representation that reads back
to the same float64 (Python's ``repr``). On long streams one numba kernel
(:mod:`imupipe.formats.csv_kernels`) writes whole lines and releases the GIL, so the CSV
sink runs it on its writer thread (:class:`RowBlock`); short streams, which never start
numba, use orjson in bulk, patched row by row where ``repr`` would differ (exponents,
non-finite values, missing cells). Reading takes the file in blocks of whole lines
(:func:`iter_blocks`) and parses each block at once, with no Python object per line: on
long files with a numba kernel (integer-only CSV, i.e. raw recordings, with
:func:`_parse_int_rows`; float, mixed and foreign CSVs with
:mod:`imupipe.formats.csv_float`, each value exactly ``float()`` of its text), on short
files (which never start numba) with numpy's C parser; a block that a kernel refuses
goes to numpy's parser, and a block that refuses both to a careful per-line parser, which
also locates bad rows. Every way gives the same bytes and arrays.
"""

from __future__ import annotations

import csv
import functools
import gzip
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

#: Limits on a CSV (docs/reliability.md): an IMU log's line is well under 1 kB.
MAX_LINE = 1 << 20  # bytes in one line (the header too)
MAX_COLUMNS = 4096
#: a .csv.gz may expand this many times its compressed size (CSV of numbers: 3-10x;
#: a "gzip bomb" of one repeated byte: 1000x) once past GZIP_FREE bytes
GZIP_MAX_RATIO = 100
GZIP_FREE = 16 << 20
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


#: dtype of a foreign CSV's time column: kept as text, so that its digits are scaled
#: exactly (``imupipe.formats.time_text``) instead of going through a float64
TIME_TEXT = np.dtype("U64")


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

    @property
    def all_int(self) -> bool:
        return all(d == INT for d in self.dtypes)

    def parse_block(
        self, data: bytes, first_line: int, lines: int | None = None, *, compiled: bool = False
    ) -> Iterator[tuple[list[np.ndarray], np.ndarray | None, int, np.ndarray | None]]:
        """Parse whole lines (``data``, UTF-8, ``lines`` of them, from
        :func:`iter_blocks`): yields ``(columns, presence mask or None, line number of the
        first row, the (rows, width) table the columns of its dtype are views of, or
        None)``, usually once for the whole block, with no Python object per line.
        ``compiled``: parse with a numba kernel (else numpy's C reader): integer-only CSV
        with :func:`_parse_int_rows`, any other with :mod:`~imupipe.formats.csv_float`
        (empty cells included). A block with blank lines, empty cells (numpy) or anything
        odd is parsed line by line as before (:meth:`parse`), which also names the file
        and line of a bad cell."""
        if not data or data.isspace():
            return  # only blank lines (at C speed: a file of newlines must not take minutes)
        if lines is None:
            lines = data.count(b"\n")
        if compiled and lines and not self.all_int and self._compiled_ok:
            parsed = self._parse_compiled(data, lines)
            if parsed is not None:
                yield (*parsed[:2], first_line, parsed[2])
                return
        if compiled and lines and self.all_int and len(self.delimiter) == 1:
            from imupipe._jit import jit_kernel

            # The kernel refuses blank lines itself (no has_blank_lines scan needed).
            out = np.empty((lines, self.width), np.int64)
            got = jit_kernel(_parse_int_rows)(
                np.frombuffer(data, np.uint8), self.width, ord(self.delimiter), out
            )
            if got == lines:
                yield [out[:, j] for j in range(self.width)], None, first_line, out
                return
        elif lines and not has_blank_lines(data):
            try:
                table = np.loadtxt(
                    io.StringIO(data.decode("utf-8"), newline=""),
                    delimiter=self.delimiter,
                    dtype=self._struct,
                    comments=None,
                    ndmin=1,
                )
                if table.shape[0] == lines:
                    yield [table[f"c{j}"] for j in range(self.width)], None, first_line, None
                    return
            except ValueError:
                pass
        text = io.StringIO(data.decode("utf-8"), newline="")
        for chunk, first, _ in iter_line_chunks(text, 1 << 16, first_line):
            cols, present = self.parse(chunk, first)
            yield cols, present, first, None

    @property
    def _compiled_ok(self) -> bool:
        """Can :mod:`~imupipe.formats.csv_float`'s kernel read these columns? (one ASCII
        delimiter that is no part of a number and not a space; int64, float64 or
        time-text columns)"""
        return (
            len(self.delimiter) == 1
            and self.delimiter not in ' \t\r\n"+-.'
            and not self.delimiter.isalnum()  # digits, exponents, nan, inf
            and ord(self.delimiter) < 128
            and all(d in (INT, FLOAT, TIME_TEXT) for d in self.dtypes)
        )

    def _parse_compiled(
        self, data: bytes, lines: int
    ) -> tuple[list[np.ndarray], np.ndarray | None, np.ndarray] | None:
        """``data``'s lines by the compiled float kernel: (columns, presence mask or None,
        the float64 (rows, width) table the float columns are views of), or None where the
        kernel refuses the block (the caller parses it as before)."""
        from imupipe._jit import jit_kernel
        from imupipe.formats import csv_float as k

        kinds = np.array(
            [k.KIND_INT if d == INT else k.KIND_FLOAT if d == FLOAT else k.KIND_TEXT
             for d in self.dtypes], np.int64,
        )  # fmt: skip
        slot = np.zeros(len(kinds), np.int64)  # a column's index among its kind's
        for kind in (k.KIND_INT, k.KIND_TEXT):
            slot[kinds == kind] = np.arange(np.count_nonzero(kinds == kind))
        n_int = int(np.count_nonzero(kinds == k.KIND_INT))
        n_text = int(np.count_nonzero(kinds == k.KIND_TEXT))
        floats = np.empty((lines, self.width), np.float64)
        ints = np.empty((lines, n_int), np.int64)
        texts = np.zeros((lines if n_text else 0, n_text, k.TEXT_CHARS), np.uint32)
        present = np.ones((lines, self.width), np.uint8)
        hard = np.empty((max(64, lines // 16), 4), np.int64)
        counts = np.zeros(2, np.int64)
        buf = np.frombuffer(data, np.uint8)
        args = (buf, kinds, slot, ord(self.delimiter), floats, floats.view(np.uint64), ints)
        got = jit_kernel(k.parse_rows)(*args, texts, present, hard, counts)
        if got == -2:  # more hard cells than ``hard`` holds (a file of subnormals?)
            hard = np.empty((lines * self.width, 4), np.int64)
            present[:] = 1
            got = jit_kernel(k.parse_rows)(*args, texts, present, hard, counts)
        if got != lines:
            return None
        for row, col, start, end in hard[: counts[0]].tolist():
            # the cells the kernel leaves to float() (long mantissas, subnormals, ...)
            floats[row, col] = float(data[start:end].decode("ascii"))
        cols: list[np.ndarray] = []
        for j, kind in enumerate(kinds.tolist()):
            if kind == k.KIND_FLOAT:
                cols.append(floats[:, j])
            elif kind == k.KIND_INT:
                cols.append(ints[:, slot[j]])
            else:
                cols.append(texts[:, slot[j]].view(TIME_TEXT)[:, 0])
        mask = present.view(bool) if counts[1] else None
        return cols, mask, floats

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
            try:
                cells = next(csv.reader([line], delimiter=self.delimiter))
            except csv.Error as exc:
                raise DataError(f"{self.path}:{lineno}: not a CSV line ({exc})") from None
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
                    elif self.dtypes[j].kind == "U":  # TIME_TEXT: converted by the caller
                        values[j][i] = cell
                    else:
                        values[j][i] = float(cell)
                except (ValueError, OverflowError):
                    kind = "an integer" if self.dtypes[j] == INT else "a number"
                    raise DataError(
                        f"{self.path}:{lineno}: column {j + 1} ({self.header[j]}) "
                        f"is not {kind}: {cell!r}"
                    ) from None
        return values, present


#: Bytes read from a CSV file at a time by :func:`iter_blocks` (cut at a line end).
BLOCK_BYTES = 1 << 20


def iter_blocks(handle, first_line: int, block_bytes: int = BLOCK_BYTES, name: str = ""):
    """Yield ``(data, first line number, line count, unterminated)`` from a binary file
    handle positioned at a line start: ``data`` is whole lines (each ending in
    ``\\n``), about ``block_bytes`` of them; the last block holds whatever follows the
    last newline (``unterminated`` True: a crashed recorder's cut-off line)."""
    lineno = first_line
    rest = b""
    while True:
        chunk = handle.read(block_bytes)
        if not chunk:
            break
        cut = chunk.rfind(b"\n") + 1
        if cut == 0:
            rest += chunk
            if len(rest) > MAX_LINE:
                raise DataError(
                    f"{name or 'the CSV'}:{lineno}: a line longer than {MAX_LINE:,} bytes "
                    "(not a CSV of samples?)"
                )
            continue
        # one copy at most (the block is a megabyte: copies cost as much as parsing)
        if not rest and cut == len(chunk):
            block = chunk
        else:
            block = b"".join((rest, memoryview(chunk)[:cut]))
        rest = chunk[cut:]
        lines = int(np.count_nonzero(np.frombuffer(block, np.uint8) == 10))  # 5x bytes.count
        yield block, lineno, lines, False
        lineno += lines
    if rest:
        yield rest, lineno, 0, True


def has_blank_lines(data: bytes) -> bool:
    """An empty line in ``data`` (whole lines)? Lines of only spaces are not looked for:
    the fast parsers do not take them as rows, and a row count that falls short of the
    line count sends the block to the careful parser all the same."""
    return data.startswith((b"\n", b"\r\n")) or b"\n\n" in data or b"\n\r\n" in data


def _parse_int_rows(buf, width, delim, out):  # pragma: no cover - compiled by numba
    """Strict integer CSV: ``[+-]digits`` cells, ``delim`` between, ``\\n`` or
    ``\\r\\n`` ends a row. Fills ``out`` (rows, width); returns the row count, or -1 for
    anything else (an empty cell, a blank line, spaces, a float, an int64 overflow): the
    caller then parses that block the careful way, which also locates errors."""
    n = len(buf)
    limit = 9223372036854775807
    row = 0
    col = 0
    i = 0
    while i < n:
        c = buf[i]
        neg = False
        if c == 45:
            neg = True
            i += 1
        elif c == 43:
            i += 1
        v = 0
        digits = 0
        while i < n:
            d = buf[i] - 48
            if d < 0 or d > 9:
                break
            if digits >= 18 and (digits >= 19 or v > (limit - d) // 10):
                return -1
            v = v * 10 + d
            digits += 1
            i += 1
        if digits == 0 or i >= n or row >= out.shape[0]:
            return -1
        out[row, col] = -v if neg else v
        c = buf[i]
        i += 1
        if c == delim:
            col += 1
            if col >= width:
                return -1
        elif c == 10 or c == 13:
            if c == 13:
                if i >= n or buf[i] != 10:
                    return -1
                i += 1
            if col != width - 1:
                return -1
            row += 1
            col = 0
        else:
            return -1
    return row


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


def format_rows(batch: Batch, schema: Schema, *, compiled: bool = False) -> bytes:
    """The CSV data lines of ``batch`` (fields in ``schema`` order), as UTF-8 bytes.

    ``compiled``: format with the numba kernel (:class:`RowBlock`) instead of orjson;
    the same bytes, for long streams, where numba's start-up pays off."""
    n = len(batch)
    if n == 0:
        return b""
    if compiled and RowBlock.supports(schema):
        return bytes(RowBlock(batch, schema).render())
    # Flatten to one 2-D block per run of same-kind columns, in column order: int64,
    # uint64 (kept apart, as int64 cannot hold it all) or float64.
    blocks: list[tuple[type, list[np.ndarray]]] = [(np.int64, [batch.t_ns.reshape(n, 1)])]
    special = np.zeros(n, bool)
    for f in schema.fields:
        col = batch.columns[f.name].reshape(n, -1)
        kind = np.uint64 if f.dtype == np.uint64 else np.int64 if f.dtype.kind in "iu" else None
        mask = batch.present.get(f.name)
        if mask is not None:
            special |= ~mask
        if kind is None:
            kind = np.float64
            a = np.abs(col)
            with np.errstate(invalid="ignore"):
                odd = ~np.isfinite(col) | ((a < 1e-4) & (a != 0)) | (a >= 1e16)
            special |= odd.any(axis=1)
        if blocks[-1][0] is kind:
            blocks[-1][1].append(col)
        else:
            blocks.append((kind, [col]))
    texts = []
    for kind, cols in blocks:
        block = np.concatenate(cols, axis=1) if len(cols) > 1 else cols[0]
        if kind is np.float64:
            block = np.where(np.isfinite(block), block, 0.0)  # patched below
        block = np.ascontiguousarray(block.astype(kind, copy=False))
        texts.append(orjson.dumps(block, option=orjson.OPT_SERIALIZE_NUMPY))
    parts = [t[2:-2].split(b"],[") for t in texts]
    rows = parts[0] if len(parts) == 1 else [b",".join(r) for r in zip(*parts, strict=True)]
    if special.any():
        for i in np.flatnonzero(special):
            rows[i] = _slow_row(batch, schema, int(i)).encode()
    return b"\n".join(rows) + b"\n"


class RowBlock:
    """One batch's cells, gathered on the calling thread into arrays the kernel owns, so
    that :meth:`render` may run later on another thread (it holds no reference to the
    batch and releases the GIL while it formats)."""

    def __init__(self, batch: Batch, schema: Schema):
        n = len(batch)
        cols: dict[bool, list[np.ndarray]] = {True: [], False: []}  # int?: 2-D columns
        plan: list[int] = []  # per cell: float column j, or int column -1 - j
        widths: list[int] = []
        for f in schema.fields:
            col = batch.columns[f.name].reshape(n, -1)
            widths.append(col.shape[1])
            is_int = f.dtype.kind in "iu"
            first = sum(c.shape[1] for c in cols[is_int])
            plan += [-1 - j if is_int else j for j in range(first, first + col.shape[1])]
            cols[is_int].append(col)
        self.t_ns = np.array(batch.t_ns, dtype=np.int64)
        self.ints = _owned_block(cols[True], n, np.int64)
        self.floats = _owned_block(cols[False], n, np.float64)
        self.plan = np.array(plan, np.int64)
        if batch.present:  # one flag per cell (most batches have no mask at all)
            self.present = np.ones((n, len(plan)), np.uint8)
            cell = 0
            for f, width in zip(schema.fields, widths, strict=True):
                mask = batch.present.get(f.name)
                if mask is not None:
                    self.present[:, cell : cell + width] = mask[:, None]
                cell += width
        else:
            self.present = np.zeros((0, len(plan)), np.uint8)

    @staticmethod
    def supports(schema: Schema) -> bool:
        """False for uint64 fields (the kernel prints int64)."""
        return all(f.dtype != np.uint64 for f in schema.fields)

    @functools.cached_property
    def max_bytes(self) -> int:
        """The most bytes :meth:`render` can write (its buffer's size)."""
        from imupipe.formats import csv_kernels as k

        cells = len(self.plan)
        return len(self.t_ns) * (k.MAX_INT_CHARS + 1 + cells * (k.MAX_FLOAT_CHARS + 1))

    def render(self, out: np.ndarray | None = None) -> memoryview:
        """The CSV lines: a view of ``out`` (a uint8 buffer of at least
        :attr:`max_bytes`, e.g. one whose bytes were written already) or of a new one."""
        from imupipe._jit import jit_kernel
        from imupipe.formats import csv_kernels as k

        if out is None or len(out) < self.max_bytes:
            out = np.empty(self.max_bytes, np.uint8)
        size = jit_kernel(k.format_rows_kernel)(
            self.t_ns, self.ints, self.floats.view(np.uint64), self.plan, self.present, out
        )
        return memoryview(out)[:size]


def _owned_block(cols: list[np.ndarray], n: int, dtype: type) -> np.ndarray:
    """The columns side by side in a new C-ordered ``dtype`` array.

    A C-ordered column of that dtype is copied as one run of bytes per row: numpy copies
    an ``(n, 9)`` slice element by element, about twice as slowly. Other columns are
    cast on assignment (as ``astype`` would)."""
    dtype = np.dtype(dtype)
    out = np.empty((n, sum(c.shape[1] for c in cols)), dtype)
    start = 0
    for c in cols:
        width = c.shape[1]
        if c.dtype == dtype and c.flags.c_contiguous and n and width:
            run = np.dtype((np.void, width * dtype.itemsize))
            rows = np.ndarray(
                (n,), run, buffer=out, offset=start * dtype.itemsize, strides=out.strides[:1]
            )
            rows[...] = c.view(run).reshape(n)
        else:
            out[:, start : start + width] = c
        start += width
    return out


def _slow_row(batch: Batch, schema: Schema, i: int) -> str:
    cells = [str(int(batch.t_ns[i]))]
    for f in schema.fields:
        mask = batch.present.get(f.name)
        here = True if mask is None else bool(mask[i])
        is_int = f.dtype.kind in "iu"
        for v in np.asarray(batch.columns[f.name][i]).reshape(-1).tolist():
            cells.append(_py_cell(v, is_int, here))
    return ",".join(cells)


class _BoundedGzip(io.RawIOBase):
    """A ``.gz`` reader that stops a decompression bomb: past :data:`GZIP_FREE` bytes
    out, more than :data:`GZIP_MAX_RATIO` times the compressed bytes read is an error."""

    def __init__(self, path: Path):
        self._raw = path.open("rb")
        self._gz = gzip.GzipFile(fileobj=self._raw, mode="rb")
        self._name = str(path)
        self._out = 0

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        n = self._gz.readinto(b)
        self._out += n
        if self._out > GZIP_FREE:
            used = max(self._raw.tell(), 1)
            if self._out > used * GZIP_MAX_RATIO:
                raise DataError(
                    f"{self._name}: decompresses to more than {GZIP_MAX_RATIO} times its "
                    f"size ({self._out:,} bytes from {used:,}); refused as a gzip bomb"
                )
        return n

    def close(self) -> None:
        try:
            self._gz.close()
        finally:
            self._raw.close()
            super().close()


def open_bytes(path: Path):
    """The file for binary reading; ``.gz`` files are decompressed on the fly (bounded)."""
    if path.suffix == ".gz":
        return io.BufferedReader(_BoundedGzip(path), BLOCK_BYTES)
    return path.open("rb")


def open_text(path: Path):
    """The file as UTF-8 text (a BOM is dropped, newlines kept); ``.gz`` decompressed."""
    return io.TextIOWrapper(open_bytes(path), encoding="utf-8-sig", newline="")


def _bounded_line(fh, path: Path, lineno: int) -> bytes:
    line = fh.readline(MAX_LINE + 1)
    if len(line) > MAX_LINE:
        raise DataError(
            f"{path}:{lineno}: a line longer than {MAX_LINE:,} bytes (not a CSV of samples?)"
        )
    return line


def read_header(path: Path, delimiter: str = ",") -> tuple[list[str], list[list[str]]]:
    """The header row and up to 200 following rows (for dtype sniffing), each line
    bounded (:data:`MAX_LINE`, :data:`MAX_COLUMNS`) before it is split."""
    with open_bytes(path) as fh:
        head = _bounded_line(fh, path, 1)
        if not head:
            raise DataError(f"{path}: the file is empty (no header row)")
        if head.count(delimiter.encode()) >= MAX_COLUMNS:
            raise DataError(
                f"{path}:1: the header has more than {MAX_COLUMNS:,} columns (not a CSV of "
                "samples?)"
            )
        # the sample: whole lines of the next 256 kB (split at C speed: a file of blank
        # lines must not cost a call per line)
        block = fh.read(1 << 18)
        if len(block) == 1 << 18:
            block = block[: block.rfind(b"\n") + 1]
        lines = [ln + b"\n" for ln in block.split(b"\n") if ln.strip()][:200]
    try:
        text = [b.decode("utf-8") for b in (head.removeprefix(b"\xef\xbb\xbf"), *lines)]
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        rows = list(csv.reader(text, delimiter=delimiter))
    except csv.Error as exc:
        raise DataError(f"{path}: not a CSV file ({exc})") from None
    header, sample = rows[0], [r for r in rows[1:] if r]
    if len(header) > MAX_COLUMNS:
        raise DataError(f"{path}:1: the header has more than {MAX_COLUMNS:,} columns")
    return header, sample
