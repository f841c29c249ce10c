"""The command line. :func:`main` is the ``imupipe`` console script: it answers
``imupipe --version`` without importing Typer, and hands everything else to the Typer
application in :mod:`imupipe.cli.app` (whose commands are imported lazily)."""

from __future__ import annotations

import sys


def main() -> None:
    if sys.argv[1:] == ["--version"]:
        from imupipe import __version__

        print(f"imupipe {__version__}")
        return
    from imupipe.cli.app import main as app_main

    app_main()
