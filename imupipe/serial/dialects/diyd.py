"""DIYd binary dialects: ``raw`` (id 0x10) and ``stock-binary`` (ids 0x02, 0x03, 0x0A).

Scanning: candidates are found with ``bytes.find(b"DIYd")``; lengths, ids and Fletcher
checksums of all candidates are checked at once with numpy; a short sequential pass
then applies the rule of serial.md §4: after a good frame, go on after it; after a bad
checksum, an unknown id/length or (at the end) a truncated frame, go on at the byte
after the failed preamble's 'D', so a frame hidden inside garbage or inside a cut-off
frame is still found.
"""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from imupipe.serial.dialects.base import (
    F64,
    I64,
    ColumnSpec,
    DecimalTextFirmwareError,
    Parser,
    SampleChunk,
)
from imupipe.serial.frames import (
    HEADER_SIZE,
    PREAMBLE,
    RAW_MESSAGES,
    RAW_RECORD,
    STOCK_ATTITUDE,
    STOCK_GPS,
    STOCK_MESSAGES,
    STOCK_PERF,
    MessageLayout,
)

_VALID, _BAD_CK, _UNKNOWN, _INCOMPLETE, _DECIMAL = 0, 1, 2, 3, 4
_DIGITS_NEEDED = 8  # 'DIYd' followed by this many ASCII digits = the decimal-text bug
#: firmware NED/FRD (roll, pitch, yaw) <-> imupipe formula-1 angles (NWU, sensor axes)
_ANG = np.array([-1.0, 1.0, 1.0])


