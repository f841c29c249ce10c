"""ArduPilot DataFlash logs (``.bin``), read as numpy arrays.

A log is a run of records ``A3 95 <type> <payload>``. ``FMT`` records (type 128, 89
bytes) define each type: its length, name, format characters and column names; ``FMTU``
gives each column a unit id and a multiplier id, ``UNIT`` and ``MULT`` the tables behind
those ids. pymavlink's DFReader unpacks one record at a time in Python (about 30 µs a
record); here one compiled loop walks the record chain and notes where the wanted
records start, and each type's records are then viewed through a numpy structured dtype
built from its FMT, thousands at a time.

Values are those of pymavlink's DFReader: the same struct types, and the format's own
scale (``c``/``C``/``e``/``E``: 1/100, ``L``: 1e-7) applied by the same division. A bad
byte run is skipped up to the next ``A3 95`` with a known type, like DFReader does, and
counted; a record cut off at the end of the file is dropped.
"""

from __future__ import annotations

import contextlib
import mmap
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from imupipe._jit import auto_backend, jit_kernel

MAGIC = b"\xa3\x95"
FMT_TYPE = 0x80
FMT_LEN = 89

#: format character -> (numpy dtype, scale of the format itself); as pymavlink's table
_FORMATS: dict[str, tuple[str, float | None]] = {
    "a": ("<i2", None),  # int16[32]
    "b": ("i1", None),
    "B": ("u1", None),
    "g": ("<f2", None),
    "h": ("<i2", None),
    "H": ("<u2", None),
    "i": ("<i4", None),
    "I": ("<u4", None),
    "f": ("<f4", None),
    "n": ("S4", None),
    "N": ("S16", None),
    "Z": ("S64", None),
    "c": ("<i2", 0.01),
    "C": ("<u2", 0.01),
    "e": ("<i4", 0.01),
    "E": ("<u4", 0.01),
    "L": ("<i4", 1.0e-7),
    "d": ("<f8", None),
    "M": ("i1", None),
    "q": ("<i8", None),
    "Q": ("<u8", None),
}

#: records found per call of the scanning loop (bounds the memory of one round)
ROUND = 1 << 18


class DataFlashError(ValueError):
    """The file is not a DataFlash log, or has no FMT records."""


