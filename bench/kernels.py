"""Propagation kernels alone, numba: thesis, robust 9D and robust 6D, in samples/s.

Usage::

    nice python bench/kernels.py [--samples 1000000] [--repeat 5] [--compare-to TREE]

The input is ``bench/run.py``'s synthetic recording (``physical``: 50 Hz, slow turns and
sway), the timing is the best of ``--repeat`` calls on the whole input after one call on
1,000 samples has loaded (or compiled) the kernel, as ``bench/run.py``'s kernel row does;
``samples/s`` is by the wall clock, ``per CPU s`` by the worker thread's CPU time (the
same on an idle machine; on a loaded one the CPU figure is the kernel's own speed).
``--compare-to TREE`` also times the thesis kernel of another imupipe source tree (e.g.
``git archive <commit> imupipe | tar -x -C /tmp/before``), each measurement in its own
subprocess, interleaved with this tree's, so a before/after runs under the same load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
KINDS = ("thesis", "robust", "robust6d")


def measure(kind: str, n: int, repeat: int) -> tuple[float, float]:
    """Best wall-clock and best CPU (this thread's) seconds for ``n`` samples of kernel
    ``kind`` (numba). On a loaded machine the wall clock also counts the time the
    process waited for a core; the CPU time does not."""
    sys.path.insert(0, str(HERE))
    from run import physical

    d = physical(n)
    t, g, a, m = d["t_ns"], d["gyro"], d["accel"], d["mag"]
    if kind == "thesis":
        from imupipe.algorithm.dcm import InitAccumulator, ThesisState, propagate_thesis

        seed = InitAccumulator(20).update(t, a, m)

        def go(k):
            propagate_thesis(ThesisState(), t[:k], g[:k], a[:k], m[:k], gyro_unit="deg/s",
                             seed=seed[:k], backend="numba")  # fmt: skip
    else:
        from imupipe.algorithm.robust import RobustState, propagate_robust

        mag = None if kind == "robust6d" else m

        def go(k):
            propagate_robust(RobustState(), t[:k], g[:k], a[:k], None if mag is None else mag[:k],
                             gyro_unit="deg/s", backend="numba")  # fmt: skip

    go(1000)
    best = cpu = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        c0 = time.thread_time()
        go(n)
        cpu = min(cpu, time.thread_time() - c0)
        best = min(best, time.perf_counter() - t0)
    return best, cpu


def _worker(tree: str | None, kind: str, n: int, repeat: int) -> tuple[float, float]:
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, __file__, "--worker", kind, "--samples", str(n), "--repeat",
           str(repeat)]  # fmt: skip
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    res = json.loads(out.strip().splitlines()[-1])
    if tree and not res["imupipe"].startswith(tree):
        raise SystemExit(f"--compare-to: the worker imported {res['imupipe']}, not {tree}")
    return res["seconds"], res["cpu_seconds"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--compare-to", default=None, help="another imupipe source tree")
    ap.add_argument("--worker", choices=KINDS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        import imupipe

        sec, cpu = measure(args.worker, args.samples, args.repeat)
        print(json.dumps({"seconds": sec, "cpu_seconds": cpu, "imupipe": imupipe.__file__}))
        return 0
    rows = [(kind, None) for kind in KINDS]
    if args.compare_to:
        rows.insert(1, ("thesis", str(Path(args.compare_to).resolve())))
    print(f"{'kernel':34s} {'samples/s':>12s} {'per CPU s':>12s}")
    for kind, tree in rows:
        sec, cpu = _worker(tree, kind, args.samples, args.repeat)
        label = kind if tree is None else f"{kind} ({tree})"
        print(f"{label:34s} {args.samples / sec:12,.0f} {args.samples / cpu:12,.0f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
