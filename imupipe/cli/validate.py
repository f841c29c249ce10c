"""``imupipe validate GRAPH``: every check, every problem, nothing run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from imupipe.cli.common import err, guarded, load_and_build
from imupipe.terminal import printable


def validate(
    graph: Annotated[Path, typer.Argument(help="the graph file (YAML)", show_default=False)],
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="override a value: SECTION.NODE.PARAM=VALUE (repeatable)"),
    ] = None,
    show_schema: Annotated[
        bool, typer.Option("--schema", help="print the schema flowing out of every node")
    ] = False,
) -> None:
    """Check a graph and print every problem as file:line:column; exit 2 if any.

    Example: imupipe validate examples/thesis.yaml --schema
    """

    def go() -> None:
        built = load_and_build(graph, set_)
        try:
            if show_schema:
                for node_id in built.order:
                    schema = built.schemas.get(node_id)
                    if schema is not None:
                        typer.echo(printable(f"{node_id}: {schema.describe()}"))
        finally:
            built.close_all()
        err(f"{graph}: ok ({len(built.nodes)} nodes)")

    guarded(go)
