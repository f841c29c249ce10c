"""The CSV sink's compiled float formatter (imupipe/formats/csv_kernels.py) against an
earlier version of itself, in ns per float, rounds alternated in one process (the machine
may be shared: compare the two columns of one run, not runs of different days).

- ``shortest``: Ryū's digits alone (``_shortest``);
- ``write_float``: the whole ``repr`` (digits and layout) of each value into a buffer,
  through the raw pointer ``format_rows_kernel`` writes through (``array``: given the
  array instead, as before: numba updates its reference count at every call);
- ``rows``: ``format_rows_kernel`` on 15-float rows as the thesis writes them (t_ns ~1e18,
  9 DCM entries in [-1, 1], 6 angles in degrees), per float.

Values: 9 of 15 uniform in [-1, 1], 6 of 15 in [-180, 180] (``--n`` of them). The other
version is ``imupipe/formats/csv_kernels.py`` at the git revision ``--against`` (default
``main``), loaded from ``git show``; both outputs are checked to be the same bytes.

``python bench/format_floats.py [--n 15000000] [--rounds 5] [--against main]``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types
from pathlib import Path

import numba
import numpy as np

REPO = Path(__file__).resolve().parent.parent
KERNELS = "imupipe/formats/csv_kernels.py"


def load_revision(rev: str) -> types.ModuleType:
    """csv_kernels.py as it was at git revision ``rev``, as a module of its own."""
    source = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{rev}:{KERNELS}"],
        check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    module = types.ModuleType(f"csv_kernels_{rev}")
    module.__file__ = f"{rev}:{KERNELS}"
    sys.modules[module.__name__] = module
    exec(compile(source, module.__file__, "exec"), module.__dict__)
    return module


def drivers(k: types.ModuleType) -> dict:
    """The three measured loops, compiled against the module ``k``."""
    shortest, write_float, rows_kernel = k._shortest, k.write_float, k.format_rows_kernel
    pointer = getattr(k, "_data_pointer", None)  # what format_rows_kernel writes through
    if pointer is None:
        pointer = numba.njit(lambda out: out)

    @numba.njit(nogil=True)
    def only_shortest(bits, out):
        s = np.uint64(0)
        for i in range(bits.shape[0]):
            d, e = shortest(bits[i])
            s += d + np.uint64(e)
        out[0] = np.uint8(s & np.uint64(255))
        return 1

    @numba.njit(nogil=True)
    def floats(bits, out):
        pos = 0
        text = pointer(out)
        for i in range(bits.shape[0]):
            pos = write_float(bits[i], text, pos)
            text[pos] = 44
            pos += 1
        return pos

    @numba.njit(nogil=True)
    def floats_array(bits, out):
        pos = 0
        for i in range(bits.shape[0]):
            pos = write_float(bits[i], out, pos)
            out[pos] = 44
            pos += 1
        return pos

    rows = numba.njit(nogil=True)(rows_kernel)
    return {"shortest": only_shortest, "write_float": floats, "array": floats_array, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=15_000_000, help="floats (default 15M)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--against", default="main", help="git revision (default main)")
    args = parser.parse_args()

    sys.path.insert(0, str(REPO))
    from imupipe.formats import csv_kernels as new

    versions = {args.against: drivers(load_revision(args.against)), "this": drivers(new)}
    rows = args.n // 15
    rng = np.random.default_rng(1)
    table = np.concatenate(
        [rng.uniform(-1, 1, (rows, 9)), rng.uniform(-180, 180, (rows, 6))], axis=1
    )
    flat = table.reshape(-1).view(np.uint64)
    t_ns = 10**18 + np.arange(rows, dtype=np.int64) * 4_999_999
    ints = np.empty((rows, 0), np.int64)
    plan = np.arange(15, dtype=np.int64)
    present = np.zeros((0, 15), np.uint8)
    out = np.empty(rows * (21 + 15 * 25), np.uint8)
    inputs = {
        "shortest": (flat, out),
        "write_float": (flat, out),
        "array": (flat, out),
        "rows": (t_ns, ints, table.view(np.uint64), plan, present, out),
    }
    small = {
        "shortest": (flat[:15], out),
        "write_float": (flat[:15], out),
        "array": (flat[:15], out),
        "rows": (t_ns[:1], ints[:1], table[:1].view(np.uint64), plan, present, out),
    }
    texts = {}
    for name, fns in versions.items():
        for what, fn in fns.items():
            fn(*small[what])  # compile
        size = fns["rows"](*inputs["rows"])
        texts[name] = bytes(out[:size])
    if len(set(texts.values())) != 1:
        sys.exit("the two versions print different bytes")

    best = {(name, what): float("inf") for name in versions for what in inputs}
    for _ in range(args.rounds):
        for what, arg in inputs.items():
            for name, fns in versions.items():
                t = time.perf_counter()
                fns[what](*arg)
                best[name, what] = min(best[name, what], time.perf_counter() - t)
    print(f"ns per float, best of {args.rounds} rounds, {len(flat):,} floats (same bytes)")
    print(f"{'':12}" + "".join(f"{name:>12}" for name in versions) + f"{'ratio':>8}")
    for what in inputs:
        old, now = (best[name, what] / len(flat) * 1e9 for name in versions)
        print(f"{what:12}{old:12.1f}{now:12.1f}{old / now:8.2f}")


if __name__ == "__main__":
    main()
