"""Tests of the ``lowpass`` stage, run inside small graphs with ``imupipe.testing``.

Run them with ``pytest`` in this folder (or ``pytest examples/plugin-template/tests``
from imupipe's repository root).
"""

from __future__ import annotations

import importlib.metadata as md

import numpy as np
import pytest
from imupipe_lowpass import plugin

from imupipe.api import Batch
from imupipe.errors import GraphError
from imupipe.testing import build_yaml, make_batch, make_registry, run_yaml

GRAPH = """
    imupipe: 1
    sources: {imu: {plugin: memory, data: imu}}
    stages:  {lp: {plugin: lowpass, inputs: [imu], time_constant_s: 0.1}}
    sinks:   {out: {plugin: memory, inputs: [lp]}}
"""


@pytest.fixture
def registry():
    """The built-ins, imupipe.testing's ``memory`` source and sink, and this plugin."""
    return make_registry(plugin)


def step(n: int, period_ns: int = 10_000_000) -> Batch:
    """accel and gyro at 0 for the first sample, then 1 on every axis."""
    x = np.ones((n, 3))
    x[0] = 0.0
    return Batch(np.arange(n, dtype=np.int64) * period_ns, {"accel": x, "gyro": 2 * x})


def test_step_response_is_the_exponential(tmp_path, registry):
    result = run_yaml(GRAPH, tmp_path, registry=registry, data={"imu": step(200)})
    out = result.output("out")
    t_s = np.arange(200) * 0.01
    expected = 1.0 - np.exp(-t_s / 0.1)
    np.testing.assert_allclose(out["accel"], np.repeat(expected[:, None], 3, axis=1), atol=1e-12)
    np.testing.assert_allclose(out["gyro"], 2 * out["accel"], atol=1e-12)


def test_the_result_does_not_depend_on_the_batch_size(tmp_path, registry):
    batch = make_batch(500, seed=3)
    whole = run_yaml(GRAPH, tmp_path, registry=registry, data={"imu": batch}).output("out")
    ones = run_yaml(GRAPH, tmp_path, registry=registry, data={"imu": batch}, batch_size=7)
    np.testing.assert_array_equal(ones.output("out")["accel"], whole["accel"])
    np.testing.assert_array_equal(ones.output("out")["mag"], batch["mag"])  # untouched


def test_units_are_kept_and_values_become_float(tmp_path, registry):
    built = build_yaml(GRAPH, tmp_path, registry=registry, data={"imu": make_batch(10)})
    schema = built.schemas["lp"]
    assert schema["accel"].unit == "g" and schema["gyro"].unit == "deg/s"
    assert schema["accel"].dtype == np.float64
    built.close_all()


def test_missing_rows_stay_missing_and_do_not_move_the_filter(tmp_path, registry):
    batch = step(5)
    present = np.array([True, True, False, True, True])
    batch = Batch(batch.t_ns, batch.columns, {"accel": present})
    out = run_yaml(GRAPH, tmp_path, registry=registry, data={"imu": batch}).output("out")
    assert out.mask("accel") is not None and not out.mask("accel")[2]
    # sample 3 comes 20 ms after sample 1: one step with dt = 20 ms
    y1 = 1 - np.exp(-0.1)
    np.testing.assert_allclose(out["accel"][3, 0], y1 + (1 - np.exp(-0.2)) * (1 - y1))


def test_raw_counts_are_refused_when_the_graph_is_built(tmp_path, registry):
    raw = make_batch(10, integer=True)  # accel and gyro in lsb
    with pytest.raises(GraphError, match=r"needs field 'accel' in g or m/s\^2"):
        build_yaml(GRAPH, tmp_path, registry=registry, data={"imu": raw})


def test_bad_parameters_are_reported_with_their_position(tmp_path, registry):
    text = GRAPH.replace("time_constant_s: 0.1", "time_constant_s: 0")
    with pytest.raises(GraphError) as info:
        build_yaml(text, tmp_path, registry=registry, data={"imu": make_batch(10)})
    (d,) = info.value.diagnostics
    assert d.line == 4 and "time_constant_s" in d.message and "greater than 0" in d.message


def test_the_entry_point_is_declared():
    try:
        dist = md.distribution("imupipe-lowpass")
    except md.PackageNotFoundError:
        pytest.skip("imupipe-lowpass is not installed (pip install -e .)")
    eps = [ep for ep in dist.entry_points if ep.group == "imupipe"]
    assert [ep.value for ep in eps] == ["imupipe_lowpass.plugin"]
