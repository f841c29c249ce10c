"""``imupipe run GRAPH``: build a graph, check it, and stream it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from imupipe.cli.common import err, guarded, load_and_build
from imupipe.pipeline.executor import DEFAULT_BATCH_SIZE, run_graph
from imupipe.pipeline.progress import Progress


def run(
    graph: Annotated[Path, typer.Argument(help="the graph file (YAML)", show_default=False)],
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="override a value: SECTION.NODE.PARAM=VALUE (repeatable)"),
    ] = None,
    batch_size: Annotated[
        int, typer.Option(min=1, help="samples per batch flowing through the graph")
    ] = DEFAULT_BATCH_SIZE,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no summary on stderr")] = False,
    each: Annotated[
        list[str] | None,
        typer.Option(
            "--each",
            help="run the graph once per file matching this glob (quote it; ** recurses; "
            "repeatable): its file source reads the file, every sink writes "
            "OUT_DIR/<file stem><suffixes of the sink's path>",
            show_default=False,
        ),
    ] = None,
    out_dir: Annotated[
        Path | None,
        typer.Option(
            "--out-dir", help="with --each: the folder for every output", show_default=False
        ),
    ] = None,
    jobs: Annotated[
        int | None,
        typer.Option(
            "--jobs",
            "-j",
            min=1,
            help="with --each: inputs run in parallel (default: all cores)",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Run a graph, or with --each once per input file, in parallel.

    Example: imupipe run examples/thesis.yaml --set stages.declination.degrees=-8.1

    Example: imupipe run examples/thesis_to_csv.yaml --each 'logs/*.csv' --out-dir out/
    """
    if each or out_dir is not None or jobs is not None:
        guarded(lambda: _run_each(graph, set_, each, out_dir, jobs, batch_size, quiet))
        return

    def go() -> None:
        built = load_and_build(graph, set_)
        total = sum((s.total_hint() or 0) for s in built.sources().values()) or None
        try:
            report = run_graph(built, batch_size=batch_size, progress=Progress(total))
        except BaseException as exc:
            # the counters (frames ok/bad, skipped samples, ...) matter most after a failure
            if not quiet and getattr(exc, "report", None) is not None:
                _summary(exc.report)
            raise
        if not quiet:
            _summary(report)

    guarded(go)


def _summary(report) -> None:
    rate = report.samples / report.seconds if report.seconds > 0 else 0.0
    err(f"imupipe: {report.samples:,} samples in {report.seconds:.2f} s ({rate:,.0f}/s)")
    for node_id, stats in report.node_stats.items():
        text = ", ".join(f"{k}={v}" for k, v in stats.items())
        err(f"  {node_id}: {text}")


def _run_each(
    graph: Path,
    overrides: list[str] | None,
    patterns: list[str] | None,
    out_dir: Path | None,
    jobs: int | None,
    batch_size: int,
    quiet: bool,
) -> None:
    import os
    import time

    from imupipe.errors import ConfigError
    from imupipe.pipeline.batchrun import plan_jobs, run_jobs, summarise

    if not patterns:
        raise ConfigError("--out-dir and --jobs go with --each PATTERN")
    if out_dir is None:
        raise ConfigError("--each needs --out-dir, the folder the outputs go to")
    planned = plan_jobs(graph, patterns, out_dir, overrides or [], batch_size=batch_size)
    out_dir.mkdir(parents=True, exist_ok=True)
    n_jobs = min(jobs or os.cpu_count() or 1, len(planned))

    def report(r: dict) -> None:
        if not r["ok"]:
            err(f"imupipe: FAILED {r['input']}: {r['error']}")
        elif not quiet:
            outs = ", ".join(r["outputs"])
            took = f"{r['samples']:,} samples in {r['seconds']:.2f} s"
            err(f"imupipe: ok {r['input']}: {took} -> {outs}")

    start = time.perf_counter()
    results = run_jobs(planned, n_jobs, on_result=report)
    err(summarise(results, time.perf_counter() - start, n_jobs))
    if not all(r["ok"] for r in results):
        raise typer.Exit(1)
