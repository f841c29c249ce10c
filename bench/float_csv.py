"""Float CSV reading (issue #17): imupipe's csv source on a BROAD-like file of physical
units, against pyarrow's streaming CSV reader on one thread and against numpy's
``loadtxt`` (the way imupipe read float CSVs before its compiled reader).

The input: ``t_ns`` and ten float columns (accel, gyro, mag in SI units and a
temperature), every value a full 17-digit ``repr`` as imupipe writes it, made by
imupipe's own writer and kept in ``--out``. Each reader runs as a whole process of its
own (``float_csv.py --worker NAME FILE``), best of ``repeat``, the readers interleaved so
that all see the same machine; each worker reports its read time after its start-up, its
CPU time, its peak RSS and an XOR of every float's bits per column, and the parent
checks that the three readers agree on every value.

- ``imupipe``: the csv source's ``batches()`` as a graph runs it (numba's start-up and the
  kernel's cached machine code included in the process);
- ``imupipe-loadtxt``: the same with ``IMUPIPE_NO_NUMBA=1`` (numpy's reader);
- ``pyarrow``: ``pyarrow.csv.open_csv(use_threads=False)``, each batch's columns to numpy.

``python bench/float_csv.py [--rows 1000000] [--out bench/out]`` prints the rows alone;
``bench/run.py`` prints them with its own.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
FIELDS = (("accel", 3, "m/s^2"), ("gyro", 3, "rad/s"), ("mag", 3, "uT"), ("temp", 1, "degC"))
WIDTH = sum(k for _, k, _ in FIELDS)  # float columns


def write_input(path: Path, n: int) -> Path:
    """The BROAD-like CSV of ``n`` rows (deterministic; kept and reused)."""
    from imupipe.formats.csv_codec import format_rows, header_line
    from imupipe.pipeline.batch import Batch
    from imupipe.pipeline.schema import Field, Schema

    stamp = path.with_name(path.name + ".ok")
    if path.exists() and stamp.exists() and stamp.read_text() == str(n):
        return path
    schema = Schema(tuple(Field(name, (k,) if k > 1 else (), unit) for name, k, unit in FIELDS))
    rng = np.random.default_rng(17)
    center = {"accel": [0.1, 0.1, 9.81], "gyro": [0.0, 0.0, 0.0], "mag": [0.4, 16.2, -42.7]}
    with path.open("wb") as fh:
        fh.write(header_line(schema).encode())
        for start in range(0, n, 100_000):
            k = min(100_000, n - start)
            cols = {
                name: rng.normal(center.get(name, 25.0), 0.5, (k, width) if width > 1 else k)
                for name, width, _ in FIELDS
            }
            t_ns = np.arange(start, start + k, dtype=np.int64) * 3_500_000
            fh.write(format_rows(Batch(t_ns, cols), schema, compiled=True))
    stamp.write_text(str(n))
    return path


def _xor_bits(acc: np.ndarray, block: np.ndarray) -> None:
    """Fold ``block``'s (rows, WIDTH) float bits into ``acc`` (one uint64 per column)."""
    acc ^= np.bitwise_xor.reduce(np.ascontiguousarray(block).view(np.uint64), axis=0)


def worker(name: str, path: str) -> dict:
    """Read ``path``; ``seconds`` from after the start-up (imports; for imupipe also
    numba's, which a long graph pays once for all its kernels) to the last batch."""
    acc = np.zeros(WIDTH, np.uint64)
    rows = 0
    if name == "pyarrow":
        import pyarrow.csv as pc

        t0, c0 = time.perf_counter(), time.process_time()
        reader = pc.open_csv(path, read_options=pc.ReadOptions(use_threads=False))
        for batch in reader:
            cols = [batch.column(j).to_numpy() for j in range(batch.num_columns)]
            rows += batch.num_rows
            _xor_bits(acc, np.stack(cols[1:], axis=1))
    else:
        from imupipe.formats.csv_codec import FLOAT, INT, ChunkParser
        from imupipe.pipeline.build import build_graph
        from imupipe.pipeline.graph import load_graph

        graph = Path(path).with_suffix(".graph.yaml")
        graph.write_text(
            "imupipe: 1\n"
            f"sources: {{imu: {{plugin: csv, path: {Path(path).name}}}}}\n"
            "sinks: {out: {plugin: csv, inputs: [imu], path: unused.csv}}\n"
        )
        source = build_graph(load_graph(graph)).sources()["imu"]
        if name == "imupipe":  # numba started, the kernel loaded from its cache
            list(ChunkParser("-", 2, [INT, FLOAT]).parse_block(b"1,2\n", 2, compiled=True))
        t0, c0 = time.perf_counter(), time.process_time()
        for batch in source.batches(4096):
            n = len(batch)
            rows += n
            _xor_bits(acc, np.hstack([batch.columns[f].reshape(n, -1) for f, _, _ in FIELDS]))
    return {
        "samples": rows,
        "seconds": time.perf_counter() - t0,
        "read_cpu_s": time.process_time() - c0,
        "xor": acc.tolist(),
    }


