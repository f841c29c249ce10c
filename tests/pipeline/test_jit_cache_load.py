"""imupipe._jit loads a cached kernel without building numba's whole typing context
(the 0.16 s that ``Cache.load_overload``'s refresh costs), and numba still compiles
what is not cached. Each check runs in a fresh interpreter, as a user's process does."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("numba")

_CALL_KERNEL = """
import sys
import numpy as np
from imupipe._jit import jit_kernel
from imupipe.formats import csv_kernels as k
values = np.array([[0.1, -2.5e-300, 1e16]])
out = np.empty(200, np.uint8)
size = jit_kernel(k.format_rows_kernel)(
    np.array([7], np.int64), np.zeros((1, 0), np.int64), values.view(np.uint64),
    np.arange(3), np.zeros((0, 3), np.uint8), out)
print(bytes(out[:size]).decode().strip())
"""


def _python(code: str) -> list[str]:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().splitlines()


def test_a_cached_kernel_runs_without_numba_s_full_registry():
    _python(_CALL_KERNEL)  # compiles and caches (or finds it cached)
    lines = _python(
        _CALL_KERNEL
        + "print('numba.np.linalg' in sys.modules, 'numba.cpython.unicode' in sys.modules)\n"
    )
    assert lines[0] == "7,0.1,-2.5e-300,1e+16"
    # the refresh imports numba.np.linalg and numba.cpython.unicode; a cache hit does not
    assert lines[1] == "False False"


def test_numba_still_compiles_a_new_function_after_a_cached_load():
    code = _CALL_KERNEL + (
        "import numba\n"
        "@numba.njit\n"
        "def twice_sum(x, name):\n"  # array maths and a string: the full registry
        "    return np.sort(x)[-1] + x.sum() * 2 + len(name.upper())\n"
        "print(twice_sum(np.array([3.0, 4.0]), 'abc'))\n"
    )
    lines = _python(code)
    assert lines == ["7,0.1,-2.5e-300,1e+16", "21.0"]
