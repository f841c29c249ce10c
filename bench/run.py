"""imupipe performance benchmark (issue #6): throughput and peak memory, with baselines.

    python bench/run.py [--sizes 1000000,10000000] [--quick] [--out bench/out]

Generates its own inputs (a synthetic raw ArduIMU+ V3 recording in LSB counts, like
examples/data/synth-a.raw.csv, scaled up; cached in --out, which git ignores), then
measures, each in a fresh subprocess of its own (so that peak RSS values do not mix):

* the thesis graph (examples/thesis_to_csv.yaml) CSV -> CSV and MCAP -> MCAP through
  imupipe's own machinery (load_graph, build_graph, run_graph), per size;
* the propagation kernel alone, numba and the pure-Python fallback;
* baselines: the same algorithm written per sample in pure Python
  (bench/baseline_pure_python.py, on a subset), imufusion's per-sample ``Ahrs.update``
  loop and ahrs's Madgwick ``updateMARG`` loop (a subset, the rate extrapolated);
* start-up: a short graph end to end, and numba's compile time with an empty cache.

It prints a table with samples/s (from wall time), imupipe's figures as ratios against
the baselines, the wall and CPU seconds and the peak RSS of every run. Every figure of
a run comes from the same machine at the same time: on a shared machine compare the
ratios, not the absolute rates. Method and caveats: bench/README.md.
"""

from __future__ import annotations

import argparse
import contextlib
import filecmp
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

# ----------------------------------------------------------------- synthetic input

HEADER = (
    "t_ns,accel_x [lsb],accel_y [lsb],accel_z [lsb],gyro_x [lsb],gyro_y [lsb],gyro_z [lsb],"
    "mag_x [lsb],mag_y [lsb],mag_z [lsb],mag_ref_x [lsb],mag_ref_y [lsb],mag_ref_z [lsb],"
    "temp [lsb]\n"
)
RATE_HZ = 50.0
_ACC_LSB = np.array([4090.0, 4072.0, 4171.0])
_ACC_OFF = np.array([118.0, -15.0, -538.0])
_GYRO_LSB = 131.0
_MAG_REF = np.array([1252.0, 1149.0, 1184.0])
_MAG_GAIN = np.array([1278.05, 1193.3, 1302.9377777777775])
_BLOCK = 250_000


def synth_block(start: int, n: int, seed: int = 1) -> np.ndarray:
    """Rows ``start .. start+n`` of the synthetic recording, ``(n, 14)`` int64 counts.

    The board turns slowly in yaw and sways in roll and pitch; the counts follow the
    arduimu_v3 preset's scales and offsets plus sensor noise, at 50 Hz with ±1 ms of
    clock jitter. Deterministic for (seed, start), so any size is a prefix of a longer
    one."""
    rng = np.random.default_rng([seed, start])
    t = np.arange(start, start + n, dtype=np.float64) / RATE_HZ
    w1, w2, w3, w4 = (2 * math.pi / p for p in (23.0, 3.7, 31.0, 97.0))
    roll = 0.35 * np.sin(w1 * t) + 0.1 * np.sin(w2 * t)
    pitch = 0.25 * np.sin(w3 * t + 1.0)
    yaw = 0.8 * np.sin(w4 * t) + 2 * math.pi * t / 300.0
    droll = 0.35 * w1 * np.cos(w1 * t) + 0.1 * w2 * np.cos(w2 * t)
    dpitch = 0.25 * w3 * np.cos(w3 * t + 1.0)
    dyaw = 0.8 * w4 * np.cos(w4 * t) + 2 * math.pi / 300.0
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    p = droll - dyaw * sp  # body rates (ZYX Euler kinematics)
    q = dpitch * cr + dyaw * cp * sr
    r = -dpitch * sr + dyaw * cp * cr
    gyro = np.degrees(np.stack([p, q, r], axis=1))
    up = np.stack([-sp, cp * sr, cp * cr], axis=1)
    cy, sy = np.cos(yaw), np.sin(yaw)
    wx, wy, wz = 0.27 * cy, -0.27 * sy, -0.15  # the Earth field: north and vertical
    bx = cp * wx + sp * wz
    by = sr * sp * wx + cr * wy - sr * cp * wz
    bz = cr * sp * wx - sr * wy + cr * cp * wz
    mag = np.stack([bx, by, bz], axis=1) * 1000.0
    out = np.empty((n, 14), np.int64)
    out[:, 0] = np.rint(t * 1e9 + 20_000_000 + rng.uniform(-1e6, 1e6, n))
    out[:, 1:4] = np.rint(up * _ACC_LSB + _ACC_OFF + rng.normal(0, 12, (n, 3)))
    out[:, 4:7] = np.rint(gyro * _GYRO_LSB + np.array([-20, 15, 37]) + rng.normal(0, 4, (n, 3)))
    out[:, 7:10] = np.rint(mag * np.array([-1, -1, 1]) + rng.normal(0, 2, (n, 3)))
    out[:, 10:13] = np.rint(_MAG_REF + rng.normal(0, 2, (n, 3)))
    out[:, 13] = np.rint(-1890 + 10 * np.sin(2 * math.pi * t / 600.0) + rng.normal(0, 3, n))
    return out


def write_raw_csv(path: Path, n: int, seed: int = 1) -> Path:
    """Write ``n`` samples (kept if ``path`` already holds exactly those)."""
    stamp = path.with_name(path.name + ".ok")
    key = f"{n} {seed} v1"
    if path.exists() and stamp.exists() and stamp.read_text() == key:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    with tmp.open("wb") as fh:
        fh.write(HEADER.encode())
        for start in range(0, n, _BLOCK):
            rows = synth_block(start, min(_BLOCK, n - start), seed)
            text = orjson.dumps(rows, option=orjson.OPT_SERIALIZE_NUMPY)
            fh.write(text[2:-2].replace(b"],[", b"\n") + b"\n")
    tmp.replace(path)
    stamp.write_text(key)
    return path


