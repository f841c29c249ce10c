"""SIGTERM and SIGHUP end a command the way Ctrl-C does (docs/reliability.md).

A service manager stops a recording with SIGTERM, a closed terminal sends SIGHUP: both
must flush and close every output like Ctrl-C, then exit ``128 + signal number``.
:func:`handled` routes them to the current SIGINT handler (the serial source's
"finish what was received" handler, or Python's, which raises KeyboardInterrupt) and
remembers which signal it was, for the exit code and the message.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

#: the signals that behave like Ctrl-C
ROUTED = tuple(s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s)

_last = [signal.SIGINT]


def last() -> int:
    """The signal that interrupted the command (SIGINT unless SIGTERM/SIGHUP came)."""
    return _last[0]


def exit_code() -> int:
    """128 + the signal number, the shell's convention (130 for Ctrl-C)."""
    return 128 + int(last())


def name() -> str:
    try:
        return signal.Signals(last()).name
    except ValueError:  # pragma: no cover - every routed signal has a name
        return f"signal {last()}"


def _route(signum, frame) -> None:
    _last[0] = signum
    handler = signal.getsignal(signal.SIGINT)
    if callable(handler) and handler is not signal.default_int_handler:
        handler(signal.SIGINT, frame)  # e.g. the serial source: finish, then stop
        return
    raise KeyboardInterrupt


def install() -> None:
    """Route SIGTERM/SIGHUP to SIGINT's handler for the rest of the process."""
    _last[0] = signal.SIGINT
    if threading.current_thread() is not threading.main_thread():
        return
    for s in ROUTED:
        with contextlib.suppress(ValueError, OSError):
            if signal.getsignal(s) != signal.SIG_IGN:  # nohup: keep ignoring SIGHUP
                signal.signal(s, _route)


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """:func:`install` for a block, restoring the previous handlers after it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in ROUTED}
    install()
    try:
        yield
    finally:
        for s, h in old.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(s, h if h is not None else signal.SIG_DFL)


__all__ = ["ROUTED", "exit_code", "handled", "install", "last", "name"]
