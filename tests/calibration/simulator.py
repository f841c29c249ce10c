"""A simulated ArduIMU+ V3 with known calibration errors, for the calibrate tests.

Frames follow algorithm.md §3: world north-west-up, ``v_body = DCM · v_world``, the
accelerometer reads +1 g along up at rest, ``gyro`` is the body rate. The board's errors
(none of them the thesis's):

* accel: ``raw = diag(k) · L · a + b`` with ``L`` lower triangular with unit rows
  (misalignment: y axis tilted in the x-y plane, z axis tilted towards x and y);
* gyro: ``raw = 131 · (ω + bias + drift·(T − 30 °C))``;
* mag (sensor axes = body axes · (−1, −1, +1)): ``raw = W · F · m + h``, ``W`` symmetric
  (soft iron), ``h`` hard iron, ``F`` the field in counts; ``mag_ref`` constant;
* temperature rising linearly through the session.

Everything is rounded to integer counts, as the board sends it.

``python -m tests.calibration.simulator OUT.csv`` writes a calibration session.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tests.algorithm.rotations import dcm_from_angles, expm

MAG_SIGN = np.array([-1.0, -1.0, 1.0])
GYRO_LSB = 131.0
#: the arduimu_v3 preset's magnetometer gains (scale.mag.gain)
MAG_GAIN = np.array([1278.05, 1193.3, 1302.9377777777775])


def _misalignment(deg: tuple[float, float, float]) -> np.ndarray:
    a, b, c = np.radians(deg)
    L = np.array([[1.0, 0.0, 0.0], [math.sin(a), math.cos(a), 0.0], [b, c, 1.0]])
    L[2] /= np.linalg.norm(L[2])
    return L


@dataclass
class Board:
    accel_k: np.ndarray = field(default_factory=lambda: np.array([4120.0, 4050.0, 4190.0]))
    accel_b: np.ndarray = field(default_factory=lambda: np.array([-60.0, 85.0, 240.0]))
    accel_mis_deg: tuple[float, float, float] = (1.5, -2.0, 1.2)
    accel_noise: float = 10.0  # LSB rms (about 2.5 mg)
    gyro_bias: np.ndarray = field(default_factory=lambda: np.array([0.8, -1.3, 0.45]))
    gyro_drift: np.ndarray = field(default_factory=lambda: np.array([0.02, -0.015, 0.01]))
    gyro_noise: float = 0.05  # deg/s rms
    temp_c: tuple[float, float] = (27.0, 33.0)
    mag_counts: float = 560.0  # |B| in counts
    mag_h: np.ndarray = field(default_factory=lambda: np.array([-120.0, 75.0, 40.0]))
    mag_w: np.ndarray = field(
        default_factory=lambda: np.array(
            [[1.04, 0.03, -0.02], [0.03, 0.97, 0.025], [-0.02, 0.025, 1.01]]
        )
    )
    mag_noise: float = 2.0
    mag_ref: np.ndarray = field(default_factory=lambda: np.array([1250, 1150, 1180]))
    dip_deg: float = 30.0

    @property
    def accel_s(self) -> np.ndarray:
        return np.diag(self.accel_k) @ _misalignment(self.accel_mis_deg)

    def true_preset(self) -> dict:
        """The exact inverse of the board's errors, in the arduimu_v3 preset's form."""
        L = _misalignment(self.accel_mis_deg)
        m = np.linalg.inv(L)
        d = MAG_GAIN / self.mag_ref
        soft = np.linalg.inv(self.mag_w) @ np.diag(1 / d)
        soft /= np.cbrt(np.linalg.det(soft))
        return {
            "scale": {"accel": {"lsb_per_unit": self.accel_k.tolist(), "matrix": m.tolist()}},
            "offset": {
                "accel": {"value": (m @ (self.accel_b / self.accel_k)).tolist(), "unit": "g"},
                "gyro": {
                    "value": (
                        self.gyro_bias + self.gyro_drift * (np.mean(self.temp_c) - 30)
                    ).tolist(),
                    "unit": "deg/s",
                },
                "mag": {"value": (d * self.mag_h).tolist(), "matrix": soft.tolist(), "unit": "au"},
            },
        }


def _pose(axis: int, up: bool, yaw: float = 0.0, tilt=(0.0, 0.0)) -> np.ndarray:
    """body->world rotation with body ``axis`` pointing up (or down)."""
    target = np.zeros(3)
    target[axis] = 1.0 if up else -1.0
    # rotation taking body `target` onto world z
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(target, z)
    c = float(target @ z)
    if np.linalg.norm(v) < 1e-12:
        r = np.eye(3) if c > 0 else expm(np.array([math.pi, 0.0, 0.0]))
    else:
        r = expm(v / np.linalg.norm(v) * math.acos(np.clip(c, -1, 1)))
    return expm(np.radians([tilt[0], tilt[1], 0.0])) @ expm(np.array([0, 0, math.radians(yaw)])) @ r


def _log(r: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    th = math.acos(c)
    if th < 1e-9:
        return np.zeros(3)
    if th > math.pi - 1e-6:
        _, v = np.linalg.eigh((r + np.eye(3)) / 2)
        return v[:, -1] * th
    return (
        th
        / (2 * math.sin(th))
        * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    )


SIX = [(2, True), (2, False), (0, True), (0, False), (1, True), (1, False)]


def session_rotations(
    rate=50.0,
    hold_s=5.0,
    move_s=2.5,
    faces=SIX,
    tilted: int = 8,
    rotate_s=60.0,
    rotate_axes="xyz",
    seed=1,
) -> tuple[np.ndarray, np.ndarray]:
    """Body rates (rad/s) and body->world rotations of a calibration session: the
    ``faces``, then ``tilted`` poses between faces, each held ``hold_s`` with smooth
    moves between, then a slow rotation about ``rotate_axes``."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate
    poses = [_pose(a, u, yaw=rng.uniform(-40, 40), tilt=rng.normal(0, 0.4, 2)) for a, u in faces]
    for _ in range(tilted):
        d = rng.normal(size=3)
        poses.append(expm(d / np.linalg.norm(d) * rng.uniform(0.6, 2.4)))
    omegas: list[np.ndarray] = []
    n_hold, n_move = int(hold_s * rate), int(move_s * rate)
    r = poses[0]
    rots: list[np.ndarray] = []

    def step(w):
        nonlocal r
        r = r @ expm(w * dt)
        omegas.append(w)
        rots.append(r)

    for i, p in enumerate(poses):
        if i:
            phi = _log(r.T @ p)
            if np.linalg.norm(phi) > 2.8:  # go round by a midway pose (no 180° log)
                mid = r @ expm(phi / 2)
                for target in (mid, p):
                    ph = _log(r.T @ target)
                    for k in range(n_move):
                        step(ph / move_s * (1 - math.cos(2 * math.pi * (k + 1) / n_move)))
            else:
                for k in range(n_move):
                    step(phi / move_s * (1 - math.cos(2 * math.pi * (k + 1) / n_move)))
            r = p @ np.eye(3)  # remove the integration rounding
            rots[-1] = r
        for _ in range(n_hold):
            step(np.zeros(3))
    mask = np.array(["xyz".index(a) for a in rotate_axes])
    ph = rng.uniform(0, 2 * math.pi, 3)
    for k in range(int(rotate_s * rate)):
        t = k * dt
        w = np.radians(45.0) * np.array(
            [math.sin(0.31 * t + ph[0]), math.sin(0.23 * t + ph[1]), math.sin(0.17 * t + ph[2])]
        )
        keep = np.zeros(3)
        keep[mask] = w[mask]
        if len(mask) == 1:
            keep[mask] = np.radians(40.0)
        step(keep)
    return np.array(omegas), np.array(rots)


