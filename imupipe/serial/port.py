"""The live reading loop: pyserial in, columnar sample chunks out (serial.md §5).

:class:`SerialReader` opens ``url`` with :func:`serial.serial_for_url` (a device path
such as ``/dev/ttyUSB0`` or any pyserial URL), parses what arrives with a dialect
parser, stamps the time and yields :class:`~imupipe.serial.dialects.SampleChunk`
objects at most every ``chunk_period_s`` or ``max_chunk`` samples.

* Unplug / OS error on read: with ``reconnect`` the reader yields what it has, waits,
  reopens with exponential back-off (``backoff=(first, max)`` seconds), logs the gap on
  the ``imupipe.serial`` logger (and ``on_event``) and goes on; without it, it yields
  everything received and then raises :class:`DeviceDisconnected`.
* No valid sample for ``timeout_s`` while connected: :class:`SerialTimeout`, whose
  message names the baud rate and the dialect (the usual causes).
* ``count`` / ``duration`` / :meth:`SerialReader.stop` end the iteration cleanly;
  on KeyboardInterrupt the samples already parsed are yielded before it propagates.
* Time (:class:`DeviceClock`): ``t_ns`` is the device time where the dialect has one,
  unwrapped at 2^32 ms and kept monotonic: a backward jump (a board reset, e.g. by DTR
  on open) is logged and ``t_ns`` goes on from the last value plus the nominal period.
  Every sample also has ``t_host_ns`` (:class:`HostClock`: wall-clock anchored,
  monotonic). Dialects without device time use ``t_host_ns`` as ``t_ns``.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import serial

from imupipe.errors import ImupipeError
from imupipe.serial.dialects import (
    DEFAULT_BAUD,
    AutoParser,
    ColumnSpec,
    DecimalTextFirmwareError,
    Parser,
    SampleChunk,
    make_parser,
)

log = logging.getLogger("imupipe.serial")

WRAP_MS = 1 << 32
NS_PER_MS = 1_000_000


class SerialError(ImupipeError):
    """Base of the serial source's runtime errors (CLI exit code 1)."""


class SerialOpenError(SerialError):
    """The port could not be opened at the start of a run."""


class DeviceDisconnected(SerialError):
    """The device went away and ``reconnect`` is off."""


class SerialTimeout(SerialError):
    """No valid sample for ``timeout_s`` seconds."""


# --------------------------------------------------------------------------- clocks


class HostClock:
    """Host receive time: ``time.time_ns()`` at creation, advanced by the monotonic clock."""

    def __init__(self) -> None:
        self._wall0 = time.time_ns()
        self._mono0 = time.monotonic_ns()

    def now_ns(self) -> int:
        return self._wall0 + (time.monotonic_ns() - self._mono0)


class DeviceClock:
    """Device milliseconds (uint32 ``millis()``) -> monotonic int64 ``t_ns``.

    A step is taken modulo 2^32: a step below 2^31 ms is forward time (this unwraps the
    49.7-day wrap), anything else is a backward jump (a reset): it is logged and counted
    and ``t_ns`` advances by ``nominal_period_ns`` instead. No sample is dropped.
    """

    def __init__(
        self,
        nominal_period_ns: int = 20_000_000,
        on_event: Callable[[str, dict], None] | None = None,
        logger: logging.Logger = log,
    ):
        self.nominal_period_ns = int(nominal_period_ns)
        self.on_event = on_event
        self.log = logger
        self.resets = 0
        self.wraps = 0
        self._last_ms: int | None = None
        self._last_ns: int | None = None

    def convert(self, ms: np.ndarray) -> np.ndarray:
        ms = np.asarray(ms, dtype=np.int64) & (WRAP_MS - 1)
        n = ms.shape[0]
        if n == 0:
            return np.empty(0, np.int64)
        if self._last_ms is None:
            prev = np.concatenate([ms[:1], ms[:-1]])
            start = int(ms[0]) * NS_PER_MS
        else:
            prev = np.concatenate([[self._last_ms], ms[:-1]])
            start = self._last_ns
        d = ms - prev
        step = d % WRAP_MS
        back = step >= (WRAP_MS >> 1)
        inc = np.where(back, self.nominal_period_ns, step * NS_PER_MS)
        if self._last_ms is None:
            inc[0] = 0
        t = start + np.cumsum(inc)
        wraps = int(((d < 0) & ~back).sum())
        if wraps:
            self.wraps += wraps
            self.log.info("device time wrapped at 2^32 ms; unwrapped")
            self._event("time_wrap", {"count": wraps})
        for i in np.flatnonzero(back):
            self.resets += 1
            info = {"from_ms": int(prev[i]), "to_ms": int(ms[i]), "t_ns": int(t[i])}
            self.log.warning(
                "device time jumped back from %d ms to %d ms (board reset?); t_ns continues "
                "from the last value plus the nominal period (%.1f ms)",
                info["from_ms"],
                info["to_ms"],
                self.nominal_period_ns / 1e6,
            )
            self._event("time_reset", info)
        self._last_ms = int(ms[-1])
        self._last_ns = int(t[-1])
        return t.astype(np.int64)

    def _event(self, kind: str, info: dict) -> None:
        if self.on_event is not None:
            self.on_event(kind, info)


