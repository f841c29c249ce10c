"""Helpers for testing plugins inside a small graph.

    from imupipe.testing import run_yaml, make_registry

    def test_my_stage(tmp_path):
        result = run_yaml('''
            imupipe: 1
            sources: {imu: {plugin: memory, data: demo}}
            stages:  {x: {plugin: my_stage, inputs: [imu]}}
            sinks:   {out: {plugin: memory, inputs: [x]}}
        ''', tmp_path, registry=make_registry(my_plugin_module),
             data={"demo": batch})
        assert result.output("out").columns["my_field"].shape == (n, 3)

``memory`` is a source and a sink that exist only in test registries: the
source yields batches you hand it, and the sink keeps what reaches it. Nothing is
kept in module globals: each :func:`build_yaml` binds its ``data`` to a fresh copy of
the registry, and each memory sink keeps what it received on itself, so one test's
data can never reach another's.
"""

from __future__ import annotations

import textwrap
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from pydantic import Field as ParamField

from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import BuiltGraph, build_graph
from imupipe.pipeline.executor import RunReport, run_graph
from imupipe.pipeline.graph import load_graph
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Sink, Source
from imupipe.pipeline.schema import Field, Schema
from imupipe.registry import PluginInfo, Registry, build_registry, make_plugin_manager


class MemorySourceParams(Params):
    data: str = ParamField(description="name of the data set handed to run_yaml(data=...)")


class MemorySource(Source):
    name = "memory"
    summary = "Test source: yields batches handed to imupipe.testing.run_yaml"
    Params = MemorySourceParams
    #: data sets by name: (schema, batches); bound per build by :func:`build_yaml`
    datasets: Mapping[str, tuple[Schema, list[Batch]]] = {}

    def schema(self) -> Schema:
        if self.params.data not in self.datasets:
            raise ValueError(f"no test data named {self.params.data!r}")
        return self.datasets[self.params.data][0]

    def batches(self, batch_size: int) -> Iterator[Batch]:
        for batch in self.datasets[self.params.data][1]:
            for start in range(0, len(batch), batch_size):
                yield batch.slice(start, start + batch_size)


class MemorySink(Sink):
    name = "memory"
    summary = "Test sink: keeps every batch it receives"

    def open(self) -> None:
        self.received: list[tuple[str, Batch]] = []

    def write(self, batch: Batch, input_id: str) -> None:
        self.received.append((input_id, batch))


@hookimpl
def imupipe_register_plugins(register):
    register(MemorySource)
    register(MemorySink)


def make_registry(*modules: ModuleType, entry_points: bool = False) -> Registry:
    """A registry with the built-ins, the ``memory`` test plugins and ``modules``."""
    import sys

    pm, origins = make_plugin_manager(entry_points=entry_points)
    from imupipe.registry import Origin

    for module in (sys.modules[__name__], *modules):
        pm.register(module)
        origins[id(module)] = Origin("test", "0", module.__name__, False)
    return build_registry(pm, origins)


@dataclass
class Result:
    graph: BuiltGraph
    report: RunReport

    def received(self, sink_id: str) -> list[tuple[str, Batch]]:
        """(input id, batch) of every batch the memory sink ``sink_id`` received."""
        return list(getattr(self.graph.nodes[sink_id], "received", []))

    def output(self, sink_id: str) -> Batch:
        """Everything the memory sink ``sink_id`` received, as one batch."""
        batches = [b for _, b in self.received(sink_id)]
        if not batches:
            schema = self.graph.sinks()[sink_id].schemas
            return Batch.empty(next(iter(schema.values())))
        return Batch.concat(batches)


def build_yaml(
    text: str,
    tmp_path: Path,
    *,
    registry: Registry | None = None,
    data: Mapping[str, Batch] | None = None,
    overrides: list[str] | None = None,
    name: str = "graph.yaml",
) -> BuiltGraph:
    """Write ``text`` to ``tmp_path/name`` and build it (raises GraphError)."""
    registry = registry or make_registry()
    if data:
        registry = with_data(registry, data)
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return build_graph(load_graph(path, overrides), registry)


def with_data(registry: Registry, data: Mapping[str, Batch]) -> Registry:
    """A copy of ``registry`` whose ``memory`` source serves ``data`` (by name)."""
    info = registry.get("source", "memory")
    if info is None:
        raise ValueError("data= needs a registry made by imupipe.testing.make_registry")
    datasets = {key: (schema_of(batch), [batch]) for key, batch in data.items()}
    bound = type("MemorySource", (info.cls,), {"datasets": datasets})
    plugins = dict(registry.plugins)
    plugins[("source", "memory")] = PluginInfo(info.kind, info.name, bound, info.origin)
    return replace(registry, plugins=plugins)


def run_yaml(text: str, tmp_path: Path, *, batch_size: int = 4096, **kwargs: Any) -> Result:
    graph = build_yaml(text, tmp_path, **kwargs)
    return Result(graph, run_graph(graph, batch_size=batch_size))


def schema_of(batch: Batch, units: Mapping[str, str] | None = None) -> Schema:
    """A schema inferred from a batch; units default to canonical ones or '1'."""
    from imupipe.pipeline.schema import CANONICAL_FIELDS

    fields = []
    for name, col in batch.columns.items():
        unit = (units or {}).get(name)
        if unit is None:
            unit = CANONICAL_FIELDS[name][1][0] if name in CANONICAL_FIELDS else "1"
            if name in CANONICAL_FIELDS and col.dtype.kind == "f" and unit == "lsb":
                unit = CANONICAL_FIELDS[name][1][1]
        fields.append(Field(name, col.shape[1:], unit, col.dtype))
    return Schema(tuple(fields))


def make_batch(
    n: int,
    *,
    start_ns: int = 0,
    period_ns: int = 20_000_000,
    seed: int = 0,
    fields: Mapping[str, tuple[int, ...]] | None = None,
    integer: bool = False,
) -> Batch:
    """Random data for tests: ``fields`` maps name -> shape (default accel/gyro/mag (3,))."""
    rng = np.random.default_rng(seed)
    fields = fields or {"accel": (3,), "gyro": (3,), "mag": (3,)}
    cols = {}
    for name, shape in fields.items():
        if integer:
            cols[name] = rng.integers(-32768, 32768, (n, *shape)).astype(np.int64)
        else:
            cols[name] = rng.normal(size=(n, *shape))
    t = start_ns + np.arange(n, dtype=np.int64) * period_ns
    return Batch(t, cols)
