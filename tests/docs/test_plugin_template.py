"""The plugin template, installed with pip, works as a user runs it; the guide's code runs.

.ci/run installs the template (``pip install -e examples/plugin-template``) before the
tests, like a user installs a third-party plugin.
"""

from __future__ import annotations

import csv
import importlib.metadata as md
import json
import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from imupipe.testing import make_registry, run_yaml

REPO = Path(__file__).resolve().parents[2]
TEMPLATE = REPO / "examples/plugin-template"
RAW = REPO / "examples/data/synth-a.raw.csv"
INSTALL_HINT = "the template is not installed: pip install -e examples/plugin-template"


def test_template_is_installed_with_its_entry_point():
    try:
        dist = md.distribution("imupipe-lowpass")
    except md.PackageNotFoundError:
        pytest.fail(INSTALL_HINT)
    assert [ep.value for ep in dist.entry_points if ep.group == "imupipe"] == [
        "imupipe_lowpass.plugin"
    ]


def test_imupipe_plugins_lists_it_with_its_distribution(cli):
    r = cli("plugins")
    assert r.returncode == 0, r.stderr
    rows = [line.split()[:4] for line in r.stdout.splitlines()]
    assert ["lowpass", "stage", "imupipe-lowpass", "0.1.0"] in rows, INSTALL_HINT
    r = cli("plugins", "show", "lowpass")
    assert r.returncode == 0 and "time_constant_s: float = required" in r.stdout


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def test_it_runs_inside_a_graph_with_imupipe_run(cli, tmp_path):
    (tmp_path / "g.yaml").write_text(
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: csv, path: {RAW}}}}}\n"
        "stages:\n"
        "  scale: {plugin: scale, inputs: [imu], preset: arduimu_v3}\n"
        "  lp: {plugin: lowpass, inputs: [scale], time_constant_s: 0.2}\n"
        "sinks:\n"
        "  raw: {plugin: csv, inputs: [scale], path: raw.csv, fields: [accel, gyro]}\n"
        "  out: {plugin: csv, inputs: [lp], path: lp.csv, fields: [accel, gyro]}\n"
    )
    r = cli("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "lp: samples=3000" in r.stderr
    header, filtered = read_csv(tmp_path / "lp.csv")
    _, raw = read_csv(tmp_path / "raw.csv")
    assert header[:4] == ["t_ns", "accel_x [g]", "accel_y [g]", "accel_z [g]"]
    assert filtered.shape == raw.shape == (3000, 7)
    np.testing.assert_array_equal(filtered[:, 0], raw[:, 0])
    # the exact first-order low-pass of what `scale` put out, tau = 0.2 s
    expected = raw[:, 1:].copy()
    alpha = -np.expm1(-np.diff(raw[:, 0]) / 0.2e9)
    for i in range(1, len(expected)):
        expected[i] = expected[i - 1] + alpha[i - 1] * (raw[i, 1:] - expected[i - 1])
    np.testing.assert_allclose(filtered[:, 1:], expected, rtol=1e-12, atol=1e-12)


def test_a_graph_with_raw_counts_is_refused_at_build_time(cli, tmp_path):
    (tmp_path / "g.yaml").write_text(
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: csv, path: {RAW}}}}}\n"
        "stages: {lp: {plugin: lowpass, inputs: [imu], time_constant_s: 0.2}}\n"
        "sinks: {out: {plugin: csv, inputs: [lp], path: out.csv}}\n"
    )
    r = cli("validate", "g.yaml", cwd=tmp_path)
    assert r.returncode == 2
    assert "needs field 'accel' in g or m/s^2, but its input 'imu' has it in lsb" in r.stderr


# ------------------------------------------------------------- docs/plugins.md