def physical(n: int, seed: int = 1) -> dict[str, np.ndarray]:
    """The first ``n`` samples calibrated as the thesis graph does (no declination):
    t_ns, gyro [deg/s], accel [g], mag [au]; for the kernel and the peer filters."""
    raw = np.concatenate([synth_block(s, min(_BLOCK, n - s), seed) for s in range(0, n, _BLOCK)])
    gyro = raw[:, 4:7] / _GYRO_LSB
    return {
        "t_ns": raw[:, 0].copy(),
        "gyro": gyro - gyro[:200].mean(axis=0),
        "accel": raw[:, 1:4] / _ACC_LSB - _ACC_OFF / _ACC_LSB,
        "mag": _MAG_GAIN * raw[:, 7:10] / raw[:, 10:13] * np.array([-1.0, -1.0, 1.0]),
    }


# ----------------------------------------------------------------- graphs

EXAMPLE = REPO / "examples" / "thesis_to_csv.yaml"


def thesis_graph(folder: Path, fmt: str, src: Path, dst: Path, **sink: object) -> Path:
    """examples/thesis_to_csv.yaml itself, with a ``fmt`` (csv or mcap) source and sink
    on ``src`` and ``dst`` (and more ``sink`` parameters)."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")  # no comments: they would describe the CSV example
    graph = yaml.load(EXAMPLE.read_text(encoding="utf-8"))
    graph["sources"]["imu"] = {"plugin": fmt, "path": str(src)}
    graph["sinks"]["out"]["plugin"] = fmt
    graph["sinks"]["out"]["path"] = str(dst)
    graph["sinks"]["out"].update(sink)
    g = folder / f"thesis-{fmt}-{src.stem}{'-' + dst.stem if sink else ''}.yaml"
    with g.open("w", encoding="utf-8") as f:
        yaml.dump(graph, f)
    return g


def convert_graph(folder: Path, src: Path, dst: Path) -> Path:
    g = folder / f"convert-{src.stem}.yaml"
    g.write_text(
        f"imupipe: 1\nsources:\n  imu: {{plugin: csv, path: '{src}'}}\n"
        f"sinks:\n  out: {{plugin: mcap, inputs: [imu], path: '{dst}'}}\n"
    )
    return g


def have_mcap_plugins() -> bool:
    from imupipe.registry import load_registry

    reg = load_registry()
    return reg.get("source", "mcap") is not None and reg.get("sink", "mcap") is not None


# ----------------------------------------------------------------- workers


def peak_rss_mb() -> float:
    """This process's peak resident set size (VmHWM), in MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def w_graph(graph: str, batch_size: int = 4096, one_core: bool = False) -> dict:
    """The graph through the real build/run path; ``one_core``: pinned to one CPU, so that
    the sinks' writer threads cannot use a second core."""
    if one_core:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from imupipe.pipeline.build import build_graph
    from imupipe.pipeline.executor import run_graph
    from imupipe.pipeline.graph import load_graph

    t0 = time.perf_counter()
    report = run_graph(build_graph(load_graph(graph)), batch_size=batch_size)
    return {"samples": report.samples, "seconds": time.perf_counter() - t0}


def w_kernel(n: int, backend: str) -> dict:
    from imupipe.algorithm.dcm import InitAccumulator, ThesisState, propagate_thesis

    d = physical(n)
    seed = InitAccumulator(20).update(d["t_ns"], d["accel"], d["mag"])
    args = (d["t_ns"], d["gyro"], d["accel"], d["mag"])

    def go(k: int) -> float:
        t0 = time.perf_counter()
        propagate_thesis(
            ThesisState(), *(a[:k] for a in args), gyro_unit="deg/s", seed=seed[:k],
            backend=backend,
        )  # fmt: skip
        return time.perf_counter() - t0

    go(1000)  # load (or compile) the kernel: not part of its rate
    best = min(go(n) for _ in range(3 if backend == "numba" else 1))
    return {"samples": n, "seconds": best}


def w_baseline(csv: str, n: int, out: str) -> dict:
    sys.path.insert(0, str(HERE))
    import baseline_pure_python

    t0 = time.perf_counter()
    done = baseline_pure_python.run(csv, out, limit=n)
    return {"samples": done, "seconds": time.perf_counter() - t0}


def w_imufusion(n: int) -> dict:
    import imufusion

    d = physical(n)
    gyro, accel, mag = d["gyro"], d["accel"], d["mag"]
    ahrs = imufusion.Ahrs()
    ahrs.set_sample_period(1 / RATE_HZ)
    t0 = time.perf_counter()
    for i in range(n):
        ahrs.update(gyro[i], accel[i], mag[i])
    return {"samples": n, "seconds": time.perf_counter() - t0}


def w_madgwick(n: int) -> dict:
    from ahrs.filters import Madgwick

    d = physical(n)
    gyro = np.radians(d["gyro"])
    accel = d["accel"] * 9.80665
    mag = d["mag"]
    f = Madgwick(frequency=RATE_HZ)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t0 = time.perf_counter()
    for i in range(n):
        q = f.updateMARG(q, gyr=gyro[i], acc=accel[i], mag=mag[i])
    return {"samples": n, "seconds": time.perf_counter() - t0}