def trajectory_rotations(rate=50.0, seconds=60.0, still_s=6.0, seed=5):
    """A test flight: still (gyro offset, DCM init), then moderate rolls, pitches, turns."""
    dt = 1.0 / rate
    r = dcm_from_angles(3.0, -4.0, 20.0).T
    omegas, rots = [], []
    for k in range(int(seconds * rate)):
        t = k * dt
        if t < still_s:
            w = np.zeros(3)
        else:
            s = t - still_s
            w = np.radians(
                [25 * math.sin(0.5 * s), 20 * math.sin(0.37 * s + 1), 30 * math.sin(0.21 * s)]
            )
        r = r @ expm(w * dt)
        omegas.append(w)
        rots.append(r)
    return np.array(omegas), np.array(rots)


def record(
    board: Board, omegas: np.ndarray, rots: np.ndarray, rate=50.0, seed=2, *,
    gyro_per_dps: float = GYRO_LSB, counts: bool = True,
) -> dict:  # fmt: skip
    """Raw counts of the board along a rotation history (columns of a raw CSV); with
    ``counts=False`` unrounded values, gyro in ``gyro_per_dps`` units (a physical log)."""
    rng = np.random.default_rng(seed)
    n = len(omegas)
    dcm = np.transpose(rots, (0, 2, 1))  # world -> body
    up = np.array([0.0, 0.0, 1.0])
    dip = math.radians(board.dip_deg)
    mw = np.array([math.cos(dip), 0.0, -math.sin(dip)])
    a = dcm @ up
    accel = a @ board.accel_s.T + board.accel_b + rng.normal(0, board.accel_noise, (n, 3))
    temp_c = np.linspace(*board.temp_c, n)
    bias = board.gyro_bias + np.outer(temp_c - 30.0, board.gyro_drift)
    gyro = gyro_per_dps * (np.degrees(omegas) + bias + rng.normal(0, board.gyro_noise, (n, 3)))
    m_sensor = (dcm @ mw) * MAG_SIGN * board.mag_counts
    mag = m_sensor @ board.mag_w.T + board.mag_h + rng.normal(0, board.mag_noise, (n, 3))
    t_ns = np.round(np.arange(1, n + 1) * 1e9 / rate).astype(np.int64)
    if not counts:
        return {"t_ns": t_ns, "accel": accel, "gyro": gyro, "mag": mag, "temp": temp_c, "dcm": dcm}
    return {
        "t_ns": t_ns,
        "accel": np.round(accel).astype(np.int64),
        "gyro": np.round(gyro).astype(np.int64),
        "mag": np.round(mag).astype(np.int64),
        "mag_ref": np.tile(board.mag_ref, (n, 1)).astype(np.int64),
        "temp": np.round((temp_c - 36.53) * 340).astype(np.int64),
        "dcm": dcm,
    }


