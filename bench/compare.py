"""Before and after in the same run: this tree against an earlier commit (issue #16).

    python bench/compare.py [--base REV] [--samples 1000000] [--repeat 3] [--out bench/out]

A refactoring must not make anything slower or change any output byte. This script
exports ``REV``'s ``imupipe/`` package (``git archive``) into a temporary folder and runs
the same whole-process workloads with either tree first on ``PYTHONPATH`` (the installed
dependencies are shared), alternating old and new so that both see the same machine:

* ``imupipe --version`` (start-up);
* the thesis graph (examples/thesis_to_csv.yaml) CSV -> CSV and MCAP -> MCAP on the
  synthetic raw recording of bench/run.py (``--samples`` rows);
* the propagation kernel alone, in-process (numba, compiled before timing).

Each workload runs once untimed per tree (numba's cache of that tree is filled), then
``--repeat`` times per tree; the table gives the best wall time of each, the ratio
new/old (below 1 is faster) and, for the graphs, whether the two outputs are
byte-identical. Exit status 1 if any output differs.
"""

from __future__ import annotations

import argparse
import filecmp
import io
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from run import thesis_graph, write_raw_csv  # noqa: E402  (bench/run.py's inputs)

KERNEL = """
import json, sys, time
sys.path.insert(0, sys.argv[2])
from run import physical  # bench/run.py's synthetic recording, calibrated
from imupipe.algorithm.dcm import InitAccumulator, ThesisState, propagate_thesis
n = int(sys.argv[1])
d = physical(n)
seed = InitAccumulator(20).update(d["t_ns"], d["accel"], d["mag"])
def once():
    t0 = time.perf_counter()
    propagate_thesis(ThesisState(), d["t_ns"], d["gyro"], d["accel"], d["mag"],
                     gyro_unit="deg/s", seed=seed, backend="numba")
    return time.perf_counter() - t0
once()
print(json.dumps(min(once() for _ in range(3))))
"""


def export_tree(rev: str, into: Path) -> Path:
    """``rev``'s imupipe/ package under ``into`` (the folder to put on PYTHONPATH)."""
    data = subprocess.run(["git", "archive", rev, "imupipe"], cwd=REPO, check=True,
                          capture_output=True).stdout  # fmt: skip
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into


def timed(cmd: list[str], tree: Path) -> tuple[float, str]:
    """Wall time of one whole process run with ``tree`` first on the path, and its
    stdout."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"compare: {' '.join(cmd)} failed with {tree}:\n{proc.stderr[-2000:]}")
    return wall, proc.stdout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="HEAD~1", help="the earlier commit (default HEAD~1)")
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=HERE / "out")
    args = ap.parse_args(argv)

    py = sys.executable
    with tempfile.TemporaryDirectory(prefix="imupipe-compare-") as tmp:
        tmp = Path(tmp)
        trees = {"old": export_tree(args.base, tmp / "old"), "new": REPO}
        src_csv = write_raw_csv(args.out / f"raw-{args.samples}.csv", args.samples)
        src_mcap = tmp / "in.mcap"
        timed([py, "-m", "imupipe", "convert", str(src_csv), str(src_mcap)], REPO)
        work: dict[str, dict[str, list[str]]] = {"start-up": {}, "kernel": {}}
        outputs: dict[str, dict[str, Path]] = {}
        for name in trees:
            work["start-up"][name] = [py, "-m", "imupipe", "--version"]
            script = tmp / "kernel.py"
            script.write_text(KERNEL)
            work["kernel"][name] = [py, str(script), str(args.samples), str(HERE)]
            for fmt, src in (("csv", src_csv), ("mcap", src_mcap)):
                key = f"thesis {fmt} -> {fmt}"
                dst = tmp / f"{name}.{fmt}"
                g = thesis_graph(tmp, fmt, src, dst)
                g = g.rename(g.with_name(f"{name}-{g.name}"))
                work.setdefault(key, {})[name] = [py, "-m", "imupipe", "run", "-q", str(g)]
                outputs.setdefault(key, {})[name] = dst

        print(f"base {args.base} vs this tree, {args.samples:,} samples, best of "
              f"{args.repeat}, whole processes (kernel: in-process)\n")  # fmt: skip
        print(f"{'workload':<22} {'old s':>8} {'new s':>8} {'new/old':>8}  output")
        differ = False
        for key, cmds in work.items():
            best = {name: float("inf") for name in cmds}
            for name in cmds:  # warm-up: numba caches, page cache
                timed(cmds[name], trees[name])
            for _ in range(args.repeat):
                for name in cmds:
                    wall, out = timed(cmds[name], trees[name])
                    best[name] = min(best[name], float(out) if key == "kernel" else wall)
            same = ""
            if key in outputs:
                ok = filecmp.cmp(outputs[key]["old"], outputs[key]["new"], shallow=False)
                differ |= not ok
                same = "byte-identical" if ok else "DIFFERENT"
            ratio = best["new"] / best["old"]
            print(f"{key:<22} {best['old']:>8.3f} {best['new']:>8.3f} {ratio:>8.2f}  {same}")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
