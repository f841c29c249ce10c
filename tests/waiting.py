"""Waiting for a condition in tests: poll it, never a fixed sleep as synchronisation.

The timeout is a hang guard, generous because the machine may be shared: a test that
waits for a condition passes on a busy machine, only later."""

from __future__ import annotations

import time
from collections.abc import Callable

#: seconds a test waits for a condition before it fails
TIMEOUT = 120.0


def wait_until(cond: Callable[[], object], what: str, timeout: float = TIMEOUT) -> None:
    """Return once ``cond()`` is true; fail, naming ``what``, after ``timeout`` seconds.
    ``cond`` may itself assert (e.g. that the process it waits on is still running)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)  # polling interval, not synchronisation
