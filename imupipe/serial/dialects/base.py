"""What every dialect parser shares: the chunk type, the stats, the errors."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np

from imupipe.errors import DataError

I64 = np.dtype(np.int64)
F64 = np.dtype(np.float64)


class DecimalTextFirmwareError(DataError):
    """The stock firmware's binary mode is sending each byte as decimal text."""

    def __init__(self, occurrences: int):
        self.occurrences = occurrences
        super().__init__(
            f"the board sends 'DIYd' followed by runs of decimal digits ({occurrences} frames): "
            "this is the known stock ArduIMU firmware bug of PRINT_BINARY 1 built with "
            "Arduino 1.0 or later, where Serial.print(byte) prints each byte as decimal text "
            "instead of writing it. Rebuild the firmware with Serial.write() for the binary "
            "bytes (or with Arduino 0023), or set PRINT_BINARY 0 and use dialect stock-ascii"
        )


@dataclass(frozen=True)
class ColumnSpec:
    """One output column; the attribute names match ``imupipe.pipeline.schema.Field``."""

    name: str
    shape: tuple[int, ...] = ()
    unit: str = "1"
    dtype: np.dtype = F64


@dataclass
class ParserStats:
    """Counters of a parser's run (serial.md §5: reported at the end and in metadata).

    ``frames_ok`` counts samples delivered (frames, blocks or lines). ``resyncs`` counts
    the times the parser lost sync after having had it (bytes had to be skipped to
    reach the next good frame); ``bytes_skipped`` every byte not part of a good frame.
    """

    frames_ok: int = 0
    bad_checksum: int = 0
    unknown_id: int = 0
    truncated: int = 0
    resyncs: int = 0
    bytes_skipped: int = 0
    frames_skipped: int = 0  # valid frames of a kind that carries no sample (stock 0x0A)
    decimal_text: int = 0
    ignored_lines: int = 0
    bad_lines: int = 0
    incomplete_blocks: int = 0
    nonfinite_values: int = 0
    unknown_keys: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["unknown_keys"] = dict(self.unknown_keys)
        return d


@dataclass
class SampleChunk:
    """Parsed samples, columnar (the shape of ``imupipe.pipeline.batch.Batch``).

    ``t_ns`` is the stream time (the reader replaces it with device time where the
    dialect has one); ``columns`` hold ``t_host_ns`` and every field; ``present`` has a
    bool mask for a field whose value is missing on some rows (the values there are NaN).
    """

    t_ns: np.ndarray
    columns: dict[str, np.ndarray]
    present: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @staticmethod
    def empty(specs: Sequence[ColumnSpec]) -> SampleChunk:
        return SampleChunk(
            np.empty(0, I64), {s.name: np.empty((0, *s.shape), s.dtype) for s in specs}, {}
        )

    @staticmethod
    def concat(chunks: Sequence[SampleChunk]) -> SampleChunk:
        chunks = [c for c in chunks if len(c)] or list(chunks[:1])
        if not chunks:
            return SampleChunk(np.empty(0, I64), {}, {})
        if len(chunks) == 1:
            return chunks[0]
        first = chunks[0]
        masked = {n for c in chunks for n in c.present}
        return SampleChunk(
            np.concatenate([c.t_ns for c in chunks]),
            {n: np.concatenate([c.columns[n] for c in chunks]) for n in first.columns},
            {
                n: np.concatenate([c.present.get(n, np.ones(len(c), bool)) for c in chunks])
                for n in masked
            },
        )

    def slice(self, start: int, stop: int | None = None) -> SampleChunk:
        s = np.s_[start:stop]
        return SampleChunk(
            self.t_ns[s],
            {n: a[s] for n, a in self.columns.items()},
            {n: m[s] for n, m in self.present.items()},
        )


def masks_from_nan(columns: Mapping[str, np.ndarray], names: Sequence[str]) -> dict:
    """Presence masks for float columns where some rows are all-NaN (missing)."""
    out = {}
    for n in names:
        a = columns[n]
        m = ~np.isnan(a.reshape(a.shape[0], -1)).all(axis=1)
        if not m.all():
            out[n] = m
    return out


class Parser(ABC):
    """Incremental parser: ``feed`` bytes as they arrive, get samples back.

    ``host_ns`` is the host receive time of ``data``; every sample completed by this
    call is stamped with it (``t_host_ns``). ``finish`` ends the stream (a pending
    partial frame is given up, any good frame hidden inside it is still found);
    ``reset`` drops buffered input, e.g. after a reconnect.
    """

    name: ClassVar[str]
    default_baud: ClassVar[int] = 115200
    has_device_time: ClassVar[bool] = False
    columns: ClassVar[tuple[ColumnSpec, ...]] = ()

    def __init__(self) -> None:
        self.stats = ParserStats()
        self.metadata: dict[str, Any] = {"dialect": self.name}
        self._buf = bytearray()

    @abstractmethod
    def feed(self, data: bytes, host_ns: int) -> SampleChunk: ...

    def finish(self, host_ns: int = 0) -> SampleChunk:
        self.reset()
        return self.empty()

    def reset(self) -> None:
        self.stats.bytes_skipped += len(self._buf)
        self._buf.clear()

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a frame or line."""
        return len(self._buf)

    def empty(self) -> SampleChunk:
        return SampleChunk.empty(self.columns)

    def _chunk(self, host_ns: int | np.ndarray, columns: dict, present=None) -> SampleChunk:
        n = next(iter(columns.values())).shape[0] if columns else 0
        t_host = np.broadcast_to(np.asarray(host_ns, dtype=np.int64), (n,)).copy()
        cols = {"t_host_ns": t_host, **columns}
        return SampleChunk(t_host.copy(), cols, present or {})


class LineParser(Parser):
    """A text dialect: input is cut into whole lines, which :meth:`_lines` parses; an
    unterminated tail waits for the rest of its line (or for :meth:`finish`)."""

    #: bytes without a newline after which the input is taken for another dialect
    MAX_LINE = 1 << 16

    @abstractmethod
    def _lines(self, lines: list[bytes], host_ns: int) -> SampleChunk: ...

    def feed(self, data: bytes, host_ns: int) -> SampleChunk:
        self._buf += data
        last = self._buf.rfind(b"\n")
        if last < 0:
            if len(self._buf) > self.MAX_LINE:  # no newline in 64 KiB: not this dialect
                self.reset()
            return self.empty()
        lines = bytes(self._buf[: last + 1]).split(b"\n")[:-1]
        del self._buf[: last + 1]
        return self._lines(lines, host_ns)

    def finish(self, host_ns: int = 0) -> SampleChunk:
        out = self._lines([bytes(self._buf)], host_ns) if self._buf else self.empty()
        self._buf.clear()
        return out
