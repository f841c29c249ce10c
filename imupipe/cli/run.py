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
) -> None:
    """Run a graph.

    Example: imupipe run examples/thesis.yaml --set stages.declination.degrees=-8.1
    """

    def go() -> None:
        built = load_and_build(graph, set_)
        total = sum((s.total_hint() or 0) for s in built.sources().values()) or None
        report = run_graph(built, batch_size=batch_size, progress=Progress(total))
        if not quiet:
            rate = report.samples / report.seconds if report.seconds > 0 else 0.0
            err(f"imupipe: {report.samples:,} samples in {report.seconds:.2f} s ({rate:,.0f}/s)")
            for node_id, stats in report.node_stats.items():
                text = ", ".join(f"{k}={v}" for k, v in stats.items())
                err(f"  {node_id}: {text}")

    guarded(go)
