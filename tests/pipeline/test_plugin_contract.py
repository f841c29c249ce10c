"""A plugin that breaks its contract is reported at the plugin, by name: a batch unlike
the schema it declared, or an exception in a build-time method."""

from __future__ import annotations

import types

import numpy as np
import pytest

from imupipe.api import Batch, Field, Params, Schema, Stage, hookimpl
from imupipe.errors import GraphError, NodeError
from imupipe.testing import build_yaml, make_batch, make_registry, run_yaml


class WrongShape(Stage):
    """Declares accel as 4 values per row, emits 3 (a 4-column header over 3 values)."""

    name = "wrong_shape"
    summary = "test: emits a shape it did not declare"
    Params = Params

    def output_schema(self, schema: Schema) -> Schema:
        return schema.without(["accel"]).with_fields(Field("accel", (4,), "g"))

    def process(self, batch: Batch) -> Batch:
        return batch


class WrongLength(Stage):
    name = "wrong_length"
    summary = "test: emits a column shorter than t_ns"
    Params = Params

    def process(self, batch: Batch) -> Batch:
        return batch.with_columns({"accel": batch["accel"][:-1]})


class WrongDtype(Stage):
    name = "wrong_dtype"
    summary = "test: emits ints for a float field"
    Params = Params

    def process(self, batch: Batch) -> Batch:
        return batch.with_columns({"accel": batch["accel"].astype(np.int64)})


class Undeclared(Stage):
    name = "undeclared"
    summary = "test: emits a field it did not declare"
    Params = Params

    def process(self, batch: Batch) -> Batch:
        return batch.with_columns({"extra": np.zeros(len(batch))})


class SchemaBug(Stage):
    name = "schema_bug"
    summary = "test: output_schema raises"
    Params = Params

    def output_schema(self, schema: Schema) -> Schema:
        return {}["missing"]

    def process(self, batch: Batch) -> Batch:
        return batch


MODULE = types.ModuleType("contract_plugins")
MODULE.imupipe_register_plugins = hookimpl(
    lambda register: [
        register(c) for c in (WrongShape, WrongLength, WrongDtype, Undeclared, SchemaBug)
    ]
)

GRAPH = """
imupipe: 1
sources: {{imu: {{plugin: memory, data: d}}}}
stages: {{bad: {{plugin: {plugin}, inputs: [imu]}}}}
sinks: {{out: {{plugin: memory, inputs: [bad]}}}}
"""


@pytest.mark.parametrize(
    ("plugin", "says"),
    [
        ("wrong_shape", "field 'accel' has shape (3,) per row, declared (4,)"),
        ("wrong_length", "field 'accel' has 99 rows, t_ns has 100"),
        ("wrong_dtype", "field 'accel' has dtype int64, declared float64"),
        ("undeclared", "undeclared ['extra']"),
    ],
)
def test_a_batch_unlike_its_schema_is_an_error_at_the_plugin(tmp_path, plugin, says):
    with pytest.raises(NodeError) as info:
        run_yaml(
            GRAPH.format(plugin=plugin),
            tmp_path,
            registry=make_registry(MODULE),
            data={"d": make_batch(100)},
        )
    assert info.value.node_id == "bad"  # not the sink that would have choked on it
    assert "emitted a batch unlike its declared schema" in str(info.value)
    assert says in str(info.value)


def test_an_exception_in_output_schema_is_a_positioned_graph_error(tmp_path):
    with pytest.raises(GraphError) as info:
        build_yaml(
            GRAPH.format(plugin="schema_bug"),
            tmp_path,
            registry=make_registry(MODULE),
            data={"d": make_batch(5)},
        )
    (diag,) = info.value.diagnostics
    assert (diag.line, diag.column) == (4, 24)  # at `plugin: schema_bug`
    assert "stage 'bad': plugin 'schema_bug' failed in negotiate()/output_schema()" in str(diag)
    assert "KeyError: 'missing'" in str(diag)
    assert info.value.exit_code == 2


def test_validate_reports_an_output_schema_bug_with_exit_2(tmp_path, monkeypatch):
    """Through the CLI: a message, never a traceback (the plugin is graph-local)."""
    from typer.testing import CliRunner

    from imupipe.cli.app import app

    (tmp_path / "bug.py").write_text(
        "from imupipe.api import Params, Stage, hookimpl\n"
        "class Bug(Stage):\n"
        "    name = 'schema_bug'\n"
        "    summary = 'x'\n"
        "    Params = Params\n"
        "    def output_schema(self, schema):\n"
        "        raise AttributeError('oops')\n"
        "    def process(self, batch):\n"
        "        return batch\n"
        "@hookimpl\n"
        "def imupipe_register_plugins(register):\n"
        "    register(Bug)\n"
    )
    graph = tmp_path / "g.yaml"
    raw = tmp_path / "raw.csv"
    raw.write_text("t_ns,accel_x [g],accel_y [g],accel_z [g]\n0,0,0,1\n")
    graph.write_text(
        "imupipe: 1\nplugins: [bug.py]\n"
        f"sources: {{imu: {{plugin: csv, path: {raw}}}}}\n"
        "stages: {bad: {plugin: schema_bug, inputs: [imu]}}\n"
        "sinks: {out: {plugin: csv, inputs: [bad], path: out.csv}}\n"
    )
    result = CliRunner().invoke(app, ["validate", str(graph)])
    assert result.exit_code == 2
    assert "plugin 'schema_bug' failed in negotiate()/output_schema(): AttributeError: oops" in (
        result.output
    )
    assert "Traceback" not in result.output