def _peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run_worker(name: str, path: Path) -> dict | None:
    """One whole process: its wall time (start-up included) as ``seconds``."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if name == "imupipe-loadtxt":
        env["IMUPIPE_NO_NUMBA"] = "1"
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--worker", name, str(path)],
        capture_output=True, text=True, env=env, cwd=REPO,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-3:])
        print(f"  ! float_csv {name} failed:\n{tail}", file=sys.stderr)
        return None
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    r["read_s"], r["seconds"] = r["seconds"], wall
    return r


READERS = ("imupipe", "pyarrow", "imupipe-loadtxt")


def measure(out: Path, n: int = 1_000_000, repeat: int = 3) -> dict:
    """Every reader on the n-row file (best of ``repeat``, interleaved) and imupipe's
    reader on a file a fifth as long (peak RSS flat with the input size?)."""
    out.mkdir(parents=True, exist_ok=True)
    big = write_input(out / f"float-{n}.csv", n)
    small = write_input(out / f"float-{n // 5}.csv", n // 5)
    run_worker("imupipe", small)  # numba's cache warm, outside the timings
    runs: dict[str, list[dict]] = {r: [] for r in READERS}
    for _ in range(repeat):
        for name in READERS:
            if name == "pyarrow" and not _have("pyarrow"):
                continue
            if (r := run_worker(name, big)) is not None:
                runs[name].append(r)
    best = {k: min(v, key=lambda r: r["seconds"]) if v else None for k, v in runs.items()}
    best["imupipe-small"] = run_worker("imupipe", small)
    xors = {k: tuple(r["xor"]) for k, r in best.items() if r and k != "imupipe-small"}
    best["same_values"] = len(set(xors.values())) == 1 and len(xors) > 1
    return best


def _have(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def rows(res: dict) -> list[tuple[str, dict | None, str]]:
    """(label, result, ratio) rows for bench/run.py's table: whole-process wall time; the
    ratios (the other reader's time over imupipe's: above 1, imupipe is faster) are those
    of whole processes (wall/CPU), then of the read after the start-up (wall/CPU)."""
    me, pa, lt = res.get("imupipe"), res.get("pyarrow"), res.get("imupipe-loadtxt")

    def ratio(other: dict | None, label: str) -> str:
        if not me or not other:
            return f"n/a vs {label}"
        return (
            f"{label} {other['seconds'] / me['seconds']:.2f}x/"
            f"{other['cpu_s'] / me['cpu_s']:.2f}x, after start-up "
            f"{other['read_s'] / me['read_s']:.2f}x/{other['read_cpu_s'] / me['read_cpu_s']:.2f}x"
        )

    out = [
        (f"float CSV read, {WIDTH} columns, imupipe", me, f"{ratio(pa, 'pyarrow')}; "
         f"{ratio(lt, 'loadtxt')} (wall/CPU)"),
        ("  baseline: pyarrow open_csv, one thread", pa, ""),
        ("  baseline: imupipe with numpy loadtxt", lt, ""),
    ]  # fmt: skip
    small = res.get("imupipe-small")
    if small:
        out.append(("  imupipe on a fifth of the rows", small, ""))
    return out


def notes(res: dict) -> list[str]:
    me, small = res.get("imupipe"), res.get("imupipe-small")
    lines = [
        "float CSV: the readers' values are "
        + ("bit-identical" if res.get("same_values") else "NOT all equal (or not compared)")
    ]
    if me and small:
        lines.append(
            f"float CSV peak RSS {small['rss_mb']:.0f} MB at {small['samples']:,} rows, "
            f"{me['rss_mb']:.0f} MB at {me['samples']:,}"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--out", type=Path, default=HERE / "out")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        r = worker(*args.worker)
        r["cpu_s"] = time.process_time()  # the whole process's
        r["rss_mb"] = _peak_rss_mb()
        print(json.dumps(r))
        return 0
    res = measure(args.out.resolve(), args.rows)
    for label, r, ratio in rows(res):
        if r:
            print(
                f"{label}: {r['samples']:,} rows, {r['seconds']:.2f} s whole process "
                f"({r['read_s']:.2f} s after start-up), CPU {r['cpu_s']:.2f} s "
                f"({r['read_cpu_s']:.2f} s), peak RSS "
                f"{r['rss_mb']:.0f} MB {ratio}"
            )
        else:
            print(f"{label}: n/a")
    for line in notes(res):
        print(f"note: {line}")
    print(f"load average: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
