"""The fuzz suite (docs/reliability.md): seeded, deterministic, fast by default.

``IMUPIPE_FUZZ_SEEDS=N`` runs N seeds per family instead of the CI default (a longer
run: ``IMUPIPE_FUZZ_SEEDS=200 pytest tests/fuzz``). Each case is derived from its seed
alone, so a failure names the seed that reproduces it.
"""

from __future__ import annotations

import os
import random

import numpy as np
import pytest

#: seeds per family in CI (the whole suite stays well under a minute)
CI_SEEDS = 5


def n_seeds(default: int = CI_SEEDS) -> int:
    try:
        return max(1, int(os.environ.get("IMUPIPE_FUZZ_SEEDS", default)))
    except ValueError:
        return default


def seeds(default: int = CI_SEEDS) -> list[int]:
    return list(range(n_seeds(default)))


def rng(seed: int, family: str) -> random.Random:
    """The case generator of one seed of one family (independent across families)."""
    return random.Random(f"{family}:{seed}")


@pytest.fixture(scope="session")
def imu_logs(tmp_path_factory):
    """An MCAP (zstd and uncompressed) and a ROS 1 bag of the same 3,000 IMU rows with
    a magnetometer at half the rate, small chunks, and their CSV conversion (the truth)."""
    from imupipe.formats.mcap_write import McapLogWriter
    from imupipe.formats.rosbag_io import BagWriter

    folder = tmp_path_factory.mktemp("logs")
    n = 1500
    t = np.arange(n, dtype=np.int64) * 10_000_000 + 10**18
    r = np.random.default_rng(1)
    a, g, m = r.normal(size=(n, 3)), r.normal(size=(n, 3)), r.normal(size=(n // 2, 3))
    units = {"accel": "g", "gyro": "deg/s"}
    out = {}

    def write(w):
        for i in range(0, n, 100):
            w.write_fields("/imu/data_raw", t[i : i + 100], {"accel": a[i : i + 100],
                           "gyro": g[i : i + 100]}, units)
            j = i // 2
            w.write_fields("/imu/mag", t[::2][j : j + 50], {"mag": m[j : j + 50]}, {"mag": "uT"})

    for name, comp in (("zstd.mcap", "zstd"), ("none.mcap", "none"), ("lz4.mcap", "lz4")):
        with McapLogWriter(folder / name, chunk_size=8 * 1024, compression=comp) as w:
            write(w)
        out[name] = folder / name
    with BagWriter(folder / "log.bag", chunk_size=8 * 1024) as w:
        write(w)
    out["log.bag"] = folder / "log.bag"
    return out


def read_rows(path) -> np.ndarray:
    """A canonical CSV's rows as floats (an empty cell is NaN)."""
    lines = path.read_text().splitlines()[1:]
    rows = [[float(x) if x else np.nan for x in line.split(",")] for line in lines]
    return np.array(rows, dtype=np.float64).reshape(len(rows), -1)
