"""The three kinds of node a graph is made of, as base classes for plugins.

A plugin is a class with a ``name``, a one-line ``summary``, a ``Params`` model,
and (for stages and sinks) the fields and units it ``needs`` and ``adds``.
Built-ins and third-party plugins are written the same way and registered
through the same hook (see :mod:`imupipe.hookspecs`).

Life cycle, driven by :mod:`imupipe.pipeline.executor`:

* build time: ``__init__(params, ctx)``; ``Source.schema()``;
  ``Stage.negotiate(schema)`` (``MultiInputStage.negotiate({input_id: schema})``);
  ``Sink.accept(schemas)``. Nothing is read past
  headers and nothing is written.
* run time: ``Sink.open()``; ``Source.batches()`` → ``Stage.process(batch)``
  (``MultiInputStage.process(batch, input_id)``) → ``Sink.write(batch, input_id)``;
  at end of stream ``Stage.finish()``; always ``Sink.close()``
  and ``Source.close()``, also on error or Ctrl-C.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from imupipe.errors import SchemaMismatch
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import Params
from imupipe.pipeline.schema import Schema

Kind = Literal["source", "stage", "sink"]


@dataclass
class NodeContext:
    """What a node knows about its place in the graph: its id, the graph file and its
    folder (relative paths resolve against it), and the ids of its inputs."""

    node_id: str
    graph_file: Path | None = None
    base_dir: Path = field(default_factory=Path.cwd)
    inputs: tuple[str, ...] = ()
    #: the sources' announced length in samples (None: unknown), set by the executor
    #: before the run starts; e.g. for ``imupipe._jit.auto_backend(expected=...)``
    expected_samples: int | None = None
    #: the graph's ``description:`` (a live view shows it as metadata)
    graph_description: str = ""

    @property
    def log(self) -> logging.Logger:
        """A logger named ``imupipe.node.<id>``. The CLI prints info, warnings and errors
        on stderr, and debug messages only with ``imupipe --debug`` (it sets the level
        of the ``imupipe`` logger). Use a warning for anything a user must know (lost
        data, a fallback taken), info for a one-line summary, debug for details."""
        return logging.getLogger(f"imupipe.node.{self.node_id}")


class Plugin(ABC):
    """Common declaration of every plugin."""

    kind: ClassVar[Kind]
    name: ClassVar[str]
    summary: ClassVar[str] = ""
    Params: ClassVar[type[Params]] = Params
    #: field -> accepted units; an empty tuple accepts any unit.
    needs: ClassVar[Mapping[str, tuple[str, ...]]] = {}
    #: field -> unit of what the plugin adds (documentation; see ``negotiate``).
    adds: ClassVar[Mapping[str, str]] = {}

    def __init__(self, params: Params, ctx: NodeContext):
        self.params = params
        self.ctx = ctx

    def stats(self) -> dict[str, Any]:
        """Counters reported at the end of a run (and in ``RunReport``)."""
        return {}

    def close(self) -> None:  # noqa: B027 - optional hook, empty by default
        """Release resources; called exactly once, also after an error or Ctrl-C."""


def require_fields(schema: Schema, needs: Mapping[str, tuple[str, ...]], plugin: str) -> None:
    """Raise :class:`SchemaMismatch` unless ``schema`` has every needed field and unit."""
    for name, units in needs.items():
        f = schema.get(name)
        if f is None:
            have = ", ".join(schema.names) or "no fields"
            raise SchemaMismatch(
                f"plugin '{plugin}' needs field '{name}', which its input lacks (it has: {have})",
                field=name,
            )
        if units and f.unit not in units:
            raise SchemaMismatch(
                f"plugin '{plugin}' needs field '{name}' in {' or '.join(units)}, "
                f"but its input has it in {f.unit}",
                field=name,
            )


class Source(Plugin):
    """Yields batches in time order. Build step (``__init__``, :meth:`schema`: may read a
    header, nothing more) and running state (:meth:`batches`) are kept apart, so
    ``imupipe validate`` opens nothing for long."""

    kind: ClassVar[Kind] = "source"

    def input_paths(self) -> list[Path]:
        """Files this source reads (an output may never overwrite one of them)."""
        return []

    @abstractmethod
    def schema(self) -> Schema:
        """The schema of every batch this source will yield (may read a header)."""

    @abstractmethod
    def batches(self, batch_size: int) -> Iterator[Batch]:
        """Yield batches of at most ``batch_size`` samples, in time order."""

    def total_hint(self) -> int | None:
        """Expected sample count, if cheaply known (for the progress bar)."""
        return None


class Stage(Plugin):
    """A node with inputs and one output stream.

    The one-input form (``max_inputs = 1``, the default): ``negotiate(schema)`` and
    ``process(batch)``. A stage that takes several inputs subclasses
    :class:`MultiInputStage` instead, which gets the schemas and batches by input id.
    """

    kind: ClassVar[Kind] = "stage"
    #: How many inputs the stage takes; 1 is the one-input form (see MultiInputStage).
    max_inputs: ClassVar[int | None] = 1

    def required_fields(self) -> Mapping[str, tuple[str, ...]]:
        """What this instance needs; defaults to the class's ``needs``."""
        return self.needs

    def negotiate(self, schema: Schema) -> Schema:
        """Check the input schema and return the output schema (build time)."""
        require_fields(schema, self.required_fields(), self.name)
        return self.output_schema(schema)

    def output_schema(self, schema: Schema) -> Schema:
        return schema

    @abstractmethod
    def process(self, batch: Batch) -> Batch | None:
        """Transform one batch; may return None or fewer rows while buffering."""

    def finish(self) -> Batch | None:
        """End of stream: return whatever is still buffered."""
        return None

    @classmethod
    def takes_input_ids(cls) -> bool:
        """Does this stage get its input ids (the several-input form)?"""
        return issubclass(cls, MultiInputStage)


