"""``imupipe run GRAPH --each PATTERN --out-dir DIR [--jobs N]``: one run per input."""

from __future__ import annotations

import json
import pickle
import shutil

import pytest

from imupipe.fleet.batchrun import EachError, plan_jobs, run_job
from tests.conftest import REPO
from tests.conftest import run_cli_in_process as run_cli  # the app in this process

RAW = REPO / "examples" / "data" / "synth-a.raw.csv"
GRAPH = """\
imupipe: 1
sources:
  imu: {plugin: csv, path: in.csv}
stages:
  scale: {plugin: scale, inputs: [imu], preset: arduimu_v3}
  offset: {plugin: offset, inputs: [scale], preset: arduimu_v3}
  axis_sign: {plugin: axis_sign, inputs: [offset], preset: arduimu_v3}
  dcm_init: {plugin: dcm_init, inputs: [axis_sign]}
  propagate: {plugin: propagate, inputs: [dcm_init]}
  angles: {plugin: angles, inputs: [propagate]}
sinks:
  att: {plugin: csv, inputs: [angles], path: out/x.attitude.csv, fields: [dcm, angles]}
  raw: {plugin: csv, inputs: [imu], path: out/copy.csv}
"""


@pytest.fixture
def fleet(tmp_path):
    """A graph and four logs: three good (one in a subfolder), one corrupt."""
    (tmp_path / "graph.yaml").write_text(GRAPH)
    logs = tmp_path / "logs"
    (logs / "more").mkdir(parents=True)
    shutil.copy(RAW, logs / "a.csv")
    shutil.copy(RAW, logs / "b.csv")
    shutil.copy(RAW, logs / "more" / "c.csv")
    lines = RAW.read_text().splitlines(keepends=True)
    (logs / "broken.csv").write_text("".join(lines[:300]) + "1,2,3\n" + "".join(lines[300:]))
    return tmp_path


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_each_runs_every_input_and_reports_the_broken_one(fleet, jobs):
    r = run_cli(
        "run", "graph.yaml", "--each", "logs/**/*.csv", "--out-dir", "res", "--jobs", jobs,
        cwd=fleet,
    )  # fmt: skip
    assert r.returncode == 1, r.stderr
    failed = [line for line in r.stderr.splitlines() if "FAILED" in line]
    assert len(failed) == 1
    assert "broken.csv" in failed[0] and ":301: expected 14 columns, got 3" in failed[0]
    assert "4 inputs: 3 ok, 1 failed; 9,000 samples" in r.stderr
    assert f"with {jobs} job" in r.stderr
    res = fleet / "res"
    assert not list(res.glob("broken*"))  # a failed input leaves no (partial) output
    for stem in ("a", "b", "c"):
        assert (res / f"{stem}.attitude.csv").is_file()
        assert (res / f"{stem}.csv").read_bytes() == RAW.read_bytes()  # the raw copy
    # the same bytes as a plain run of the graph on that input
    single = run_cli("run", "-q", "graph.yaml", "--set", f"sources.imu.path={RAW}", cwd=fleet)
    assert single.returncode == 0, single.stderr
    expected = (fleet / "out" / "x.attitude.csv").read_bytes()
    assert (res / "a.attitude.csv").read_bytes() == expected
    assert (res / "c.attitude.csv").read_bytes() == expected


def test_each_all_good_exits_0_and_set_still_applies(fleet):
    r = run_cli(
        "run", "graph.yaml", "--each", "logs/a.csv", "--each", "logs/b.csv", "--out-dir", "res",
        "--set", "stages.dcm_init.samples=10", "--jobs", "1",  # no pool: jobs are tested above
        cwd=fleet,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "2 inputs: 2 ok, 0 failed" in r.stderr
    first = (fleet / "res" / "a.attitude.csv").read_text().splitlines()
    assert first[9].split(",")[1] == "" and first[10].split(",")[1] != ""  # DCM0 at row 10


@pytest.mark.parametrize(
    ("graph", "args", "message"),
    [
        (GRAPH, ["--each", "nothing/*.csv", "--out-dir", "r"], "matches no file"),
        (GRAPH, ["--each", "logs/*.csv"], "needs --out-dir"),
        (GRAPH.replace("out/copy.csv", "out/copy.attitude.csv"), ["--each", "logs/*.csv", "--out-dir", "r"], "would both write"),
        (GRAPH.replace("stages:", "  imu2: {plugin: csv, path: in.csv}\nstages:")
         .replace("inputs: [imu], path: out/copy.csv", "inputs: [imu2], path: out/copy.csv"),
         ["--each", "logs/*.csv", "--out-dir", "r"], "exactly one file source"),
        (GRAPH.replace("preset: arduimu_v3}", "preset: arduimu_v3, typo: 1}", 1),
         ["--each", "logs/*.csv", "--out-dir", "r"], "unknown parameter 'typo'"),
    ],
    ids=["no-match", "no-out-dir", "same-suffix", "two-sources", "bad-graph"],
)  # fmt: skip
def test_each_binding_problems_are_usage_errors(fleet, graph, args, message):
    (fleet / "g2.yaml").write_text(graph)
    r = run_cli("run", "g2.yaml", *args, cwd=fleet)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr
    assert "FAILED" not in r.stderr  # refused before anything ran
    assert not (fleet / "r").exists()


def test_a_sink_without_a_file_is_refused(fleet):
    with pytest.raises(EachError, match="sink 'screen' writes no file"):
        plan_jobs(REPO / "examples" / "thesis.yaml", [str(fleet / "logs" / "*.csv")], fleet)


def test_two_inputs_with_the_same_stem_are_refused(fleet):
    shutil.copy(RAW, fleet / "logs" / "more" / "a.csv")
    with pytest.raises(EachError, match="same file name stem"):
        plan_jobs(fleet / "graph.yaml", [str(fleet / "logs" / "**" / "*.csv")], fleet / "r")


def test_the_unit_of_work_is_a_pure_picklable_function(fleet):
    jobs = plan_jobs(fleet / "graph.yaml", [str(fleet / "logs" / "*.csv")], fleet / "r")
    assert [j["input"].rsplit("/", 1)[-1] for j in jobs] == ["a.csv", "b.csv", "broken.csv"]
    job = pickle.loads(pickle.dumps(jobs[0]))
    assert json.loads(json.dumps(job)) == job
    result = run_job(**job)
    assert json.loads(json.dumps(result)) == result
    assert result["ok"] and result["samples"] == 3000 and result["error"] is None
    assert sorted(result["outputs"]) == [
        str(fleet / "r" / "a.attitude.csv"),
        str(fleet / "r" / "a.csv"),
    ]
    bad = run_job(**jobs[2])
    assert not bad["ok"] and "broken.csv:301" in bad["error"] and "\n" not in bad["error"]
