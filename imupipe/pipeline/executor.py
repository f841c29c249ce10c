"""Runs a built graph: batches flow from sources through stages to sinks.

Push model, single thread. Sources are pulled round-robin, one batch at a time;
each batch is pushed depth-first to the node's children. End of stream travels
along the same edges: a node finishes (``Stage.finish``) once every one of its
inputs has ended, and passes the end on. Whatever happens (a node error,
Ctrl-C), every sink is closed, so outputs are flushed and finalised, and every
source is closed.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from imupipe.errors import Interrupted, NodeError, SchemaMismatch
from imupipe.pipeline.batch import Batch, batch_mismatch
from imupipe.pipeline.build import BuiltGraph
from imupipe.pipeline.plugin import Sink, Stage
from imupipe.pipeline.progress import Progress

DEFAULT_BATCH_SIZE = 4096
log = logging.getLogger("imupipe.run")


@dataclass
class RunReport:
    samples: int = 0
    seconds: float = 0.0
    node_stats: dict[str, dict[str, Any]] = field(default_factory=dict)
    interrupted: bool = False


class Executor:
    def __init__(
        self,
        graph: BuiltGraph,
        *,
        batch_size: int = DEFAULT_BATCH_SIZE,
        progress: Progress | None = None,
        discard_on_error: bool = False,
    ):
        if batch_size < 1:
            raise ValueError("batch size must be at least 1")
        self.graph = graph
        self.batch_size = batch_size
        self.progress = progress
        self.discard_on_error = discard_on_error
        self._pending = {node_id: len(graph.spec.nodes[node_id].inputs) for node_id in graph.nodes}
        #: stages that get the input id with each batch (MultiInputStage)
        self._multi = {
            i for i, n in graph.nodes.items() if isinstance(n, Stage) and n.takes_input_ids()
        }

    def _expected_samples(self) -> int | None:
        """The sources' announced length (``total_hint``), if every one announces it."""
        total = 0
        for src in self.graph.sources().values():
            try:
                hint = src.total_hint()
            except Exception:  # a hint is only a hint
                hint = None
            if hint is None:
                return None
            total += int(hint)
        return total

    def run(self) -> RunReport:
        report = RunReport()
        start = time.perf_counter()
        error: BaseException | None = None
        try:
            # Long streams get the numba kernels from the first batch, short ones never
            # pay numba's start-up (``backend: auto``, see imupipe._jit).
            expected = self._expected_samples()
            for node in self.graph.nodes.values():
                node.ctx.expected_samples = expected
            for node_id, sink in self.graph.sinks().items():
                self._call(node_id, sink.open)
            self._pump(report)
        except KeyboardInterrupt:
            report.interrupted = True
        except BaseException as exc:
            error = exc
        finally:
            failed = error is not None or (report.interrupted and self.discard_on_error)
            close_error = self._close(
                discard=failed and self.discard_on_error, keep_only=error is not None
            )
            if self.progress is not None:
                self.progress.close()
            report.seconds = time.perf_counter() - start
            report.node_stats = {i: s for i, n in self.graph.nodes.items() if (s := n.stats())}
        failure = error or close_error
        if failure is None and report.interrupted:
            failure = _interrupted(self.discard_on_error)
        if failure is not None:
            with contextlib.suppress(AttributeError):
                failure.report = report  # the counters still matter after a failure
            raise failure
        return report

    def _pump(self, report: RunReport) -> None:
        """Pull every source to its end, pushing each batch down the graph; counts the
        samples in ``report`` as they go (so a run that fails or is interrupted reports
        what it read)."""
        streams: dict[str, Iterator[Batch]] = {
            node_id: iter(self._call(node_id, src.batches, self.batch_size))
            for node_id, src in self.graph.sources().items()
        }
        while streams:
            for node_id in list(streams):
                try:
                    batch = self._call(node_id, next, streams[node_id])
                except StopIteration:
                    del streams[node_id]
                    self._end(node_id)
                    continue
                self._check(node_id, batch)
                if len(batch):
                    report.samples += len(batch)
                    if self.progress is not None:
                        self.progress.advance(len(batch))
                    self._push(node_id, batch)

    def _push(self, from_id: str, batch: Batch) -> None:
        for child_id in self.graph.children[from_id]:
            node = self.graph.nodes[child_id]
            if isinstance(node, Stage):
                if child_id in self._multi:
                    out = self._call(child_id, node.process, batch, from_id)
                else:
                    out = self._call(child_id, node.process, batch)
                if out is not None and len(out):
                    self._check(child_id, out)
                    self._push(child_id, out)
            elif isinstance(node, Sink):
                self._call(child_id, node.write, batch, from_id)

    def _end(self, from_id: str) -> None:
        for child_id in self.graph.children[from_id]:
            self._pending[child_id] -= 1
            node = self.graph.nodes[child_id]
            if child_id in self._multi:  # one of several inputs ended
                out = self._call(child_id, node.input_ended, from_id)
                if out is not None and len(out):
                    self._push(child_id, out)
            if self._pending[child_id] > 0:
                continue
            if isinstance(node, Stage):
                out = self._call(child_id, node.finish)
                if out is not None and len(out):
                    self._check(child_id, out)
                    self._push(child_id, out)
                self._end(child_id)

    def _check(self, node_id: str, batch: Batch) -> None:
        """A batch must match the schema its node declared at build time, so that a
        plugin bug is reported at the plugin, not as a reshape error in a sink."""
        if not isinstance(batch, Batch):
            raise NodeError(node_id, TypeError(f"emitted a {type(batch).__name__}, not a Batch"))
        problem = batch_mismatch(batch, self.graph.schemas[node_id])
        if problem is not None:
            raise NodeError(
                node_id, SchemaMismatch(f"emitted a batch unlike its declared schema: {problem}")
            )

    def _call(self, node_id: str, fn, *args):
        try:
            return fn(*args)
        except (StopIteration, KeyboardInterrupt, NodeError):
            raise
        except Exception as exc:
            raise NodeError(node_id, exc) from exc

    def _close(self, *, discard: bool = False, keep_only: bool = False) -> BaseException | None:
        """Close every sink first (flush and finalise), then the other nodes.

        ``close`` is called on every node exactly once, even on nodes whose
        ``open`` never ran, so it must be safe in that state. With ``discard``
        (a failed or interrupted run of a job that must be all-or-nothing, like
        ``convert``) sinks get ``abort()`` instead; with ``keep_only`` (a failed
        run) ``fail()``: what was written stays under the temporary name and an
        earlier output under the final name is not replaced. The first error is kept
        and re-raised after everything was closed.
        """
        first: BaseException | None = None
        sinks = self.graph.sinks()
        for node_id in [*sinks, *(i for i in self.graph.nodes if i not in sinks)]:
            node = self.graph.nodes[node_id]
            try:
                if discard and node_id in sinks:
                    sinks[node_id].abort()
                elif keep_only and node_id in sinks:
                    sinks[node_id].fail()
                else:
                    node.close()
            except BaseException as exc:
                log.error("node '%s' failed to close: %s", node_id, exc)
                if first is None:
                    first = NodeError(node_id, exc)
        return first


def _interrupted(discarded: bool) -> Interrupted:
    """The error of an interrupted run, with the signal's exit code (128 + n)."""
    from imupipe import signals

    done = "the output was discarded" if discarded else "every sink was flushed and closed"
    exc = Interrupted(f"interrupted by {signals.name()}; {done}")
    exc.exit_code = signals.exit_code()
    return exc


def run_graph(
    graph: BuiltGraph,
    *,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: Progress | None = None,
    discard_on_error: bool = False,
) -> RunReport:
    """Run ``graph``. On an error, sinks keep what they wrote under its temporary name (a
    live recording must not lose data; an earlier output is not replaced) unless
    ``discard_on_error``; on Ctrl-C (SIGTERM, SIGHUP) they finish their outputs, unless
    ``discard_on_error`` (all or nothing, like ``convert``)."""
    return Executor(
        graph, batch_size=batch_size, progress=progress, discard_on_error=discard_on_error
    ).run()


__all__ = ["DEFAULT_BATCH_SIZE", "Executor", "RunReport", "run_graph"]
