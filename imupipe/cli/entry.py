"""The ``imupipe`` console script: Ctrl-C (or SIGTERM) while Python is still importing
the command line gives one line, not a traceback."""

from __future__ import annotations

import signal
import sys


def main() -> None:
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