def w_jit_cold() -> dict:
    """First call of every numba kernel imupipe uses, with the empty cache the parent
    points NUMBA_CACHE_DIR at: what a fresh install's first long run pays once."""
    t0 = time.perf_counter()
    import numba  # noqa: F401

    t1 = time.perf_counter()
    from imupipe.algorithm import angles, dcm
    from imupipe.formats import csv_codec, mcap_blocks
    from imupipe.pipeline.batch import Batch
    from imupipe.pipeline.schema import Field, Schema

    d = physical(2000)
    seed = dcm.InitAccumulator(20).update(d["t_ns"], d["accel"], d["mag"])
    out, _ = dcm.propagate_thesis(
        dcm.ThesisState(), d["t_ns"], d["gyro"], d["accel"], d["mag"], gyro_unit="deg/s",
        seed=seed, backend="numba",
    )  # fmt: skip
    angles.formula1(out[20:], backend="numba")
    buf = np.frombuffer(b"1,2\n3,4\n", np.uint8)
    dcm.jit_kernel(csv_codec._parse_int_rows)(buf, 2, 44, np.empty((2, 2), np.int64))
    batch = Batch(d["t_ns"][:3], {"gyro": d["gyro"][:3]})
    csv_codec.RowBlock(batch, Schema((Field("gyro", (3,), "deg/s"),))).render()
    empty = [np.empty(1, t) for t in (np.uint8, np.int64, np.int64, np.int64, np.uint64)]
    dcm.jit_kernel(mcap_blocks.scan_records)(np.zeros(0, np.uint8), *empty)
    t2 = time.perf_counter()
    return {"samples": 0, "seconds": t2 - t0, "import_s": t1 - t0, "compile_s": t2 - t1}


def w_floor(src: str, ref: str, out: str, lib: str, keep: bool = False) -> dict:
    """The I/O floor (issue #17): ``lib`` (polars or pyarrow) reads the graph's input CSV
    and writes a CSV of the graph's output columns and values (``ref``, imupipe's own
    output, loaded before the clock starts). Import and loading are not timed."""
    if lib == "polars":
        import polars as pl

        frame = pl.read_csv(ref)
        t0 = time.perf_counter()
        n = pl.read_csv(src).height
        frame.write_csv(out)
    else:
        import pyarrow.csv as pcsv

        frame = pcsv.read_csv(ref)
        t0 = time.perf_counter()
        n = pcsv.read_csv(src).num_rows
        pcsv.write_csv(frame, out)
    seconds = time.perf_counter() - t0
    size = Path(out).stat().st_size
    if not keep:
        Path(out).unlink()
    return {"samples": n, "seconds": seconds, "bytes": size}


def w_mcap_plain(src: str, n: int, dst: str) -> dict:
    """rosbags + mcap writing the messages of the first ``n`` samples of imupipe's MCAP
    output (``src``): ``serialize_cdr`` and ``Writer.add_message`` per message, zstd
    chunks. The messages are deserialized beforehand, untimed: only the writing is
    measured (the baseline of issue #17's MCAP -> MCAP goal)."""
    from mcap.writer import CompressionType, Writer

    from imupipe.formats.mcap_read import McapScan
    from imupipe.formats.msgs import typestore

    store = typestore(2)
    msgs, channels, primary = [], {}, None
    for m in McapScan(src):
        if primary is None:
            primary = m.channel.id
        if m.channel.id == primary and len(msgs) >= 2 * n:
            break
        channels.setdefault(m.channel.id, (m.channel, m.schema))
        msgs.append((m.channel.id, m.log_time, m.publish_time, m.schema.name,
                     store.deserialize_cdr(m.data, m.schema.name)))  # fmt: skip
    samples = sum(1 for c, *_ in msgs if c == primary)
    t0 = time.perf_counter()
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start("ros2", "bench")
        ids = {}
        for cid, (ch, sch) in channels.items():
            sid = w.register_schema(sch.name, sch.encoding, sch.data)
            ids[cid] = w.register_channel(ch.topic, ch.message_encoding, sid)
        for seq, (cid, log, pub, name, msg) in enumerate(msgs):
            w.add_message(ids[cid], log, bytes(store.serialize_cdr(msg, name)), pub, seq)
        w.finish()
    return {"samples": samples, "seconds": time.perf_counter() - t0}


WORKERS = {
    "floor": w_floor,
    "graph": w_graph,
    "mcap_plain": w_mcap_plain,
    "kernel": w_kernel,
    "baseline": w_baseline,
    "imufusion": w_imufusion,
    "madgwick": w_madgwick,
    "jit_cold": w_jit_cold,
}


def worker_main(name: str, args_json: str) -> None:
    c0 = time.process_time()
    result = WORKERS[name](**json.loads(args_json))
    result["cpu_s"] = time.process_time() - c0
    result["rss_mb"] = peak_rss_mb()
    print(json.dumps(result))


# ----------------------------------------------------------------- driver


