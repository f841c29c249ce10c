"""The executor: fan-out, end of stream, batch sizes, node errors, closing sinks."""

from __future__ import annotations

import numpy as np
import pytest

from imupipe.errors import Interrupted, NodeError
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.executor import run_graph
from imupipe.pipeline.plugin import Source
from imupipe.testing import build_yaml, make_batch, make_registry, run_yaml
from tests.pipeline import testplugins

REG = make_registry(testplugins)


def test_fan_out_delivers_the_same_data_to_every_branch(tmp_path):
    b = make_batch(1000)
    result = run_yaml(
        """
        imupipe: 1
        sources: {imu: {plugin: memory, data: d}}
        stages:
          double: {plugin: times, inputs: [imu], factor: 2}
          triple: {plugin: times, inputs: [imu], factor: 3}
        sinks:
          a: {plugin: memory, inputs: [double]}
          b: {plugin: memory, inputs: [triple]}
          raw: {plugin: memory, inputs: [imu]}
        """,
        tmp_path,
        registry=REG,
        data={"d": b},
        batch_size=64,
    )
    assert result.report.samples == 1000
    np.testing.assert_array_equal(result.output("a")["accel"], b["accel"] * 2)
    np.testing.assert_array_equal(result.output("b")["accel"], b["accel"] * 3)
    np.testing.assert_array_equal(result.output("raw")["accel"], b["accel"])


def test_batches_respect_batch_size(tmp_path):

    r = run_yaml(
        """
        imupipe: 1
        sources: {imu: {plugin: memory, data: d}}
        sinks: {out: {plugin: memory, inputs: [imu]}}
        """,
        tmp_path,
        registry=REG,
        data={"d": make_batch(1000)},
        batch_size=100,
    )
    sizes = [len(b) for _, b in r.received("out")]
    assert sizes == [100] * 10


def test_end_of_stream_flushes_buffering_stages(tmp_path):
    b = make_batch(777)
    result = run_yaml(
        """
        imupipe: 1
        sources: {imu: {plugin: memory, data: d}}
        stages: {h: {plugin: hoard, inputs: [imu]}, t: {plugin: times, inputs: [h], factor: 1}}
        sinks: {out: {plugin: memory, inputs: [t]}}
        """,
        tmp_path,
        registry=REG,
        data={"d": b},
        batch_size=50,
    )
    np.testing.assert_array_equal(result.output("out").t_ns, b.t_ns)


def test_node_error_names_the_node_and_closes_sinks(tmp_path):
    text = """
        imupipe: 1
        sources: {imu: {plugin: memory, data: d}}
        stages: {bad: {plugin: explode, inputs: [imu]}}
        sinks: {out: {plugin: csv, inputs: [bad], path: out.csv}}
        """
    graph = build_yaml(text, tmp_path, registry=REG, data={"d": make_batch(300)})
    with pytest.raises(NodeError) as info:
        run_graph(graph, batch_size=100)
    assert info.value.node_id == "bad"
    assert "node 'bad'" in str(info.value) and "boom" in str(info.value)
    # The sink was closed: the first batch that got through is on disk, complete, but
    # under the temporary name (a failed run never takes the final name).
    assert not (tmp_path / "out.csv").exists()
    (kept,) = tmp_path.glob(".out.csv.*.part")
    assert graph.nodes["out"].stats()["kept_in"] == str(kept)
    lines = kept.read_text().splitlines()
    assert len(lines) == 1 + 100
    # the report still counts what was read before the failure (the run summary shows it)
    assert info.value.report.samples == 200


def test_a_failed_run_never_replaces_the_earlier_output(tmp_path):
    """docs/reliability.md: node error -> the earlier good file stays, byte for byte."""
    text = """
        imupipe: 1
        sources: {imu: {plugin: memory, data: d}}
        stages: {bad: {plugin: explode, inputs: [imu]}}
        sinks: {out: {plugin: csv, inputs: [bad], path: out.csv}}
        """
    good = b"t_ns,accel_x [g]\n1,2\n" * 1000
    (tmp_path / "out.csv").write_bytes(good)
    graph = build_yaml(text, tmp_path, registry=REG, data={"d": make_batch(300)})
    with pytest.raises(NodeError):
        run_graph(graph, batch_size=100)
    assert (tmp_path / "out.csv").read_bytes() == good


class Interrupting(Source):
    name = "interrupting"

    def schema(self):
        from imupipe.testing import schema_of

        return schema_of(make_batch(1))

    def batches(self, batch_size):
        yield make_batch(10)
        yield make_batch(10, start_ns=10 * 20_000_000)
        raise KeyboardInterrupt


def test_ctrl_c_flushes_and_closes_every_sink(tmp_path):
    import types

    from imupipe.hookspecs import hookimpl

    mod = types.ModuleType("interrupting_plugin")
    mod.imupipe_register_plugins = hookimpl(lambda register: register(Interrupting))
    reg = make_registry(mod)
    graph = build_yaml(
        """
        imupipe: 1
        sources: {imu: {plugin: interrupting}}
        sinks:
          a: {plugin: csv, inputs: [imu], path: a.csv}
          b: {plugin: csv, inputs: [imu], path: b.csv}
        """,
        tmp_path,
        registry=reg,
    )
    with pytest.raises(Interrupted) as info:
        run_graph(graph)
    assert info.value.exit_code == 130
    for name in ("a.csv", "b.csv"):
        assert len((tmp_path / name).read_text().splitlines()) == 21
    assert not list(tmp_path.glob(".*.part"))


def test_batch_concat_and_masks():
    a = Batch(np.arange(2), {"x": np.ones((2, 3))}, {"x": np.array([False, True])})
    b = Batch(np.arange(2, 4), {"x": np.zeros((2, 3))})
    c = Batch.concat([a, b])
    assert c.mask("x").tolist() == [False, True, True, True]
    assert c.slice(1, 3).mask("x").tolist() == [True, True]
