"""Issue #7 through graphs: robust mode, the peer estimators and the evaluate sink."""

from __future__ import annotations

import gzip
import json
import shutil

import numpy as np
import pytest

from imupipe.errors import GraphError
from imupipe.testing import build_yaml, run_yaml
from tests.conftest import DATA
from tests.plugins.test_thesis_stages import VEC, chain, oriented

TRIAL = "02_undisturbed_slow_rotation_B.60s"

COMPARE = f"""
imupipe: 1
sources:
  imu: {{plugin: csv, path: {TRIAL}.imu.csv}}
  truth:
    plugin: csv
    path: {TRIAL}.truth.csv
    time: {{column: t_ns, unit: ns}}
    columns:
      quat_enu: {{columns: [q_w, q_x, q_y, q_z], unit: "1"}}
      movement: {{columns: [movement], unit: "1"}}
stages:
  init: {{plugin: dcm_init, inputs: [imu]}}
  thesis: {{plugin: propagate, inputs: [init], mode: thesis}}
  robust: {{plugin: propagate, inputs: [init], mode: robust}}
  vqf: {{plugin: vqf, inputs: [imu]}}
  madgwick: {{plugin: madgwick, inputs: [imu], beta: 0.12}}
sinks:
  score: {{plugin: evaluate, inputs: [truth, thesis, robust, vqf, madgwick], truth: truth, path: scores.json}}
"""


@pytest.fixture(scope="module")
def broad(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("broad")
    for kind in ("imu", "truth"):
        src_path = DATA / "broad" / f"{TRIAL}.{kind}.csv.gz"
        with gzip.open(src_path, "rb") as src, open(tmp / f"{TRIAL}.{kind}.csv", "wb") as dst:
            shutil.copyfileobj(src, dst)
    return tmp


def test_comparison_graph_runs_every_estimator_side_by_side(broad, capsys):
    res = run_yaml(COMPARE, broad)
    scores = json.loads((broad / "scores.json").read_text())
    assert set(scores) == {"thesis", "robust", "vqf", "madgwick"}
    table = capsys.readouterr().err
    assert "RMSE in degrees (BROAD metric)" in table
    for name in scores:
        assert name in table
    robust = scores["robust"]
    print({k: round(v["total_rmse_deg"], 3) for k, v in scores.items()})
    assert robust["samples"] > 5000
    assert robust["total_rmse_deg"] < 2.0  # the acceptance bound over full trials is 4.9°
    assert robust["total_rmse_deg"] < scores["thesis"]["total_rmse_deg"]
    assert scores["vqf"]["total_rmse_deg"] < 2.0 and scores["madgwick"]["total_rmse_deg"] < 4.0
    assert res.report.node_stats["score"]["robust"] == round(robust["total_rmse_deg"], 3)


def test_evaluate_command_scores_a_csv_estimate(broad, cli):
    text = COMPARE.split("sinks:")[0] + (
        "sinks:\n  out: {plugin: csv, inputs: [robust], path: robust.csv, fields: [dcm]}\n"
        "  t: {plugin: csv, inputs: [truth], path: t.csv}\n"
    )
    text = text.replace("  vqf: {plugin: vqf, inputs: [imu]}\n", "").replace(
        "  madgwick: {plugin: madgwick, inputs: [imu], beta: 0.12}\n", ""
    ).replace("  thesis: {plugin: propagate, inputs: [init], mode: thesis}\n", "")
    (broad / "est.yaml").write_text(text)
    r = cli("run", "est.yaml", cwd=broad)
    assert r.returncode == 0, r.stderr
    r = cli("evaluate", "robust.csv", f"{TRIAL}.truth.csv", "--json", "e.json", cwd=broad)
    assert r.returncode == 0, r.stderr
    assert "estimate" in r.stderr and "total" in r.stderr
    got = json.loads((broad / "e.json").read_text())["estimate"]
    if not (broad / "scores.json").exists():  # the test above was not selected (-k)
        run_yaml(COMPARE, broad)
    want = json.loads((broad / "scores.json").read_text())["robust"]
    assert got["total_rmse_deg"] == pytest.approx(want["total_rmse_deg"], rel=1e-9)


def test_robust_mode_on_the_synthetic_thesis_recording(tmp_path):
    text = chain("dcm").replace("mode: thesis}", "mode: robust}")
    got = oriented(run_yaml(text, tmp_path).output("out"))
    truth = np.loadtxt(VEC / "synth-a.truth.csv", delimiter=",", skiprows=1)
    idx = np.searchsorted(truth[:, 0].astype(np.int64), got.t_ns)
    err = got["angles"] - truth[idx, 1:4]
    err[:, 2] = (err[:, 2] + 180) % 360 - 180
    rmse = np.sqrt((err**2).mean(axis=0))
    print(f"robust formula-1 RMSE vs truth = {rmse.round(4).tolist()} deg")
    assert (rmse < 0.5).all()


def test_robust_parameters_are_validated_and_documented(tmp_path):
    text = chain().replace("mode: thesis}", "mode: robust, robust: {tau_acc_s: -1}}")
    with pytest.raises(GraphError) as info:
        build_yaml(text, tmp_path)
    assert "robust.tau_acc_s" in str(info.value) or "tau_acc_s" in str(info.value)
    text = chain().replace("mode: thesis}", "mode: robust, robust: {tau_acc_z: 1}}")
    with pytest.raises(GraphError) as info:
        build_yaml(text, tmp_path)
    assert "unknown parameter 'robust.tau_acc_z'" in str(info.value)
    from imupipe.plugins._robust_params import RobustOptions

    assert "accelerometer" in RobustOptions.model_fields["tau_acc_s"].description


def test_evaluate_sink_needs_a_valid_truth_input(broad):
    text = COMPARE.replace("inputs: [truth, thesis", "inputs: [imu, thesis").replace(
        "truth: truth, path", "truth: imu, path"
    ).replace("  truth:\n    plugin: csv", "  truth_unused:\n    plugin: csv")
    with pytest.raises(GraphError) as info:
        build_yaml(text, broad)
    assert "truth input 'imu' has no field 'quat_enu'" in str(info.value)


def test_the_comparison_example_validates(cli):
    from tests.conftest import REPO

    r = cli("validate", str(REPO / "examples" / "compare_estimators.yaml"))
    assert r.returncode == 0, r.stderr