class Bench:
    def __init__(self, out: Path, verbose: bool):
        self.out = out
        self.verbose = verbose
        self.env = dict(os.environ)
        # OpenBLAS core-type overrides (set on some machines of this workplace) slow a
        # current numpy; workers run without them (see bench/README.md).
        self.openblas = {k: self.env.pop(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")
                         if k in self.env}  # fmt: skip
        # An installed package has its bytecode compiled; with PYTHONDONTWRITEBYTECODE
        # set (some shells here set it) every run would recompile imupipe's modules.
        self.no_bytecode = self.env.pop("PYTHONDONTWRITEBYTECODE", None) is not None

    def best(self, name: str, repeat: int, env: dict | None = None, **kwargs) -> dict | None:
        """The fastest of ``repeat`` runs (the others were slowed by someone else)."""
        runs = [r for _ in range(repeat) if (r := self.run(name, env, **kwargs))]
        return min(runs, key=lambda r: r["seconds"]) if runs else None

    def run(self, name: str, env: dict | None = None, **kwargs) -> dict | None:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name, json.dumps(kwargs)]
        t0 = time.perf_counter()
        proc = subprocess.run(
            cmd, capture_output=True, text=True, env={**self.env, **(env or {})}, cwd=REPO
        )
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
            print(f"  ! {name} {kwargs} failed:\n{tail}", file=sys.stderr)
            return None
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        result["process_s"] = wall
        if self.verbose:
            print(f"  . {name} {kwargs}: {result}", file=sys.stderr)
        return result

    def whole(self, cmd: list[str], samples: int = 0, rss: bool = True,
              env: dict | None = None) -> dict | None:  # fmt: skip
        """``cmd`` as a whole process, as a user runs it: wall time from spawn to exit
        (start-up included), the child's own CPU time (``wait4``) and, with ``rss``, its
        peak RSS: ``VmHWM`` of /proc/PID/status, read every 10 ms until it exits
        (``wait4``'s ``ru_maxrss`` would count this big parent's memory, which the child
        shares between fork and exec)."""
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=REPO, env={**self.env, **(env or {})},
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
        peak_kb = 0
        status_file = Path(f"/proc/{proc.pid}/status")
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG if rss else 0)
            if pid:
                break
            with contextlib.suppress(OSError, ValueError, IndexError):
                for line in status_file.read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        peak_kb = max(peak_kb, int(line.split()[1]))
            time.sleep(0.01)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        stderr = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        if proc.stderr:
            proc.stderr.close()
        if proc.returncode != 0:
            tail = "\n".join(stderr.strip().splitlines()[-5:])
            print(f"  ! {' '.join(cmd[-2:])} failed:\n{tail}", file=sys.stderr)
            return None
        result = {"samples": samples, "seconds": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
                  "rss_mb": peak_kb / 1024 if rss else math.nan}  # fmt: skip
        if self.verbose:
            print(f"  . {' '.join(cmd[-2:])}: {result}", file=sys.stderr)
        return result

    def process_time(self, cmd: list[str], env: dict | None = None, repeat: int = 3) -> float:
        """Best wall time of a whole command (start-up included)."""
        best = math.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True, cwd=REPO,
                           env={**self.env, **(env or {})})  # fmt: skip
            best = min(best, time.perf_counter() - t0)
        return best


def whole_ratio(r: dict | None, base: float | None, floor: dict | None) -> str:
    """A whole-process row's ratios: to the per-sample baseline, and to the I/O floor."""
    ratio = f"{fmt_ratio(rate(r), base)} per-sample Python"
    if r and floor:
        ratio += f"; {r['seconds'] / floor['seconds']:.2f}x the I/O floor"
    return ratio


def fastest(runs: list[dict | None]) -> dict | None:
    ok = [r for r in runs if r]
    return min(ok, key=lambda r: r["seconds"]) if ok else None


