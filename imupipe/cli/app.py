"""The Typer application: global options, and one command per module."""

from __future__ import annotations

from typing import Annotated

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


def main() -> None:
    app()
