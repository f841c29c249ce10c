"""The validation matrix: every kind of graph error, with its line and column."""

from __future__ import annotations

import re

import pytest

from imupipe.errors import GraphError
from imupipe.testing import build_yaml, make_batch, make_registry
from tests.pipeline import testplugins

REG = make_registry(testplugins)
DATA = {"d": make_batch(10)}


def problems(text: str, tmp_path, **kw) -> list[str]:
    with pytest.raises(GraphError) as info:
        build_yaml(text, tmp_path, registry=REG, **{"data": DATA, **kw})
    return [str(d) for d in info.value.diagnostics]


def one(text: str, tmp_path, pattern: str, line: int, at: str | None = None, **kw) -> str:
    """The problem matching ``pattern``; it must point at ``line`` and at the token ``at``."""
    found = problems(text, tmp_path, **kw)
    column = text.splitlines()[line - 1].index(at) + 1 if at is not None else None
    hits = [p for p in found if re.search(pattern, p)]
    assert hits, f"no problem matching {pattern!r} in {found}"
    m = re.match(r"^(.*?):(\d+):(\d+): ", hits[0])
    assert m, hits[0]
    assert int(m.group(2)) == line, hits[0]
    if column is not None:
        assert int(m.group(3)) == column, hits[0]
    assert m.group(1).endswith("graph.yaml")
    return hits[0]


GOOD = """\
imupipe: 1
sources:
  imu: {plugin: memory, data: d}
stages:
  t: {plugin: times, inputs: [imu], factor: 2}
sinks:
  out: {plugin: memory, inputs: [t]}
"""


def test_good_graph_builds(tmp_path):
    g = build_yaml(GOOD, tmp_path, registry=REG, data=DATA)
    assert g.order == ["imu", "t", "out"]
    assert g.schemas["t"].names == ["accel", "gyro", "mag"]


def test_yaml_syntax_error(tmp_path):
    one("imupipe: 1\nsources:\n  imu: {plugin: memory\n", tmp_path, "YAML syntax error", 4)


def test_unknown_top_level_key_with_suggestion(tmp_path):
    msg = one(GOOD + "stagse: {}\n", tmp_path, "unknown top-level key", 8, "stagse")
    assert "did you mean 'stages'" in msg


def test_missing_version(tmp_path):
    one(GOOD.replace("imupipe: 1\n", ""), tmp_path, "missing 'imupipe: 1'", 1)


def test_wrong_version(tmp_path):
    one(
        GOOD.replace("imupipe: 1", "imupipe: 7"),
        tmp_path,
        "unsupported graph format version",
        1,
        "7",
    )


def test_unknown_plugin_did_you_mean(tmp_path):
    msg = one(
        GOOD.replace("plugin: times", "plugin: tims"), tmp_path, "unknown stage plugin", 5, "tims"
    )
    assert "did you mean 'times'" in msg


def test_plugin_of_another_kind(tmp_path):
    text = GOOD.replace("plugin: times, inputs: [imu], factor: 2", "plugin: memory, inputs: [imu]")
    msg = one(text, tmp_path, "unknown stage plugin 'memory'", 5)
    assert "is a source and a sink plugin" in msg


def test_unknown_parameter_did_you_mean(tmp_path):
    msg = one(
        GOOD.replace("factor: 2", "factor: 2, nots: y"), tmp_path, "unknown parameter", 5, "nots"
    )
    assert "'nots'" in msg and "did you mean 'note'" in msg


def test_missing_parameter(tmp_path):
    one(GOOD.replace(", factor: 2", ""), tmp_path, "missing required parameter 'factor'", 5, "t:")


def test_mistyped_parameter(tmp_path):
    msg = one(GOOD.replace("factor: 2", "factor: two"), tmp_path, "parameter 'factor'", 5, "two")
    assert "'two'" in msg


def test_duplicate_ids(tmp_path):
    text = GOOD.replace("sinks:\n", "sinks:\n  t: {plugin: memory, inputs: [imu]}\n")
    msg = one(text, tmp_path, "duplicate node id 't'", 7, "t:")
    assert "line 5" in msg


