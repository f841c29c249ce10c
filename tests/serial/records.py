"""Recordings for the serial tests (raw frames and attitudes), shared by several folders."""

from __future__ import annotations

import numpy as np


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
