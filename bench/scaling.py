"""``--each`` on a local process pool vs a Dask LocalCluster (issue #18; docs/scaling.md).

    nice python bench/scaling.py [--files 100] [--samples 100000] [--workers 2] [--out bench/out]

Generates ``--files`` synthetic raw recordings of ``--samples`` samples each (the
generator of bench/run.py, a different seed per file; cached in ``--out``), then runs
the thesis graph (examples/thesis_to_csv.yaml) over all of them with the real command
line, each executor in a fresh process, interleaved ``--repeat`` times:

* ``pool``: ``imupipe run ... --each ... --jobs W`` (the default executor);
* ``dask``: ``imupipe run ... --each ... --executor dask --jobs W`` (a LocalCluster of
  W worker processes, one thread each, started and stopped by the command).

For each it prints the wall time of the whole command (Python's start-up, planning,
starting the workers, every run, the manifest), files/s, and the **overhead per file**:
``(wall x W - sum of the per-file run times) / files``, the time a worker slot spends on
anything but running a graph (start-up, scheduling, transfers, idling at the end),
spread over the files. It checks that both executors wrote byte-identical outputs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from run import thesis_graph, write_raw_csv  # noqa: E402  (bench/run.py's generator)


def digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.glob("*.csv")):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()[:16]


def one_run(kind: str, graph: Path, inputs: Path, out: Path, workers: int) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "imupipe", "run", "-q", str(graph),
           "--each", f"{inputs}/*.csv", "--out-dir", str(out), "--jobs", str(workers)]  # fmt: skip
    if kind == "dask":
        cmd += ["--executor", "dask"]
    start = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if r.returncode != 0:
        raise SystemExit(f"{kind}: exit {r.returncode}\n{r.stderr}")
    entries = [json.loads(x) for x in (out / "imupipe-manifest.jsonl").read_text().splitlines()]
    busy = sum(e["seconds"] for e in entries)
    n = len(entries)
    return {
        "executor": kind,
        "files": n,
        "wall_s": wall,
        "files_per_s": n / wall,
        "run_s_per_file": busy / n,
        "overhead_s_per_file": (wall * workers - busy) / n,
        "samples_per_s": sum(e["rows"] for e in entries) / wall,
        "workers": len({e["worker"] for e in entries}),
        "digest": digest(out),
        "summary": r.stderr.strip().splitlines()[-1],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=100)
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--repeat", type=int, default=2, help="interleaved runs per executor")
    ap.add_argument("--out", type=Path, default=HERE / "out")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    inputs = args.out / f"scaling-{args.files}x{args.samples}"
    t0 = time.perf_counter()
    for i in range(args.files):
        write_raw_csv(inputs / f"log-{i:04d}.csv", args.samples, seed=100 + i)
    prep = time.perf_counter() - t0
    graph = thesis_graph(args.out, "csv", inputs / "in.csv", args.out / "x.orientation.csv")
    load = os.getloadavg()[0]
    print(f"# {args.files} files x {args.samples:,} samples, {args.workers} workers, "
          f"{os.cpu_count()} cores, load {load:.2f}; inputs ready in {prep:.1f} s")  # fmt: skip
    rows = []
    for rep in range(args.repeat):
        for kind in ("pool", "dask"):
            r = one_run(kind, graph, inputs, args.out / f"scaling-out-{kind}", args.workers)
            r["repeat"] = rep
            rows.append(r)
            print(
                f"{kind:5s} run {rep + 1}: {r['wall_s']:6.2f} s wall, "
                f"{r['files_per_s']:5.2f} files/s, "
                f"{r['samples_per_s']:>10,.0f} samples/s, run {r['run_s_per_file']:.3f} s/file, "
                f"overhead {r['overhead_s_per_file']:.3f} s/file, {r['workers']} workers, "
                f"outputs {r['digest']}",
                flush=True,
            )  # fmt: skip
    digests = {r["digest"] for r in rows}
    print("outputs byte-identical across executors and runs:", len(digests) == 1)
    print("best of each:")
    for kind in ("pool", "dask"):
        best = min((r for r in rows if r["executor"] == kind), key=lambda r: r["wall_s"])
        ms = best["overhead_s_per_file"] * 1000
        print(f"  {kind:5s} {best['wall_s']:6.2f} s, {best['files_per_s']:.2f} files/s, "
              f"overhead {ms:.0f} ms/file | {best['summary']}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"out": str(args.out),
                                         "json": str(args.json)}, "load": load, "rows": rows},
                                        indent=1))  # fmt: skip
    return 0 if len(digests) == 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
