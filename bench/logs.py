"""Log conversion throughput: ``imupipe convert`` vs the straightforward per-message route.

    python bench/logs.py [--samples 1000000] [--keep DIR] [--skip-codec]

Generates its own raw IMU recording (canonical CSV, 50 Hz, ``/imupipe/raw`` messages)
and measures, side by side in the same run, each route in a fresh subprocess (so each
peak RSS is its own):

* CSV -> MCAP: ``imupipe convert`` (the in-process API: the same graph as the command)
  vs ``csv.reader`` + rosbags ``serialize_cdr`` per message + ``mcap.writer.Writer``;
* MCAP -> CSV: ``imupipe convert`` vs ``mcap.reader.make_reader(...).iter_messages()``
  + rosbags ``deserialize_cdr`` per message + ``csv.writer``.

It prints samples/s, the speed-up (goal: at least 5x) and the peak RSS of every route,
and checks that CSV -> MCAP -> CSV through imupipe gives back the identical file.

The codec micro-benchmark (1M ``sensor_msgs/Imu``: encode+write and
read+decode, vectorised vs per message) that used to be an opt-in test.

Then the flight logs (``--only-flight`` for this section alone): a synthetic ArduPilot
DataFlash log (``--flight-minutes``, two IMUs at 400 Hz) to CSV, ``imupipe convert`` vs a
pymavlink DFReader loop writing the same rows (goal: at least 10x); a ULog file
(``--ulog``, default pyulog's 4 MB sample.ulg, bundled in tests/data/logs) to CSV vs
pyulog's own load of the whole file and of the topics read (goal: within 1.5x of the
former; pyulog is the parser).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RAW = "imupipe_msgs/msg/RawImu"
HEADER = (
    "t_ns,accel_x [lsb],accel_y [lsb],accel_z [lsb],gyro_x [lsb],gyro_y [lsb],gyro_z [lsb],"
    "mag_x [lsb],mag_y [lsb],mag_z [lsb],mag_ref_x [lsb],mag_ref_y [lsb],mag_ref_z [lsb],"
    "temp [lsb]"
)


def peak_rss_mb() -> float:
    """This process's peak RSS: VmHWM, since Linux carries ``ru_maxrss`` over ``exec``
    from the (v)forking parent."""
    with open("/proc/self/status") as status:
        hwm = next(line for line in status if line.startswith("VmHWM:"))
    return int(hwm.split()[1]) / 1024  # kB


# ------------------------------------------------------------------------ data


def make_csv(path: Path, n: int, seed: int = 0) -> None:
    """A raw recording in canonical CSV, written in blocks (bounded memory)."""
    from imupipe.formats.csv_codec import format_rows, header_line
    from imupipe.pipeline.batch import Batch
    from imupipe.pipeline.schema import Schema, canonical_field

    names = ("accel", "gyro", "mag", "mag_ref", "temp")
    schema = Schema(tuple(canonical_field(f, "lsb") for f in names))
    rng = np.random.default_rng(seed)
    base = np.array([130, -10, 3600, -20, 15, 35, -290, -310, -245, 1250, 1150, 1185, -1885])
    block = 100_000
    with path.open("wb") as f:
        f.write(header_line(schema).encode())
        for start in range(0, n, block):
            k = min(block, n - start)
            t = 20_000_000 + (np.arange(start, start + k, dtype=np.int64) * 20_000_000)
            v = base + rng.integers(-40, 41, size=(k, 13))
            cols = {
                "accel": v[:, 0:3],
                "gyro": v[:, 3:6],
                "mag": v[:, 6:9],
                "mag_ref": v[:, 9:12],
                "temp": v[:, 12],
            }
            f.write(format_rows(Batch(t, cols), schema))


# ---------------------------------------------------------------------- routes


def route_imupipe(src: Path, dst: Path) -> None:
    from imupipe.cli.convert import build_convert_graph, detect_format, output_format
    from imupipe.pipeline.build import build_graph
    from imupipe.pipeline.executor import run_graph

    spec = build_convert_graph(src, detect_format(src), dst, output_format(dst))
    run_graph(build_graph(spec))


def route_plain_csv2mcap(src: Path, dst: Path) -> None:
    from mcap.writer import CompressionType, Writer

    from imupipe.formats.mcap_write import ros2_schema
    from imupipe.formats.msgs import typestore

    store = typestore(2)
    T = store.types
    Raw, Hdr, Time = T[RAW], T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    with src.open(newline="") as fin, dst.open("wb") as fout:
        w = Writer(fout, compression=CompressionType.ZSTD)
        w.start("ros2", "bench")
        sid = w.register_schema(RAW, "ros2msg", ros2_schema(RAW))
        cid = w.register_channel("/imupipe/raw", "cdr", sid)
        reader = csv.reader(fin)
        next(reader)
        for seq, row in enumerate(reader):
            t = int(row[0])
            v = [int(x) for x in row[1:]]
            msg = Raw(
                Hdr(Time(t // 10**9, t % 10**9), "imu_link"),
                np.array(v[0:3], np.int16),
                np.array(v[3:6], np.int16),
                np.array(v[6:9], np.int16),
                np.array(v[9:12], np.int16),
                v[12],
                0,
            )
            w.add_message(cid, t, bytes(store.serialize_cdr(msg, RAW)), t, seq)
        w.finish()


def route_plain_mcap2csv(src: Path, dst: Path) -> None:
    from mcap.reader import make_reader

    from imupipe.formats.msgs import typestore

    store = typestore(2)
    with src.open("rb") as fin, dst.open("w", newline="") as fout:
        out = csv.writer(fout, lineterminator="\n")
        fout.write(HEADER + "\n")
        for _schema, _channel, m in make_reader(fin).iter_messages():
            r = store.deserialize_cdr(m.data, RAW)
            st = r.header.stamp
            out.writerow(
                [
                    st.sec * 1_000_000_000 + st.nanosec,
                    *r.accel.tolist(),
                    *r.gyro.tolist(),
                    *r.mag.tolist(),
                    *r.mag_ref.tolist(),
                    r.temp,
                ]
            )


def route_pymavlink_dataflash2csv(src: Path, dst: Path) -> None:
    """A pymavlink DFReader loop over the IMU (instance 0) and MAG messages: the same
    rows and columns as ``imupipe convert`` writes (MAG held onto the IMU rows)."""
    from pymavlink import DFReader

    reader = DFReader.DFReader_binary(str(src))
    mag = None
    mag_t = None
    with dst.open("w", newline="") as fout:
        out = csv.writer(fout, lineterminator="\n")
        while (m := reader.recv_match(type=["IMU", "MAG"])) is not None:
            if getattr(m, "I", 0) != 0:
                continue
            t = m.TimeUS * 1000
            if m.get_type() == "MAG":
                mag, mag_t = (m.MagX / 1000.0, m.MagY / 1000.0, m.MagZ / 1000.0), t
                continue
            fresh = mag is not None and t - mag_t <= 500_000_000
            out.writerow(
                [
                    t,
                    m.AccX,
                    m.AccY,
                    m.AccZ,
                    m.GyrX,
                    m.GyrY,
                    m.GyrZ,
                    *(mag if fresh else ("",) * 3),
                    m.T,
                ]
            )


def route_pyulog_load(src: Path, dst: Path) -> None:
    """pyulog parsing the topics the ulog source reads (what ``imupipe convert`` starts with)."""
    from pyulog import ULog

    from imupipe.plugins.ulog import _TOPICS

    ULog(str(src), _TOPICS)


def route_pyulog_load_all(src: Path, dst: Path) -> None:
    """pyulog parsing every topic of the file."""
    from pyulog import ULog

    ULog(str(src))


ROUTES = {
    "imupipe": route_imupipe,
    "pymavlink_dataflash2csv": route_pymavlink_dataflash2csv,
    "pyulog_load": route_pyulog_load,
    "pyulog_load_all": route_pyulog_load_all,
    "plain_csv2mcap": route_plain_csv2mcap,
    "plain_mcap2csv": route_plain_mcap2csv,
}


def run_route(name: str, src: Path, dst: Path) -> dict:
    """Run one route in a fresh interpreter; its wall time and peak RSS."""
    cmd = [sys.executable, __file__, "--route", name, "--src", str(src), "--dst", str(dst)]
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SystemExit(f"route {name} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def best_of(k: int, name: str, src: Path, dst: Path) -> dict:
    """The fastest of ``k`` runs (a shared machine's noise only ever adds time)."""
    return min((run_route(name, src, dst) for _ in range(k)), key=lambda r: r["seconds"])


def rss_now_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def child(name: str, src: Path, dst: Path) -> None:
    # imports are not part of the timing, nor of the memory a route needs
    import mcap.reader
    import mcap.writer
    import pymavlink.DFReader
    import pyulog

    import imupipe.formats.msgs
    import imupipe.pipeline.build
    import imupipe.plugins
    import imupipe.registry

    imupipe.formats.msgs.typestore(2)
    imupipe.registry.load_registry()  # the plugin registry, built once per process
    del mcap, imupipe, pymavlink, pyulog
    base = rss_now_mb()
    t0 = time.perf_counter()
    ROUTES[name](src, dst)
    seconds = time.perf_counter() - t0
    print(json.dumps({"seconds": seconds, "rss_mb": peak_rss_mb(), "base_mb": base}))


def digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------- codec


def bench_codec(n: int, tmp: Path) -> None:
    """Encode+write and read+decode n Imu messages: vectorised vs per message."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    from imupipe.formats import ros_codec as rc
    from imupipe.formats.mcap_read import iter_mcap
    from imupipe.formats.mcap_write import McapLogWriter, ros2_schema

    rng = np.random.default_rng(0)
    t = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 10_000_000
    accel = rng.normal(size=(n, 3))
    gyro = rng.normal(size=(n, 3))
    q = rng.normal(size=(n, 4))
    dcm = rc.quat_enu_to_dcm_nwu(q / np.linalg.norm(q, axis=1, keepdims=True))
    fields = {"accel": accel, "gyro": gyro, "dcm": dcm}
    units = {"accel": "g", "gyro": "deg/s"}
    batch = 65536
    out = {}

    fast = tmp / "fast.mcap"
    t0 = time.perf_counter()
    with McapLogWriter(fast) as w:
        for i in range(0, n, batch):
            s = slice(i, i + batch)
            w.write_fields("/imu/data", t[s], {k: v[s] for k, v in fields.items()}, units)
    out["write vectorised"] = time.perf_counter() - t0

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    Imu, Hdr, Time = (
        T["sensor_msgs/msg/Imu"],
        T["std_msgs/msg/Header"],
        T["builtin_interfaces/msg/Time"],
    )
    Quat, Vec = T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    slow = tmp / "slow.mcap"
    t0 = time.perf_counter()
    with slow.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start("ros2", "bench")
        sid = w.register_schema(
            "sensor_msgs/msg/Imu", "ros2msg", ros2_schema("sensor_msgs/msg/Imu")
        )
        cid = w.register_channel("/imu/data", "cdr", sid)
        zeros = np.zeros(9)
        for i in range(0, n, batch):
            s = slice(i, i + batch)
            qq = rc.dcm_nwu_to_quat_enu(dcm[s])  # same math, per-message serialisation
            a = accel[s] * 9.80665
            g = np.deg2rad(gyro[s])
            for j, ti in enumerate(t[s].tolist()):
                msg = Imu(
                    Hdr(Time(ti // 10**9, ti % 10**9), "imu_link"),
                    Quat(*qq[j]),
                    zeros,
                    Vec(*g[j]),
                    zeros,
                    Vec(*a[j]),
                    zeros,
                )
                w.add_message(cid, ti, bytes(store.serialize_cdr(msg, "sensor_msgs/msg/Imu")), ti)
        w.finish()
    out["write per-message"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    acc = np.empty((n, 3))
    with slow.open("rb") as f:
        for k, (_s, _c, m) in enumerate(make_reader(f).iter_messages()):
            obj = store.deserialize_cdr(m.data, "sensor_msgs/msg/Imu")
            la = obj.linear_acceleration
            acc[k] = (la.x, la.y, la.z)
    out["read per-message"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    parts = []
    buf = []
    for m in iter_mcap(fast):
        buf.append(m.data)
        if len(buf) == batch:
            parts.append(rc.decode("/imu/data", buf).fields["accel"])
            buf = []
    if buf:
        parts.append(rc.decode("/imu/data", buf).fields["accel"])
    out["read vectorised"] = time.perf_counter() - t0
    np.testing.assert_allclose(np.concatenate(parts), acc, rtol=0, atol=0)

    print(f"\ncodec: {n:,} sensor_msgs/Imu messages (encode+write, read+decode)")
    for k, v in out.items():
        print(f"  {k:>18}: {n / v / 1e3:8.0f} k msg/s  ({v:.2f} s)")
    print(f"  {'write speed-up':>18}: {out['write per-message'] / out['write vectorised']:.1f}x")
    print(f"  {'read speed-up':>18}: {out['read per-message'] / out['read vectorised']:.1f}x")
    print(
        f"  sizes: vectorised {fast.stat().st_size / 1e6:.1f} MB, "
        f"per-message {slow.stat().st_size / 1e6:.1f} MB"
    )


# ----------------------------------------------------------------- flight logs


def bench_flight_logs(work: Path, minutes: float, ulog: Path) -> bool:
    """DataFlash -> CSV (imupipe vs a pymavlink DFReader loop, goal >= 10x) and
    ULog -> CSV (imupipe vs pyulog's own load, goal within 1.5x); True if both are met."""
    from imupipe.formats.dataflash_write import synthetic_log

    src = work / "flight.bin"
    t0 = time.perf_counter()
    counts = synthetic_log(src, minutes * 60.0, imu_hz=400.0, imus=2)
    print(
        f"\nDataFlash: {minutes:g} min synthetic ArduPilot log, {src.stat().st_size / 1e6:.0f} MB, "
        f"{counts['IMU']:,} IMU (2 instances at 400 Hz), {counts['MAG']:,} MAG, "
        f"{counts['BARO']:,} BARO records (generated in {time.perf_counter() - t0:.1f} s)"
    )
    # untimed first run: numba compiles the record scanner once per install (cached)
    run_route("imupipe", src, work / "flight.csv")
    fast = best_of(3, "imupipe", src, work / "flight.csv")
    slow = run_route("pymavlink_dataflash2csv", src, work / "flight_pymavlink.csv")
    rows = counts["IMU"] // 2
    for name, r in (("imupipe convert", fast), ("pymavlink DFReader", slow)):
        print(
            f"  {name:20s} {rows / r['seconds']:12,.0f} rows/s {r['seconds']:8.2f} s "
            f"{r['rss_mb']:6.0f} MB peak RSS"
        )
    df_ratio = slow["seconds"] / fast["seconds"]
    df_ok = df_ratio >= 10
    print(
        f"DataFlash -> CSV: imupipe is {df_ratio:.1f}x pymavlink "
        f"({'ok' if df_ok else 'BELOW the 10x goal'})"
    )
    hour, hour_slow = (r["seconds"] * 60 / minutes for r in (fast, slow))
    print(
        f"  (a 1-hour log at these rates: {hour:.0f} s with imupipe, {hour_slow:.0f} s pymavlink)"
    )

    print(f"\nULog: {ulog} ({ulog.stat().st_size / 1e6:.1f} MB)")
    conv = best_of(5, "imupipe", ulog, work / "ulog.csv")
    load = best_of(5, "pyulog_load", ulog, work / "unused")
    load_all = best_of(5, "pyulog_load_all", ulog, work / "unused")
    for name, r in (
        ("imupipe convert", conv),
        ("pyulog load (topics)", load),
        ("pyulog load (all)", load_all),
    ):
        print(f"  {name:22s} {r['seconds']:8.2f} s {r['rss_mb']:6.0f} MB peak RSS")
    u_ratio = conv["seconds"] / load_all["seconds"]
    u_ok = u_ratio <= 1.5
    print(
        f"ULog -> CSV: {u_ratio:.2f}x pyulog's load of the file "
        f"({'ok' if u_ok else 'ABOVE the 1.5x goal'}); "
        f"{conv['seconds'] / load['seconds']:.2f}x its load of just the topics read"
    )
    return df_ok and u_ok


# ------------------------------------------------------------------------ main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000, help="samples to generate")
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder, keep files")
    ap.add_argument("--skip-codec", action="store_true", help="skip the codec section")
    ap.add_argument("--codec-messages", type=int, default=None, help="default: --samples")
    ap.add_argument(
        "--flight-minutes", type=float, default=10.0, help="length of the synthetic DataFlash log"
    )
    ap.add_argument(
        "--ulog",
        type=Path,
        default=Path(__file__).parent.parent / "tests" / "data" / "logs" / "sample.ulg",
        help="the ULog file of the ULog -> CSV row",
    )
    ap.add_argument("--only-flight", action="store_true", help="only the flight-log section")
    ap.add_argument("--skip-flight", action="store_true", help="skip the flight-log section")
    ap.add_argument("--route", choices=sorted(ROUTES), help=argparse.SUPPRESS)
    ap.add_argument("--src", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--dst", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.route:
        child(args.route, args.src, args.dst)
        return

    with tempfile.TemporaryDirectory(prefix="imupipe-bench-") as tmpdir:
        work = args.keep or Path(tmpdir)
        work.mkdir(parents=True, exist_ok=True)
        if args.only_flight:
            sys.exit(0 if bench_flight_logs(work, args.flight_minutes, args.ulog) else 1)
        n = args.samples
        src = work / "raw.csv"
        t0 = time.perf_counter()
        make_csv(src, n)
        print(
            f"{n:,} raw samples, /imupipe/raw (imupipe_msgs/RawImu), "
            f"CSV {src.stat().st_size / 1e6:.1f} MB (generated in {time.perf_counter() - t0:.1f} s)"
        )
        results = {
            ("CSV -> MCAP", "imupipe"): run_route("imupipe", src, work / "imupipe.mcap"),
            ("CSV -> MCAP", "straightforward"): run_route(
                "plain_csv2mcap", src, work / "plain.mcap"
            ),
            ("MCAP -> CSV", "imupipe"): run_route(
                "imupipe", work / "imupipe.mcap", work / "imupipe.csv"
            ),
            ("MCAP -> CSV", "straightforward"): run_route(
                "plain_mcap2csv", work / "imupipe.mcap", work / "plain.csv"
            ),
        }
        same = digest(src) == digest(work / "imupipe.csv")
        print(
            f"\n{'direction':12s} {'route':16s} {'samples/s':>12s} {'seconds':>8s} "
            f"{'peak RSS':>9s} {'above imports':>14s}"
        )
        for (direction, route), r in results.items():
            print(
                f"{direction:12s} {route:16s} {n / r['seconds']:12,.0f} {r['seconds']:8.2f} "
                f"{r['rss_mb']:6.0f} MB {r['rss_mb'] - r['base_mb']:+11.0f} MB"
            )
        for direction in ("CSV -> MCAP", "MCAP -> CSV"):
            fast = results[(direction, "imupipe")]["seconds"]
            slow = results[(direction, "straightforward")]["seconds"]
            verdict = "ok" if slow / fast >= 5 else "BELOW the 5x goal"
            print(
                f"{direction}: imupipe is {slow / fast:.1f}x the straightforward route ({verdict})"
            )
        print(f"CSV -> MCAP -> CSV through imupipe is byte-identical: {same}")
        sizes = (work / "imupipe.mcap").stat().st_size, (work / "plain.mcap").stat().st_size
        print(
            f"MCAP sizes: imupipe {sizes[0] / 1e6:.1f} MB, straightforward {sizes[1] / 1e6:.1f} MB"
        )
        if not args.skip_codec:
            bench_codec(args.codec_messages or n, work)
        if not args.skip_flight:
            bench_flight_logs(work, args.flight_minutes, args.ulog)
        if not same:
            sys.exit(1)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    main()
