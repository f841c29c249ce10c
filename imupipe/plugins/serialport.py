"""The ``serial`` source: a live ArduIMU+ V3 over a serial port (serial.md, docs/serial.md).

The reading itself (dialect parsers, reconnects, timeouts, time stamping) is
:class:`imupipe.serial.SerialReader`; this module maps it onto the plugin life cycle:

* build time: ``schema()`` comes from the dialect's columns. For a fixed dialect the
  port is **not** opened. For ``dialect: auto`` the port is opened and read until the
  dialect is known (``detect_timeout``); the port stays open and every byte read is kept
  for the run (so the board is not reset twice by DTR). A failure there is reported
  like any other graph problem (exit 2, nothing ran).
* run time: ``batches()`` yields the reader's chunks as Batches (at most ``batch_size``
  rows each, at most ``latency`` seconds after the bytes arrived).
* Ctrl-C: while the source runs on the main thread, the first SIGINT asks the reader to
  stop; the reader ends cleanly, everything parsed is yielded, and then
  KeyboardInterrupt is raised, so the executor closes every sink and the CLI exits 130.
  A second Ctrl-C interrupts at once. A KeyboardInterrupt raised by other means is also
  handled: what was received is drained and yielded before it propagates.
* ``DeviceDisconnected`` (``reconnect: false``), ``SerialTimeout`` and the stock
  firmware's decimal-text bug end the run with exit 1; the executor closes every sink
  first, so outputs hold everything received.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any, Literal

from pydantic import Field as ParamField
from pydantic import field_validator

from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Source
from imupipe.pipeline.schema import Field, Schema
from imupipe.serial import SampleChunk, SerialReader

#: While no data arrives, the source still hands control back to the executor this
#: often (an empty batch), so one silent board never blocks the other sources of a graph.
HEARTBEAT_S = 0.05

Dialect = Literal["raw", "thesis", "stock-ascii", "stock-binary", "auto"]

#: ParserStats counters reported by stats() even when zero (serial.md §5).
_MAIN_COUNTERS = ("frames_ok", "bad_checksum", "resyncs", "bytes_skipped")
#: Further ParserStats counters, reported when non-zero.
_EXTRA_COUNTERS = (
    "unknown_id",
    "truncated",
    "frames_skipped",
    "decimal_text",
    "ignored_lines",
    "bad_lines",
    "incomplete_blocks",
    "nonfinite_values",
)


class SerialParams(Params):
    port: str = ParamField(
        description="device path (/dev/ttyUSB0, COM3) or pyserial URL (socket://host:port, "
        "rfc2217://..., loop://)"
    )
    dialect: Dialect = ParamField(
        "raw",
        description="what the firmware sends: raw (firmware/arduimu_raw), thesis (console "
        "blocks), stock-ascii, stock-binary, or auto (detected at build time: opens the port)",
    )
    baud: int | None = ParamField(
        None,
        gt=0,
        description="baud rate; default per dialect: 115200 raw/thesis/auto, "
        "38400 stock-ascii/stock-binary",
    )
    timeout: float | None = ParamField(
        5.0,
        gt=0,
        description="seconds without a valid sample before the run fails (wrong baud rate or "
        "dialect?); null waits forever",
    )
    reconnect: bool = ParamField(
        True,
        description="on a disconnect, wait and reopen the port with back-off; false: end the "
        "run (exit 1) after flushing every sink",
    )
    backoff: tuple[float, float] = ParamField(
        (0.1, 2.0),
        description="reconnect back-off [first, max] in seconds (doubles after each attempt)",
    )
    count: int | None = ParamField(None, ge=1, description="stop cleanly after this many samples")
    duration: float | None = ParamField(
        None, gt=0, description="stop cleanly after this many seconds"
    )
    latency: float = ParamField(
        0.05,
        gt=0,
        description="longest time (s) a received sample waits before it is passed on",
    )
    detect_timeout: float = ParamField(
        5.0, gt=0, description="dialect auto: seconds to wait for recognisable data at build time"
    )
    nominal_period_ms: float = ParamField(
        20.0,
        gt=0,
        description="raw: sample period used to continue t_ns after the device time jumps "
        "back (board reset)",
    )

    @field_validator("backoff")
    @classmethod
    def _check_backoff(cls, v: tuple[float, float]) -> tuple[float, float]:
        first, most = v
        if first <= 0 or most < first:
            raise ValueError("backoff must be [first, max] with 0 < first <= max")
        return v


class SerialSource(Source):
    """Read an ArduIMU+ V3 live through pyserial, in one of its firmware dialects.

    Fields: raw -> t_host_ns, t_device_ms, accel, temp, gyro, mag, mag_ref (int lsb);
    thesis -> t_host_ns, dcm, angles, angles2; stock-ascii -> angles, rpy_ned, dcm, gyro,
    accel, mag, GPS fields; stock-binary -> msg_id, angles, rpy_ned, GPS fields.
    t_ns is the device time (raw, unwrapped and monotonic) or the host receive time.
    Bad frames are skipped and counted; see docs/serial.md.
    """

    name = "serial"
    summary = "Read an ArduIMU+ V3 live over a serial port (raw, thesis, stock dialects)"
    Params = SerialParams

    def __init__(self, params: SerialParams, ctx):
        super().__init__(params, ctx)
        self.listeners: list = []  # extra on_event callbacks: fn(kind, info)
        self.reader = self._make_reader()
        self._schema: Schema | None = None
        self._interrupted = False
        self._old_handler: Any = None
        self._handler_installed = False

    # ------------------------------------------------------------ build time
    def _make_reader(self) -> SerialReader:
        p = self.params
        return SerialReader(
            p.port,
            p.baud,
            p.dialect,
            timeout_s=p.timeout,
            reconnect=p.reconnect,
            backoff=p.backoff,
            count=p.count,
            duration=p.duration,
            chunk_period_s=p.latency,
            nominal_period_ns=round(p.nominal_period_ms * 1e6),
            on_event=self._on_event,
            heartbeat_s=HEARTBEAT_S,
        )

    def _on_event(self, kind: str, info: dict) -> None:
        for fn in list(self.listeners):
            fn(kind, info)

    @property
    def dialect(self) -> str | None:
        """The dialect in use (None for ``auto`` before detection)."""
        return self.reader.detected_dialect

    @property
    def metadata(self) -> dict[str, Any]:
        """The reader's full metadata: url, baud, dialect, header status, stats, gaps."""
        return self.reader.metadata

    def schema(self) -> Schema:
        if self._schema is None:
            if self.params.dialect == "auto":
                self.reader.detect(self.params.detect_timeout)
            fields = tuple(
                Field(c.name, tuple(c.shape), c.unit, c.dtype) for c in self.reader.columns
            )
            md = {
                "source": "serial",
                "port": self.params.port,
                "baud": self.reader.baud,
                "dialect": self.dialect,
                "device_time": bool(self.reader.parser.has_device_time),
            }
            md.update(
                {
                    k: v
                    for k, v in self.reader.parser.metadata.items()
                    if k != "dialect" and v is not None
                }
            )
            if self.params.dialect == "auto":
                md["detected_by"] = "auto"
            self._schema = Schema(fields, md)
        return self._schema

    # ------------------------------------------------------------ run time
    def batches(self, batch_size: int) -> Iterator[Batch]:
        reader = self.reader
        reader.max_chunk = batch_size
        self._install_sigint()
        it = iter(reader)
        chunk: SampleChunk | None = None
        off = 0
        try:
            while True:
                try:
                    chunk, off = next(it), 0
                except StopIteration:
                    chunk = None
                    break
                if not len(chunk):  # a heartbeat: give the other sources their turn
                    chunk = None
                    yield self._empty
                    continue
                while off < len(chunk):
                    end = min(off + batch_size, len(chunk))
                    batch = self._batch(chunk.slice(off, end))
                    off = end
                    yield batch
                chunk = None
            if self._interrupted:
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            # Nothing received is lost: the rest of the current chunk, then whatever the
            # reader parsed but did not yield yet, then the interrupt goes on.
            rest = [chunk.slice(off)] if chunk is not None and off < len(chunk) else []
            with contextlib.suppress(Exception):
                rest.append(reader.drain())
            for c in rest:
                for start in range(0, len(c), batch_size):
                    yield self._batch(c.slice(start, start + batch_size))
            raise
        finally:
            self._restore_sigint()

    @property
    def _empty(self) -> Batch:
        return Batch.empty(self.schema())

    def _batch(self, chunk: SampleChunk) -> Batch:
        return Batch(chunk.t_ns, chunk.columns, chunk.present)

    # ------------------------------------------------------------ Ctrl-C
    def _install_sigint(self) -> None:
        """SIGINT -> stop the reader (see the module docstring); chained, so several
        serial sources in one graph all stop, and an ignored SIGINT stays ignored."""
        if threading.current_thread() is not threading.main_thread():
            return
        try:
            old = signal.getsignal(signal.SIGINT)
            if old == signal.SIG_IGN:
                return
            self._old_handler = old
            signal.signal(signal.SIGINT, self._sigint)
        except (ValueError, TypeError):  # not the main interpreter / odd embedding
            return
        self._handler_installed = True

    def _restore_sigint(self) -> None:
        if not self._handler_installed:
            return
        self._handler_installed = False
        with contextlib.suppress(ValueError, TypeError):
            if signal.getsignal(signal.SIGINT) == self._sigint:
                old = self._old_handler
                signal.signal(signal.SIGINT, old if old is not None else signal.default_int_handler)
            # else another handler was installed on top of ours; it chains to ours, and
            # ours, no longer installed, passes the signal on to the one it replaced

    def _sigint(self, signum, frame) -> None:
        old = self._old_handler
        if not self._handler_installed:  # this source is done: behave like the old handler
            if callable(old):
                old(signum, frame)
                return
            raise KeyboardInterrupt
        if self._interrupted:  # second Ctrl-C: stop now
            raise KeyboardInterrupt
        self._interrupted = True
        self.ctx.log.warning("interrupted; finishing what was received (Ctrl-C again to abort)")
        self.reader.stop()
        if callable(old) and old is not signal.default_int_handler:
            old(signum, frame)  # e.g. another serial source of the same graph

    # ------------------------------------------------------------ reporting
    def stats(self) -> dict[str, Any]:
        ps = self.reader.parser.stats
        rs = self.reader.stats_dict()
        out: dict[str, Any] = {"samples": rs["samples"]}
        out.update({k: getattr(ps, k) for k in _MAIN_COUNTERS})
        out["reconnects"] = len(rs["gaps"])
        for k in _EXTRA_COUNTERS:
            if getattr(ps, k):
                out[k] = getattr(ps, k)
        for k in ("disconnects", "time_resets", "time_wraps"):
            if rs[k]:
                out[k] = rs[k]
        if rs["gaps"]:
            out["gap_s"] = round(sum(g["gap_s"] for g in rs["gaps"]), 3)
        if ps.unknown_keys:
            out["unknown_keys"] = ",".join(sorted(ps.unknown_keys))
        md = self.reader.parser.metadata
        for k in ("gyro_ok", "mag_status", "firmware_version"):
            if md.get(k) is not None:
                out[k] = md[k]
        if self.params.dialect == "auto" and self.dialect:
            out["dialect"] = self.dialect
        return out

    def close(self) -> None:
        self._restore_sigint()
        self.reader.close()


@hookimpl
def imupipe_register_plugins(register):
    register(SerialSource)