def cpu_steal() -> tuple[int, int]:
    """(steal, total) jiffies so far (/proc/stat): time the hypervisor gave others."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def rate(r: dict | None) -> float | None:
    if not r or not r.get("seconds"):
        return None
    return r["samples"] / r["seconds"]


def fmt_rate(x: float | None) -> str:
    if x is None:
        return "n/a"
    return f"{x / 1e6:.2f} M" if x >= 1e6 else f"{x / 1e3:.0f} k"


def fmt_ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or b == 0:
        return "n/a"
    return f"{a / b:.1f}x"


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numba

    return {
        "nproc": os.cpu_count(),
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "load": " ".join(f"{v:.1f}" for v in os.getloadavg()),
    }


# ----------------------------------------------------------------- as the user runs it


def imupipe_command() -> list[str]:
    """The ``imupipe`` console script of this interpreter's environment (what a user
    types), else ``python -m imupipe``."""
    script = Path(sys.executable).with_name("imupipe")
    return [str(script)] if script.exists() else [sys.executable, "-m", "imupipe"]


def floor_lib() -> list[str]:
    """The I/O-floor libraries installed (the ``bench`` extra installs both)."""
    import importlib.util

    return [m for m in ("polars", "pyarrow") if importlib.util.find_spec(m) is not None]


def fresh(path: Path) -> Path:
    """Remove an output of an earlier run before a timed run writes it again (untimed),
    then let the file system settle (``os.sync``): every timed writer, imupipe, the
    baseline and the I/O floor, writes a new file. Replacing a file that is on disk
    costs more than writing a new one (its blocks are freed; on this machine's
    ``discard`` mount 0.13-0.2 s for 300 MB, whoever replaces it): :func:`replace_runs`
    measures that apart."""
    path.unlink(missing_ok=True)
    os.sync()
    return path


def replace_runs(b: Bench, n: int, cmd: list[str], dst: Path, src: Path, lib: str,
                 notes: list[str]) -> None:  # fmt: skip
    """The timed rows write new files (:func:`fresh`); a re-run replaces the output it
    made before. One run of each, imupipe and the floor, over its earlier output, says
    what that adds (a note; the file system's cost, paid by whoever replaces a file)."""

    def note(name: str, r: dict | None) -> None:
        if r:
            notes.append(f"{name} at {n:,} samples over its earlier output: {r['seconds']:.2f} s")

    os.sync()  # dst: the last timed run's output
    note("imupipe run", b.whole(cmd, n))
    floor_out = fresh(dst.with_suffix(f".{lib}.csv"))

    def floor() -> dict | None:
        return b.run("floor", src=str(src), ref=str(dst), lib=lib, out=str(floor_out), keep=True)

    floor()  # its earlier output
    os.sync()
    note(f"the I/O floor ({lib})", floor())
    floor_out.unlink(missing_ok=True)


def whole_process_runs(b: Bench, n: int, graph: str, dst: Path, src: Path, repeat: int,
                       results: dict, notes: list[str], floor: bool = True,
                       compare_to: Path | None = None) -> None:  # fmt: skip
    """Issue #17: ``imupipe run -q GRAPH`` as a whole process (best of ``repeat``), the
    I/O floor (polars or pyarrow reading ``src`` and writing ``dst``'s columns, the faster
    of the two, best of ``repeat``), interleaved; and ``dst``'s bytes against the last
    bench run's (its SHA-1 is kept in --out): the output must not change. ``floor``: the
    floor's libraries hold the whole output in memory, so it is left out past 1M.
    ``compare_to``: the same whole process with that imupipe tree, interleaved too."""
    import hashlib

    cmd = [*imupipe_command(), "run", "-q", graph]
    libs = floor_lib() if floor else []
    runs: dict[str, list] = {"whole": [], "old": [], **{lib: [] for lib in libs}}
    for _ in range(repeat):
        if compare_to is not None:
            fresh(dst)
            runs["old"].append(b.whole(cmd, n, env={"PYTHONPATH": str(compare_to.resolve())}))
        fresh(dst)
        runs["whole"].append(b.whole(cmd, n))
        for lib in libs:
            floor_out = fresh(dst.with_suffix(f".{lib}.csv"))
            runs[lib].append(b.run("floor", src=str(src), ref=str(dst), lib=lib,
                                   out=str(floor_out)))  # fmt: skip
    results[f"whole_csv_{n}"] = fastest(runs["whole"])
    if compare_to is not None:
        results[f"old_whole_csv_{n}"] = fastest(runs["old"])
    floors = {lib: fastest(runs[lib]) for lib in libs}
    floors = {lib: r for lib, r in floors.items() if r}
    if floors:
        lib = min(floors, key=lambda k: floors[k]["seconds"])
        results[f"floor_{n}"] = {**floors[lib], "lib": lib}
        for other, r in floors.items():
            mb_in, mb_out = src.stat().st_size / 1e6, r["bytes"] / 1e6
            notes.append(f"I/O floor at {n:,} samples, {other}: {r['seconds']:.2f} s "
                         f"(reads {mb_in:.0f} MB, writes {mb_out:.0f} MB)")  # fmt: skip
        replace_runs(b, n, cmd, dst, src, lib, notes)
        # The floor's figure leaves out its start-up; imupipe's whole process has its own.
        start = b.process_time([sys.executable, "-c", f"import {lib}"], repeat=5)
        whole, fl = results[f"whole_csv_{n}"], results[f"floor_{n}"]
        if whole and math.isfinite(start):
            total = fl["seconds"] + start
            ratio = whole["seconds"] / total
            notes.append(f"I/O floor at {n:,} samples with its own start-up (a Python process "
                         f"importing {lib}: {start:.2f} s, best of 5): {total:.2f} s; the "
                         f"`imupipe run` whole process is {ratio:.2f}x that")  # fmt: skip
    digest = hashlib.sha1(dst.read_bytes()).hexdigest()
    stamp = dst.with_name(dst.name + ".sha1")
    if stamp.exists():
        same = stamp.read_text().strip() == digest
        notes.append(f"CSV output at {n:,} samples: "
                     + ("byte-identical to the previous bench run's" if same
                        else "DIFFERS from the previous bench run's"))  # fmt: skip
        results[f"same_bytes_{n}"] = same
    stamp.write_text(digest)


def startup_runs(b: Bench, repeat: int = 5) -> dict[str, float]:
    """Issue #17's start-up figures: best of ``repeat`` whole processes."""
    cmd = imupipe_command()
    out = {}
    for key, argv in (("version", ["--version"]), ("help", ["--help"]),
                      ("thesis", ["run", "-q", "examples/thesis.yaml"])):  # fmt: skip
        runs = [b.whole([*cmd, *argv], rss=False) for _ in range(repeat)]
        out[key] = min((r["seconds"] for r in runs if r), default=math.inf)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="imupipe performance benchmark (bench/README.md)")
    ap.add_argument("--sizes", default=None, help="comma-separated sample counts")
    ap.add_argument("--quick", action="store_true", help="small sizes and subsets (~1 min)")
    ap.add_argument("--out", type=Path, default=HERE / "out", help="inputs and outputs")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument(
        "--compare-to",
        type=Path,
        default=None,
        help="another imupipe source tree (e.g. `git archive` of an older commit): its "
        "CSV -> CSV rows are measured too, in the same run (before/after)",
    )
    ap.add_argument("--no-mcap", action="store_true", help="leave out the MCAP rows")
    ap.add_argument("--verbose", "-v", action="store_true")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker_main(*args.worker)
        return 0

    if args.sizes:
        sizes = [int(s.replace("_", "")) for s in args.sizes.split(",")]
    else:
        sizes = [200_000] if args.quick else [1_000_000, 10_000_000]
    sub_base = 20_000 if args.quick else 100_000
    sub_madgwick = 5_000 if args.quick else 20_000
    sub_mcap = 10_000 if args.quick else 50_000  # rosbags + mcap baseline (samples)
    n_kernel = 1_000_000
    sub_py_kernel = 50_000 if args.quick else 200_000
    n_fusion = 200_000 if args.quick else 1_000_000
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    b = Bench(out, args.verbose)
    info = machine()
    print(
        f"machine: {info['nproc']} cores, {info['cpu']}; Python {info['python']}, "
        f"numpy {info['numpy']}, numba {info['numba']}; load average at start {info['load']}"
    )
    if b.openblas:
        print(f"(workers run without {', '.join(b.openblas)}; see bench/README.md)")
    if b.no_bytecode:
        print("(workers run without PYTHONDONTWRITEBYTECODE; see bench/README.md)")
    mcap = have_mcap_plugins() and not args.no_mcap
    steal0 = cpu_steal()
    results: dict[str, dict | None] = {}
    notes: list[str] = []

    print("generating inputs ...", file=sys.stderr)
    biggest = max([*sizes, sub_base])
    raw = {n: write_raw_csv(out / f"raw-{n}.csv", n) for n in sorted({*sizes, biggest})}
    src_base = raw[biggest]

    # Warm numba's cache (a fresh checkout compiles once here, outside every timing).
    warm = out / "raw-60000.csv"
    write_raw_csv(warm, 60_000)
    b.run("graph", graph=str(thesis_graph(out, "csv", warm, out / "warm.out.csv")))
    if args.compare_to:
        b.run("graph", env={"PYTHONPATH": str(args.compare_to.resolve())},
              graph=str(thesis_graph(out, "csv", warm, out / "warm.out.csv")))  # fmt: skip

    # -- baselines
    print("baselines ...", file=sys.stderr)
    results["baseline"] = b.run("baseline", csv=str(src_base), n=sub_base,
                                out=str(out / "baseline.out.csv"))  # fmt: skip
    results["imufusion"] = b.best("imufusion", 2, n=n_fusion)
    results["madgwick"] = b.best("madgwick", 2, n=sub_madgwick)

    # -- correctness of the baseline: same bytes as imupipe on a small input
    small = write_raw_csv(out / "raw-3000.csv", 3000)
    b.run("graph", graph=str(thesis_graph(out, "csv", small, out / "check.imupipe.csv")))
    b.run("baseline", csv=str(small), n=3000, out=str(out / "check.baseline.csv"))
    same = (out / "check.imupipe.csv").read_bytes() == (out / "check.baseline.csv").read_bytes()
    notes.append(
        "baseline check (3,000 samples): "
        + ("byte-identical to imupipe's CSV" if same else "DIFFERS from imupipe's CSV")
    )

    # -- kernels
    print("kernels ...", file=sys.stderr)
    results["kernel_numba"] = b.run("kernel", n=n_kernel, backend="numba")
    results["kernel_python"] = b.run("kernel", n=sub_py_kernel, backend="python")

    # -- graphs
    for n in sizes:
        print(f"graphs, {n:,} samples ...", file=sys.stderr)
        dst = out / f"orientation-{n}.csv"
        graph = str(thesis_graph(out, "csv", raw[n], dst))
        repeat = 3 if n <= 1_000_000 else 1
        runs: dict[str, list[dict]] = {"csv": [], "old": [], "base": [], "one": []}
        for _ in range(repeat):
            # interleaved with the baseline, so that both see the same machine; every
            # run writes a new output, as the I/O floor does (see replace_runs)
            fresh(dst)
            runs["csv"].append(b.run("graph", graph=graph))
            if n == min(sizes) and hasattr(os, "sched_setaffinity"):
                fresh(dst)
                runs["one"].append(b.run("graph", graph=graph, one_core=True))
            if args.compare_to:
                old = {"PYTHONPATH": str(args.compare_to.resolve())}
                fresh(dst)
                runs["old"].append(b.run("graph", env=old, graph=graph))
            if n == min(sizes):
                base_out = fresh(out / "baseline.out.csv")
                runs["base"].append(b.run("baseline", csv=str(src_base), n=sub_base,
                                          out=str(base_out)))  # fmt: skip
        results[f"csv_{n}"] = fastest(runs["csv"])
        if runs["one"]:
            results[f"one_core_{n}"] = fastest(runs["one"])
        if args.compare_to:
            results[f"old_csv_{n}"] = fastest(runs["old"])
        results["baseline"] = fastest([results["baseline"], *runs["base"]])
        whole_process_runs(b, n, graph, dst, raw[n], repeat, results, notes,
                           floor=n <= 1_000_000, compare_to=args.compare_to)  # fmt: skip
        dst.unlink(missing_ok=True)
        if mcap:
            src = out / f"raw-{n}.mcap"
            stamp = src.with_name(src.name + ".ok")
            if not (src.exists() and stamp.exists() and stamp.read_text() == str(n)):
                results[f"conv_{n}"] = b.run("graph", graph=str(convert_graph(out, raw[n], src)))
                stamp.write_text(str(n))
            dst = out / f"orientation-{n}.mcap"
            results[f"mcap_{n}"] = b.run("graph", graph=str(thesis_graph(out, "mcap", src, dst)))
            if n == min(sizes) and dst.exists():  # the same messages, rosbags + mcap
                results["mcap_plain"] = b.run("mcap_plain", src=str(dst), n=min(n, sub_mcap),
                                              dst=str(out / "plain.mcap"))  # fmt: skip
                (out / "plain.mcap").unlink(missing_ok=True)
            if args.compare_to:  # byte-identical output? (no timed flush: same chunks)
                old = {"PYTHONPATH": str(args.compare_to.resolve())}
                same = []
                for tag, env in (("new", None), ("old", old)):
                    o = out / f"orientation-{n}.{tag}.mcap"
                    g = thesis_graph(out, "mcap", src, o, flush_interval=None)
                    results[f"{tag}_mcap_{n}"] = b.run("graph", env=env, graph=str(g))
                    same.append(o)
                same_bytes = "yes" if filecmp.cmp(*same, shallow=False) else "NO"
                notes.append(f"MCAP -> MCAP output at {n:,} samples byte-identical to "
                             f"{args.compare_to.name}'s: {same_bytes}")  # fmt: skip
                for o in same:
                    o.unlink(missing_ok=True)
            dst.unlink(missing_ok=True)

    # -- start-up
    print("start-up ...", file=sys.stderr)
    imupipe = [sys.executable, "-m", "imupipe", "run", "-q", "examples/thesis.yaml"]
    t_auto = b.process_time(imupipe)
    t_numba = b.process_time([*imupipe, "--set", "stages.propagate.backend=numba"])
    t_python = b.process_time(imupipe, env={"IMUPIPE_NO_NUMBA": "1"})
    startup = startup_runs(b)
    cold_dir = Path(tempfile.mkdtemp(prefix="imupipe-numba-cold-"))
    try:
        results["jit_cold"] = b.run("jit_cold", env={"NUMBA_CACHE_DIR": str(cold_dir)})
    finally:
        shutil.rmtree(cold_dir, ignore_errors=True)

    # -- report
    base = rate(results["baseline"])
    fusion = rate(results["imufusion"])
    madg = rate(results["madgwick"])
    kn = rate(results["kernel_numba"])
    rows = [("run", "samples", "samples/s", "ratio", "wall s", "CPU s", "peak RSS")]

    def add(label: str, r: dict | None, ratio: str, samples: int | None = None) -> None:
        n = samples if samples is not None else (r or {}).get("samples")
        rss = f"{r['rss_mb']:.0f} MB" if r else "n/a"
        wall = f"{r['seconds']:.2f}" if r else ""
        cpu = f"{r['cpu_s']:.2f}" if r else ""
        rows.append((label, f"{n:,}" if n else "", fmt_rate(rate(r)), ratio, wall, cpu, rss))

    for n in sizes:
        r = results.get(f"csv_{n}")
        add("thesis graph CSV -> CSV", r, f"{fmt_ratio(rate(r), base)} per-sample Python")
    for n in sizes:
        fl = results.get(f"floor_{n}")
        r = results.get(f"whole_csv_{n}")
        add("  same, `imupipe run` whole process", r, whole_ratio(r, base, fl))
        old = results.get(f"old_whole_csv_{n}")
        if old:
            add(f"  same, whole process, {args.compare_to.name}", old, whole_ratio(old, base, fl))
        r = results.get(f"csv_{n}")
        if r and fl:
            add("  same, in-process", r, f"{r['seconds'] / fl['seconds']:.2f}x the I/O floor")
        if fl:
            add(f"  I/O floor: {fl['lib']} reads the input, writes the output CSV", fl, "1.0x")
    for n in sizes:
        if f"one_core_{n}" in results:
            r = results[f"one_core_{n}"]
            add("  same, pinned to one core", r, f"{fmt_ratio(rate(r), base)} per-sample Python")
    for n in sizes:
        if f"old_csv_{n}" in results:
            r = results[f"old_csv_{n}"]
            add(
                f"  same, {args.compare_to.name}",
                r,
                f"{fmt_ratio(rate(r), base)} per-sample Python",
            )
    for n in sizes:
        r = results.get(f"mcap_{n}")
        if mcap:
            plain = rate(results.get("mcap_plain"))
            add("thesis graph MCAP -> MCAP", r, f"{fmt_ratio(rate(r), base)} per-sample Python, "
                f"{fmt_ratio(rate(r), plain)} rosbags + mcap")  # fmt: skip
        else:
            why = "n/a (--no-mcap)" if args.no_mcap else "n/a (no mcap plugin)"
            rows.append(("thesis graph MCAP -> MCAP", f"{n:,}", why, *[""] * 4))
    for n in sizes:
        if f"conv_{n}" in results:
            add("(input prep: raw CSV -> MCAP)", results[f"conv_{n}"], "")
    add("propagation kernel, numba", results["kernel_numba"],
        f"{fmt_ratio(kn, fusion)} imufusion, {fmt_ratio(kn, madg)} Madgwick")  # fmt: skip
    add("propagation kernel, Python fallback", results["kernel_python"],
        f"{fmt_ratio(rate(results['kernel_python']), base)} per-sample Python")  # fmt: skip
    add("baseline: per-sample pure Python CSV -> CSV", results["baseline"], "1.0x")
    add("baseline: imufusion Ahrs.update loop", results["imufusion"], "")
    add("baseline: ahrs Madgwick updateMARG loop", results["madgwick"], "")
    if mcap:
        add("baseline: rosbags + mcap writing MCAP", results.get("mcap_plain"), "")
    # -- float CSV reading (issue #17): bench/float_csv.py, whole processes, its
    # baselines (pyarrow on one thread, numpy's loadtxt) measured here in the same run
    print("float CSV reading ...", file=sys.stderr)
    sys.path.insert(0, str(HERE))
    import float_csv

    results["float_csv"] = fcsv = float_csv.measure(out, 200_000 if args.quick else 1_000_000)
    for label, r, ratio in float_csv.rows(fcsv):
        add(label, r, ratio)
    notes.extend(float_csv.notes(fcsv))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    print()
    for k, row in enumerate(rows):
        print("  ".join(c.ljust(w) if i in (0, 3) else c.rjust(w)
                        for i, (c, w) in enumerate(zip(row, widths, strict=True))))  # fmt: skip
        if k == 0:
            print("  ".join("-" * w for w in widths))
    print()
    print(
        f"short graph end to end (examples/thesis.yaml, 3,000 samples, whole process): "
        f"{t_auto:.2f} s with backend auto (no numba start-up), {t_numba:.2f} s with numba "
        f"forced, {t_python:.2f} s with IMUPIPE_NO_NUMBA=1"
    )
    shown = (("version", "--version"), ("help", "--help"),
             ("thesis", "run -q examples/thesis.yaml"))  # fmt: skip
    print("start-up, whole processes (best of 5): "
          + ", ".join(f"`imupipe {a}` {startup[k]:.2f} s" for k, a in shown))  # fmt: skip
    jc = results.get("jit_cold")
    if jc:
        notes.append(
            f"numba with an empty cache: import {jc['import_s']:.2f} s + compiling every "
            f"kernel {jc['compile_s']:.2f} s, once per install (then cached)"
        )
    notes.append(
        f"per-sample Python baseline: best of 4 runs on the first {sub_base:,} samples, "
        f"interleaved with the {min(sizes):,}-sample graph runs (best of 3); Madgwick on "
        f"{sub_madgwick:,} (rate extrapolated: "
        + (f"{1e6 / madg:.0f} s per million samples)" if madg else "n/a)")
    )
    if results["kernel_python"]:
        notes.append(f"Python-fallback kernel measured on {sub_py_kernel:,} samples")
    # flatness
    if len(sizes) > 1:
        lo, hi = min(sizes), max(sizes)
        for fmt in ("csv", "mcap"):
            a, z = results.get(f"{fmt}_{lo}"), results.get(f"{fmt}_{hi}")
            if a and z:
                notes.append(
                    f"{fmt.upper()} {lo:,} -> {hi:,} samples: rate x{rate(z) / rate(a):.2f}, "
                    f"peak RSS {a['rss_mb']:.0f} -> {z['rss_mb']:.0f} MB"
                )
    steal1 = cpu_steal()
    if steal1[1] > steal0[1]:
        share = (steal1[0] - steal0[0]) / (steal1[1] - steal0[1])
        notes.append(f"CPU time stolen by the hypervisor during the run: {share:.0%}")
    notes.append(f"load average at the end: {machine()['load']}")
    for line in notes:
        print(f"note: {line}")
    # goals (issue #6)
    goals = []
    if kn:
        goals.append(("kernel >= 5M samples/s", kn >= 5e6))
        if fusion:
            goals.append(("kernel >= 5x imufusion's loop", kn >= 5 * fusion))
    r1 = results.get(f"csv_{min(sizes)}")
    if r1 and base:
        goals.append(
            (f"CSV -> CSV at {min(sizes):,} >= 10x per-sample Python", rate(r1) >= 10 * base)
        )
    for key in [k for k in results if k.startswith(("csv_", "mcap_"))]:
        if results[key]:
            goals.append((f"{key} peak RSS <= 300 MB", results[key]["rss_mb"] <= 300))
    goals += issue17_goals(results, sizes, base, startup)
    print("goals: " + "; ".join(f"{g}: {'yes' if ok else 'NO'}" for g, ok in goals))
    if args.json:
        args.json.write_text(json.dumps({"machine": info, "results": results}, indent=1))
    return 0