class MultiInputStage(Stage):
    """A stage with several inputs: it is told which input each schema and batch is from.

    Build time: ``negotiate(schemas)`` gets ``{input_id: schema}`` in the order of the
    node's ``inputs:`` list and returns the one output schema. Run time:
    ``process(batch, input_id)`` for every batch of every input, ``input_ended(input_id)``
    when one input's stream ends (the others may still run), ``finish()`` once all
    have ended. The input ids are also in ``ctx.inputs``.
    """

    #: At least one input; None means any number.
    max_inputs: ClassVar[int | None] = None
    #: At least this many inputs (checked when the graph is built).
    min_inputs: ClassVar[int] = 1

    def negotiate(self, schemas: Mapping[str, Schema]) -> Schema:  # type: ignore[override]
        """Check every input's schema and return the output schema (build time).

        The default checks ``required_fields()`` on every input and returns
        ``output_schema`` of the first one."""
        for schema in schemas.values():
            require_fields(schema, self.required_fields(), self.name)
        return self.output_schema(next(iter(schemas.values())))

    @abstractmethod
    def process(self, batch: Batch, input_id: str) -> Batch | None:  # type: ignore[override]
        """Take one batch from input ``input_id``; return output rows, None or fewer."""

    def input_ended(self, input_id: str) -> Batch | None:
        """Input ``input_id`` ended (others may continue): return rows now complete."""
        return None


class Sink(Plugin):
    """Consumes batches from one or more inputs. :meth:`close` is called exactly once
    whatever happens (success, error, Ctrl-C, SIGTERM) and must finish the output;
    :meth:`abort` replaces it when the run failed and must leave no output (as
    ``imupipe convert`` does). File sinks write to a temporary file and rename it on
    success, so a failed run never replaces an earlier good output."""

    kind: ClassVar[Kind] = "sink"
    #: How many inputs the sink takes; None means any number (at least one).
    max_inputs: ClassVar[int | None] = None

    def output_paths(self) -> list[Path]:
        """Files this sink writes (checked against every source's inputs)."""
        return []

    def accept(self, schemas: Mapping[str, Schema]) -> None:
        """Check the input schemas at build time (raise SchemaMismatch)."""
        for schema in schemas.values():
            require_fields(schema, self.needs, self.name)
        self.schemas = dict(schemas)

    def open(self) -> None:
        """Create outputs (run time, before the first batch)."""

    @abstractmethod
    def write(self, batch: Batch, input_id: str) -> None:
        """Consume one batch from input ``input_id``."""

    def abort(self) -> None:
        """The run failed and its output must not appear (``imupipe convert``): drop
        what was written. Default: keep it, like ``close``."""
        self.close()

    def fail(self) -> None:
        """The run failed (``imupipe run``/``record``): finish without replacing an
        earlier output under the final name; keep what was written under the temporary
        name and say where (docs/reliability.md). Default: ``close``."""
        self.close()
