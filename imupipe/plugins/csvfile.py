"""The ``csv`` source and sink (interfaces.md §4)."""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field as ParamField

from imupipe import outputs
from imupipe._jit import auto_backend
from imupipe.errors import DataError, SchemaMismatch
from imupipe.formats.csv_codec import (
    TIME_TEXT,
    ChunkParser,
    CsvLayout,
    FieldColumns,
    RowBlock,
    format_rows,
    header_line,
    iter_blocks,
    iter_line_chunks,
    layout_from_header,
    open_bytes,
    open_text,
    read_header,
    sniff_dtypes,
)
from imupipe.formats.time_text import parse_times
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.plugin import Sink, Source
from imupipe.pipeline.schema import CANONICAL_FIELDS, FLOAT, INT, Field, Schema
from imupipe.pipeline.units import TIME_UNITS_NS


class ColumnMap(Params):
    columns: list[str] = ParamField(description="CSV header names, one per component (x, y, z)")
    unit: str = ParamField(description="unit of the values, e.g. deg/s, g, uT, lsb")


class TimeColumn(Params):
    column: str = ParamField(description="header name of the time column")
    unit: Literal["s", "ms", "us", "ns"] = ParamField(
        "s",
        description="unit of the time column (decimal digits are scaled exactly; ISO 8601 "
        "date-times are read whatever the unit)",
    )


class CsvSourceParams(Params):
    path: FilePath = ParamField(
        description="the CSV file (relative to the graph's folder); .csv.gz is read too"
    )
    columns: dict[str, ColumnMap] | None = ParamField(
        None,
        description="column map for a foreign CSV: field name -> {columns: [...], unit: ...}; "
        "leave out for a canonical imupipe CSV",
    )
    time: TimeColumn | None = ParamField(
        None, description="time column of a foreign CSV: {column: 'Time (s)', unit: s}"
    )
    units: dict[str, str] = ParamField(
        default_factory=dict,
        description="units for canonical headers without [unit] (default lsb for raw fields)",
    )
    delimiter: str = ParamField(",", description="field separator")
    strict: bool = ParamField(
        False, description="a cut-off last line (a truncated file) is an error, not a warning"
    )


