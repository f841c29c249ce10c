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
            help="run the graph once per file matching this glob, a path or an fsspec URL "
            "such as s3://bucket/logs/*.mcap (quote it; ** recurses; repeatable): its file "
            "source reads the file, every sink writes "
            "OUT_DIR/<file stem><suffixes of the sink's path>",
            show_default=False,
        ),
    ] = None,
    out_dir: Annotated[
        str | None,
        typer.Option(
            "--out-dir",
            help="with --each: the folder (a path or an fsspec URL) for every output and "
            "the manifest imupipe-manifest.jsonl",
            show_default=False,
        ),
    ] = None,
    jobs: Annotated[
        int | None,
        typer.Option(
            "--jobs",
            "-j",
            min=1,
            help="with --each: inputs run in parallel (default: all cores; with "
            "--executor dask: the LocalCluster's worker processes)",
            show_default=False,
        ),
    ] = None,
    executor: Annotated[
        str,
        typer.Option(
            "--executor",
            help="with --each: who runs the inputs: pool (local processes), dask (a Dask "
            "LocalCluster) or dask://HOST:PORT (a running Dask scheduler); dask needs the "
            "dask extra",
        ),
    ] = "pool",
    skip_existing: Annotated[
        bool,
        typer.Option(
            "--skip-existing",
            help="with --each: skip inputs the manifest records as done with the same "
            "input (size, etag or mtime) and graph, whose outputs are all there",
        ),
    ] = False,
    retry: Annotated[
        int,
        typer.Option(
            "--retry",
            min=0,
            help="with --each: run an input again up to N times after a transient I/O "
            "error (never after a data error)",
        ),
    ] = 0,
) -> None:
    """Run a graph, or with --each once per input file, in parallel.

    Example: imupipe run examples/thesis.yaml --set stages.declination.degrees=-8.1

    Example: imupipe run examples/thesis_to_csv.yaml --each 'logs/*.csv' --out-dir out/
    """
    fleet = (executor != "pool", skip_existing, retry != 0)
    if each or out_dir is not None or jobs is not None or any(fleet):
        guarded(
            lambda: _run_each(
                graph, set_, each, out_dir, jobs, batch_size, quiet,
                executor=executor, skip_existing=skip_existing, retries=retry,
            )
        )  # fmt: skip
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
    out_dir: str | None,
    jobs: int | None,
    batch_size: int,
    quiet: bool,
    *,
    executor: str = "pool",
    skip_existing: bool = False,
    retries: int = 0,
) -> None:
    from imupipe.errors import ConfigError
    from imupipe.fleet.fleetrun import run_fleet

    if not patterns:
        raise ConfigError(
            "--out-dir, --jobs, --executor, --skip-existing and --retry go with --each PATTERN"
        )
    if out_dir is None:
        raise ConfigError("--each needs --out-dir, the folder the outputs go to")
    outcome = run_fleet(
        graph, patterns, out_dir, overrides or [], batch_size=batch_size,
        executor=executor, n_jobs=jobs, retries=retries, skip_existing=skip_existing,
        echo=err, quiet=quiet,
    )  # fmt: skip
    err(outcome.summary)
    if not outcome.ok:
        raise typer.Exit(1)
