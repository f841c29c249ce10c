"""The ``join`` stage and multi-input stages: synthetic streams with known offsets and
rates (exact for hold/nearest, 1e-12 for linear), max_gap, batch-size independence,
build-time refusals, a stalled input (clear error, bounded memory), a third-party
two-input stage written against the public API."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from types import ModuleType

import numpy as np
import pytest

from imupipe import api
from imupipe.errors import DataError, GraphError, NodeError
from imupipe.pipeline.batch import Batch
from imupipe.testing import make_registry, run_yaml
from tests.conftest import REPO

MS = 1_000_000


def stream(n: int, start_ns: int, period_ns: int, name: str, slope: float) -> Batch:
    """A 3-vector field that is a linear function of time (value = slope * t_s + k)."""
    t = start_ns + np.arange(n, dtype=np.int64) * period_ns
    ts = t / 1e9
    return Batch(t, {name: np.stack([slope * ts, -slope * ts + 1, 2 * slope * ts + 3], axis=1)})


def join_graph(params: str = "", inputs: str = "[a, b]") -> str:
    return f"""
    imupipe: 1
    sources:
      a: {{plugin: memory, data: a}}
      b: {{plugin: memory, data: b}}
    stages:
      j: {{plugin: join, inputs: {inputs}{", " + params if params else ""}}}
    sinks:
      out: {{plugin: memory, inputs: [j]}}
    """


A = stream(1000, 0, 10 * MS, "accel", 1.0)  # 100 Hz from 0
B = stream(270, 3 * MS, 37 * MS, "gyro", 2.0)  # 27 Hz, 3 ms late


def expected_index(t_out, t_src, method):
    prev = np.searchsorted(t_src, t_out, side="right") - 1
    if method == "hold":
        return prev, prev >= 0
    nxt = np.searchsorted(t_src, t_out, side="left")
    d_prev = np.where(prev >= 0, t_out - t_src[np.clip(prev, 0, None)], np.iinfo(np.int64).max)
    d_next = np.where(
        nxt < len(t_src), t_src[np.clip(nxt, None, len(t_src) - 1)] - t_out, np.iinfo(np.int64).max
    )
    return np.where(d_next < d_prev, nxt, prev), (prev >= 0) | (nxt < len(t_src))


@pytest.mark.parametrize("method", ["hold", "nearest"])
@pytest.mark.parametrize("batch_size", [1, 7, 4096])
def test_hold_and_nearest_are_exact(tmp_path, method, batch_size):
    res = run_yaml(
        join_graph(f"method: {method}"), tmp_path, data={"a": A, "b": B}, batch_size=batch_size
    )
    out = res.output("out")
    assert np.array_equal(out.t_ns, A.t_ns)
    assert np.array_equal(out["accel"], A["accel"])
    idx, ok = expected_index(A.t_ns, B.t_ns, method)
    mask = out.mask("gyro")
    assert np.array_equal(np.ones(len(ok), bool) if mask is None else mask, ok)
    assert np.array_equal(out["gyro"][ok], B["gyro"][idx[ok]])
    if method == "hold":
        assert not ok[0]  # a has samples before b's first one: masked


@pytest.mark.parametrize("batch_size", [3, 4096])
def test_linear_is_exact_to_1e_12(tmp_path, batch_size):
    res = run_yaml(
        join_graph("method: linear"), tmp_path, data={"a": A, "b": B}, batch_size=batch_size
    )
    out = res.output("out")
    inside = (A.t_ns >= B.t_ns[0]) & (A.t_ns <= B.t_ns[-1])
    assert np.array_equal(out.mask("gyro"), inside)
    ts = A.t_ns[inside] / 1e9
    truth = np.stack([2 * ts, -2 * ts + 1, 4 * ts + 3], axis=1)
    got = out["gyro"][inside]
    assert np.all(np.abs(got - truth) <= 1e-12 * np.maximum(np.abs(truth), 1e-300))


def test_rate_of_the_other_input_and_max_gap(tmp_path):
    # b gives the rows; a (100 Hz) held with max_gap 5 ms: rows 3 ms after a sample keep it,
    # rows later than 5 ms after the last a sample are masked
    res = run_yaml(
        join_graph("rate: b, method: hold, max_gap: 0.005"), tmp_path, data={"a": A, "b": B}
    )
    out = res.output("out")
    assert np.array_equal(out.t_ns, B.t_ns)
    assert out.columns.keys() == {"gyro", "accel"}
    idx, ok = expected_index(B.t_ns, A.t_ns, "hold")
    ok &= (B.t_ns - A.t_ns[idx]) <= 5 * MS
    assert np.array_equal(out.mask("accel"), ok) and not ok.all()
    assert np.array_equal(out["accel"][ok], A["accel"][idx[ok]])
    assert res.report.node_stats["j"]["accel_masked"] == int((~ok).sum())


def test_per_input_method_and_gap_with_three_inputs(tmp_path):
    temp_t = np.arange(0, 10_000 * MS, 1000 * MS, dtype=np.int64)  # 1 Hz
    temp = Batch(temp_t, {"temp": 20 + temp_t / 1e9})
    text = """
    imupipe: 1
    sources:
      a: {plugin: memory, data: a}
      b: {plugin: memory, data: b}
      t: {plugin: memory, data: t}
    stages:
      j:
        plugin: join
        inputs: [a, b, t]
        methods: {b: nearest, t: linear}
        max_gaps: {b: 0.02}
    sinks:
      out: {plugin: memory, inputs: [j]}
    """
    out = run_yaml(text, tmp_path, data={"a": A, "b": B, "t": temp}).output("out")
    truth = 20 + A.t_ns / 1e9
    ok = A.t_ns <= temp_t[-1]
    assert np.array_equal(out.mask("temp"), ok)
    assert np.allclose(out["temp"][ok], truth[ok], rtol=1e-12, atol=0)
    idx, near_ok = expected_index(A.t_ns, B.t_ns, "nearest")
    near_ok &= np.abs(B.t_ns[idx] - A.t_ns) <= 20 * MS
    assert np.array_equal(out.mask("gyro"), near_ok)


def test_build_time_refusals(tmp_path):
    a2 = stream(10, 0, MS, "accel", 1.0)
    with pytest.raises(GraphError, match="both have field 'accel'"):
        run_yaml(join_graph(), tmp_path, data={"a": A, "b": a2})
    # choosing fields resolves it
    out = run_yaml(join_graph("fields: {b: []}"), tmp_path, data={"a": A, "b": a2}).output("out")
    assert list(out.columns) == ["accel"]
    ints = Batch(B.t_ns, {"gyro": np.zeros((len(B), 3), np.int64)})
    with pytest.raises(GraphError, match="linear interpolation of the integer field 'gyro'"):
        run_yaml(join_graph("method: linear"), tmp_path, data={"a": A, "b": ints})
    with pytest.raises(GraphError, match="rate: 'c' is not an input"):
        run_yaml(join_graph("rate: c"), tmp_path, data={"a": A, "b": B})
    with pytest.raises(GraphError, match="takes at least 2 inputs, got 1"):
        run_yaml(join_graph(inputs="[a]"), tmp_path, data={"a": A, "b": B})


def test_input_going_back_in_time_is_a_data_error(tmp_path):
    back = Batch(B.t_ns[::-1].copy(), {"gyro": B["gyro"]})
    with pytest.raises(NodeError, match="input 'b' goes back in time"):
        run_yaml(join_graph(), tmp_path, data={"a": A, "b": back})


def test_stalled_input_stops_the_run_naming_it(tmp_path):
    # b's clock is a day ahead: every row of b waits for a, which never gets there
    late = stream(5000, 86_400 * 10**9, MS, "gyro", 1.0)
    early = stream(100_000, 0, MS, "accel", 1.0)
    with pytest.raises(NodeError) as info:
        run_yaml(
            join_graph("max_buffer: 1000"), tmp_path, data={"a": early, "b": late}, batch_size=512
        )
    assert isinstance(info.value.__cause__, DataError)
    msg = str(info.value)
    assert "input 'a' stalled at t_ns" in msg and "rows of input 'b'" in msg
    assert "max_buffer (1,000)" in msg


STALL_SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from collections.abc import Iterator
    import numpy as np
    from types import ModuleType
    from imupipe.api import Batch, Field, FLOAT, Params, Schema, Source, hookimpl
    from imupipe.errors import NodeError
    from imupipe.pipeline.build import build_graph
    from imupipe.pipeline.executor import run_graph
    from imupipe.pipeline.graph import load_graph
    from imupipe.testing import make_registry

    class GenParams(Params):
        start_s: float = 0.0
        field: str = "accel"
        silent: bool = False

    class Gen(Source):
        '''Endless 1 kHz stream (or, silent, one that never yields a sample).'''
        name = "gen"
        Params = GenParams
        def schema(self):
            return Schema((Field(self.params.field, (3,), "1", FLOAT),))
        def batches(self, batch_size) -> Iterator[Batch]:
            k = 0
            while True:
                if self.params.silent:
                    yield Batch(np.empty(0, np.int64), {self.params.field: np.empty((0, 3))})
                    continue
                t = int(self.params.start_s * 1e9) + (k + np.arange(batch_size)) * 1_000_000
                k += batch_size
                yield Batch(t.astype(np.int64), {self.params.field: np.ones((batch_size, 3))})

    mod = ModuleType("gen_plugin")
    mod.imupipe_register_plugins = hookimpl(lambda register: register(Gen))
    path = sys.argv[1]
    built = build_graph(load_graph(path), make_registry(mod))
    try:
        run_graph(built, batch_size=4096)
    except NodeError as exc:
        print("ERROR:", exc)
    # VmHWM, this process's own peak (ru_maxrss would start from pytest's, the parent's)
    status = Path("/proc/self/status").read_text().splitlines()
    print("MAXRSS_KB:", next(x for x in status if x.startswith("VmHWM:")).split()[1])
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
@pytest.mark.parametrize("b", ["{plugin: gen, field: gyro, start_s: 1000000}",
                               "{plugin: gen, field: gyro, silent: true}"])  # fmt: skip
def test_stalled_endless_input_has_bounded_memory(tmp_path, b):
    script = tmp_path / "stall.py"
    script.write_text(STALL_SCRIPT)
    g = tmp_path / "g.yaml"
    g.write_text(
        textwrap.dedent(
            f"""
            imupipe: 1
            sources:
              a: {{plugin: gen}}
              b: {b}
            stages:
              j: {{plugin: join, inputs: [a, b]}}
            sinks:
              out: {{plugin: memory, inputs: [j]}}
            """
        )
    )
    proc = subprocess.run(
        [sys.executable, str(script), str(g)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    lines = dict(line.split(": ", 1) for line in proc.stdout.splitlines() if ": " in line)
    assert "stalled" in lines["ERROR"] and "max_buffer (1,000,000)" in lines["ERROR"]
    stalled = "a" if "start_s" in b else "b"
    assert f"input '{stalled}' stalled" in lines["ERROR"]
    # 1,000,000 waiting rows of 32 bytes, with copies: far below what never stopping needs
    assert int(lines["MAXRSS_KB"]) < 700_000


# ----------------------------------------------------------------- a third-party stage


class DifferenceParams(api.Params):
    pass


class Difference(api.MultiInputStage):
    """Third-party style: two inputs, public API only; remembers the input ids it saw."""

    name = "difference"
    summary = "test: per input, row counts"
    Params = DifferenceParams
    max_inputs = 2
    min_inputs = 2
    seen: list[str] = []

    def negotiate(self, schemas):
        assert list(schemas) == list(self.ctx.inputs)
        self.first = next(iter(schemas))
        fields = tuple(f for s in schemas.values() for f in s.fields)
        return api.Schema(fields[:1])

    def process(self, batch, input_id):
        Difference.seen.append(input_id)
        if input_id == self.first:
            return batch.select([next(iter(batch.columns))])
        return None

    def input_ended(self, input_id):
        Difference.seen.append(f"end:{input_id}")
        return None


def _module() -> ModuleType:
    mod = ModuleType("thirdparty_difference")

    @api.hookimpl
    def imupipe_register_plugins(register):
        register(Difference)

    mod.imupipe_register_plugins = imupipe_register_plugins
    return mod


def test_third_party_two_input_stage_gets_input_ids(tmp_path):
    Difference.seen = []
    text = join_graph().replace("plugin: join", "plugin: difference")
    res = run_yaml(text, tmp_path, data={"a": A, "b": B}, registry=make_registry(_module()))
    out = res.output("out")
    assert np.array_equal(out.t_ns, A.t_ns)
    assert set(Difference.seen) == {"a", "b", "end:a", "end:b"}
    assert Difference.seen.count("a") >= 1 and Difference.seen.count("b") >= 1


def test_one_input_stage_given_two_inputs_is_a_clear_build_error(tmp_path):
    class Old(api.Stage):
        name = "old"
        max_inputs = 2  # today's API: one-input process(batch)

        def process(self, batch):
            return batch

    mod = ModuleType("old_stage")
    mod.imupipe_register_plugins = api.hookimpl(lambda register: register(Old))
    text = join_graph().replace("plugin: join", "plugin: old")
    with pytest.raises(
        GraphError, match=r"one-input Stage .* subclasses imupipe\.api\.MultiInputStage"
    ):
        run_yaml(text, tmp_path, data={"a": A, "b": B}, registry=make_registry(mod))
