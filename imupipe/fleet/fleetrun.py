"""A ``--each`` run as a whole: plan, skip what is done, run on an executor, keep the
manifest, report progress and the summary. The CLI (``imupipe run --each``) is a thin
layer over :func:`run_fleet`."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from imupipe.errors import ConfigError
from imupipe.fleet import locations
from imupipe.fleet.manifest import Manifest, entry_for, graph_hash, is_done


@dataclass
class Outcome:
    results: list[dict[str, Any]]
    skipped: int
    summary: str

    @property
    def ok(self) -> bool:
        return all(r["ok"] for r in self.results)


class Progress:
    """Files done/failed/remaining and samples/s, as a suffix of each per-file line."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0
        self.failed = 0
        self.samples = 0
        self.start = time.perf_counter()

    def add(self, result: dict[str, Any]) -> str:
        self.done += 1
        self.failed += 0 if result["ok"] else 1
        self.samples += result["samples"]
        elapsed = time.perf_counter() - self.start
        rate = self.samples / elapsed if elapsed > 0 else 0.0
        left = self.total - self.done
        return (
            f"[{self.done}/{self.total} done, {self.failed} failed, {left} remaining; "
            f"{rate:,.0f} samples/s]"
        )


def run_fleet(
    graph: str | Path,
    patterns: Sequence[str],
    out_dir: str,
    overrides: Sequence[str] = (),
    *,
    batch_size: int | None = None,
    executor: str = "pool",
    n_jobs: int | None = None,
    retries: int = 0,
    skip_existing: bool = False,
    echo: Callable[[str], None] = print,
    quiet: bool = False,
) -> Outcome:
    """Run ``graph`` once per input; raises ``ConfigError`` (exit 2) before anything runs
    for a binding problem, ``KeyboardInterrupt`` after saving the manifest."""
    from imupipe.fleet.batchrun import plan_jobs, summarise
    from imupipe.fleet.executors import make_executor, parse_executor

    parse_executor(executor)
    found = locations.expand(list(patterns))
    planned = plan_jobs(
        graph, patterns, out_dir, list(overrides), batch_size=batch_size,
        inputs=[f.url for f in found],
    )  # fmt: skip
    by_url = {f.url: f for f in found}
    in_memory = any(locations.protocol(p) == "memory" for p in [out_dir, *by_url])
    if in_memory and (executor != "pool" or (n_jobs or 1) > 1):
        raise ConfigError("memory:// lives in one process: use it with the pool and --jobs 1")
    out = locations.normalise_dir(out_dir)
    ghash = graph_hash(graph, overrides, batch_size)
    manifest = Manifest(out)
    entries = manifest.load()  # kept: a rewrite keeps the other inputs' entries
    todo = []
    skipped = 0
    for job in planned:
        outputs = [v for k, v in job["paths"].items() if k.startswith("sinks.")]
        entry = entries.get(job["input"])
        if skip_existing and is_done(entry, by_url[job["input"]], ghash, outputs):
            skipped += 1
        else:
            todo.append(job)
    if executor == "pool":
        n_jobs = 1 if in_memory else min(n_jobs or os.cpu_count() or 1, max(1, len(todo)))
    locations.makedirs(out)
    if skipped:
        echo(f"imupipe: {skipped} input{'s' if skipped != 1 else ''} done before "
             f"(manifest {manifest.url}), skipped")  # fmt: skip
    if any(locations.is_remote(j["input"]) for j in todo) and not quiet:
        echo("imupipe: remote inputs are copied to a local temporary file on their worker "
             "before they run (the sources read local files)")  # fmt: skip
    progress = Progress(len(todo))
    start = time.perf_counter()

    def on_result(r: dict[str, Any]) -> None:
        manifest.record(entry_for(r, by_url[r["input"]], ghash))
        line = progress.add(r)
        if not r["ok"]:
            echo(f"imupipe: FAILED {r['input']}: {r['error']} {line}")
        elif not quiet:
            outs = ", ".join(r["outputs"])
            took = f"{r['samples']:,} samples in {r['seconds']:.2f} s"
            echo(f"imupipe: ok {r['input']}: {took} -> {outs} {line}")

    results: list[dict[str, Any]] = []
    ex = make_executor(executor, n_jobs) if todo else None
    try:
        if ex is not None:
            if ex.dashboard and not quiet:
                echo(f"imupipe: dask dashboard: {ex.dashboard}")
            results = ex.run(todo, on_result, retries)
    finally:
        manifest.rewrite([j["input"] for j in planned])
        if ex is not None:
            ex.close()
    workers = ex.workers if ex is not None else 0
    where = ex.where if ex is not None else ""
    summary = summarise(results, time.perf_counter() - start, workers, skipped=skipped,
                        where=where)  # fmt: skip
    return Outcome(results, skipped, summary)
