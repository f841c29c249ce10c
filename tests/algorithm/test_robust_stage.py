"""The ``propagate`` stage in robust mode through graphs: 6D when the input has no
``mag`` field (no ``dcm_init`` needed) or when ``robust.use_mag`` is false, and the same
numbers as the kernel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from imupipe.algorithm.robust import RobustParams, run_robust
from imupipe.errors import GraphError
from imupipe.evaluation import read_broad_trial
from imupipe.testing import build_yaml, run_yaml

BROAD = Path(__file__).resolve().parents[1] / "data" / "broad"
N = 4000


@pytest.fixture(scope="module")
def trial():
    tr = read_broad_trial(BROAD / "02_undisturbed_slow_rotation_B.60s")
    return {k: v[:N] for k, v in tr.items()}


def _write_csv(path: Path, tr, *, mag: bool) -> None:
    cols = ["t_ns"] + [f"accel_{c} [m/s^2]" for c in "xyz"] + [f"gyro_{c} [rad/s]" for c in "xyz"]
    parts = [tr["accel"], tr["gyro"]]
    if mag:
        cols += [f"mag_{c} [uT]" for c in "xyz"]
        parts.append(tr["mag"])
    rows = np.concatenate(parts, axis=1)
    with path.open("w") as fh:
        fh.write(",".join(cols) + "\n")
        for t, row in zip(tr["t_ns"].tolist(), rows.tolist(), strict=True):
            fh.write(str(t) + "," + ",".join(repr(v) for v in row) + "\n")


GRAPH = """
imupipe: 1
sources:
  imu: {{plugin: csv, path: imu.csv}}
stages:
  prop: {{plugin: propagate, inputs: [imu], mode: robust{extra}}}
sinks:
  out: {{plugin: memory, inputs: [prop]}}
"""


def test_no_mag_field_runs_6d(tmp_path, trial):
    _write_csv(tmp_path / "imu.csv", trial, mag=False)
    res = run_yaml(GRAPH.format(extra=""), tmp_path, batch_size=777)
    assert res.graph.schemas["prop"].metadata["propagate_mode"] == "robust_6d"
    dcm = res.output("out")["dcm"]
    expected, _ = run_robust(trial["t_ns"], trial["gyro"], trial["accel"], None)
    np.testing.assert_array_equal(dcm, expected)
    assert np.isfinite(dcm[19:]).all()


def test_use_mag_false_ignores_the_magnetometer(tmp_path, trial):
    _write_csv(tmp_path / "imu.csv", trial, mag=True)
    res = run_yaml(GRAPH.format(extra=", robust: {use_mag: false}"), tmp_path)
    dcm = res.output("out")["dcm"]
    expected, _ = run_robust(trial["t_ns"], trial["gyro"], trial["accel"], trial["mag"],
                             RobustParams(use_mag=False))  # fmt: skip
    np.testing.assert_array_equal(dcm, expected)


def test_9d_without_dcm_init_uses_its_own_init_window(tmp_path, trial):
    _write_csv(tmp_path / "imu.csv", trial, mag=True)
    res = run_yaml(GRAPH.format(extra=""), tmp_path, batch_size=500)
    assert res.graph.schemas["prop"].metadata["propagate_mode"] == "robust"
    expected, _ = run_robust(trial["t_ns"], trial["gyro"], trial["accel"], trial["mag"])
    np.testing.assert_array_equal(res.output("out")["dcm"], expected)


def test_thesis_mode_still_needs_mag_and_dcm(tmp_path, trial):
    _write_csv(tmp_path / "imu.csv", trial, mag=False)
    text = GRAPH.format(extra="").replace("mode: robust", "mode: thesis")
    with pytest.raises(GraphError, match="mag"):
        build_yaml(text, tmp_path)
