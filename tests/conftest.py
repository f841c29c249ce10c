"""Shared fixtures: paths to the bundled test data, and a CLI runner."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
REPO = Path(__file__).parent.parent


def pytest_configure(config) -> None:
    """Ctrl-C as in a terminal. A command started in the background by a script (`cmd &`
    without job control, as some CI runners and nohup do) inherits SIGINT ignored, and an
    ignored signal stays ignored in every child: the tests that interrupt a subprocess
    would then wait for it in vain. Python's own handler is inherited as the default."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def data_dir() -> Path:
    return DATA


def run_cli(
    *args: str, cwd: Path | None = None, input: str | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    """Run the real ``imupipe`` command line in a subprocess (for what needs a process of
    its own: signals, the console script, start-up)."""
    return subprocess.run(
        [sys.executable, "-m", "imupipe", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        input=input,
        timeout=timeout,
    )


@dataclass
class CliResult:
    """What a test needs of a finished command, as ``subprocess.CompletedProcess`` has it."""

    returncode: int
    stdout: str
    stderr: str
    stdout_bytes: bytes = b""  # as written (``stdout`` has Click's \r\n -> \n)


def run_cli_in_process(
    *args: str | Path, cwd: Path | None = None, input: str | None = None, timeout: float = 120
) -> CliResult:
    """Run ``imupipe ARGS`` in this process with Typer's CliRunner: the same app, parsing
    and exit codes as the console script, without a new interpreter per test. An
    exception that escapes the app is printed as the real command would (a traceback on
    stderr, exit 1), so tests that assert "no traceback" still see one."""
    from typer.testing import CliRunner

    from imupipe.cli.app import app

    del timeout  # in-process: the test's own time limit applies
    old = Path.cwd()
    root = logging.getLogger()
    with contextlib.ExitStack() as stack:
        # The command points the root logger at the runner's stream, closed afterwards;
        # left so (``--debug`` sets DEBUG), every later debug line of any library (numba
        # logs thousands while it compiles) would fail there and print a stack, turning a
        # second's compilation into minutes.
        stack.callback(setattr, root, "handlers", list(root.handlers))
        stack.callback(root.setLevel, root.level)
        # A library imported during the command may have given its own logger a handler
        # on that stream (distributed does, at import): point such handlers at the real
        # stderr, or its background threads' later lines fail there ("Logging error").
        stack.callback(_repoint_closed_stream_handlers)
        if cwd is not None:
            os.chdir(cwd)
            stack.callback(os.chdir, old)
        result = CliRunner().invoke(app, [str(a) for a in args], input=input)
    stderr = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        exc = result.exception
        stderr += "Traceback (most recent call last):\n" + "".join(
            traceback.format_exception(type(exc), exc, exc.__traceback__)
        )
    return CliResult(result.exit_code, result.stdout, stderr, result.stdout_bytes)


def _repoint_closed_stream_handlers() -> None:
    loggers = [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]
    for logger in loggers:
        for handler in getattr(logger, "handlers", ()):
            stream = getattr(handler, "stream", None)
            if isinstance(handler, logging.StreamHandler) and getattr(stream, "closed", False):
                handler.stream = sys.__stderr__  # not setStream: it flushes the closed one


@pytest.fixture
def cli():
    return run_cli_in_process
