"""The Typer application: global options, and one command per module, loaded lazily.

``imupipe --help`` lists the commands from :data:`COMMANDS` without importing them, and
a command's module (with numpy, pydantic, the formats...) is imported only when that
command runs or shows its own help. ``imupipe --version`` is answered before Typer is
imported at all. The table's summaries are checked against each command's docstring by
``tests/cli/test_help.py``, so they cannot drift.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Annotated, Any

import click
import typer
from typer.core import TyperGroup

from imupipe import __version__

#: command name -> (module, attribute, one-line summary). The attribute is a command
#: function, or a ``typer.Typer`` for a command group.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "run": (
        "imupipe.cli.run",
        "run",
        "Run a graph, or with --each once per input file, in parallel.",
    ),
    "validate": (
        "imupipe.cli.validate",
        "validate",
        "Check a graph and print every problem as file:line:column; exit 2 if any.",
    ),
    "convert": (
        "imupipe.cli.convert",
        "convert",
        "Convert a log between csv, mcap, bag (ROS 1) and ros2 (ROS 2 bag folder).",
    ),
    "info": (
        "imupipe.cli.info",
        "info",
        "Show what a log holds: topics (or CSV fields), counts, rates, time span, gaps.",
    ),
    "plot": (
        "imupipe.cli.plot",
        "plot",
        "Plot a log: roll/pitch/yaw and the sensors over time, one panel each, units on "
        "the axes.",
    ),
    "plugins": (
        "imupipe.cli.plugins",
        "app",
        "List plugins, or show one plugin's parameters.",
    ),
    "record": (
        "imupipe.cli.record",
        "record",
        "Record a live board to a file (a serial -> csv/mcap graph), with a status line.",
    ),
    "emulate": (
        "imupipe.cli.emulate",
        "emulate",
        "Play a recorded log as a board on a pseudo-terminal; print its path on stdout.",
    ),
    "evaluate": (
        "imupipe.cli.evaluate",
        "evaluate",
        "Score an orientation estimate against ground truth (BROAD metric); print a table.",
    ),
    "calibrate": (
        "imupipe.cli.calibrate",
        "calibrate",
        "Find a board's calibration constants and write them as a preset file.",
    ),
}


def load_command(name: str) -> click.Command:
    """Import the module of command ``name`` and turn it into a click command."""
    module_name, attr, _ = COMMANDS[name]
    target = getattr(importlib.import_module(module_name), attr)
    if isinstance(target, typer.Typer):
        cmd = typer.main.get_group(target)
    else:
        single = typer.Typer(
            add_completion=False, context_settings={"help_option_names": ["-h", "--help"]}
        )
        single.command(name)(target)
        cmd = typer.main.get_command(single)
    cmd.name = name
    return cmd


class LazyGroup(TyperGroup):
    """A Typer group whose commands are imported on first use (see module docstring)."""

    _listing = False

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        if self._listing:  # the group's own help: the summary is enough
            summary = COMMANDS[cmd_name][2]
            return click.Command(cmd_name, help=summary)
        return load_command(cmd_name)

    def format_help(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False


app = typer.Typer(
    name="imupipe",
    cls=LazyGroup,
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
    no_plugins: Annotated[
        bool,
        typer.Option(
            "--no-plugins",
            help="load no third-party plugins (same as IMUPIPE_DISABLE_PLUGINS='*'; "
            "that variable also takes a list of distribution names)",
        ),
    ] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="print the version"),
    ] = False,
) -> None:
    from imupipe.cli.common import setup_logging

    if no_plugins:
        os.environ["IMUPIPE_DISABLE_PLUGINS"] = "*"
    setup_logging(debug)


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
