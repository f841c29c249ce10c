"""``auto``: recognise the dialect from the first bytes, then hand over to it.

Markers, whichever comes first in the stream:

* a complete ``DIYd`` frame with a good checksum: id 0x10 -> ``raw``; ids 0x02, 0x03,
  0x0A -> ``stock-binary``;
* ``DIYd`` followed by a run of decimal digits -> ``stock-binary`` (whose parser then
  reports the decimal-text firmware bug);
* ``!!!VER:`` -> ``stock-ascii``;
* ``Formula 1:``, ``Inicio del programa``, ``Inicializacion del`` or a DCM row
  ``|d.dddddddddd\\t...|`` -> ``thesis``.

Every byte seen while detecting is replayed into the chosen parser, so nothing is
lost. Until then ``feed`` returns empty chunks; ``dialect`` is None.
"""

from __future__ import annotations

import re

import numpy as np

from imupipe.serial.dialects.base import Parser, SampleChunk
from imupipe.serial.frames import HEADER_SIZE, PREAMBLE, RAW_MESSAGES, STOCK_MESSAGES, fletcher8

_TEXT = re.compile(
    rb"(?P<ascii>!!!VER:)|(?P<thesis>Formula [12]:\t\[|Inicio del programa|Inicializacion del"
    rb"|\|-?\d\.\d{4,}\t-?\d\.\d{4,}\t)"
)
_DIGITS = re.compile(rb"DIYd\d{8}")


def detect(buf: bytes) -> tuple[str | None, int]:
    """-> (dialect or None, offset of the marker)."""
    best: tuple[str | None, int] = (None, len(buf) + 1)
    i = buf.find(PREAMBLE)
    while i != -1 and i < best[1]:
        if i + HEADER_SIZE <= len(buf):
            ln, mid = buf[i + 4], buf[i + 5]
            for table, name in ((RAW_MESSAGES, "raw"), (STOCK_MESSAGES, "stock-binary")):
                lay = table.get(mid)
                if lay is not None and lay.length == ln and i + lay.frame_size <= len(buf):
                    body = buf[i + 4 : i + HEADER_SIZE + ln]
                    if bytes(fletcher8(body)) == buf[i + HEADER_SIZE + ln : i + lay.frame_size]:
                        best = (name, i)
                        break
            if best[0] is None and _DIGITS.match(buf, i):
                best = ("stock-binary", i)
            if best[0] is not None:
                break
        i = buf.find(PREAMBLE, i + 1)
    m = _TEXT.search(buf)
    if m is not None and m.start() < best[1]:
        best = ("stock-ascii" if m.group("ascii") else "thesis", m.start())
    return best if best[0] is not None else (None, -1)


class AutoParser(Parser):
    name = "auto"

    def __init__(self, max_detect_bytes: int = 1 << 16, **dialect_kwargs):
        super().__init__()
        self.max_detect_bytes = max_detect_bytes
        self._kw = dialect_kwargs
        self.inner: Parser | None = None

    @property
    def dialect(self) -> str | None:
        return None if self.inner is None else self.inner.name

    @property
    def has_device_time(self) -> bool:  # type: ignore[override]
        return bool(self.inner and self.inner.has_device_time)

    @property
    def columns(self):  # type: ignore[override]
        return () if self.inner is None else self.inner.columns

    @property
    def default_baud(self) -> int:  # type: ignore[override]
        return 115200 if self.inner is None else self.inner.default_baud

    def _adopt(self, name: str) -> None:
        from imupipe.serial.dialects import make_parser

        self.inner = make_parser(name, **self._kw)
        self.inner.stats = self.stats  # one set of counters
        self.inner.metadata.update({"detected_by": "auto"})
        self.metadata = self.inner.metadata

    def feed(self, data: bytes, host_ns: int) -> SampleChunk:
        if self.inner is not None:
            return self.inner.feed(data, host_ns)
        self._buf += data
        name, _ = detect(bytes(self._buf))
        if name is None:
            if len(self._buf) > self.max_detect_bytes:
                drop = len(self._buf) - self.max_detect_bytes // 2
                self.stats.bytes_skipped += drop
                del self._buf[:drop]
            return SampleChunk(np.empty(0, np.int64), {}, {})
        self._adopt(name)
        buf = bytes(self._buf)
        self._buf.clear()
        return self.inner.feed(buf, host_ns)

    def finish(self, host_ns: int = 0) -> SampleChunk:
        if self.inner is not None:
            return self.inner.finish(host_ns)
        self.reset()
        return SampleChunk(np.empty(0, np.int64), {}, {})

    def reset(self) -> None:
        if self.inner is not None:
            self.inner.reset()
        else:
            super().reset()

    @property
    def buffered(self) -> int:
        return self.inner.buffered if self.inner is not None else len(self._buf)
