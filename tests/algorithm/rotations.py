"""Rotations for building test orientations (algorithm.md §3 conventions)."""

from __future__ import annotations

import math

import numpy as np


def _rot(axis: str, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def dcm_from_angles(roll, pitch, yaw) -> np.ndarray:
    """algorithm.md §3: DCM = Rx(roll)·Ry(pitch)·Rz(yaw); yaw = clockwise heading."""
    return _rot("x", roll) @ _rot("y", pitch) @ _rot("z", yaw)


def expm(w) -> np.ndarray:
    """The rotation matrix of the rotation vector ``w`` (rad), by Rodrigues' formula."""
    th = np.linalg.norm(w)
    if th == 0:
        return np.eye(3)
    k = np.asarray(w) / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx
