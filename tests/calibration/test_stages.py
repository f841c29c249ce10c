"""The full models of ``scale`` and ``offset`` (optional ``matrix``, the gyro's
temperature drift) and preset files, through real graphs on the bundled recording."""

from __future__ import annotations

import numpy as np
import pytest

from imupipe.errors import GraphError
from imupipe.testing import build_yaml, run_yaml
from tests.conftest import DATA

RAW = DATA / "vectors" / "synth-a.raw.csv"
M = [[1.0, 0.02, -0.01], [0.0, 0.99, 0.03], [0.01, 0.0, 1.01]]


def graph(scale: str, offset: str) -> str:
    return f"""
imupipe: 1
sources: {{imu: {{plugin: csv, path: {RAW}}}}}
stages:
  scale: {{plugin: scale, inputs: [imu], {scale}}}
  offset: {{plugin: offset, inputs: [scale], {offset}}}
sinks: {{out: {{plugin: memory, inputs: [offset]}}}}
"""


def run(scale: str, offset: str, folder):
    folder.mkdir(exist_ok=True)
    return run_yaml(graph(scale, offset), folder).output("out").columns


def test_scale_and_offset_matrices(tmp_path):
    a = run("accel: {lsb_per_unit: 1, unit: lsb}", "accel: {value: 0}", tmp_path / "raw")["accel"]
    r = run_yaml(
        graph(
            f"accel: {{lsb_per_unit: [4000, 4100, 4200], unit: g, matrix: {M}}}",
            f"accel: {{value: [0.01, -0.02, 0.03], unit: g, matrix: {M}}}",
        ),
        tmp_path,
    )
    got = r.output("out").columns["accel"]
    m = np.array(M)
    want = ((a / [4000, 4100, 4200]) @ m.T - [0.01, -0.02, 0.03]) @ m.T
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)


def test_gyro_offset_with_temperature_drift(tmp_path):
    r = run_yaml(
        graph(
            "gyro: {lsb_per_unit: 131, unit: deg/s}, temp: {lsb_per_unit: 340, "
            "intercept: 36.53, unit: degC}",
            "gyro: {value: [0.1, 0.2, 0.3], unit: deg/s, per_degc: [0.01, 0, -0.02], temp_ref: 30}",
        ),
        tmp_path,
    )
    out = r.output("out").columns
    base = run("gyro: {lsb_per_unit: 131, unit: deg/s}", "gyro: {value: 0}", tmp_path / "b")
    base = base["gyro"]
    temp = out["temp"][:, None]
    want = base - ([0.1, 0.2, 0.3] + (temp - 30.0) * [0.01, 0.0, -0.02])
    np.testing.assert_allclose(out["gyro"], want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "offset, message",
    [
        ("accel: {value: 0, matrix: [[1, 0], [0, 1]]}", "3 rows of 3 numbers"),
        ("accel: {value: 0, matrix: [[1, 0, 0], [0, 1, 0], [0, 0, 0]]}", "invertible"),
        ("gyro: {value: 0, per_degc: 0.1}", "both 'per_degc' and 'temp_ref'"),
        ("gyro: {mean_of_first: 10, per_degc: 0.1, temp_ref: 20}", "needs a fixed 'value'"),
    ],
)
def test_bad_full_model_parameters(tmp_path, offset, message):
    with pytest.raises(GraphError) as e:
        build_yaml(graph("accel: {lsb_per_unit: 4096, unit: g}", offset), tmp_path)
    assert message in str(e.value)
    assert "graph.yaml:6:" in str(e.value)  # the offset line


def test_drift_needs_temperature_in_degc(tmp_path):
    with pytest.raises(GraphError) as e:
        build_yaml(
            graph(
                "gyro: {lsb_per_unit: 131, unit: deg/s}",
                "gyro: {value: 0, per_degc: 0.1, temp_ref: 20}",
            ),
            tmp_path,
        )
    assert "temp" in str(e.value)


def test_preset_file_relative_to_the_graph_and_named_presets_unchanged(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.yaml").write_text(
        "imupipe_preset: 1\nscale:\n  accel: {lsb_per_unit: 4096, unit: g}\n"
    )
    text = graph("preset: ./b.yaml", "accel: {value: 0, unit: g}")
    g = build_yaml(text, tmp_path / "sub")
    assert g.nodes["scale"].params.accel.lsb_per_unit == 4096
    with pytest.raises(GraphError) as e:
        build_yaml(text.replace("./b.yaml", "arduimu_v4"), tmp_path)
    assert "unknown preset 'arduimu_v4' (did you mean 'arduimu_v3'?)" in str(e.value)


@pytest.mark.parametrize(
    "text, where, message",
    [
        ("scale: {accel: 1}\n", "b.yaml:1:1", "missing 'imupipe_preset: 1'"),
        ("imupipe_preset: 2\n", "b.yaml:1:17", "unsupported preset format 2"),
        ("imupipe_preset: 1\nscale: [1]\n", "b.yaml:2:8", "must be a mapping"),
        ("imupipe_preset: 1\nscale: {accel: {a: [}\n", "b.yaml:2:", "YAML syntax error"),
        ("- 1\n", "b.yaml:1:1", "a preset must be a mapping"),
    ],
)
def test_malformed_preset_files(tmp_path, text, where, message):
    (tmp_path / "b.yaml").write_text(text)
    with pytest.raises(GraphError) as e:
        build_yaml(graph("preset: ./b.yaml", "accel: {value: 0}"), tmp_path)
    assert where in str(e.value) and message in str(e.value)
