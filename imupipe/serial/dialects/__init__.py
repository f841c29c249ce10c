"""Incremental parsers for what an ArduIMU+ V3 sends over its serial port.

=================  =========================================  =======  ===========
dialect            firmware                                   baud     device time
=================  =========================================  =======  ===========
``raw``            ``firmware/arduimu_raw`` (DIYd id 0x10)    115200   yes (ms)
``thesis``         the thesis firmware's console blocks       115200   no
``stock-ascii``    stock ArduIMU v1.9-1.9.8, PRINT_BINARY 0   38400    no
``stock-binary``   stock ArduIMU, PRINT_BINARY 1 (DIYd)       38400    no
``auto``           detected from the first bytes              -        -
=================  =========================================  =======  ===========
"""

from __future__ import annotations

from imupipe.serial.dialects.auto import AutoParser, detect
from imupipe.serial.dialects.base import (
    ColumnSpec,
    DecimalTextFirmwareError,
    Parser,
    ParserStats,
    SampleChunk,
)
from imupipe.serial.dialects.diyd import DIYdParser, RawParser, StockBinaryParser
from imupipe.serial.dialects.stock_ascii import StockAsciiParser
from imupipe.serial.dialects.thesis import ThesisParser

PARSERS: dict[str, type[Parser]] = {
    p.name: p for p in (RawParser, ThesisParser, StockAsciiParser, StockBinaryParser, AutoParser)
}
DIALECTS = tuple(PARSERS)

#: dialect -> the baud rate its firmware uses
DEFAULT_BAUD = {n: p.default_baud for n, p in PARSERS.items() if n != "auto"}


def make_parser(dialect: str, **kwargs) -> Parser:
    """A fresh parser for ``dialect`` (one of :data:`DIALECTS`)."""
    try:
        cls = PARSERS[dialect]
    except KeyError:
        raise ValueError(
            f"unknown serial dialect {dialect!r}; expected one of {', '.join(DIALECTS)}"
        ) from None
    if dialect == "auto":
        return cls(**kwargs)
    import inspect

    accepted = inspect.signature(cls.__init__).parameters
    return cls(**{k: v for k, v in kwargs.items() if k in accepted})


def parse_bytes(data: bytes, dialect: str = "auto", host_ns: int = 0, **kwargs) -> SampleChunk:
    """Parse a whole byte dump at once (``feed`` + ``finish``); ``t_ns`` is not filled
    from device time here (use :class:`imupipe.serial.port.DeviceClock`)."""
    p = make_parser(dialect, **kwargs)
    return SampleChunk.concat([p.feed(data, host_ns), p.finish(host_ns)])


__all__ = [
    "DEFAULT_BAUD",
    "DIALECTS",
    "PARSERS",
    "AutoParser",
    "ColumnSpec",
    "DIYdParser",
    "DecimalTextFirmwareError",
    "Parser",
    "ParserStats",
    "RawParser",
    "SampleChunk",
    "StockAsciiParser",
    "StockBinaryParser",
    "ThesisParser",
    "detect",
    "make_parser",
    "parse_bytes",
]


def benchmark(n: int = 20000, feed_size: int = 4096, repeat: int = 3) -> dict[str, float]:
    """Parser throughput per dialect on clean encoded data, bytes/s (best of ``repeat``).

    ``python -c "from imupipe.serial.dialects import benchmark; benchmark()"`` prints it
    with the factor over the 115200-baud data rate (11520 B/s).
    """
    import time

    import numpy as np

    from imupipe.serial.emulator import encode_units

    rng = np.random.default_rng(0)
    ang = np.column_stack(
        [rng.uniform(-170, 170, n), rng.uniform(-60, 60, n), rng.uniform(-179, 179, n)]
    )
    dcm = np.repeat(np.eye(3)[None], n, axis=0) + rng.uniform(-0.5, 0.5, (n, 3, 3))
    att = {"angles": ang, "angles2": ang, "dcm": dcm}
    i16 = {k: rng.integers(-32768, 32768, (n, 3)) for k in ("accel", "gyro", "mag", "mag_ref")}
    raw = {**i16, "temp": rng.integers(-32768, 32768, n), "t_device_ms": np.arange(n) * 20}
    out = {}
    for dialect in ("raw", "stock-binary", "thesis", "stock-ascii"):
        pre, units = encode_units(raw if dialect == "raw" else att, dialect)
        data = pre + b"".join(units)
        best = 0.0
        for _ in range(repeat):
            p = make_parser(dialect)
            t = time.perf_counter()
            for i in range(0, len(data), feed_size):
                p.feed(data[i : i + feed_size], 0)
            p.finish()
            best = max(best, len(data) / (time.perf_counter() - t))
            assert p.stats.frames_ok == n
        out[dialect] = best
        print(f"{dialect:13s} {best / 1e6:8.2f} MB/s  {best / 11520:8.0f}x 115200 baud")
    return out
