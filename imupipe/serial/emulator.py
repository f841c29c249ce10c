"""A board on a pseudo-terminal: stream a recording in any dialect, with faults.

:class:`PtyEmulator` opens a pty (``os.openpty()``, slave in raw mode), publishes a
**stable symlink** (:attr:`PtyEmulator.path`, like socat's ``link=``) to the slave, and
streams the encoded recording from a thread, in real time × ``speed`` (record
timestamps) or as fast as possible (``speed=None``).

Why a symlink: a hang-up closes the pty master, which is what unplugging a USB serial
adapter looks like to the reader (EIO / "device reports readiness to read but returned
no data"). A new ``os.openpty()`` gets a new ``/dev/pts/N``, so the emulator removes the
link while the "device" is away and points it at the new slave when it comes back; a
reader that reopens ``path`` (``SerialReader`` with ``reconnect``) finds the new pty.

Handshake: the emulator writes nothing until a reader has opened the port. pyserial
flushes the input queue when it opens a port (``tcflush(TCIFLUSH)``), which the master,
in packet mode (``TIOCPKT``), sees as ``TIOCPKT_FLUSHREAD``; bytes written before that
would be thrown away. Before a hang-up the emulator waits until the reader has read
every byte sent (``TIOCINQ`` of the slave is 0), so "sent" means "received".
``wait_for_reader=False`` streams at once (for readers that do not flush, e.g. ``cat``).

Ground truth: :attr:`PtyEmulator.truth` tells, per record, whether it was sent intact
or corrupted (``bitflip``, ``drop``, ``truncate``) and whether it was written at all.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import select
import shutil
import struct
import tempfile
import termios
import threading
import time
import tty
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from imupipe.serial.frames import (
    RAW_RECORD,
    STOCK_ATTITUDE,
    STOCK_GPS,
    encode_frames,
    raw_record_arrays,
)

_S = np.array([1.0, -1.0, -1.0])  # FRD <-> sensor axes, NED <-> NWU
_ANG = np.array([-1.0, 1.0, 1.0])  # stock (RLL, PCH, YAW) <-> formula-1 angles
_TIOCPKT = getattr(termios, "TIOCPKT", 0x5420)
_TIOCPKT_FLUSHREAD = getattr(termios, "TIOCPKT_FLUSHREAD", 1)
_TIOCINQ = getattr(termios, "TIOCINQ", 0x541B)

# --------------------------------------------------------------------------- Arduino text


def arduino_float(x: float, digits: int = 2) -> str:
    """``Serial.print(float, digits)`` of Arduino's Print.cpp on AVR (float32 arithmetic):
    ``nan``/``inf``/``ovf``, a minus sign, then adding 0.5·10^-digits and truncating."""
    x = np.float32(x)
    if np.isnan(x):
        return "nan"
    if np.isinf(x):
        return "inf"
    if x > 4294967040.0 or x < -4294967040.0:
        return "ovf"
    out = ""
    if x < 0:
        out = "-"
        x = -x
    rounding = np.float32(0.5)
    for _ in range(digits):
        rounding = np.float32(rounding / np.float32(10.0))
    x = np.float32(x + rounding)
    ip = int(x)
    rem = np.float32(x - np.float32(ip))
    out += str(ip)
    if digits > 0:
        out += "."
    for _ in range(digits):
        rem = np.float32(rem * np.float32(10.0))
        d = int(rem)
        out += str(d)
        rem = np.float32(rem - np.float32(d))
    return out


THESIS_HEADER_OK = (
    b"Inicio del programa\r\n"
    b"Inicializacion del MPU6000:\r\n"
    b"    3-Axis Magnetometer: ok!\r\n"  # the stray line of MPU6000_set_offset()
    b"    3-Axis Gyroscope: ok!\n"
    b"Inicializacion del HMC5883L:\r\n"
    b"    3-Axis Magnetometer: ok!\n"
)


def thesis_header(mag_ok: bool | None = True) -> bytes:
    """The thesis firmware's start-up text (algorithm.md §5), as the firmware prints it.

    ``mag_ok`` True: "ok!"; False: "Error" (printed without a newline); None: nothing
    (what the firmware prints when only the y or z reference is out of limits).
    """
    head = THESIS_HEADER_OK[: THESIS_HEADER_OK.rindex(b"    3-Axis Magnetometer: ok!\n")]
    if mag_ok is None:
        return head
    status = b"ok!\n" if mag_ok else b"Error"
    return head + b"    3-Axis Magnetometer: " + status


def thesis_block(dcm: np.ndarray, angles: np.ndarray, angles2: np.ndarray) -> bytes:
    """One ``printdata()`` block (algorithm.md §5)."""
    rows = "".join(
        "|" + "\t".join(arduino_float(v, 10) for v in dcm[r]) + "|\r\n" for r in range(3)
    )

    def f(k, a):
        return f"Formula {k}:\t[" + "\t\t".join(arduino_float(v, 2) for v in a) + "\t]\r\n"

    return ("\t\r\n" + rows + f(1, angles) + f(2, angles2)).encode("ascii")


# --------------------------------------------------------------------------- encoders


def _rpy_ned(records: Mapping[str, np.ndarray]) -> np.ndarray:
    if "rpy_ned" in records:
        return np.asarray(records["rpy_ned"], dtype=np.float64)
    return np.asarray(records["angles"], dtype=np.float64) * _ANG


def _has_gps(records, i) -> bool:
    lat = records.get("gps_lat")
    return lat is not None and not np.isnan(lat[i])


def _c_trunc(x: float) -> int:
    """C float -> integer conversion (toward zero)."""
    return int(np.trunc(x))


def stock_ascii_line(records: Mapping[str, np.ndarray], i: int, version: str = "1.9") -> bytes:
    """Record ``i`` as the stock firmware's ``!!!VER:...***`` line (inverse mapping of
    :class:`~imupipe.serial.dialects.StockAsciiParser`)."""
    parts = [f"VER:{version}"]
    if "gyro" in records or "accel" in records:
        g = np.asarray(records["gyro"][i], float) if "gyro" in records else np.zeros(3)
        a = np.asarray(records["accel"][i], float) if "accel" in records else np.zeros(3)
        an = np.concatenate([g * _S, -a * _S])
        parts += [f"AN{k}:{arduino_float(v, 2)}" for k, v in enumerate(an)]
    if "dcm" in records:
        c = (np.outer(_S, _S) * np.asarray(records["dcm"][i], float)).T  # body -> NED
        parts += [
            f"EX{k}:{_c_trunc(np.float32(v) * np.float32(1e7))}" for k, v in enumerate(c.flat)
        ]
    r, p, y = _rpy_ned(records)[i]
    parts += [f"RLL:{arduino_float(r)}", f"PCH:{arduino_float(p)}", f"YAW:{arduino_float(y)}"]
    parts.append(f"IMUH:{int(records['imu_health'][i]) if 'imu_health' in records else 253}")
    if "mag" in records:
        m = np.asarray(records["mag"][i], float) * np.array([-1.0, 1.0, -1.0])
        parts += [f"MGX:{int(m[0])}", f"MGY:{int(m[1])}", f"MGZ:{int(m[2])}"]
        parts.append(f"MGH:{arduino_float(records.get('mag_heading_deg', np.zeros(i + 1))[i])}")
    if _has_gps(records, i):
        g = {k: records[k][i] for k in records if k.startswith("gps_")}
        parts += [
            f"LAT:{round(g['gps_lat'] * 1e7)}",
            f"LON:{round(g.get('gps_lon', 0.0) * 1e7)}",
            f"ALT:{int(g.get('gps_alt_m', 0))}",
            f"COG:{int(g.get('gps_cog_deg', 0))}",
            f"SOG:{int(g.get('gps_sog_mps', 0))}",
            f"FIX:{int(g.get('gps_fix', 1))}",
            f"SAT:{int(g.get('gps_sat', 0))}",
        ]
    tow = records.get("gps_tow_ms")
    parts.append(f"TOW:{0 if tow is None or np.isnan(tow[i]) else int(tow[i])}")
    return ("!!!" + ",".join(parts) + "***\r\n").encode("ascii")


def stock_binary_frames(records: Mapping[str, np.ndarray]) -> list[bytes]:
    """One frame per record: GPS (0x03) on rows with ``gps_lat``, else attitude (0x02)."""
    rpy = _rpy_ned(records)
    cd = np.trunc(rpy * 100.0)
    cd[:, 2] = np.where(cd[:, 2] > 18000, cd[:, 2] - 36000, cd[:, 2])
    cd[:, 2] = np.where(cd[:, 2] < -18000, cd[:, 2] + 36000, cd[:, 2])
    att = encode_frames(
        STOCK_ATTITUDE,
        {"roll_cdeg": cd[:, 0], "pitch_cdeg": cd[:, 1], "yaw_cdeg": cd[:, 2]},
    )
    out = [row.tobytes() for row in att]
    if "gps_lat" in records:
        lat = np.asarray(records["gps_lat"], float)
        rows = np.flatnonzero(~np.isnan(lat))
        if rows.size:

            def col(k, scale=1.0, default=0.0):
                a = np.asarray(records.get(k, np.full(lat.shape, default)), float)[rows]
                return np.round(np.nan_to_num(a) * scale)

            gps = encode_frames(
                STOCK_GPS,
                {
                    "lon_e7": col("gps_lon", 1e7),
                    "lat_e7": col("gps_lat", 1e7),
                    "alt_m": col("gps_alt_m"),
                    "sog_cms": col("gps_sog_mps", 100.0),
                    "cog_cdeg": col("gps_cog_deg", 100.0),
                    "tow_ms": col("gps_tow_ms"),
                    "imu_health": col("imu_health", default=253),
                },
            )
            for r, row in zip(rows, gps, strict=True):
                out[r] = row.tobytes()
    return out


def encode_units(
    records: Mapping[str, np.ndarray], dialect: str, *, mag_ok: bool | None = True
) -> tuple[bytes, list[bytes]]:
    """A recording -> (start-up preamble, one byte string per record) in ``dialect``.

    raw: ``t_device_ms`` (or ``t_ns``), accel, temp, gyro, mag, mag_ref.
    thesis: dcm, angles, angles2 (preamble: the start-up header).
    stock-ascii: angles or rpy_ned; optional gyro, accel, mag, dcm, imu_health, gps_*.
    stock-binary: angles or rpy_ned; optional gps_* (a GPS frame replaces that row's
    attitude frame, as in the firmware).
    """
    if dialect == "raw":
        rows = encode_frames(RAW_RECORD, raw_record_arrays(records))
        return b"", [r.tobytes() for r in rows]
    if dialect == "thesis":
        dcm = np.asarray(records["dcm"], float)
        a1 = np.asarray(records["angles"], float)
        a2 = np.asarray(records.get("angles2", records["angles"]), float)
        units = [thesis_block(dcm[i], a1[i], a2[i]) for i in range(dcm.shape[0])]
        return thesis_header(mag_ok), units
    if dialect == "stock-ascii":
        n = _rpy_ned(records).shape[0]
        return b"", [stock_ascii_line(records, i) for i in range(n)]
    if dialect == "stock-binary":
        return b"", stock_binary_frames(records)
    raise ValueError(f"cannot encode dialect {dialect!r}")


# --------------------------------------------------------------------------- faults


@dataclass
class Faults:
    """Fault injection, drawn per record from ``seed`` (deterministic).

    ``garbage_prob``: random bytes (length in ``garbage_len``, never a byte of
    ``garbage_exclude``) are sent before the record. At most one corruption per record:
    ``bitflip_prob`` (one bit), ``drop_prob`` (1..``drop_max`` bytes removed),
    ``truncate_prob`` (only a prefix is sent). ``pauses`` {record index: seconds} stops
    sending before that record; ``hangups`` {record index: seconds away} hangs up before
    it (close the master, remove the link), then comes back on a new pty.
    """

    seed: int = 0
    garbage_prob: float = 0.0
    garbage_len: tuple[int, int] = (1, 64)
    garbage_exclude: bytes = b""
    bitflip_prob: float = 0.0
    drop_prob: float = 0.0
    drop_max: int = 3
    truncate_prob: float = 0.0
    pauses: Mapping[int, float] = field(default_factory=dict)
    hangups: Mapping[int, float] = field(default_factory=dict)


@dataclass
class Truth:
    """Per record: ``status`` ('intact', 'bitflip', 'drop', 'truncate') and ``written``."""

    status: np.ndarray
    written: np.ndarray

    def intact(self) -> np.ndarray:
        """Indices of the records sent intact."""
        return np.flatnonzero((self.status == "intact") & self.written)

    def corrupted(self) -> np.ndarray:
        return np.flatnonzero((self.status != "intact") & self.written)


def apply_faults(units: Sequence[bytes], faults: Faults | None) -> tuple[list[bytes], np.ndarray]:
    """-> (bytes to send per record, garbage included; status per record)."""
    status = np.full(len(units), "intact", dtype="<U8")
    if faults is None:
        return list(units), status
    rng = np.random.default_rng(faults.seed)
    allowed = np.setdiff1d(
        np.arange(256, dtype=np.uint8), np.frombuffer(faults.garbage_exclude, np.uint8)
    )
    out = []
    lo, hi = faults.garbage_len
    for i, u in enumerate(units):
        pre = b""
        if faults.garbage_prob and rng.random() < faults.garbage_prob:
            pre = rng.choice(allowed, int(rng.integers(lo, hi + 1))).astype(np.uint8).tobytes()
        r = rng.random()
        b = faults.bitflip_prob
        d = b + faults.drop_prob
        t = d + faults.truncate_prob
        if r < b and u:
            arr = bytearray(u)
            k = int(rng.integers(len(arr)))
            arr[k] ^= 1 << int(rng.integers(8))
            u, status[i] = bytes(arr), "bitflip"
        elif r < d and len(u) > 1:
            arr = bytearray(u)
            for _ in range(int(rng.integers(1, faults.drop_max + 1))):
                if len(arr) > 1:
                    del arr[int(rng.integers(len(arr)))]
            u, status[i] = bytes(arr), "drop"
        elif r < t and len(u) > 1:
            u, status[i] = u[: int(rng.integers(1, len(u)))], "truncate"
        out.append(pre + u)
    return out, status


# --------------------------------------------------------------------------- the pty


class PtyEmulator:
    """Stream ``records`` (or pre-encoded ``units``) in ``dialect`` on a pty.

    ``speed``: 1.0 real time, N for N× faster (record ``t_ns`` decides when each record
    is due), None as fast as the reader reads. ``link_path``: where the stable symlink
    goes (default: a fresh temporary directory). ``units``/``t_ns``/``preamble``: send
    these bytes instead of encoding ``records`` (one unit per sample).
    """

    def __init__(
        self,
        records: Mapping[str, np.ndarray] | None = None,
        dialect: str = "raw",
        speed: float | None = 1.0,
        faults: Faults | None = None,
        *,
        units: Sequence[bytes] | None = None,
        t_ns: np.ndarray | None = None,
        preamble: bytes | None = None,
        link_path: str | None = None,
        wait_for_reader: bool = True,
        mag_ok: bool | None = True,
        default_period_ns: int = 20_000_000,
    ):
        if units is None:
            if records is None:
                raise ValueError("give records or units")
            pre, units = encode_units(records, dialect, mag_ok=mag_ok)
            preamble = pre if preamble is None else preamble
            if t_ns is None and "t_ns" in records:
                t_ns = np.asarray(records["t_ns"], dtype=np.int64)
        self.dialect = dialect
        self.units = list(units)
        n = len(self.units)
        self.t_ns = (
            np.arange(n, dtype=np.int64) * default_period_ns
            if t_ns is None
            else np.asarray(t_ns, dtype=np.int64)
        )
        self.preamble = preamble or b""
        self.speed = speed
        self.faults = faults
        self.wait_for_reader = wait_for_reader
        self._send, status = apply_faults(self.units, faults)
        self.truth = Truth(status, np.zeros(n, dtype=bool))
        self._own_dir = None
        if link_path is None:
            self._own_dir = tempfile.mkdtemp(prefix="imupipe-emu-")
            link_path = os.path.join(self._own_dir, "ttyIMU")
        self.path = str(link_path)
        self.slave_path: str | None = None
        self.hangups_done = 0
        self.connects = 0
        self.error: BaseException | None = None
        self._master = self._slave = -1
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._drained = threading.Event()
        self._finished = threading.Event()
        self._thread: threading.Thread | None = None
        self._open_pty()

    # ------------------------------------------------------------ public
    def start(self) -> PtyEmulator:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="PtyEmulator", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        self._close_pty()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        if self._own_dir:
            shutil.rmtree(self._own_dir, ignore_errors=True)
            self._own_dir = None

    def wait_connected(self, timeout: float | None = None) -> bool:
        return self._connected.wait(timeout)

    def wait_done(self, timeout: float | None = None) -> bool:
        """True once every record was written and read by the reader."""
        ok = self._drained.wait(timeout)
        if self.error is not None:
            raise self.error
        return ok

    @property
    def done(self) -> bool:
        return self._drained.is_set()

    def __enter__(self) -> PtyEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ pty handling
    def _open_pty(self) -> None:
        m, s = os.openpty()
        tty.setraw(s, termios.TCSANOW)
        fcntl.ioctl(m, _TIOCPKT, struct.pack("i", 1))
        os.set_blocking(m, False)
        self._master, self._slave = m, s
        self.slave_path = os.ttyname(s)
        tmp = self.path + ".tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.slave_path, tmp)
        os.replace(tmp, self.path)

    def _close_pty(self) -> None:
        for attr in ("_master", "_slave"):
            fd = getattr(self, attr)
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
                setattr(self, attr, -1)

    def _wait_reader(self) -> bool:
        """Block until a reader opened the slave (TIOCPKT_FLUSHREAD); False if stopped."""
        if not self.wait_for_reader:
            return True
        while not self._stop.is_set():
            r, _, _ = select.select([self._master], [], [], 0.05)
            if not r:
                continue
            try:
                pkt = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError as e:
                if e.errno == errno.EIO:
                    time.sleep(0.01)
                    continue
                raise
            if pkt and pkt[0] & _TIOCPKT_FLUSHREAD:
                return True
        return False

    def _inq(self) -> int:
        buf = fcntl.ioctl(self._slave, _TIOCINQ, b"\0\0\0\0")
        return struct.unpack("I", buf)[0]

    def _drain(self, timeout: float = 5.0) -> bool:
        """Wait until the reader has read everything written (slave input queue empty)."""
        t_end = time.monotonic() + timeout
        quiet = 0
        while time.monotonic() < t_end and not self._stop.is_set():
            quiet = quiet + 1 if self._inq() == 0 else 0
            if quiet >= 3:
                return True
            time.sleep(0.005)
        return False

    def _write(self, data: bytes) -> bool:
        view = memoryview(data)
        while view.nbytes:
            if self._stop.is_set():
                return False
            try:
                k = os.write(self._master, view)
                view = view[k:]
            except BlockingIOError:
                select.select([], [self._master], [], 0.05)
        return True

    def _hangup(self, away_s: float) -> bool:
        self._drain()
        self._close_pty()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        self.hangups_done += 1
        if self._stop.wait(away_s):
            return False
        self._open_pty()
        return self._connect()

    def _connect(self) -> bool:
        if not self._wait_reader():
            return False
        self.connects += 1
        self._connected.set()
        return True

    # ------------------------------------------------------------ the thread
    def _run(self) -> None:
        try:
            self._stream()
        except BaseException as e:  # surfaced by wait_done()
            self.error = e
            self._drained.set()
        finally:
            self._finished.set()

    def _stream(self) -> None:
        if not self._connect():
            return
        if self.preamble and not self._write(self.preamble):
            return
        n = len(self._send)
        faults = self.faults or Faults()
        events = sorted(set(faults.pauses) | set(faults.hangups))
        t = self.t_ns
        speed = self.speed
        t0 = time.monotonic()
        base = int(t[0]) if n else 0
        i = 0
        while i < n:
            if self._stop.is_set():
                return
            if i in faults.hangups:
                if not self._hangup(faults.hangups[i]):
                    return
                t0 = time.monotonic() - (int(t[i]) - base) / 1e9 / (speed or 1)
            if i in faults.pauses:
                if self._stop.wait(faults.pauses[i]):
                    return
                t0 = time.monotonic() - (int(t[i]) - base) / 1e9 / (speed or 1)
            nxt = next((e for e in events if e > i), n)
            if speed is None:
                j, size = i, 0
                while j < nxt and size < 1 << 15:
                    size += len(self._send[j])
                    j += 1
            else:
                due = t0 + (int(t[i]) - base) / 1e9 / speed
                wait = due - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    return
                now_rel = (time.monotonic() - t0) * speed * 1e9 + base
                j = i + 1
                while j < nxt and t[j] <= now_rel:
                    j += 1
            if not self._write(b"".join(self._send[i:j])):
                return
            self.truth.written[i:j] = True
            i = j
        if self._drain(timeout=30.0):
            self._drained.set()
