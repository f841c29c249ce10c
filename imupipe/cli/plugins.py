"""``imupipe plugins``: what is installed, and each plugin's parameters."""

from __future__ import annotations

from typing import Annotated

import typer

from imupipe.cli.common import err, guarded
from imupipe.errors import ConfigError
from imupipe.pipeline.params import describe_params
from imupipe.registry import load_registry

app = typer.Typer(
    help="List plugins, or show one plugin's parameters.\n\nExample: imupipe plugins --all"
)


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows
    )


def _print_params(rows: list[dict], indent: str) -> None:
    for row in rows:
        typer.echo(f"{indent}{row['name']}: {row['type']} = {row['default']}")
        if row["doc"]:
            typer.echo(f"{indent}    {row['doc']}")
        for model in row["nested"]:
            typer.echo(f"{indent}    {model.__name__}:")
            _print_params(describe_params(model), indent + "      ")


@app.callback(invoke_without_command=True)
def list_plugins(
    ctx: typer.Context,
    all_: Annotated[bool, typer.Option("--all", help="include the built-in plugins")] = False,
) -> None:
    """List third-party plugins; --all adds the built-ins.

    Example: imupipe plugins --all
    """
    if ctx.invoked_subcommand is not None:
        return

    def go() -> None:
        registry = load_registry()
        rows = [["NAME", "KIND", "DISTRIBUTION", "VERSION", "SUMMARY"]]
        for p in registry.all():
            if p.origin.builtin and not all_:
                continue
            rows.append([p.name, p.kind, p.origin.distribution, p.origin.version, p.summary])
        for msg in registry.load_errors:
            err(f"imupipe: warning: {msg}")
        if len(rows) == 1:
            typer.echo(
                "no third-party plugins installed (imupipe plugins --all lists the built-ins)"
            )
            return
        typer.echo(_table(rows))

    guarded(go)


@app.command("show")
def show(
    name: Annotated[str, typer.Argument(help="plugin name, e.g. csv or propagate")],
    kind: Annotated[
        str | None, typer.Option(help="source, stage or sink, when the name is used by several")
    ] = None,
) -> None:
    """Show a plugin's parameters (types, defaults, docs) and the fields it needs and adds.

    Example: imupipe plugins show propagate
    """

    def go() -> None:
        registry = load_registry()
        found = [p for p in registry.find(name) if kind is None or p.kind == kind]
        if not found:
            from imupipe.text import did_you_mean

            names = sorted({p.name for p in registry.all()})
            hint = did_you_mean(name, names)
            raise ConfigError(
                f"no plugin named '{name}'" + (f" (did you mean '{hint}'?)" if hint else "")
            )
        for i, p in enumerate(found):
            if i:
                typer.echo("")
            typer.echo(f"{p.name} ({p.kind}) — {p.summary}")
            typer.echo(f"  from {p.origin}")
            if p.cls.__doc__:
                typer.echo("")
                for line in p.cls.__doc__.strip().splitlines():
                    typer.echo(f"  {line.strip()}")
            if p.cls.needs:
                needs = ", ".join(f"{f} [{' | '.join(u) or 'any'}]" for f, u in p.cls.needs.items())
                typer.echo(f"  needs: {needs}")
            if p.cls.adds:
                typer.echo("  adds:  " + ", ".join(f"{f} [{u}]" for f, u in p.cls.adds.items()))
            params = describe_params(p.cls.Params)
            typer.echo("  parameters:" if params else "  parameters: none")
            _print_params(params, "    ")

    guarded(go)
