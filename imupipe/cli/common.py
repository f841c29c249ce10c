"""What every command shares: error reporting, exit codes, graph loading."""

from __future__ import annotations

import logging
import os
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import typer

from imupipe.errors import GraphError, ImupipeError
from imupipe.pipeline.build import BuiltGraph, build_graph
from imupipe.pipeline.graph import load_graph
from imupipe.terminal import SafeFormatter, printable

T = TypeVar("T")


class State:
    debug = False


def err(message: str) -> None:
    """One diagnostic line on stderr (control characters from files shown escaped)."""
    typer.echo(printable(message), err=True)


def setup_logging(debug: bool) -> None:
    """imupipe's own records on stderr (``--debug``: its debug lines too); other
    libraries' only from warnings up, even with ``--debug``: numba alone logs thousands
    of debug lines while it compiles a kernel, which also slows the compilation."""
    State.debug = debug
    logging.basicConfig(
        level=logging.WARNING,
        format="imupipe: %(levelname)s: %(message)s"
        if not debug
        else "imupipe: %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )
    for h in logging.getLogger().handlers:  # names from files must not drive the terminal
        h.setFormatter(SafeFormatter(h.formatter._fmt if h.formatter else None))
    logging.getLogger("imupipe").setLevel(logging.DEBUG if debug else logging.INFO)


def guarded(fn: Callable[[], T]) -> T:
    """Run ``fn``; turn imupipe errors into one clear stderr line and the right exit code.

    SIGTERM and SIGHUP are routed to SIGINT's handler meanwhile (:mod:`imupipe.signals`):
    outputs are flushed and closed as on Ctrl-C, and the exit code is 128 + n."""
    from imupipe import signals

    try:
        with signals.handled():
            return fn()
    except BrokenPipeError:
        _quiet_broken_pipe()
    except GraphError as exc:
        for d in exc.diagnostics:
            err(str(d))
        n = len(exc.diagnostics)
        err(f"imupipe: {n} problem{'s' if n != 1 else ''} found; nothing was run")
        raise typer.Exit(exc.exit_code) from None
    except ImupipeError as exc:
        if isinstance(getattr(exc, "cause", None), BrokenPipeError):
            _quiet_broken_pipe()  # e.g. `imupipe run ... | head`: the reader left
        if State.debug:
            traceback.print_exc()
        err(f"imupipe: error: {printable(str(exc))}")
        raise typer.Exit(exc.exit_code) from None
    except KeyboardInterrupt:
        err(f"imupipe: interrupted by {signals.name()}")
        raise typer.Exit(signals.exit_code()) from None
    except MemoryError:
        err("imupipe: error: out of memory (an input too large or malformed?)")
        raise typer.Exit(1) from None
    except RecursionError:
        err("imupipe: error: the input nests too deeply")
        raise typer.Exit(1) from None
    except OSError as exc:
        if State.debug:
            traceback.print_exc()
        where = f": {exc.filename}" if exc.filename else ""
        err(f"imupipe: error: {exc.strerror or exc}{printable(where)}")
        raise typer.Exit(1) from None
    except UnicodeError as exc:
        if State.debug:
            traceback.print_exc()
        err(f"imupipe: error: the input is not text in the expected encoding ({exc.reason})")
        raise typer.Exit(1) from None


def _quiet_broken_pipe() -> None:
    """The reader of stdout went away: stop quietly, like other Unix tools."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    raise typer.Exit(0)


def load_and_build(graph: Path, overrides: list[str] | None) -> BuiltGraph:
    return build_graph(load_graph(graph, overrides))