def python_blocks(page: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", page.read_text(encoding="utf-8"), re.S | re.M)


BLOCKS = python_blocks(REPO / "docs/plugins.md")


def test_the_worked_example_is_the_template_verbatim():
    code = (TEMPLATE / "src/imupipe_lowpass/plugin.py").read_text(encoding="utf-8")
    assert code in BLOCKS, (
        "docs/plugins.md must show examples/plugin-template/src/imupipe_lowpass/plugin.py "
        "in full, as it is"
    )


@pytest.fixture(scope="module")
def doc_modules():
    """Every python block of docs/plugins.md, executed as a module of its own."""
    modules = []
    for i, code in enumerate(BLOCKS):
        name = f"_imupipe_docs_plugins_{i}"
        module = types.ModuleType(name)
        sys.modules[name] = module  # pydantic resolves annotations through sys.modules
        exec(compile(code, f"docs/plugins.md[python block {i}]", "exec"), module.__dict__)
        modules.append(module)
    yield modules
    for m in modules:
        sys.modules.pop(m.__name__, None)


def test_the_guides_plugins_run_in_a_graph(doc_modules, tmp_path):
    plugins = [m for m in doc_modules if hasattr(m, "imupipe_register_plugins")]
    presets = [m for m in doc_modules if hasattr(m, "imupipe_register_presets")]
    registry = make_registry(*plugins, *[m for m in presets if m not in plugins])
    for kind, name in [("source", "spin"), ("stage", "accel_norm"), ("sink", "summary")]:
        assert registry.get(kind, name) is not None, (kind, name)
    assert set(registry.presets["my_board"]) == {"scale", "dcm_init"}
    result = run_yaml(
        """
        imupipe: 1
        sources: {spin: {plugin: spin, rate_dps: 30, seconds: 4}}
        stages:
          norm: {plugin: accel_norm, inputs: [spin]}
          lp: {plugin: lowpass, inputs: [norm], time_constant_s: 0.1}
          init: {plugin: dcm_init, inputs: [lp]}
          prop: {plugin: propagate, inputs: [init]}
          ang: {plugin: angles, inputs: [prop]}
        sinks:
          summary: {plugin: summary, inputs: [ang], path: summary.json}
          mem: {plugin: memory, inputs: [ang]}
        """,
        tmp_path,
        registry=registry,
        batch_size=64,
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["accel_norm"]["count"] == 200
    assert summary["accel_norm"]["mean"] == pytest.approx([1.0])
    assert summary["gyro"]["mean"] == pytest.approx([0.0, 0.0, 30.0])
    assert summary["angles"]["unit"] == "deg" and summary["angles"]["count"] > 150
    yaw = result.output("mem")["angles"][-1, 2] - result.output("mem")["angles"][40, 2]
    assert abs(abs(yaw) - 30 * (199 - 40) / 50) < 5  # turned at 30 deg/s


def test_the_guides_params_example_validates(doc_modules):
    (clip,) = [m for m in doc_modules if hasattr(m, "ClipParams")]
    ok = clip.ClipParams.model_validate({"limits": {"low": -2, "high": 2}})
    assert ok.fields == ["accel"] and ok.mode == "clip"
    with pytest.raises(ValueError, match="low must be below high"):
        clip.ClipParams.model_validate({"limits": {"low": 2, "high": -2}})


def test_the_guides_test_example_passes(doc_modules, tmp_path):
    (tests,) = [m for m in doc_modules if hasattr(m, "test_batch_size_does_not_matter")]
    tests.test_batch_size_does_not_matter(tmp_path)
    tests.test_raw_counts_are_refused(tmp_path)


def test_the_guides_pyproject_installs_as_written():
    """Every line of the guide's pyproject snippet is in the template's pyproject, which
    CI installs with pip; and the snippet has what `pip install .` needs."""
    import tomllib

    guide = (REPO / "docs" / "plugins.md").read_text()
    snippet = re.search(r"```toml\n(\[build-system\].*?)```", guide, re.S).group(1)
    parsed = tomllib.loads(snippet)
    assert parsed["build-system"]["build-backend"] and parsed["project"]["version"]
    template = (TEMPLATE / "pyproject.toml").read_text()
    template_lines = {line.split("#")[0].strip() for line in template.splitlines()}
    for line in snippet.splitlines():
        assert line.strip() in template_lines, line
