"""Fixtures for the algorithm tests: the synth-a reference vectors (copied into
tests/data/vectors) and the calibrated chain scale → offset → axis_sign."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from imupipe.algorithm.calibration import (
    MeanOffsetEstimator,
    apply_axis_sign,
    scale_by,
    scale_with_ref,
    subtract_offset,
)
from imupipe.presets import load_preset

VECTORS = Path(__file__).resolve().parents[1] / "data" / "vectors"


def _read_csv(name: str) -> tuple[list[str], list[list[str]]]:
    with open(VECTORS / name, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


@pytest.fixture(scope="session")
def raw():
    """synth-a.raw.csv as int64 arrays (t_ns and the lsb fields)."""
    header, rows = _read_csv("synth-a.raw.csv")
    assert header[0] == "t_ns"
    data = np.array([[int(v) for v in r] for r in rows], dtype=np.int64)
    col = {h.split(" ")[0]: i for i, h in enumerate(header)}

    def vec(name):
        return data[:, [col[f"{name}_x"], col[f"{name}_y"], col[f"{name}_z"]]]

    return {
        "t_ns": data[:, 0],
        "accel": vec("accel"),
        "gyro": vec("gyro"),
        "mag": vec("mag"),
        "mag_ref": vec("mag_ref"),
        "temp": data[:, col["temp"]],
    }


def _read_expected(name: str) -> dict[str, np.ndarray]:
    header, rows = _read_csv(name)
    data = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    t = np.array([int(r[0]) for r in rows], dtype=np.int64)
    col = {h.split(" ")[0]: i for i, h in enumerate(header)}
    dcm = data[:, [col[f"dcm_{r}{c}"] for r in range(3) for c in range(3)]].reshape(-1, 3, 3)
    ang = data[:, [col[f"angles_{k}"] for k in ("roll", "pitch", "yaw")]]
    ang2 = data[:, [col[f"angles2_{k}"] for k in ("roll", "pitch", "yaw")]]
    return {"t_ns": t, "dcm": dcm, "angles": ang, "angles2": ang2}


@pytest.fixture(scope="session")
def expected():
    return _read_expected("synth-a.expected.csv")


@pytest.fixture(scope="session")
def expected_decl():
    return _read_expected("synth-a.expected-decl.csv")


@pytest.fixture(scope="session")
def truth():
    header, rows = _read_csv("synth-a.truth.csv")
    assert header == ["t_ns", "roll", "pitch", "yaw"]
    return {
        "t_ns": np.array([int(r[0]) for r in rows], dtype=np.int64),
        "angles": np.array([[float(v) for v in r[1:]] for r in rows], dtype=np.float64),
    }


@pytest.fixture(scope="session")
def console_text() -> bytes:
    return (VECTORS / "synth-a.console.txt").read_bytes()


@pytest.fixture(scope="session")
def preset():
    return load_preset("arduimu_v3")


@pytest.fixture(scope="session")
def calibrated(raw, preset):
    """The stage chain scale → offset → axis_sign with the arduimu_v3 preset.

    Returns physical fields: accel [g], gyro [rad/s] (and [deg/s]), mag [au], temp [degC].
    """
    sc, of, sg = preset["scale"], preset["offset"], preset["axis_sign"]
    # scale
    accel = scale_by(raw["accel"], sc["accel"]["lsb_per_unit"])
    gyro = scale_by(raw["gyro"], sc["gyro"]["lsb_per_unit"])
    mag = scale_with_ref(raw["mag"], raw[sc["mag"]["ref_field"]], sc["mag"]["gain"])
    temp = scale_by(raw["temp"], sc["temp"]["lsb_per_unit"]) + sc["temp"]["intercept"]
    # offset (gyro: mean of the first N samples, applied to all of them)
    accel = subtract_offset(accel, of["accel"]["value"])
    est = MeanOffsetEstimator(of["gyro"]["mean_of_first"])
    est.update(gyro)
    assert est.ready
    gyro = subtract_offset(gyro, est.offset)
    mag = subtract_offset(mag, of["mag"]["value"])
    # axis_sign
    accel = apply_axis_sign(accel, sg["accel"])
    gyro = apply_axis_sign(gyro, sg["gyro"])
    mag = apply_axis_sign(mag, sg["mag"])
    return {
        "t_ns": raw["t_ns"],
        "accel": accel,
        "gyro_dps": gyro,
        "gyro": np.radians(gyro),
        "mag": mag,
        "temp": temp,
    }


@pytest.fixture(scope="session")
def firmware_inputs(raw):
    """The inputs computed with the firmware's own expressions (annex D/E), in float64:
    accel (raw−off)/scale, gyro (1/131)·(raw − sum/200) in deg/s, mag
    ((gain·raw/ref − off)·sign)·1.16/1.08 on z. With these the kernel is bit-exact."""
    accel = (raw["accel"] - np.array([118.0, -15.0, -538.0])) / np.array([4090.0, 4072.0, 4171.0])
    gain = np.array([1278.05, 1193.30, 1213.08])
    mag = (gain * raw["mag"] / raw["mag_ref"] - np.array([-38.5, -120.25, -71.5])) * np.array(
        [-1.0, -1.0, 1.0]
    )
    mag[:, 2] = mag[:, 2] * 1.16 / 1.08
    off = raw["gyro"][:200].sum(axis=0) / 200
    gyro_dps = (1.0 / 131) * (raw["gyro"] - off)
    return {"t_ns": raw["t_ns"], "accel": accel, "gyro_dps": gyro_dps, "mag": mag}


def _has_numba() -> bool:
    import importlib.util

    return importlib.util.find_spec("numba") is not None


@pytest.fixture(
    params=[
        "python",
        pytest.param(
            "numba", marks=pytest.mark.skipif(not _has_numba(), reason="numba not installed")
        ),
    ]
)
def backend(request) -> str:
    """Each kernel backend: python always, numba when installed."""
    return request.param
