"""Text from files (topic names, CSV headers, YAML keys) made safe for a terminal.

A name in a log file may hold escape sequences (ESC [ ... , OSC, BEL, a C1 CSI byte):
printed raw they move the cursor, retitle the window or hide text. Everything imupipe
prints that may carry such a name goes through :func:`printable`, which shows control
characters escaped (``\\x1b``) instead.
"""

from __future__ import annotations

import logging

_TABLE = {c: f"\\x{c:02x}" for c in [*range(0x20), 0x7F, *range(0x80, 0xA0)]}
_TABLE.update({0x09: "\\t", 0x0D: "\\r"})
_ONE_LINE = {**_TABLE, 0x0A: "\\n"}
_MULTI = {k: v for k, v in _TABLE.items() if k != 0x0A}


def printable(text: str, *, newlines: bool = True) -> str:
    """``text`` with control characters escaped; newlines kept unless ``newlines`` is
    False (a single name)."""
    return str(text).translate(_MULTI if newlines else _ONE_LINE)


class SafeFormatter(logging.Formatter):
    """A log formatter whose output has its control characters escaped."""

    def format(self, record: logging.LogRecord) -> str:
        return printable(super().format(record))


__all__ = ["SafeFormatter", "printable"]