class MonotonicClock:
    """Keeps host-stamped ``t_ns`` non-decreasing across chunks."""

    def __init__(self) -> None:
        self._last = np.iinfo(np.int64).min

    def convert(self, t: np.ndarray) -> np.ndarray:
        if t.shape[0] == 0:
            return t
        out = np.maximum.accumulate(np.maximum(t, self._last))
        self._last = int(out[-1])
        return out


# --------------------------------------------------------------------------- stats


@dataclass
class ReaderStats:
    samples: int = 0
    bytes_read: int = 0
    connects: int = 0
    disconnects: int = 0
    reconnect_attempts: int = 0
    gaps: list[dict[str, Any]] = field(default_factory=list)
    time_resets: int = 0
    time_wraps: int = 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------- reader


class SerialReader:
    """Iterate over the samples a board sends; see the module docstring.

    ``baud=None`` uses the dialect's firmware rate (115200 for raw/thesis/auto, 38400
    for the stock dialects). ``dialect_kwargs`` go to the parser (e.g.
    ``decimal_text_threshold``). ``serial_kwargs`` go to ``serial_for_url``.
    ``heartbeat_s``: yield an empty chunk when nothing was yielded for that long (while
    waiting for data or for a reconnect), so a single-threaded consumer that polls
    several sources in turn is never blocked by a silent board.
    """

    def __init__(
        self,
        url: str,
        baud: int | None = None,
        dialect: str = "auto",
        timeout_s: float | None = 5.0,
        reconnect: bool = True,
        backoff: tuple[float, float] = (0.1, 2.0),
        count: int | None = None,
        duration: float | None = None,
        *,
        chunk_period_s: float = 0.05,
        max_chunk: int = 1000,
        nominal_period_ns: int = 20_000_000,
        read_size: int = 1 << 16,
        on_event: Callable[[str, dict], None] | None = None,
        heartbeat_s: float | None = None,
        logger: logging.Logger | None = None,
        dialect_kwargs: dict | None = None,
        serial_kwargs: dict | None = None,
    ):
        self.url = url
        self.dialect = dialect
        self.parser: Parser = make_parser(dialect, **(dialect_kwargs or {}))
        self.baud = int(baud) if baud else DEFAULT_BAUD.get(dialect, 115200)
        self.timeout_s = timeout_s
        self.reconnect = reconnect
        self.backoff = (float(backoff[0]), float(backoff[1]))
        self.count = count
        self.duration = duration
        self.chunk_period_s = chunk_period_s
        self.max_chunk = max_chunk
        self.read_size = read_size
        self.on_event = on_event
        self.heartbeat_s = heartbeat_s
        self._last_yield = 0.0
        self.log = logger or log
        self.serial_kwargs = dict(serial_kwargs or {})
        self.stats = ReaderStats()
        self.host_clock = HostClock()
        self.device_clock = DeviceClock(nominal_period_ns, self._event, self.log)
        self._mono_clock = MonotonicClock()
        self._port: serial.SerialBase | None = None
        self._stop = threading.Event()
        self._pending: list[SampleChunk] = []
        self._pending_n = 0
        self._pending_since = 0.0
        self._yielded = 0
        self._connected_at = 0.0
        self._last_sample_at = 0.0
        self._bytes_since_connect = 0
        self._t_start = time.monotonic()

    # ------------------------------------------------------------ public API
    @property
    def columns(self) -> tuple[ColumnSpec, ...]:
        """The fields of every chunk, ``t_ns`` excluded (after detection for ``auto``)."""
        return self.parser.columns

    @property
    def detected_dialect(self) -> str | None:
        p = self.parser
        return p.dialect if isinstance(p, AutoParser) else p.name

    @property
    def metadata(self) -> dict[str, Any]:
        """Stream metadata: url, baud, dialect, header status, parser and reader stats."""
        md = {"url": self.url, "baud": self.baud, "dialect": self.detected_dialect}
        md.update({k: v for k, v in self.parser.metadata.items() if k != "dialect"})
        md["parser_stats"] = self.parser.stats.as_dict()
        md["reader_stats"] = self.stats_dict()
        return md

    def stats_dict(self) -> dict[str, Any]:
        self.stats.time_resets = self.device_clock.resets
        self.stats.time_wraps = self.device_clock.wraps
        return self.stats.as_dict()

    def stop(self) -> None:
        """Ask the iteration to end (thread-safe); what was received is still yielded."""
        self._stop.set()
        port = self._port
        if port is not None:
            with contextlib.suppress(Exception):
                port.cancel_read()

    def open(self) -> None:
        """Open the port now (iteration opens it on demand); raises SerialOpenError."""
        if self._port is None:
            try:
                self._port = self._open_port()
            except (serial.SerialException, OSError, ValueError) as e:
                raise SerialOpenError(f"cannot open serial port {self.url}: {e}") from e
            self._on_connect()

    def detect(self, timeout_s: float = 5.0) -> str:
        """For ``auto``: read until the dialect is known (bytes are kept for iteration)."""
        self.open()
        t_end = time.monotonic() + timeout_s
        while self.detected_dialect is None:
            if time.monotonic() > t_end:
                raise SerialTimeout(self._timeout_message(timeout_s))
            data = self._read()
            if data:
                self._ingest(data)
        return self.detected_dialect

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    def drain(self) -> SampleChunk:
        """Everything parsed but not yet yielded (and the parser's end of stream)."""
        self._add(self.parser.finish(self.host_clock.now_ns()))
        return self._take()

    def __enter__(self) -> SerialReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self) -> Iterator[SampleChunk]:
        return self._run()

    # ------------------------------------------------------------ internals
    def _event(self, kind: str, info: dict) -> None:
        if self.on_event is not None:
            try:
                self.on_event(kind, info)
            except Exception:  # a callback must not kill the source
                self.log.exception("serial on_event callback failed")

    def _open_port(self) -> serial.SerialBase:
        return serial.serial_for_url(
            self.url,
            baudrate=self.baud,
            timeout=min(self.chunk_period_s, 0.05),
            **self.serial_kwargs,
        )

    def _on_connect(self) -> None:
        self.stats.connects += 1
        self._connected_at = time.monotonic()
        self._last_sample_at = self._connected_at
        self._bytes_since_connect = 0
        self._event("connected", {"url": self.url, "baud": self.baud})

    def _read(self) -> bytes:
        port = self._port
        n = port.in_waiting
        if n:
            return port.read(min(n, self.read_size))
        data = port.read(1)
        if data:
            n = port.in_waiting
            if n:
                data += port.read(min(n, self.read_size))
        return data

    def _stamp(self, chunk: SampleChunk) -> SampleChunk:
        if self.parser.has_device_time:
            chunk.t_ns = self.device_clock.convert(chunk.columns["t_device_ms"])
        else:
            chunk.t_ns = self._mono_clock.convert(chunk.t_ns)
        return chunk

    def _add(self, chunk: SampleChunk) -> None:
        if not len(chunk):
            return
        if self.count is not None:
            room = self.count - self._yielded - self._pending_n
            if room <= 0:
                return
            if len(chunk) > room:
                chunk = chunk.slice(0, room)
        chunk = self._stamp(chunk)
        if not self._pending:
            self._pending_since = time.monotonic()
        self._pending.append(chunk)
        self._pending_n += len(chunk)
        self._last_sample_at = time.monotonic()

    def _take(self) -> SampleChunk:
        self._last_yield = time.monotonic()
        if not self._pending:
            return self.parser.empty()
        out = SampleChunk.concat(self._pending)
        self._pending = []
        self._pending_n = 0
        self._yielded += len(out)
        self.stats.samples += len(out)
        return out

    def _ingest(self, data: bytes) -> None:
        self.stats.bytes_read += len(data)
        self._bytes_since_connect += len(data)
        self._add(self.parser.feed(data, self.host_clock.now_ns()))

    def _count_done(self) -> bool:
        return self.count is not None and self._yielded + self._pending_n >= self.count

    def _timeout_message(self, waited: float) -> str:
        d = self.detected_dialect or self.dialect
        got = self._bytes_since_connect
        what = (
            "no bytes at all"
            if not got
            else f"{got} bytes, but no valid {d} {'frame' if d != 'auto' else 'stream'}"
        )
        expect = ", ".join(f"{k} {v}" for k, v in DEFAULT_BAUD.items())
        return (
            f"no data from serial port {self.url} for {waited:.1f} s ({what}) at {self.baud} "
            f"baud with dialect {self.dialect!r}. The usual cause is a wrong baud rate or a "
            f"wrong dialect: check `baud:` and `dialect:` against the board's firmware "
            f"(baud per dialect: {expect}); also check the cable and that the board is powered"
        )

    def _beat_due(self) -> bool:
        if self.heartbeat_s is None or time.monotonic() - self._last_yield < self.heartbeat_s:
            return False
        self._last_yield = time.monotonic()
        return True

    def _sleep(self, seconds: float) -> Iterator[SampleChunk]:
        """Wait ``seconds`` (or until stopped), yielding heartbeats; True when stopped."""
        t_end = time.monotonic() + seconds
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return self._stop.is_set()
            step = left if self.heartbeat_s is None else min(left, self.heartbeat_s)
            if self._stop.wait(step):
                return True
            if self._beat_due():
                yield self.parser.empty()

    def _wait_reconnect(self, err: BaseException) -> Iterator[SampleChunk]:
        """Back-off loop (a generator of heartbeats); returns True when reconnected,
        False when stopped."""
        t0_host = self.host_clock.now_ns()
        t0 = time.monotonic()
        delay = self.backoff[0]
        attempt = 0
        while not self._stop.is_set():
            if self.duration is not None and time.monotonic() - self._t_start >= self.duration:
                return False
            if (yield from self._sleep(delay)):
                return False
            attempt += 1
            self.stats.reconnect_attempts += 1
            try:
                self._port = self._open_port()
            except (serial.SerialException, OSError, ValueError) as e:
                self.log.debug("reconnect attempt %d to %s failed: %s", attempt, self.url, e)
                self._event("reconnect_failed", {"attempt": attempt, "error": str(e)})
                delay = min(delay * 2, self.backoff[1])
                continue
            gap = time.monotonic() - t0
            info = {
                "start_host_ns": t0_host,
                "end_host_ns": self.host_clock.now_ns(),
                "gap_s": gap,
                "attempts": attempt,
                "error": str(err),
            }
            self.stats.gaps.append(info)
            self.log.warning(
                "serial port %s reconnected after a %.2f s gap (%d attempts)",
                self.url,
                gap,
                attempt,
            )
            self._on_connect()
            self._event("reconnected", info)
            return True
        return False

    def _run(self) -> Iterator[SampleChunk]:
        self._t_start = time.monotonic()
        try:
            self.open()
            while True:
                if self._stop.is_set() or self._count_done():
                    break
                now = time.monotonic()
                if self.duration is not None and now - self._t_start >= self.duration:
                    break
                try:
                    data = self._read()
                except (serial.SerialException, OSError) as e:
                    self.stats.disconnects += 1
                    self.close()
                    self._add(self.parser.finish(self.host_clock.now_ns()))
                    self.parser.reset()
                    self.log.warning("serial port %s: device disconnected (%s)", self.url, e)
                    self._event("disconnected", {"url": self.url, "error": str(e)})
                    if self._pending:
                        yield self._take()
                    if not self.reconnect:
                        raise DeviceDisconnected(
                            f"serial device {self.url} disconnected ({e}); reconnect is off, "
                            f"so the run ends after the {self._yielded} samples received"
                        ) from e
                    if not (yield from self._wait_reconnect(e)):
                        break
                    continue
                if data:
                    try:
                        self._ingest(data)
                    except DecimalTextFirmwareError:
                        if self._pending:
                            yield self._take()
                        raise
                now = time.monotonic()
                if self._pending and (
                    self._pending_n >= self.max_chunk
                    or now - self._pending_since >= self.chunk_period_s
                    or self._count_done()
                ):
                    yield self._take()
                elif self._beat_due():
                    yield self.parser.empty()
                if (
                    self.timeout_s is not None
                    and now - max(self._last_sample_at, self._connected_at) > self.timeout_s
                ):
                    self._add(self.parser.finish(self.host_clock.now_ns()))
                    if self._pending:
                        yield self._take()
                    raise SerialTimeout(self._timeout_message(self.timeout_s))
            # clean end: stop(), count or duration
            if not self._count_done():
                self._add(self.parser.finish(self.host_clock.now_ns()))
            if self._pending:
                yield self._take()
        except KeyboardInterrupt:
            if self._pending:
                yield self._take()
            raise
        finally:
            self.close()
