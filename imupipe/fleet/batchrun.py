"""One graph over many inputs: ``imupipe run GRAPH --each 'logs/*.mcap' --out-dir out/``.

The unit of work is :func:`run_job`, a pure function of plain, picklable values (the
graph file, the input, the path bindings and ``--set`` overrides) returning a plain
dict: a local process pool (:func:`run_jobs`) runs it here, and a distributed engine
(Ray, Dask; docs/scaling.md) can run the very same function elsewhere.

Binding rule (:func:`plan_jobs`), for each input file ``IN``:

* the graph's single **file source** (the one source whose plugin has a ``path``
  parameter) reads ``IN``;
* every **sink** writes ``OUT_DIR/<stem of IN><suffixes of the sink's own file name>``,
  the suffixes being everything from the first dot of the sink's ``path`` as the graph
  (or ``--set``) gives it: ``path: out/orientation.csv`` → ``OUT_DIR/flight-7.csv``,
  ``path: out/x.attitude.mcap`` → ``OUT_DIR/flight-7.attitude.mcap``.

Inputs and the output folder may be URLs (``s3://``, ``gs://``, ``memory://``, ...):
see :mod:`imupipe.fleet`, which also runs the jobs on a process pool or a Dask cluster.

Each input's failure is one line and does not stop the others; a failed input leaves no
output (a partial file named like a good one would pass for it).

Every problem with the binding is reported before anything runs (exit code 2): no file
source or several, a sink that writes no file, two sinks or two inputs that would write
the same output, a pattern that matches nothing.
"""

from __future__ import annotations

import copy
import os
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

from imupipe.errors import ConfigError, GraphError, ImupipeError

__all__ = ["EachError", "failed_result", "plan_jobs", "run_job", "run_jobs", "summarise"]


class EachError(ConfigError):
    """A graph or a set of inputs that ``--each`` cannot bind (exit code 2)."""


def expand_inputs(patterns: Iterable[str]) -> list[str]:
    """The files matching the glob patterns (``**`` recurses; paths or fsspec URLs),
    sorted, without repeats: resolved local paths, or URLs."""
    from imupipe.fleet.locations import expand

    return [f.url for f in expand(list(patterns))]


def _suffixes(name: str) -> str:
    """Everything from the first dot of a file name (``x.attitude.csv`` → ``.attitude.csv``),
    a leading dot of a hidden file aside."""
    stripped = name.lstrip(".")
    dot = stripped.find(".")
    return stripped[dot:] if dot >= 0 else ""