def write_raw_csv(path: Path, rec: dict, units: dict | None = None) -> Path:
    """The canonical CSV (the header of examples/data/synth-a.raw.csv); ``units`` per
    field (default lsb, integer values), e.g. ``{"accel": "m/s^2", ...}``."""
    units = units or {}
    cols = ["t_ns"]
    data = [rec["t_ns"][:, None].astype(np.float64)]
    for f in ("accel", "gyro", "mag", "mag_ref"):
        if f in rec:
            cols += [f"{f}_{a} [{units.get(f, 'lsb')}]" for a in "xyz"]
            data.append(rec[f])
    cols.append(f"temp [{units.get('temp', 'lsb')}]")
    data.append(rec["temp"][:, None])
    rows = np.concatenate(data, axis=1)
    path = Path(path)
    with path.open("w", encoding="utf-8") as fh:
        fh.write(",".join(cols) + "\n")
        for row in rows:
            values = [repr(float(v)) if units else str(int(v)) for v in row[1:]]
            fh.write(",".join([str(int(row[0])), *values]) + "\n")
    return path


def session(board: Board | None = None, seed=1, **kw) -> dict:
    board = board or Board()
    w, r = session_rotations(seed=seed, **kw)
    return record(board, w, r, seed=seed + 1)


if __name__ == "__main__":
    write_raw_csv(Path(sys.argv[1]), session())
