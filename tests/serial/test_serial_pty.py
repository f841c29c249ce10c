"""Every dialect end to end: PtyEmulator -> real pseudo-terminal -> pyserial -> SerialReader."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from imupipe.serial import (
    DecimalTextFirmwareError,
    DeviceDisconnected,
    Faults,
    PtyEmulator,
    SampleChunk,
    SerialReader,
    SerialTimeout,
)
from imupipe.serial.emulator import encode_units
from imupipe.serial.frames import STOCK_ATTITUDE, encode_frames, encode_raw_records

NOISE = dict(garbage_prob=0.3, garbage_len=(1, 60), bitflip_prob=0.08, drop_prob=0.08)


def _raw_index(c: SampleChunk, t0_ms: int = 1000) -> np.ndarray:
    return (c.columns["t_device_ms"] - t0_ms) // 20


def _assert_raw_exact(c: SampleChunk, rec: dict, idx: np.ndarray):
    for k in ("accel", "gyro", "mag", "mag_ref", "temp"):
        assert (c.columns[k] == rec[k][idx]).all(), k


@pytest.mark.parametrize("exclude_d", [True, False])
def test_raw_through_noise(sh, exclude_d):
    rec = sh.raw_records(1500, seed=1)
    faults = Faults(seed=2, truncate_prob=0.08, garbage_exclude=b"D" if exclude_d else b"", **NOISE)
    with PtyEmulator(rec, "raw", speed=None, faults=faults) as emu:
        reader = SerialReader(emu.path, 115200, "raw", timeout_s=5)
        c = sh.run_until_done(emu, reader)
    idx = _raw_index(c)
    intact = emu.truth.intact()
    assert len(emu.truth.corrupted()) > 200
    assert idx.tolist() == intact.tolist()  # every intact frame, in order, nothing else
    _assert_raw_exact(c, rec, idx)
    # byte-exact: re-encoding what was parsed gives the frames that were sent intact
    assert encode_raw_records(c.columns) == b"".join(emu.units[i] for i in intact)
    assert (c.t_ns == rec["t_ns"][idx]).all()  # t_ns is device time
    assert (np.diff(c.columns["t_host_ns"]) >= 0).all()
    st = reader.parser.stats
    assert st.frames_ok == len(intact) and st.bad_checksum > 0 and st.resyncs > 0
    md = reader.metadata
    assert md["dialect"] == "raw" and md["parser_stats"]["frames_ok"] == len(intact)


def test_stock_binary_through_noise(sh):
    rec = sh.attitude_records(800, seed=3)
    lat = np.full(800, np.nan)
    lat[::50] = -41.2937350
    rec.update(gps_lat=lat, gps_lon=np.full(800, 173.2472), gps_tow_ms=np.arange(800) * 20.0)
    faults = Faults(seed=4, truncate_prob=0.05, garbage_exclude=b"D", **NOISE)
    with PtyEmulator(rec, "stock-binary", speed=None, faults=faults) as emu:
        reader = SerialReader(emu.path, None, "stock-binary", timeout_s=5)
        c = sh.run_until_done(emu, reader)
    assert reader.baud == 38400
    intact = emu.truth.intact()
    gps_rows = c.columns["msg_id"] == 3
    assert len(c) == len(intact)
    want_rpy = np.trunc(rec["angles"][intact] * [-1, 1, 1] * 100) / 100
    att = ~gps_rows
    np.testing.assert_allclose(c.columns["rpy_ned"][att], want_rpy[att], atol=1e-9)
    assert np.isin(intact[gps_rows], np.arange(0, 800, 50)).all()
    np.testing.assert_allclose(c.columns["gps_lat"][gps_rows], -41.293735)
    cd = np.round(c.columns["rpy_ned"][att] * 100)
    frames = encode_frames(
        STOCK_ATTITUDE, {"roll_cdeg": cd[:, 0], "pitch_cdeg": cd[:, 1], "yaw_cdeg": cd[:, 2]}
    )
    assert frames.tobytes() == b"".join(emu.units[i] for i in intact[att])


def test_thesis_through_garbage_and_truncation(sh):
    rec = sh.attitude_records(300, seed=5)
    faults = Faults(seed=6, garbage_prob=0.3, truncate_prob=0.1)
    with PtyEmulator(rec, "thesis", speed=None, faults=faults, mag_ok=False) as emu:
        reader = SerialReader(emu.path, 115200, "thesis", timeout_s=5)
        c = sh.run_until_done(emu, reader)
    intact = emu.truth.intact()
    assert len(c) == len(intact) and len(emu.truth.corrupted()) > 10
    # the values are the printed digits
    printed = []
    for i in intact:
        u = emu.units[i].decode()
        nums = u.replace("Formula 1:", "").replace("Formula 2:", "")
        for ch in "|[]\r\n":
            nums = nums.replace(ch, "\t")
        printed.append([float(x) for x in nums.split("\t") if x])
    printed = np.array(printed)
    got = np.concatenate(
        [c.columns["dcm"].reshape(-1, 9), c.columns["angles"], c.columns["angles2"]], axis=1
    )
    assert (got == printed).all()
    assert reader.metadata["gyro_ok"] is True and reader.metadata["mag_ok"] is False
    assert (np.diff(c.t_ns) >= 0).all() and (c.t_ns == c.columns["t_host_ns"]).all()


PUBLISHED = [
    b"!!!VER:1.9,RLL:-0.52,PCH:0.06,YAW:80.24,IMUH:253,MGX:44,MGY:-254,MGZ:-257,MGH:80.11,"
    b"LAT:-412937350,LON:1732472000,ALT:14,COG:116,SOG:0,FIX:1,SAT:5,TOW:22504700***\r\n",
    b"!!!VER:1.9,RLL:-0.50,PCH:0.07,YAW:80.26,IMUH:253,MGX:45,MGY:-253,MGZ:-257,MGH:80.13,"
    b"TOW:22504820***\r\n",
]
CHATTER = [
    b"???Welcome...***\r\n",
    b"!!!INT:1***\r\n",
    b"!!!ADC:512,510,509***\r\n",
    b"-12\r\n",
    b"$PMTK220,200*2C\r\n$PGCMD,16,0,0,0,0,0*6A\r\n",
    b"PPPpTm:20002,mLc:1000,DtM:21,gsc:0,adc:0,rsc:0,rbc:0,gms:5,imu:253,***",
]


def test_stock_ascii_published_lines_with_chatter(sh):
    rng = np.random.default_rng(7)
    units, want = [], []
    for i in range(400):
        line = PUBLISHED[i % 2]
        pre = b"".join(CHATTER[k] for k in rng.choice(len(CHATTER), rng.integers(0, 3)))
        units.append(pre + line)
        want.append(i % 2)
    with PtyEmulator(dialect="stock-ascii", units=units, speed=None) as emu:
        reader = SerialReader(emu.path, 38400, "stock-ascii", timeout_s=5)
        c = sh.run_until_done(emu, reader)
    assert len(c) == 400
    yaw = np.where(np.array(want) == 0, 80.24, 80.26)
    np.testing.assert_allclose(c.columns["rpy_ned"][:, 2], yaw)
    assert c.present["gps_lat"].tolist() == [w == 0 for w in want]
    assert reader.parser.stats.ignored_lines > 100


def test_stock_ascii_encoded_roundtrip_with_garbage(sh):
    rec = sh.attitude_records(200, seed=8)
    rec["gyro"] = np.random.default_rng(1).uniform(-500, 500, (200, 3)).round(2)
    faults = Faults(seed=9, garbage_prob=0.5, truncate_prob=0.1)
    with PtyEmulator(rec, "stock-ascii", speed=None, faults=faults) as emu:
        c = sh.run_until_done(emu, SerialReader(emu.path, 38400, "stock-ascii", timeout_s=5))
    intact = emu.truth.intact()
    assert len(c) == len(intact)
    np.testing.assert_allclose(c.columns["gyro"], rec["gyro"][intact], atol=0.0051)
    np.testing.assert_allclose(c.columns["angles"], rec["angles"][intact], atol=0.0051)


@pytest.mark.parametrize("dialect", ["raw", "thesis", "stock-ascii", "stock-binary"])
def test_auto_detects_through_a_pty(sh, dialect):
    rec = sh.raw_records(30) if dialect == "raw" else sh.attitude_records(30)
    with PtyEmulator(rec, dialect, speed=None) as emu:
        reader = SerialReader(emu.path, 115200, "auto", timeout_s=5)
        c = sh.run_until_done(emu, reader)
    assert reader.detected_dialect == dialect and len(c) == 30


# ------------------------------------------------------------------ disconnects


def test_hangup_then_reconnect_loses_nothing(sh, events, caplog):
    rec = sh.raw_records(600, seed=10)
    faults = Faults(hangups={200: 0.15, 400: 0.05})
    with (
        caplog.at_level(logging.WARNING, logger="imupipe.serial"),
        PtyEmulator(rec, "raw", speed=None, faults=faults) as emu,
    ):
        reader = SerialReader(
            emu.path, 115200, "raw", timeout_s=5, backoff=(0.02, 0.1), on_event=events
        )
        c = sh.run_until_done(emu, reader)
    assert emu.hangups_done == 2
    assert _raw_index(c).tolist() == list(range(600))
    _assert_raw_exact(c, rec, np.arange(600))
    kinds = [k for k, _ in events.list]
    assert kinds.count("disconnected") == 2 and kinds.count("reconnected") == 2
    # the gap is measured on the host clock: positive, its size depends on the load
    assert len(reader.stats.gaps) == 2 and reader.stats.gaps[0]["gap_s"] > 0
    assert "reconnected after" in caplog.text and "disconnected" in caplog.text


def test_hangup_without_reconnect_raises_after_yielding_everything(sh):
    rec = sh.raw_records(300, seed=11)
    with PtyEmulator(rec, "raw", speed=None, faults=Faults(hangups={120: 5.0})) as emu:
        reader = SerialReader(emu.path, 115200, "raw", timeout_s=5, reconnect=False)
        chunks = []
        with pytest.raises(DeviceDisconnected) as ei:
            for ch in reader:
                chunks.append(ch)
    c = SampleChunk.concat(chunks)
    assert _raw_index(c).tolist() == list(range(120))
    assert "disconnected" in str(ei.value) and emu.path in str(ei.value)
    assert ei.value.exit_code == 1


def test_board_reset_time_jump_keeps_t_ns_monotonic(sh, events):
    rec = sh.raw_records(100, seed=12)
    rec["t_device_ms"] = np.concatenate([1000 + np.arange(50) * 20, 3 + np.arange(50) * 20])
    with PtyEmulator(rec, "raw", speed=None) as emu:
        reader = SerialReader(emu.path, 115200, "raw", timeout_s=5, on_event=events)
        c = sh.run_until_done(emu, reader)
    assert len(c) == 100
    d = np.diff(c.t_ns)
    assert (d == 20_000_000).all()  # the reset step is replaced by the nominal period
    assert [k for k, _ in events.list].count("time_reset") == 1
    assert reader.stats_dict()["time_resets"] == 1


# ------------------------------------------------------------------ limits


def test_count_ends_cleanly(sh):
    rec = sh.raw_records(500)
    with PtyEmulator(rec, "raw", speed=None) as emu:
        reader = SerialReader(emu.path, 115200, "raw", count=123)
        c = SampleChunk.concat(list(reader))
    assert len(c) == 123 and _raw_index(c).tolist() == list(range(123))
    assert reader._port is None  # closed


def test_duration_ends_cleanly_in_real_time(sh):
    rec = sh.raw_records(1000)  # 20 s of data at 50 Hz, sent in real time
    with PtyEmulator(rec, "raw", speed=1.0) as emu:
        reader = SerialReader(emu.path, 115200, "raw", duration=0.5)
        t0 = time.monotonic()
        chunks = list(reader)
        elapsed = time.monotonic() - t0
    c = SampleChunk.concat(chunks)
    # it ran at least the duration and stopped long before the recording ended (an upper
    # bound on the time would fail on a busy machine: speed is not what this tests)
    assert elapsed >= 0.45
    assert 1 <= len(c) < 1000
    assert _raw_index(c).tolist() == list(range(len(c)))
    assert all(len(ch) for ch in chunks)


def test_chunks_are_bounded_by_max_chunk(sh):
    rec = sh.raw_records(500)
    with PtyEmulator(rec, "raw", speed=None) as emu:  # as fast as the pty takes it
        reader = SerialReader(emu.path, 115200, "raw", count=300, max_chunk=40, read_size=64)
        chunks = list(reader)
    # a chunk is handed out once it holds max_chunk samples: at most one read (64 bytes,
    # so fewer than 64 samples) past that, whatever the timing
    assert sum(len(ch) for ch in chunks) == 300
    assert all(1 <= len(ch) < 40 + 64 for ch in chunks)
    assert _raw_index(SampleChunk.concat(chunks)).tolist() == list(range(300))


def test_stop_from_another_thread(sh):
    rec = sh.raw_records(5000)
    with PtyEmulator(rec, "raw", speed=20.0) as emu:
        reader = SerialReader(emu.path, 115200, "raw")
        threading.Timer(0.3, reader.stop).start()
        c = SampleChunk.concat(list(reader))
    assert 50 < len(c) < 1000 and _raw_index(c).tolist() == list(range(len(c)))


def test_keyboard_interrupt_yields_what_was_received(sh, monkeypatch):
    rec = sh.raw_records(50)
    with PtyEmulator(rec, "raw", speed=None) as emu:
        reader = SerialReader(emu.path, 115200, "raw", chunk_period_s=30.0)
        real_read = reader._read

        def read():
            if reader._pending_n >= 50:
                raise KeyboardInterrupt
            return real_read()

        monkeypatch.setattr(reader, "_read", read)
        chunks = []
        with pytest.raises(KeyboardInterrupt):
            for ch in reader:
                chunks.append(ch)
    assert len(SampleChunk.concat(chunks)) == 50


def test_timeout_names_baud_and_dialect(sh):
    # stock-ascii text read as raw: bytes arrive, but never a valid frame
    _, units = encode_units(sh.attitude_records(400), "stock-ascii")
    with PtyEmulator(dialect="stock-ascii", units=units, speed=5.0) as emu:
        reader = SerialReader(emu.path, 57600, "raw", timeout_s=0.4)
        with pytest.raises(SerialTimeout) as ei:
            list(reader)
    msg = str(ei.value)
    assert "57600 baud" in msg and "'raw'" in msg and "wrong baud rate" in msg
    assert "wrong dialect" in msg and "bytes" in msg


def test_timeout_with_silence():
    with PtyEmulator(dialect="raw", units=[], speed=None) as emu:
        reader = SerialReader(emu.path, 115200, "thesis", timeout_s=0.3)
        with pytest.raises(SerialTimeout, match="no bytes at all"):
            list(reader)


def test_decimal_text_bug_through_a_pty():
    from imupipe.serial.frames import fletcher8

    units = []
    for i in range(20):
        body = bytes([6, 2]) + np.array([i, -i, 2 * i], "<i2").tobytes()
        units.append(b"DIYd" + "".join(str(x) for x in body + bytes(fletcher8(body))).encode())
    with PtyEmulator(dialect="stock-binary", units=units, speed=None) as emu:
        reader = SerialReader(emu.path, 38400, "auto", timeout_s=5)
        with pytest.raises(DecimalTextFirmwareError, match="decimal"):
            list(reader)


def test_detect_before_iterating_keeps_every_byte(sh):
    rec = sh.attitude_records(40)
    with PtyEmulator(rec, "thesis", speed=None) as emu:
        reader = SerialReader(emu.path, 115200, "auto", timeout_s=5)
        assert reader.detect(timeout_s=5) == "thesis"
        assert [c.name for c in reader.columns] == ["t_host_ns", "dcm", "angles", "angles2"]
        c = sh.run_until_done(emu, reader)
    assert len(c) == 40 and reader.metadata["gyro_ok"] is True
    np.testing.assert_allclose(c.columns["angles"], rec["angles"], atol=0.0051)