def test_unknown_input_did_you_mean(tmp_path):
    msg = one(GOOD.replace("inputs: [t]", "inputs: [tt]"), tmp_path, "unknown input 'tt'", 7, "tt")
    assert "did you mean 't'" in msg


def test_missing_inputs(tmp_path):
    one(GOOD.replace(", inputs: [t]", ""), tmp_path, "missing 'inputs'", 7, "out")


def test_source_with_inputs(tmp_path):
    one(GOOD.replace("data: d}", "data: d, inputs: [t]}"), tmp_path, "a source takes no inputs", 3)


def test_cycle(tmp_path):
    text = GOOD.replace(
        "  t: {plugin: times, inputs: [imu], factor: 2}\n",
        "  t: {plugin: times, inputs: [u], factor: 2}\n  u: {plugin: times, inputs: [t], factor: 3}\n",
    )
    msg = one(text, tmp_path, ": cycle ", 6)
    assert "t -> u -> t" in msg or "u -> t -> u" in msg


def test_node_reaching_no_sink(tmp_path):
    text = GOOD.replace("stages:\n", "stages:\n  lost: {plugin: times, inputs: [imu], factor: 1}\n")
    one(text, tmp_path, "stage 'lost': reaches no sink", 5, "lost")


def test_schema_unit_mismatch_names_both_nodes_field_and_units(tmp_path):
    text = GOOD.replace("plugin: times, inputs: [imu], factor: 2", "plugin: needs_g, inputs: [imu]")
    # The memory data is float accel, which schema_of labels 'g'; relabel it lsb via --set-free path:
    from imupipe.pipeline.batch import Batch

    raw = make_batch(5, integer=True)
    msg = one(
        text,
        tmp_path,
        "needs field 'accel' in g or m/s\\^2",
        5,
        "imu]",
        data={"d": Batch(raw.t_ns, raw.columns)},
    )
    assert "stage 't'" in msg and "'imu'" in msg and "lsb" in msg


def test_missing_field(tmp_path):
    text = GOOD.replace("plugin: times, inputs: [imu], factor: 2", "plugin: needs_g, inputs: [imu]")
    b = make_batch(5, fields={"gyro": (3,)})
    msg = one(text, tmp_path, "needs field 'accel'", 5, data={"d": b})
    assert "lacks" in msg


def test_everything_reported_at_once(tmp_path):
    text = """\
imupipe: 1
sources:
  imu: {plugin: memory, data: d}
stages:
  a: {plugin: tims, inputs: [imu]}
  b: {plugin: times, inputs: [c], factor: 1}
  c: {plugin: times, inputs: [b], factor: 1}
  d: {plugin: times, inputs: [imu], factor: lots}
sinks:
  out: {plugin: memory, inputs: [a, b, d, ghost]}
"""
    found = problems(text, tmp_path)
    joined = "\n".join(found)
    assert ":5:" in joined and "unknown stage plugin 'tims'" in joined
    assert re.search(r":[67]:\d+: .*: cycle (b -> c -> b|c -> b -> c)", joined)
    assert re.search(r":8:\d+: .*parameter 'factor'", joined)
    assert re.search(r":10:\d+: .*unknown input 'ghost'", joined)
    lines = [int(p.split(":")[1]) for p in found]
    assert lines == sorted(lines)


def test_set_override(tmp_path):
    g = build_yaml(GOOD, tmp_path, registry=REG, data=DATA, overrides=["stages.t.factor=5"])
    assert g.nodes["t"].params.factor == 5.0


def test_set_override_bad_value_is_reported(tmp_path):
    msg = problems(GOOD, tmp_path, overrides=["stages.t.factor=abc"])
    assert any("parameter 'factor'" in m for m in msg)


def test_set_override_unknown_node(tmp_path):
    msg = problems(GOOD, tmp_path, overrides=["stages.tt.factor=1"])
    assert any("no node 'tt' in stages" in m and "did you mean 't'" in m for m in msg)
