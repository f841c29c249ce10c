"""The ``imupipe`` console script. It answers ``imupipe --version`` without importing
Typer, and Ctrl-C (or SIGTERM, SIGHUP) while Python is still importing the command line
gives one line, not a traceback. Everything else goes to the Typer application in
:mod:`imupipe.cli.app`, whose commands are imported lazily."""

from __future__ import annotations

import signal
import sys


def main() -> None:
    if sys.argv[1:] == ["--version"]:
        from imupipe import __version__

        print(f"imupipe {__version__}")
        return
    got = [signal.SIGINT]

    def _stop(signum, frame):
        got[0] = signum
        raise KeyboardInterrupt

    for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)):
        if s is not None and signal.getsignal(s) != signal.SIG_IGN:
            signal.signal(s, _stop)
    try:
        from imupipe.cli.app import main as app_main
    except KeyboardInterrupt:
        sys.stderr.write("imupipe: interrupted while starting; nothing was done\n")
        sys.exit(128 + int(got[0]))
    app_main()


if __name__ == "__main__":
    main()