def issue17_goals(results: dict, sizes: list[int], base: float | None,
                  startup: dict[str, float]) -> list[tuple[str, bool]]:  # fmt: skip
    """Issue #17's acceptance, from this run's figures."""
    goals = [("`imupipe --version` <= 0.25 s", startup["version"] <= 0.25),
             ("`imupipe run examples/thesis.yaml` <= 0.6 s", startup["thesis"] <= 0.6)]  # fmt: skip
    n = 1_000_000 if 1_000_000 in sizes else min(sizes)
    whole, inproc, fl = (results.get(f"{k}_{n}") for k in ("whole_csv", "csv", "floor"))
    if whole and base:
        goals.append((f"CSV -> CSV at {n:,}, whole process >= 20x per-sample Python",
                      rate(whole) >= 20 * base))  # fmt: skip
    if whole and fl:
        goals.append(("whole process <= 2x the I/O floor", whole["seconds"] <= 2 * fl["seconds"]))
    if inproc and fl:
        goals.append(("in-process <= 1.5x the I/O floor", inproc["seconds"] <= 1.5 * fl["seconds"]))
    for key in [k for k in results if k.startswith("same_bytes_")]:
        goals.append((f"CSV output at {key[11:]} unchanged", bool(results[key])))
    mcap, plain = results.get(f"mcap_{n}"), results.get("mcap_plain")
    if mcap:
        goals.append((f"MCAP -> MCAP at {n:,}, in-process >= 1M samples/s", rate(mcap) >= 1e6))
        if plain:
            goals.append(("MCAP -> MCAP >= 10x rosbags + mcap", rate(mcap) >= 10 * rate(plain)))
    fcsv = results.get("float_csv") or {}
    me, pa = fcsv.get("imupipe"), fcsv.get("pyarrow")
    if me and pa:
        goals.append(("float CSV read >= pyarrow one thread, after start-up",
                      pa["read_s"] >= me["read_s"]))  # fmt: skip
        goals.append(("float CSV read >= pyarrow one thread, whole process",
                      pa["seconds"] >= me["seconds"]))  # fmt: skip
    return goals


if __name__ == "__main__":
    raise SystemExit(main())