def plan_jobs(
    graph: str | Path,
    patterns: Sequence[str],
    out_dir: str | Path,
    overrides: Sequence[str] = (),
    *,
    batch_size: int | None = None,
    inputs: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """One job (keyword arguments of :func:`run_job`) per input matched by ``patterns``
    (or per input of ``inputs``, already expanded by :func:`expand_inputs`).

    Raises :class:`EachError` (or :class:`GraphError` for the graph itself) if the
    graph cannot be bound as described in the module docstring."""
    from imupipe.pipeline.graph import load_graph
    from imupipe.registry import load_registry

    spec = load_graph(graph, list(overrides))
    registry = load_registry()

    def has_path(kind: str, plugin: str | None) -> bool:
        info = registry.get(kind, plugin) if plugin else None
        return info is not None and "path" in info.cls.Params.model_fields

    sources = [n for n in spec.of_kind("source") if has_path("source", n.plugin)]
    if len(sources) != 1:
        what = ", ".join(f"'{n.id}'" for n in sources) or "none"
        raise EachError(
            f"--each needs a graph with exactly one file source (a source with a 'path'), "
            f"this one has {len(sources)} ({what})"
        )
    (source,) = sources
    sinks: list[tuple[str, str]] = []
    for n in spec.of_kind("sink"):
        path = n.params.get("path") if has_path("sink", n.plugin) else None
        if not path:
            raise EachError(
                f"sink '{n.id}' writes no file (no 'path'); with --each every sink must "
                "write one, named after the input"
            )
        sinks.append((n.id, _suffixes(Path(str(path)).name)))
    by_suffix: dict[str, str] = {}
    for sink_id, suffix in sinks:
        if suffix in by_suffix:
            raise EachError(
                f"sinks '{by_suffix[suffix]}' and '{sink_id}' would both write "
                f"<input stem>{suffix}; give their paths different suffixes, e.g. "
                f"x.a{suffix or '.csv'} and x.b{suffix or '.csv'}"
            )
        by_suffix[suffix] = sink_id

    from imupipe.fleet import locations

    out = locations.normalise_dir(str(out_dir))
    inputs = list(inputs) if inputs is not None else expand_inputs(patterns)
    probe_dir = Path(tempfile.gettempdir()) if locations.is_remote(out) else Path(out)
    _check_graph(spec, source.id, PurePosixPath(locations.name_of(inputs[0])).suffix, probe_dir)
    writers: dict[str, str] = {}
    jobs = []
    for inp in inputs:
        paths = {f"sources.{source.id}.path": inp}
        stem = PurePosixPath(locations.name_of(inp)).stem
        for sink_id, suffix in sinks:
            target = locations.join(out, f"{stem}{suffix}")
            if target in writers:
                raise EachError(
                    f"inputs {writers[target]} and {inp} would both write {target} "
                    "(same file name stem); run them into different --out-dir folders"
                )
            if target == inp:
                raise EachError(f"{inp} would be overwritten by sink '{sink_id}'")
            writers[target] = inp
            paths[f"sinks.{sink_id}.path"] = target
        job: dict[str, Any] = {
            "graph": str(Path(graph).resolve()),
            "input": inp,
            "paths": paths,
            "overrides": list(overrides),
        }
        if batch_size is not None:
            job["batch_size"] = batch_size
        jobs.append(job)
    return jobs


def _check_graph(spec, source_id: str, suffix: str, out: Path) -> None:
    """Every check of ``imupipe validate`` that does not depend on an input, once, before
    anything runs: build the graph with the source pointing at a file that does not
    exist, and raise the problems other than that one (a problem of an input is that
    input's failure, reported with the others)."""
    from imupipe.pipeline.build import build_graph

    placeholder = str(out / f".imupipe-each-check-{os.getpid()}{suffix}")
    probe = copy.deepcopy(spec)
    _bind(probe, {f"sources.{source_id}.path": placeholder})
    try:
        built = build_graph(probe)
    except GraphError as exc:
        rest = [d for d in exc.diagnostics if placeholder not in d.message]
        if rest:
            raise GraphError(rest) from None
    else:
        built.close_all()


def _bind(spec, paths: dict[str, str]) -> None:
    """Set ``SECTION.NODE.path`` values on a parsed graph (no YAML parsing of the value,
    so any file name works; absolute, so the working directory does not matter)."""
    for key, value in paths.items():
        _section, node_id, param = key.split(".", 2)
        n = spec.nodes[node_id]
        n.params[param] = value
        n.overridden.add(param)
        for k in [k for k in n.param_pos if k[:1] == (param,)]:
            del n.param_pos[k]


def run_job(
    graph: str,
    input: str,
    paths: dict[str, str],
    overrides: Sequence[str] = (),
    batch_size: int | None = None,
) -> dict[str, Any]:
    """Run ``graph`` once with its file source reading ``input`` and its sinks writing
    ``paths`` (``{"SECTION.NODE.path": file}``, local files: :func:`imupipe.fleet.task.run_task`
    stages URLs), after the ``--set`` ``overrides``. Never raises for a problem of the
    input: returns ``{"input", "ok", "samples", "seconds", "outputs", "error", "stats",
    "transient"}``, plain values only (picklable, JSON-able), ``error`` being one line and
    ``transient`` saying whether it was an I/O error worth retrying (never a data
    error). The outputs of a failed run are removed."""
    from imupipe.fleet.task import is_transient
    from imupipe.pipeline.build import build_graph
    from imupipe.pipeline.executor import DEFAULT_BATCH_SIZE, run_graph
    from imupipe.pipeline.graph import load_graph

    start = time.perf_counter()
    outputs = [v for k, v in paths.items() if k.startswith("sinks.")]
    result: dict[str, Any] = {
        "input": input,
        "ok": False,
        "samples": 0,
        "seconds": 0.0,
        "outputs": outputs,
        "error": None,
        "stats": {},
        "transient": False,
    }
    try:
        spec = load_graph(graph, list(overrides))
        _bind(spec, paths)
        built = build_graph(spec)
        report = run_graph(built, batch_size=batch_size or DEFAULT_BATCH_SIZE)
        result.update(ok=True, samples=report.samples, stats=_plain(report.node_stats))
    except GraphError as exc:
        result["error"] = "; ".join(d.message for d in exc.diagnostics)
    except ImupipeError as exc:
        result["error"] = str(exc)
        result["transient"] = is_transient(exc)
    except KeyboardInterrupt:
        result["error"] = "interrupted"
    except Exception as exc:  # a bug or an unexpected library error: still one line
        where = traceback.extract_tb(exc.__traceback__)[-1]
        result["error"] = (
            f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})"
        )
        result["transient"] = is_transient(exc)
    if not result["ok"]:
        # A single run flushes what it got before an error; in a batch, a partial file
        # named like a good output would pass for one: a failed input leaves none.
        for out in outputs:
            Path(out).unlink(missing_ok=True)
    result["seconds"] = time.perf_counter() - start
    return result


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def run_jobs(
    jobs: Sequence[dict[str, Any]],
    n_jobs: int | None = None,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every job, ``n_jobs`` at a time in worker processes (default: one per
    core; 1: in this process, one after the other). ``on_result`` gets each result as
    it completes; the list returned is in the order of ``jobs``. A failed input never
    stops the others; a worker process that dies fails only its own input. (The
    process pool of :mod:`imupipe.fleet.executors`, without retries.)"""
    from imupipe.fleet.executors import PoolExecutor

    with PoolExecutor(n_jobs) as pool:
        return pool.run(jobs, on_result or (lambda r: None))


def failed_result(job: dict[str, Any], error: str) -> dict[str, Any]:
    """The result of a job that did not run to its end, for ``error`` (one line)."""
    return {
        "input": job["input"],
        "ok": False,
        "samples": 0,
        "seconds": 0.0,
        "outputs": [v for k, v in job["paths"].items() if k.startswith("sinks.")],
        "error": error,
        "stats": {},
        "transient": False,
    }


def summarise(
    results: Sequence[dict[str, Any]],
    seconds: float,
    n_jobs: int,
    *,
    skipped: int = 0,
    where: str = "",
) -> str:
    """The last line of a ``--each`` run (``skipped``: inputs ``--skip-existing`` found
    done; ``where``: e.g. " on dask tcp://...:8786")."""
    ok = sum(1 for r in results if r["ok"])
    failed = len(results) - ok
    samples = sum(r["samples"] for r in results)
    rate = samples / seconds if seconds > 0 else 0.0
    n = len(results) + skipped
    skip = f", {skipped} skipped (done before)" if skipped else ""
    return (
        f"imupipe: {n} input{'s' if n != 1 else ''}: {ok} ok, "
        f"{failed} failed{skip}; {samples:,} samples in {seconds:.2f} s ({rate:,.0f}/s)"
        + (f" with {n_jobs} job{'s' if n_jobs != 1 else ''}{where}" if n_jobs else "")
    )