class CsvSource(Source):
    name = "csv"
    summary = "Read a canonical imupipe CSV, or any CSV through a column map"
    Params = CsvSourceParams

    def __init__(self, params: CsvSourceParams, ctx):
        super().__init__(params, ctx)
        self.path = Path(params.path)
        if (params.columns is None) != (params.time is None):
            raise ParamError(
                "columns" if params.columns is None else "time",
                "a column map needs both 'time:' and 'columns:'",
            )
        self._layout: CsvLayout | None = None
        self._time_scale = 1
        self.rows = 0
        self.skipped_truncated = 0
        self._hint: int | None = None

    def input_paths(self) -> list[Path]:
        return [self.path]

    def _build_layout(self) -> CsvLayout:
        if not self.path.exists():
            raise ParamError("path", f"no such file: {self.path}")
        header, sample = read_header(self.path, self.params.delimiter)
        dtypes = sniff_dtypes(sample, len(header))
        if self.params.columns is None:
            try:
                return layout_from_header(header, dtypes, dict(self.params.units))
            except ValueError as exc:
                raise ParamError("path", f"{self.path}: {exc}") from None
        return self._mapped_layout(header, dtypes)

    def _mapped_layout(self, header: list[str], dtypes: list[np.dtype]) -> CsvLayout:
        index = {name.strip(): i for i, name in enumerate(header)}

        def find(name: str, param: str) -> int:
            if name not in index:
                from imupipe.text import did_you_mean

                hint = did_you_mean(name, list(index))
                raise ParamError(
                    param,
                    f"{self.path}: no column {name!r} in the header"
                    + (f" (did you mean {hint!r}?)" if hint else ""),
                )
            return index[name]

        assert self.params.time is not None and self.params.columns is not None
        t_col = find(self.params.time.column, "time")
        self._time_scale = TIME_UNITS_NS[self.params.time.unit]
        fields = []
        for name, cmap in self.params.columns.items():
            cols = tuple(find(c, "columns") for c in cmap.columns)
            canonical_shape = CANONICAL_FIELDS.get(name, (None,))[0]
            shape = () if len(cols) == 1 else (len(cols),)
            if canonical_shape is not None and shape != canonical_shape:
                raise ParamError(
                    "columns",
                    f"field '{name}' needs {int(np.prod(canonical_shape) or 1)} columns, "
                    f"got {len(cols)}",
                )
            is_int = cmap.unit == "lsb" and all(dtypes[c] == INT for c in cols)
            fields.append(
                FieldColumns(Field(name, shape, cmap.unit, INT if is_int else FLOAT), cols)
            )
        return CsvLayout(tuple(header), t_col, tuple(fields))

    def schema(self) -> Schema:
        if self._layout is None:
            self._layout = self._build_layout()
        return Schema(self._layout.schema_fields, {"source": str(self.path)})

    def batches(self, batch_size: int) -> Iterator[Batch]:
        layout = self._layout or self._build_layout()
        header, sample = read_header(self.path, self.params.delimiter)
        width = len(header)
        dtypes = sniff_dtypes(sample, width)
        if self.params.time is not None:
            dtypes[layout.time_column] = TIME_TEXT  # digits scaled exactly, ISO 8601 too
        for fc in layout.fields:
            for c in fc.columns:
                dtypes[c] = fc.field.dtype
        parser = ChunkParser(str(self.path), width, dtypes, self.params.delimiter, header)
        compiled = self._compiled()
        pending: Batch | None = None
        with contextlib.ExitStack() as stack:
            fh = stack.enter_context(open_bytes(self.path))
            head = fh.readline()
            if b"\r" in head.removesuffix(b"\r\n"):  # old Mac line ends (CR only)
                yield from self._batches_by_line(layout, parser, batch_size)
                return
            blocks = iter_blocks(fh, 2, name=str(self.path))
            if compiled:  # a long file: read and parse the next blocks on other cores

                def parse(b):
                    return b if b[3] else (b, list(parser.parse_block(*b[:3], compiled=True)))

                blocks = read_ahead(blocks, work=parse, workers=parse_workers())
                stack.callback(blocks.close)  # the thread stops before the file closes
            for block in blocks:
                if len(block) == 2:  # parsed by the read-ahead threads
                    parts = block[1]
                else:
                    data, first, lines, unterminated = block
                    if unterminated:
                        parts = self._last_line(parser, data, first)
                    else:
                        # a file without a length hint (.csv.gz) switches once it is long
                        compiled = compiled or self._compiled(seen=self.rows)
                        parts = parser.parse_block(data, first, lines, compiled=compiled)
                for cols, present, line, table in parts:
                    n = len(cols[0]) if cols else 0
                    if not n:
                        continue
                    self.rows += n
                    batch = self._to_batch(layout, cols, present, line, table)
                    if pending is not None:
                        need = batch_size - len(pending)
                        pending = Batch.concat([pending, batch.slice(0, need)])
                        if len(pending) < batch_size:
                            continue
                        yield pending
                        pending = None
                        batch = batch.slice(need)
                    full = len(batch) - len(batch) % batch_size
                    for start in range(0, full, batch_size):
                        yield batch.slice(start, start + batch_size)
                    if full < len(batch):
                        pending = batch.slice(full) if full else batch
        if pending is not None:
            yield pending

    def _batches_by_line(self, layout: CsvLayout, parser: ChunkParser, batch_size: int):
        """Line by line in text mode, for files whose lines end in a bare CR."""
        with open_text(self.path) as fh:
            fh.readline()
            for lines, first, unterminated in iter_line_chunks(fh, batch_size, 2):
                try:
                    cols, present = parser.parse(lines, first)
                except DataError:
                    if not unterminated or self.params.strict:
                        raise
                    self.skipped_truncated += 1
                    self.ctx.log.warning(
                        "%s:%d: the last line is incomplete (truncated file?); skipped it",
                        self.path,
                        first + len(lines) - 1,
                    )
                    lines = lines[:-1]
                    if not lines:
                        break
                    cols, present = parser.parse(lines, first)
                self.rows += len(lines)
                yield self._to_batch(layout, cols, present, first)

    def _compiled(self, seen: int = 0) -> bool:
        """Parse with the numba kernel? Only for a long file (by its size, or the ``seen``
        rows so far): numba's start-up costs more than it saves on a short one (the same
        rule as the DCM stages' ``backend: auto``)."""
        return auto_backend(expected=self._samples_hint(), seen=seen) == "numba"

    def _last_line(self, parser: ChunkParser, data: bytes, first: int):
        """The text after the last newline: a cut-off line if it does not parse."""
        try:
            yield from list(parser.parse_block(data + b"\n", first))
        except DataError:
            if self.params.strict:
                where = first + data.count(b"\n")
                raise DataError(
                    f"--strict: {self.path}:{where}: the last line is incomplete (truncated "
                    "file?); nothing written"
                ) from None
            # A crashed recorder leaves a cut-off last line: keep the complete ones.
            self.skipped_truncated += 1
            self.ctx.log.warning(
                "%s:%d: the last line is incomplete (truncated file?); skipped it",
                self.path,
                first + data.count(b"\n"),
            )

    def _samples_hint(self) -> int | None:
        """Rows estimated from the file size and the first lines' length (no full read)."""
        if self.path.suffix == ".gz":
            return None  # compressed: the size says little about the row count
        if self._hint is None:
            try:
                size = self.path.stat().st_size
                with self.path.open("rb") as fh:
                    head = fh.readline()
                    sample = fh.read(1 << 16)
            except OSError:
                return None
            lines = sample.count(b"\n")
            if not lines:
                self._hint = 1 if sample.strip() else 0
            else:
                per_line = sample.rfind(b"\n") + 1
                self._hint = max(1, round((size - len(head)) * lines / per_line))
        return self._hint

    def total_hint(self) -> int | None:
        return self._samples_hint()

    def _to_batch(self, layout: CsvLayout, cols, present, first_line: int, table=None) -> Batch:
        t = cols[layout.time_column]
        if present is not None and not present[:, layout.time_column].all():
            bad = int(np.flatnonzero(~present[:, layout.time_column])[0])
            raise DataError(f"{self.path}:{first_line + bad}: the time cell is empty")
        if self.params.time is not None:
            t_ns = parse_times(np.asarray(t), self.params.time.unit, str(self.path), first_line)
        elif self._time_scale != 1:
            t_ns = np.rint(np.asarray(t, np.float64) * self._time_scale).astype(np.int64)
        else:
            t_ns = np.asarray(t, np.int64)
        columns: dict[str, np.ndarray] = {}
        masks: dict[str, np.ndarray] = {}
        for fc in layout.fields:
            f = fc.field
            c0 = fc.columns[0]
            if len(fc.columns) == 1:
                arr = np.asarray(cols[c0], f.dtype)
            elif (
                table is not None
                and table.dtype == f.dtype
                and fc.columns == tuple(range(c0, c0 + len(fc.columns)))
            ):
                arr = table[:, c0 : c0 + len(fc.columns)]  # a view: no copy
            else:
                arr = np.stack([cols[c] for c in fc.columns], axis=1).astype(f.dtype, copy=False)
            columns[f.name] = arr.reshape(len(t_ns), *f.shape)
            if present is not None:
                m = present[:, list(fc.columns)]
                if not m.all():
                    masks[f.name] = m.all(axis=1)
        return Batch(t_ns, columns, masks)

    def stats(self) -> dict:
        out = {"rows": self.rows}
        if self.skipped_truncated:
            out["truncated_last_line_skipped"] = self.skipped_truncated
        return out