class DIYdParser(Parser):
    """Common DIYd scanner; subclasses give the message table and decode frames."""

    messages: dict[int, MessageLayout] = {}
    #: up to this many candidates per scan are checked in plain Python, more with numpy
    few = 8

    def __init__(self, decimal_text_threshold: int = 3):
        super().__init__()
        self.decimal_text_threshold = decimal_text_threshold
        self._synced = False  # had a good frame and skipped nothing since
        self._decimal_run = 0
        self._max_frame = max(m.frame_size for m in self.messages.values())

    # ---------------------------------------------------------------- scanning
    def _classify(self, arr: np.ndarray, pos: np.ndarray, final: bool) -> np.ndarray:
        n = arr.shape[0]
        status = np.full(pos.shape[0], _UNKNOWN, dtype=np.int8)
        hdr = pos + HEADER_SIZE <= n
        status[~hdr] = _INCOMPLETE
        ph = pos[hdr]
        lens = arr[ph + 4].astype(np.int64)
        ids = arr[ph + 5]
        st_h = status[hdr]
        for layout in self.messages.values():
            m = (ids == layout.msg_id) & (lens == layout.length)
            if not m.any():
                continue
            p = ph[m]
            complete = p + layout.frame_size <= n
            sub = np.full(p.shape[0], _INCOMPLETE, dtype=np.int8)
            if complete.any():
                pc = p[complete]
                win = arr[(pc + 4)[:, None] + np.arange(layout.length + 2)].astype(np.int64)
                a = win.sum(axis=1) & 0xFF
                b = (win @ np.arange(layout.length + 2, 0, -1, dtype=np.int64)) & 0xFF
                ok = (a == arr[pc + HEADER_SIZE + layout.length]) & (
                    b == arr[pc + HEADER_SIZE + layout.length + 1]
                )
                sub[complete] = np.where(ok, _VALID, _BAD_CK)
            st_h[m] = sub
        # decimal-text bug: 'DIYd' then digits (only where nothing else matched)
        digit_lead = (lens >= 0x30) & (lens <= 0x39) & (st_h == _UNKNOWN)
        if digit_lead.any():
            p = ph[digit_lead]
            enough = p + 4 + _DIGITS_NEEDED <= n
            sub = np.full(p.shape[0], _UNKNOWN, dtype=np.int8)
            if enough.any():
                pe = p[enough]
                w = arr[(pe + 4)[:, None] + np.arange(_DIGITS_NEEDED)]
                dig = ((w >= 0x30) & (w <= 0x39)).all(axis=1)
                sub[enough] = np.where(dig, _DECIMAL, _UNKNOWN)
            if not final:
                sub[~enough] = _INCOMPLETE
            st_h[digit_lead] = sub
        status[hdr] = st_h
        return status

    def _classify_few(self, buf: bytes, cands: list[int], final: bool) -> list[int]:
        """The same as :meth:`_classify`, in plain Python (faster for a few candidates)."""
        n = len(buf)
        out = []
        digits = b"0123456789"
        for p in cands:
            if p + HEADER_SIZE > n:
                out.append(_INCOMPLETE)
                continue
            ln, mid = buf[p + 4], buf[p + 5]
            lay = self.messages.get(mid)
            if lay is not None and lay.length == ln:
                if p + lay.frame_size > n:
                    out.append(_INCOMPLETE)
                    continue
                a = b = 0
                for x in buf[p + 4 : p + HEADER_SIZE + ln]:
                    a = (a + x) & 0xFF
                    b = (b + a) & 0xFF
                ok = a == buf[p + HEADER_SIZE + ln] and b == buf[p + HEADER_SIZE + ln + 1]
                out.append(_VALID if ok else _BAD_CK)
                continue
            if 0x30 <= ln <= 0x39:
                if p + 4 + _DIGITS_NEEDED <= n:
                    w = buf[p + 4 : p + 4 + _DIGITS_NEEDED]
                    out.append(_DECIMAL if not w.translate(None, digits) else _UNKNOWN)
                else:
                    out.append(_UNKNOWN if final else _INCOMPLETE)
                continue
            out.append(_UNKNOWN)
        return out

    def _scan(self, final: bool) -> tuple[list[tuple[int, int]], int]:
        """-> (accepted [(offset, msg_id)], bytes consumed from the buffer front)."""
        buf = self._buf
        n = len(buf)
        cands = []
        find = buf.find
        i = find(PREAMBLE)
        while i != -1:
            cands.append(i)
            i = find(PREAMBLE, i + 1)
        if not cands:
            keep = 0 if final else min(n, len(PREAMBLE) - 1)
            self._skip(n - keep)
            return [], n - keep
        data = bytes(buf)
        if len(cands) <= self.few:
            status = self._classify_few(data, cands, final)
        else:
            arr = np.frombuffer(data, dtype=np.uint8)
            status = self._classify(arr, np.asarray(cands, dtype=np.int64), final).tolist()
        ids = [data[min(p + 5, n - 1)] for p in cands]
        sizes = {k: m.frame_size for k, m in self.messages.items()}
        st = self.stats
        accepted: list[tuple[int, int]] = []
        end = 0  # end of the last accepted frame (buffer offset)
        consumed = None
        for k, (p, s, mid) in enumerate(zip(cands, status, ids, strict=True)):
            if p < end:
                continue  # inside an accepted frame
            if s == _VALID:
                clash = self._clash(data, cands, status, ids, sizes, k, final)
                if clash == "wait":  # decide once the overlapping frame is complete
                    consumed = p
                    break
                if clash == "collision":
                    st.bad_checksum += 1
                    continue
                if p > end:
                    self._skip(p - end)
                accepted.append((p, mid))
                end = p + sizes[mid]
                self._synced = True
                self._decimal_run = 0
                continue
            if s == _INCOMPLETE:
                if not final:
                    consumed = p
                    break
                st.truncated += 1
            elif s == _BAD_CK:
                st.bad_checksum += 1
            elif s == _DECIMAL:
                st.decimal_text += 1
                self._decimal_run += 1
                if self._decimal_run >= self.decimal_text_threshold:
                    raise DecimalTextFirmwareError(st.decimal_text)
            else:
                st.unknown_id += 1
        if consumed is None:
            keep = 0 if final else min(n - end, len(PREAMBLE) - 1)
            consumed = n - keep
        if consumed > end:
            self._skip(consumed - end)
        return accepted, consumed

    @staticmethod
    def _clash(data: bytes, cands, status, ids, sizes, k: int, final: bool) -> str | None:
        """Does a frame start inside the valid frame ``k`` and run past its end?

        Genuine frames follow one another; they do not overlap. A frame cut short (dropped
        bytes, truncation) borrows the first bytes of the next frame, and its 16-bit
        checksum then matches by chance once in 65536 times. When the frame starting
        inside it is valid too, the cut-short one is that collision ("collision"; it is
        counted as a bad checksum and scanning goes on at the byte after its 'D'). When
        that frame, or its preamble at the end of the buffer, is not complete yet, the
        decision waits for more bytes ("wait"; about 1 frame in 256 ends in a 'D', and
        waits for the next read).
        """
        p = cands[k]
        fe = p + sizes[ids[k]]
        for j in range(k + 1, len(cands)):
            q = cands[j]
            if q >= fe:
                break
            if status[j] == _VALID and q + sizes[ids[j]] > fe:
                return "collision"
            if status[j] == _INCOMPLETE and not final:
                return "wait"
        if not final:
            n = len(data)
            for q in range(max(p + 1, n - len(PREAMBLE) + 1), fe):
                if PREAMBLE.startswith(data[q:n]):
                    return "wait"
        return None

    def _skip(self, nbytes: int) -> None:
        if nbytes <= 0:
            return
        self.stats.bytes_skipped += nbytes
        if self._synced:
            self.stats.resyncs += 1
            self._synced = False

    def _run(self, host_ns: int, final: bool) -> SampleChunk:
        accepted, consumed = self._scan(final)
        data = bytes(self._buf[:consumed]) if accepted else b""
        del self._buf[:consumed]
        if not accepted:
            return self.empty()
        arr = np.frombuffer(data, dtype=np.uint8)
        pos = np.fromiter((p for p, _ in accepted), dtype=np.int64, count=len(accepted))
        ids = np.fromiter((m for _, m in accepted), dtype=np.int64, count=len(accepted))
        return self._decode(arr, pos, ids, host_ns)

    def feed(self, data: bytes, host_ns: int) -> SampleChunk:
        self._buf += data
        if len(self._buf) < HEADER_SIZE:
            return self.empty()
        return self._run(host_ns, final=False)

    def finish(self, host_ns: int = 0) -> SampleChunk:
        out = self._run(host_ns, final=True) if self._buf else self.empty()
        self._buf.clear()
        return out

    def reset(self) -> None:
        self._skip(len(self._buf))
        self._buf.clear()

    @staticmethod
    def _payloads(arr: np.ndarray, pos: np.ndarray, layout: MessageLayout) -> np.ndarray:
        return arr[(pos + HEADER_SIZE)[:, None] + np.arange(layout.length)]

    @abstractmethod
    def _decode(self, arr, pos, ids, host_ns) -> SampleChunk:
        """Turn the frames found at ``pos`` (message ``ids``) into samples."""


