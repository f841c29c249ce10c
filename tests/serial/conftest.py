"""Shared helpers for the serial tests: recordings and a reader/emulator runner."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from imupipe.serial import PtyEmulator, SampleChunk, SerialReader


def raw_records(n: int, seed: int = 0, period_ms: int = 20, t0_ms: int = 1000) -> dict:
    rng = np.random.default_rng(seed)

    def i16(*shape):
        return rng.integers(-32768, 32768, shape).astype(np.int64)

    return {
        "t_ns": (t0_ms + np.arange(n, dtype=np.int64) * period_ms) * 1_000_000,
        "accel": i16(n, 3),
        "temp": i16(n),
        "gyro": i16(n, 3),
        "mag": i16(n, 3),
        "mag_ref": i16(n, 3),
    }


def rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rx(roll)·Ry(pitch)·Rz(yaw), degrees (algorithm.md §3)."""
    r, p, y = np.radians([roll, pitch, yaw])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rx @ ry @ rz


def attitude_records(n: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    ang = np.column_stack(
        [rng.uniform(-170, 170, n), rng.uniform(-60, 60, n), rng.uniform(-179, 179, n)]
    )
    return {
        "t_ns": np.arange(n, dtype=np.int64) * 20_000_000,
        "dcm": np.array([rot(*a) for a in ang]),
        "angles": ang,
        "angles2": ang[:, ::-1].copy(),
    }


def run_until_done(emu: PtyEmulator, reader: SerialReader, timeout: float = 15.0):
    """Iterate ``reader`` until the emulator has sent (and the reader read) everything."""

    def stopper():
        emu.wait_done(timeout)
        reader.stop()

    threading.Thread(target=stopper, daemon=True).start()
    chunks = list(reader)
    return SampleChunk.concat(chunks) if chunks else reader.parser.empty()


@pytest.fixture
def events():
    """A list collecting (kind, info) from SerialReader(on_event=...)."""
    out: list = []

    def cb(kind, info):
        out.append((kind, info))

    cb.list = out
    return cb


@pytest.fixture
def sh():
    """The helpers above, as a fixture (test modules do not import conftest)."""
    import types

    return types.SimpleNamespace(
        raw_records=raw_records,
        rot=rot,
        attitude_records=attitude_records,
        run_until_done=run_until_done,
    )