#: Blocks (about 1 MB each) the read-ahead thread of :func:`read_ahead` may be ahead by.
READ_AHEAD_BLOCKS = 2


def parse_workers() -> int:
    """Threads that parse a long CSV's blocks: two where this process may use two cores
    or more (``taskset`` and container limits counted), else one.

    Why two: reading a float CSV is the compiled parser on one thread (0.45 s of a 0.65 s
    read of 1M rows × 11 columns here); blocks are independent, so a second core halves it.
    More threads gain nothing on the 2-core machines this was measured on."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cores = os.cpu_count() or 1
    return 2 if cores >= 2 else 1


def read_ahead(
    items: Iterator, depth: int = READ_AHEAD_BLOCKS, work=None, workers: int = 1
) -> Iterator:
    """``work(item)`` for each of ``items``, in order, computed off the calling thread at
    most ``depth`` items ahead: ``items`` are drawn on a thread of its own and ``work``
    runs there (``workers`` 1) or on ``workers`` threads at once. Reading (a system call)
    and the compiled parsers release the GIL, so they overlap the stages on other cores.
    An exception of ``items`` or ``work`` is raised here, at its place in the sequence;
    closing this generator (an error downstream, Ctrl-C) stops the threads."""
    work = work or (lambda item: item)
    pool = None
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(workers, "csv parse")
    q: queue.Queue = queue.Queue(max(depth, workers))
    stop = threading.Event()
    end = object()

    def produce() -> None:
        try:
            for item in items:
                task = pool.submit(work, item) if pool else work(item)
                while not stop.is_set():
                    try:
                        q.put((task, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((end, None))
        except BaseException as exc:  # handed to the consumer, raised there
            q.put((end, exc))

    thread = threading.Thread(target=produce, name="csv read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            task, exc = q.get()
            if task is end:
                if exc is not None:
                    raise exc
                return
            yield task.result() if pool else task
    finally:
        stop.set()
        with contextlib.suppress(queue.Empty):
            while True:  # let a producer blocked on a full queue see the stop
                q.get_nowait()
        thread.join()
        if pool:
            pool.shutdown(wait=True, cancel_futures=True)


class CsvSinkParams(Params):
    path: FilePath = ParamField(description="output CSV file (written atomically)")
    fields: list[str] | None = ParamField(
        None, description="fields to write, in this order (default: all)"
    )
    fsync_interval: float | None = ParamField(
        None,
        gt=0,
        description="seconds between fsyncs of the file being written (a live recording: "
        "a crash or power loss loses at most this much; default: only at the end)",
    )


class BufferPool:
    """Byte buffers whose bytes were written, kept for the next chunks.

    Why: a new buffer of a megabyte or more per batch is fresh memory from the kernel, a
    page fault and a zeroed page per 4 KB (half the minor faults of a 1M-row CSV run and
    about 0.1 s of system time, measured with ``/usr/bin/time``). ``take`` and ``give``
    may be called from any thread."""

    def __init__(self, keep: int):
        self.keep = keep
        self._free: list[np.ndarray] = []
        self._lock = threading.Lock()

    def take(self, size: int) -> np.ndarray:
        """A uint8 buffer of at least ``size`` bytes (its contents are garbage)."""
        with self._lock:
            for i, buf in enumerate(self._free):
                if len(buf) >= size:
                    return self._free.pop(i)
        return np.empty(size, np.uint8)

    def give(self, buf: object) -> None:
        """Hand back a buffer from :meth:`take` once nothing reads it any more."""
        if isinstance(buf, np.ndarray):
            with self._lock:
                if len(self._free) < self.keep:
                    self._free.append(buf)


class AtomicFile:
    """Write to a fresh temporary file beside ``path``; rename it into place on commit.

    The temporary file comes from :mod:`imupipe.outputs` (random name, ``O_EXCL``, no
    symlink followed); a leftover of an earlier crash is reported and kept. With
    ``fsync_interval`` (a live recording) the file is flushed and fsynced that often,
    so a crash or power loss loses at most that much. :meth:`keep` (a failed run)
    leaves the temporary file, with everything written, and the final name untouched.

    :meth:`write` hands the bytes to a writer thread (the system call releases the GIL,
    so writing overlaps the next batch's work), or a function that makes them, which the
    thread calls (a compiled formatter that releases the GIL then runs beside the
    pipeline); at most :data:`QUEUE_CHUNKS` chunks wait in its queue, so memory stays
    bounded. When :data:`BEHIND_CHUNKS` or more wait (the thread is behind), the caller
    runs such a function itself and queues the bytes, so both cores format and neither
    waits for the other: the thread catches up on the formatted chunks, and the caller
    hands the next ones over again. An error of the thread is raised by the next
    :meth:`write` or by :meth:`commit`. ``handle`` may be written to directly instead,
    but not both: the first :meth:`write` owns the file from then on.

    The file is put on disk as it is written (:class:`imupipe.outputs.WriteBehind`),
    so that the fsync of :meth:`commit` is short. With ``recycle``, a chunk given as a
    memoryview of a buffer is handed to ``recycle(buffer)`` once its bytes are written
    (see :class:`BufferPool`)."""

    QUEUE_CHUNKS = 8
    #: Why 2 and not "when the queue is full": a caller that formatted only when the
    #: queue was full then waited for a free place, in turns with the thread, a third of
    #: its time in a 1M-row run (py-spy; ``Queue.put``).
    BEHIND_CHUNKS = 2

    def __init__(
        self,
        path: Path,
        *,
        fsync_interval: float | None = None,
        log=None,
        recycle: Callable[[object], None] | None = None,
    ):
        self.path = path
        self.recycle = recycle
        self.log = log
        path.parent.mkdir(parents=True, exist_ok=True)
        outputs.warn_leftovers(path, log)
        self.handle, self.tmp = outputs.open_temp(path)
        self.behind = outputs.WriteBehind(self.handle)
        self.fsync_interval = fsync_interval
        self._last_sync = time.monotonic()
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def write(self, data: bytes | Callable[[], bytes | memoryview]) -> None:
        if self._error is not None:
            raise self._error
        if self._thread is None:
            self._queue = queue.Queue(self.QUEUE_CHUNKS)
            self._thread = threading.Thread(
                target=self._drain, name=f"write {self.path.name}", daemon=True
            )
            self._thread.start()
        assert self._queue is not None
        if callable(data) and self._queue.qsize() >= self.BEHIND_CHUNKS:
            data = data()  # the writer thread is behind: format here
        self._queue.put(data)

    def _drain(self) -> None:
        assert self._queue is not None
        written = 0
        while (data := self._queue.get()) is not None:
            if self._error is None:
                try:
                    chunk = data() if callable(data) else data
                    written += self.handle.write(chunk) or 0
                    if self.recycle is not None and isinstance(chunk, memoryview):
                        self.recycle(chunk.obj)
                    del chunk
                    self.behind.wrote(written)
                    if self.fsync_interval is not None:
                        now = time.monotonic()
                        if now - self._last_sync >= self.fsync_interval:
                            self._last_sync = now
                            self.handle.flush()
                            os.fsync(self.handle.fileno())
                except BaseException as exc:  # reported by the next write() or commit()
                    self._error = exc

    def _stop(self) -> None:
        if self._thread is not None:
            assert self._queue is not None
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def commit(self) -> None:
        try:
            self._stop()
            self.behind.finish()
            if self._error is not None:
                raise self._error
            self.handle.flush()
        except BaseException:
            self.keep()  # a failed write (a full disk): what was written stays
            raise
        self.handle.close()
        outputs.commit(self.tmp, self.path)  # fsynced there

    def keep(self, what: str = "") -> Path:
        """Stop; leave what was written in the temporary file (said on the log)."""
        self._stop()
        with contextlib.suppress(OSError):
            self.behind.finish()
        with contextlib.suppress(OSError):
            self.handle.flush()
        with contextlib.suppress(OSError):
            os.fsync(self.handle.fileno())
        with contextlib.suppress(OSError):
            self.handle.close()
        return outputs.kept(self.tmp, self.path, self.log, what)

    def discard(self) -> None:
        self._stop()
        with contextlib.suppress(OSError):
            self.behind.finish()
        with contextlib.suppress(OSError):
            self.handle.close()
        outputs.discard(self.tmp)


class CsvSink(Sink):
    name = "csv"
    summary = "Write canonical imupipe CSV (atomically: temporary file, then rename)"
    Params = CsvSinkParams
    max_inputs = 1

    def __init__(self, params: CsvSinkParams, ctx):
        super().__init__(params, ctx)
        self.path = Path(params.path)
        self._out: AtomicFile | None = None
        # the writer's queue, the chunk being written and the one being formatted
        self._buffers = BufferPool(keep=AtomicFile.QUEUE_CHUNKS + 2)
        self.rows = 0
        self.kept: Path | None = None

    def output_paths(self) -> list[Path]:
        return [self.path]

    def accept(self, schemas: Mapping[str, Schema]) -> None:
        (schema,) = schemas.values()
        if self.params.fields is not None:
            missing = [f for f in self.params.fields if f not in schema]
            if missing:
                raise SchemaMismatch(
                    f"fields {missing} are not in its input (it has: {', '.join(schema.names)})",
                    param="fields",
                )
            schema = schema.select(self.params.fields)
        self.schema_out = schema

    def open(self) -> None:
        self._out = AtomicFile(
            self.path,
            fsync_interval=self.params.fsync_interval,
            log=self.ctx.log,
            recycle=self._buffers.give,
        )
        self._out.write(header_line(self.schema_out).encode())

    def write(self, batch: Batch, input_id: str) -> None:
        assert self._out is not None
        self.rows += len(batch)
        fast = auto_backend(expected=self.ctx.expected_samples, seen=self.rows) == "numba"
        if fast and RowBlock.supports(self.schema_out):
            block = RowBlock(batch, self.schema_out)
            take = self._buffers.take
            self._out.write(lambda: block.render(take(block.max_bytes)))  # on the writer thread
        else:
            self._out.write(format_rows(batch, self.schema_out))

    def close(self) -> None:
        if self._out is not None:
            out, self._out = self._out, None
            try:
                out.commit()
            except BaseException:
                self.kept = out.tmp
                raise

    def fail(self) -> None:
        if self._out is not None:
            out, self._out = self._out, None
            if not self.rows:  # nothing but the header: nothing worth keeping
                out.discard()
                return
            self.kept = out.keep(f"{self.rows:,} rows")

    def abort(self) -> None:
        if self._out is not None:
            out, self._out = self._out, None
            out.discard()

    def stats(self) -> dict:
        out = {"rows": self.rows, "path": str(self.path)}
        if self.kept is not None:
            out["kept_in"] = str(self.kept)
        return out


@hookimpl
def imupipe_register_plugins(register):
    register(CsvSource)
    register(CsvSink)
