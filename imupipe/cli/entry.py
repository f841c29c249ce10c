"""The ``imupipe`` console script. It answers ``imupipe --version`` without importing
Typer, and Ctrl-C (or SIGTERM, SIGHUP) while Python is still importing the command line
gives one line, not a traceback. Everything else goes to the Typer application in
:mod:`imupipe.cli.app`, whose commands are imported lazily; at the end the process's
objects are frozen out of the garbage collector, so that exiting does not take longer
than the run's own end."""

from __future__ import annotations

import gc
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
    try:
        app_main()
    finally:
        # The interpreter's shutdown collections would walk every object alive now, and
        # numba leaves over 100,000 (0.3-1 s after a long run); the work is done.
        gc.freeze()


if __name__ == "__main__":
    main()
