"""Issue #2 acceptance: `imupipe validate` reports every problem at once, with positions."""

from __future__ import annotations

import re
import shutil

from tests.conftest import REPO

BROKEN = """\
imupipe: 1
sources:
  imu: {plugin: csv, path: data/synth-a.raw.csv}
stages:
  scale: {plugin: scael, inputs: [imu], preset: arduimu_v3}
  init: {plugin: dcm_init, inputs: [prop], samples: twenty}
  prop: {plugin: propagate, inputs: [init]}
  angles: {plugin: angles, inputs: [porp]}
sinks:
  out: {plugin: csv, inputs: [angles], path: out.csv}
"""


def test_validate_reports_typo_cycle_unknown_input_and_mistyped_parameter(cli, tmp_path):
    shutil.copytree(REPO / "examples" / "data", tmp_path / "data")
    (tmp_path / "g.yaml").write_text(BROKEN)
    r = cli("validate", "g.yaml", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    want = [
        (5, "unknown stage plugin 'scael' (did you mean 'scale'?)"),
        (6, "parameter 'samples'"),
        (7, "cycle"),
        (8, "unknown input 'porp' (did you mean 'prop'?)"),
    ]
    for line, text in want:
        hits = [x for x in lines if re.match(rf"^g\.yaml:{line}:\d+: ", x) and text in x]
        assert hits, f"line {line}: {text!r} not in:\n{r.stderr}"
    assert "problems found; nothing was run" in lines[-1]
    assert not (tmp_path / "out.csv").exists()


def test_validate_ok_and_schema(cli):
    r = cli("validate", str(REPO / "examples" / "thesis.yaml"), "--schema")
    assert r.returncode == 0, r.stderr
    assert "angles: accel [g], gyro [deg/s]" in r.stdout and "dcm [1], angles [deg], angles2 [deg]" in r.stdout
    assert "ok (9 nodes)" in r.stderr


def test_progress_line_when_enabled():
    import io

    from imupipe.pipeline.progress import Progress

    buf = io.StringIO()
    p = Progress(total=1000, stream=buf, enabled=True, interval=0)
    p.advance(500)
    p.close()
    assert "500/1,000 samples" in buf.getvalue() and "1,000" in buf.getvalue()
    quiet = io.StringIO()
    Progress(stream=quiet).advance(5)  # a StringIO is not a terminal: nothing drawn
    assert quiet.getvalue() == ""