class RawParser(DIYdParser):
    """``raw``: the raw-record stream of ``firmware/arduimu_raw`` (serial.md §1)."""

    name = "raw"
    default_baud = 115200
    has_device_time = True
    messages = RAW_MESSAGES
    columns = (
        ColumnSpec("t_host_ns", (), "ns", I64),
        ColumnSpec("t_device_ms", (), "ms", I64),
        ColumnSpec("accel", (3,), "lsb", I64),
        ColumnSpec("temp", (), "lsb", I64),
        ColumnSpec("gyro", (3,), "lsb", I64),
        ColumnSpec("mag", (3,), "lsb", I64),
        ColumnSpec("mag_ref", (3,), "lsb", I64),
    )

    def _decode(self, arr, pos, ids, host_ns) -> SampleChunk:
        fields = RAW_RECORD.decode(self._payloads(arr, pos, RAW_RECORD))
        self.stats.frames_ok += pos.shape[0]
        cols = {name: a.astype(np.int64) for name, a in fields.items()}
        return self._chunk(host_ns, cols)


class StockBinaryParser(DIYdParser):
    """``stock-binary``: stock ArduIMU firmware with ``PRINT_BINARY 1`` (serial.md §4).

    One row per attitude (0x02) or GPS (0x03) frame, in stream order; the stock firmware
    sends a GPS frame *instead of* that cycle's attitude frame. Attitude fields are
    missing (NaN, ``present`` False) on GPS rows and GPS fields on attitude rows. 0x0A
    performance frames are checked and skipped (``frames_skipped``).

    ``angles`` are in imupipe's convention (NWU world, sensor body axes, formula 1):
    ``(-roll, pitch, yaw)`` of the firmware's NED/FRD angles; ``rpy_ned`` keeps the
    firmware's own values. See docs/serial.md "Stock firmware frames".
    """

    name = "stock-binary"
    default_baud = 38400
    messages = STOCK_MESSAGES
    columns = (
        ColumnSpec("t_host_ns", (), "ns", I64),
        ColumnSpec("msg_id", (), "1", I64),
        ColumnSpec("angles", (3,), "deg", F64),
        ColumnSpec("rpy_ned", (3,), "deg", F64),
        ColumnSpec("gps_lat", (), "deg", F64),
        ColumnSpec("gps_lon", (), "deg", F64),
        ColumnSpec("gps_alt_m", (), "m", F64),
        ColumnSpec("gps_sog_mps", (), "m/s", F64),
        ColumnSpec("gps_cog_deg", (), "deg", F64),
        ColumnSpec("gps_tow_ms", (), "ms", F64),
        ColumnSpec("imu_health", (), "1", F64),
    )
    _GPS = (
        "gps_lat",
        "gps_lon",
        "gps_alt_m",
        "gps_sog_mps",
        "gps_cog_deg",
        "gps_tow_ms",
        "imu_health",
    )

    def _decode(self, arr, pos, ids, host_ns) -> SampleChunk:
        keep = ids != STOCK_PERF.msg_id
        self.stats.frames_skipped += int((~keep).sum())
        pos, ids = pos[keep], ids[keep]
        n = pos.shape[0]
        self.stats.frames_ok += n
        rpy = np.full((n, 3), np.nan)
        gps = {k: np.full(n, np.nan) for k in self._GPS}
        att = ids == STOCK_ATTITUDE.msg_id
        if att.any():
            f = STOCK_ATTITUDE.decode(self._payloads(arr, pos[att], STOCK_ATTITUDE))
            rpy[att] = np.stack([f["roll_cdeg"], f["pitch_cdeg"], f["yaw_cdeg"]], 1) / 100.0
        g = ~att
        if g.any():
            f = STOCK_GPS.decode(self._payloads(arr, pos[g], STOCK_GPS))
            gps["gps_lat"][g] = f["lat_e7"] * 1e-7
            gps["gps_lon"][g] = f["lon_e7"] * 1e-7
            gps["gps_alt_m"][g] = f["alt_m"]
            gps["gps_sog_mps"][g] = f["sog_cms"] / 100.0
            gps["gps_cog_deg"][g] = f["cog_cdeg"] / 100.0
            gps["gps_tow_ms"][g] = f["tow_ms"]
            gps["imu_health"][g] = f["imu_health"]
        cols = {"msg_id": ids.astype(np.int64), "angles": rpy * _ANG, "rpy_ned": rpy, **gps}
        present = {}
        if not att.all():
            present["angles"] = att.copy()
            present["rpy_ned"] = att.copy()
        if not g.all():
            for k in self._GPS:
                present[k] = g.copy()
        return self._chunk(host_ns, cols, present)