def _null_term(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


@dataclass
class MessageFormat:
    """One FMT record, with FMTU's units and multipliers once they are known."""

    type: int
    name: str
    length: int
    format: str
    columns: list[str]
    units: dict[str, str] = field(default_factory=dict)
    mults: dict[str, float] = field(default_factory=dict)

    def packed_dtype(self) -> np.dtype:
        """The columns as packed by the format (3 header bytes first), without padding."""
        names, types = ["_head"], ["V3"]
        for col, ch in zip(self.columns, self.format, strict=False):
            if ch not in _FORMATS:
                raise DataFlashError(f"message {self.name}: unknown format character {ch!r}")
            names.append(col)
            types.append(("<i2", (32,)) if ch == "a" else _FORMATS[ch][0])
        return np.dtype({"names": names, "formats": types})

    def dtype(self) -> np.dtype:
        """The structured dtype of a whole record of ``length`` bytes."""
        dt = self.packed_dtype()
        names = list(dt.names)
        types = [dt.fields[n][0] for n in names]
        if dt.itemsize > self.length:
            raise DataFlashError(
                f"message {self.name}: format {self.format!r} needs {dt.itemsize} bytes, "
                f"FMT says {self.length}"
            )
        return np.dtype({"names": names, "formats": types, "itemsize": self.length})

    @property
    def instance_field(self) -> str | None:
        """The column that numbers sensor instances in newer logs (``I``)."""
        if self.units.get("I") == "instance" or "I" in self.columns:
            return "I"
        return None


def values(fmt: MessageFormat, records: np.ndarray, column: str) -> np.ndarray:
    """One column as pymavlink gives it: numbers as float64 or int64 with the format's
    own scale (``v / (1 / scale)``, DFReader's division), strings as bytes."""
    ch = fmt.format[fmt.columns.index(column)]
    raw = records[column]
    scale = _FORMATS[ch][1]
    if scale is not None:
        return raw.astype(np.float64) / (1 / scale)
    if raw.dtype.kind == "f":
        return raw.astype(np.float64)
    if raw.dtype.kind in "iu" and raw.dtype != np.uint64:
        return raw.astype(np.int64)
    return raw


def _scan(buf, lengths, want, offsets, start):  # pragma: no cover - also run compiled
    """Walk records from ``start``: note the offsets of wanted types in ``offsets``; stop
    after a FMT record (so the caller learns its type before going on), when ``offsets``
    is full, or at the end. Returns (records noted, next offset, bytes skipped,
    1 if the last record was cut off)."""
    n = buf.shape[0]
    i = start
    k = 0
    skipped = 0
    cap = offsets.shape[0]
    while i + 3 <= n:
        if buf[i] == 0xA3 and buf[i + 1] == 0x95:
            t = buf[i + 2]
            size = lengths[t]
            if size > 0:
                if i + size > n:
                    return k, i, skipped, 1
                if want[t]:
                    offsets[k] = i
                    k += 1
                i += size
                if t == 0x80 or k == cap:
                    return k, i, skipped, 0
                continue
        skipped += 1
        i += 1
    return k, i, skipped, 0


def _gather(buf, offsets, length, out):  # pragma: no cover - run compiled
    """Copy ``length`` bytes from each offset into ``out``, one record after another."""
    for r in range(offsets.shape[0]):
        o = offsets[r]
        base = r * length
        for j in range(length):
            out[base + j] = buf[o + j]


@dataclass
class ScanResult:
    """A round of the scan: wanted records by type (offsets into the file)."""

    offsets: dict[int, np.ndarray]


class DataFlashLog:
    """A DataFlash file, memory-mapped; :meth:`rounds` yields the wanted records."""

    def __init__(self, path: Path, *, backend: str = "auto"):
        self.path = Path(path)
        self.backend = backend  # of the scanning loop: auto, numba or python
        self._file = self.path.open("rb")
        size = self.path.stat().st_size
        if size == 0:
            self._file.close()
            raise DataFlashError(f"{self.path}: the file is empty")
        self._map = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        self.buf = np.frombuffer(self._map, np.uint8)
        if bytes(self.buf[:2]) != MAGIC:
            self.close()
            raise DataFlashError(f"{self.path}: not a DataFlash log (no A3 95 record header)")
        self.formats: dict[int, MessageFormat] = {}
        self.by_name: dict[str, MessageFormat] = {}
        self.unit_table: dict[str, str] = {}
        self.mult_table: dict[str, float] = {}
        self.skipped = 0
        self.truncated = False
        self._lengths = np.zeros(256, np.int64)
        self._lengths[FMT_TYPE] = FMT_LEN
        self._fmt_dtype = np.dtype(
            {
                "names": ["_head", "Type", "Length", "Name", "Format", "Columns"],
                "formats": ["V3", "u1", "u1", "S4", "S16", "S64"],
            }
        )

    def close(self) -> None:
        self.buf = np.empty(0, np.uint8)
        if getattr(self, "_map", None) is not None:
            with contextlib.suppress(BufferError):  # a view still alive goes with it
                self._map.close()
            self._map = None
        self._file.close()

    def _kernel(self):
        expected = self.buf.shape[0] // 40  # about one record per 40 bytes
        if auto_backend(self.backend, expected=expected) == "numba":
            return jit_kernel(_scan)
        return _scan

    def _learn_fmt(self, off: int) -> None:
        r = self.buf[off : off + FMT_LEN].view(self._fmt_dtype)[0]
        ftype, flen = int(r["Type"]), int(r["Length"])
        fmt = MessageFormat(
            ftype,
            _null_term(r["Name"]),
            flen,
            _null_term(r["Format"]),
            [c for c in _null_term(r["Columns"]).split(",") if c],
        )
        old = self.formats.get(ftype)
        if old is not None:
            fmt.units, fmt.mults = old.units, old.mults
        self.formats[ftype] = fmt
        self.by_name[fmt.name] = fmt
        if flen >= 3:
            self._lengths[ftype] = flen

    def records(self, fmt: MessageFormat, offsets: np.ndarray) -> np.ndarray:
        """The records at ``offsets`` as a structured array of ``fmt.dtype()`` (a copy)."""
        out = np.empty(len(offsets) * fmt.length, np.uint8)
        if len(offsets) > 64 and self._kernel() is not _scan:
            jit_kernel(_gather)(self.buf, offsets, fmt.length, out)
        else:
            idx = offsets[:, None] + np.arange(fmt.length)
            out[:] = self.buf[idx].reshape(-1)
        return out.view(fmt.dtype())

    def rounds(self, names: set[str] | None, *, end: int | None = None) -> Iterator[ScanResult]:
        """Scan the file once; yield the offsets of the records of ``names`` (None: of
        every type), in rounds of
        at most :data:`ROUND` records, in file order. FMT, FMTU, UNIT and MULT records
        are read on the way (``formats`` has units and multipliers before a round that
        uses them, as FMTU precedes its data in ArduPilot's logs)."""
        meta = {"FMTU", "UNIT", "MULT"}
        want = np.zeros(256, np.bool_)
        want[FMT_TYPE] = True
        scan = self._kernel()
        offsets = np.empty(ROUND, np.int64)
        pos = 0
        buf = self.buf if end is None else self.buf[:end]  # end: only the first bytes
        n = buf.shape[0]
        while pos < n:
            k, pos, skipped, cut = scan(buf, self._lengths, want, offsets, pos)
            self.skipped += int(skipped)
            if cut and end is None:
                self.truncated = True
            found = offsets[:k]
            types = self.buf[found + 2] if k else np.empty(0, np.uint8)
            result: dict[int, np.ndarray] = {}
            # the round ends at a FMT record, so every other record in it is of a type
            # known before: read those first, then learn the new format
            for t in (int(x) for x in np.unique(types) if x != FMT_TYPE):
                sel = found[types == t]
                fmt = self.formats[t]
                if fmt.name in meta:
                    self._learn_meta(fmt, sel)
                else:
                    result[t] = sel.copy()
            for off in found[types == FMT_TYPE]:
                self._learn_fmt(int(off))
            for t, fmt in self.formats.items():
                want[t] = names is None or fmt.name in names or fmt.name in meta
            want[FMT_TYPE] = True
            if result:
                yield ScanResult(result)
            if cut:
                break

    def _learn_meta(self, fmt: MessageFormat, offsets: np.ndarray) -> None:
        rec = self.records(fmt, offsets)
        if fmt.name == "UNIT":
            for r in rec:
                self.unit_table[chr(int(r["Id"]))] = _null_term(r["Label"])
        elif fmt.name == "MULT":
            for r in rec:
                # logged as a double; DFReader rounds to 7 significant digits likewise
                self.mult_table[chr(int(r["Id"]))] = float(f"{float(r['Mult']):.7g}")
        else:  # FMTU
            for r in rec:
                target = self.formats.get(int(r["FmtType"]))
                if target is None:
                    continue
                unit_ids = _null_term(r["UnitIds"])
                mult_ids = _null_term(r["MultIds"])
                for col, u, m in zip(target.columns, unit_ids, mult_ids, strict=False):
                    if u in self.unit_table:
                        target.units[col] = self.unit_table[u]
                    if m in self.mult_table:
                        target.mults[col] = self.mult_table[m]


def summarize_dataflash(path: Path) -> dict:
    """The ``imupipe info`` object for a DataFlash log: one entry per message type (and
    per instance, ``IMU[1]``, where the type has an instance column), times from TimeUS."""
    from imupipe.formats.mcap_info import GAP_FACTOR, topic_stats

    log = DataFlashLog(path)
    times: dict[tuple[str, int | None], list[np.ndarray]] = {}
    try:
        for found in log.rounds(None):
            for t, offsets in found.offsets.items():
                fmt = log.formats[t]
                cols = fmt.columns
                if "TimeUS" in cols:
                    sel = ["TimeUS"]
                elif "TimeMS" in cols:
                    sel = ["TimeMS"]
                else:
                    times.setdefault((fmt.name, None), []).append(np.zeros(len(offsets), np.int64))
                    continue
                rec = log.records(fmt, offsets)
                scale = 1000 if sel[0] == "TimeUS" else 1_000_000
                tns = rec[sel[0]].astype(np.int64) * scale
                inst = fmt.instance_field
                if inst is None:
                    times.setdefault((fmt.name, None), []).append(tns)
                    continue
                ids = rec[inst]
                for i in np.unique(ids):
                    times.setdefault((fmt.name, int(i)), []).append(tns[ids == i])
        skipped, truncated = log.skipped, log.truncated
    finally:
        log.close()
    entries = []
    for (name, inst), parts in sorted(times.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0)):
        t = np.concatenate(parts)
        label = name if not inst else f"{name}[{inst}]"
        has_time = bool(t.any())
        e = topic_stats(label, name, t if has_time else np.empty(0, np.int64), encoding="dataflash")
        e["count"] = len(t)
        entries.append(e)
    firsts = [e["first_ns"] for e in entries if e["first_ns"] is not None]
    lasts = [e["last_ns"] for e in entries if e["last_ns"] is not None]
    start, end = (min(firsts), max(lasts)) if firsts else (None, None)
    warnings = []
    if skipped:
        warnings.append(f"skipped {skipped} bad bytes")
    if truncated:
        warnings.append("the last record is cut off")
    sensors = {"IMU", "IMU2", "IMU3", "MAG", "MAG2", "MAG3", "BARO", "BAR2", "BAR3"}
    return {
        "path": str(path),
        "format": "dataflash",
        "messages": sum(e["count"] for e in entries),
        "topics": entries,
        "imu_topics": sorted(e["topic"] for e in entries if e["type"] in sensors),
        "start_ns": start,
        "end_ns": end,
        "duration_s": None if start is None else (end - start) / 1e9,
        "size_bytes": Path(path).stat().st_size,
        "gap_factor": GAP_FACTOR,
        "warnings": warnings,
    }


__all__ = [
    "FMT_LEN",
    "FMT_TYPE",
    "MAGIC",
    "DataFlashError",
    "DataFlashLog",
    "MessageFormat",
    "ScanResult",
    "summarize_dataflash",
    "values",
]
