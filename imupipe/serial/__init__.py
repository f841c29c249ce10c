"""Reading an ArduIMU+ V3 over a serial port (serial.md), and emulating one on a pty.

* :mod:`imupipe.serial.frames` - the DIYd frame layouts (the one place they live).
* :mod:`imupipe.serial.dialects` - incremental parsers: raw, thesis, stock-ascii,
  stock-binary, auto.
* :mod:`imupipe.serial.port` - :class:`SerialReader`, the live loop over pyserial.
* :mod:`imupipe.serial.emulator` - :class:`PtyEmulator`, a board on a pseudo-terminal.
"""

from __future__ import annotations

from imupipe.serial.dialects import (
    DEFAULT_BAUD,
    DIALECTS,
    ColumnSpec,
    DecimalTextFirmwareError,
    Parser,
    ParserStats,
    SampleChunk,
    make_parser,
    parse_bytes,
)
from imupipe.serial.emulator import Faults, PtyEmulator, Truth, encode_units
from imupipe.serial.frames import encode_frame, encode_raw_records, fletcher8
from imupipe.serial.port import (
    DeviceClock,
    DeviceDisconnected,
    SerialError,
    SerialOpenError,
    SerialReader,
    SerialTimeout,
)

__all__ = [
    "DEFAULT_BAUD",
    "DIALECTS",
    "ColumnSpec",
    "DecimalTextFirmwareError",
    "DeviceClock",
    "DeviceDisconnected",
    "Faults",
    "Parser",
    "ParserStats",
    "PtyEmulator",
    "SampleChunk",
    "SerialError",
    "SerialOpenError",
    "SerialReader",
    "SerialTimeout",
    "Truth",
    "encode_frame",
    "encode_raw_records",
    "encode_units",
    "fletcher8",
    "make_parser",
    "parse_bytes",
]
