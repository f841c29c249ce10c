"""The Typer application: global options, and one command per module."""

from __future__ import annotations

import sys
from typing import Annotated, Any

import typer

from imupipe import __version__
from imupipe.cli import (
    convert,
    emulate,
    evaluate,
    info,
    plot,
    plugins,
    record,
    run,
    validate,
)
from imupipe.cli.common import setup_logging

app = typer.Typer(
    name="imupipe",
    help="IMU data pipelines and IMU log tooling.\n\nExample: imupipe run examples/thesis.yaml",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"imupipe {__version__}")
        raise typer.Exit(0)


@app.callback()
def main_options(
    debug: Annotated[
        bool, typer.Option("--debug", help="log details and show tracebacks on errors")
    ] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="print the version"),
    ] = False,
) -> None:
    setup_logging(debug)


app.command("run")(run.run)
app.command("validate")(validate.validate)
app.command("convert")(convert.convert)
app.command("info")(info.info)
app.command("plot")(plot.plot)
app.add_typer(plugins.app, name="plugins")
app.command("record")(record.record)
app.command("emulate")(emulate.emulate)
app.command("evaluate")(evaluate.evaluate)


def command_tree(width: int | None = None) -> list[tuple[str, Any, Any]]:
    """(command path, click context, click command) of every visible command, depth
    first: for the generated CLI reference and the tests of every command's help.
    ``width``: the terminal width the contexts format help for."""
    out: list[tuple[str, Any, Any]] = []

    def walk(cmd: Any, parent: Any, name: str) -> None:
        settings = dict(getattr(cmd, "context_settings", None) or {})  # e.g. "-h"
        if width is not None:
            settings |= {"terminal_width": width, "max_content_width": width}
        ctx = typer.Context(cmd, info_name=name, parent=parent, **settings)
        out.append((ctx.command_path, ctx, cmd))
        if hasattr(cmd, "list_commands"):
            for sub in cmd.list_commands(ctx):
                child = cmd.get_command(ctx, sub)
                if child is not None and not getattr(child, "hidden", False):
                    walk(child, ctx, sub)

    walk(typer.main.get_command(app), None, "imupipe")
    return out


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # before a command's own handling started
        from imupipe import signals

        sys.stderr.write(f"imupipe: interrupted by {signals.name()} while starting\n")
        sys.exit(signals.exit_code())
