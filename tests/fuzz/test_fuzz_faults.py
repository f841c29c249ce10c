"""Faults a user meets (docs/reliability.md): signals, a full disk, hostile output paths,
and memory on hostile inputs. Real subprocesses where exit codes and signals matter,
synchronised on conditions (a file holding N lines), never on sleeps."""

from __future__ import annotations

import io
import os
import resource
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from imupipe.cli.app import app
from imupipe.serial import PtyEmulator
from tests.fuzz.conftest import rng, seeds
from tests.serial.records import raw_records
from tests.waiting import wait_until

runner = CliRunner()
TIMEOUT = 120  # generous: the machine may be shared
RAW = ("accel", "temp", "gyro", "mag", "mag_ref")


def popen(*args: str, cwd: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "imupipe", *args],
        cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **kw,
    )


def part_lines(folder: Path, name: str) -> int:
    return max((p.read_bytes().count(b"\n") for p in folder.glob(f".{name}.*.part")), default=0)


def raw_rows(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = []
    for line in lines[1:]:
        cells = line.split(",")
        if len(cells) != len(header):
            break  # a line cut by the full disk
        rows.append([int(x) for x in cells])
    return header, np.array(rows, np.int64).reshape(-1, len(header))


def assert_prefix(header: list[str], rows: np.ndarray, rec: dict) -> None:
    for k in RAW:
        names = [f"{k} [lsb]"] if k == "temp" else [f"{k}_{a} [lsb]" for a in "xyz"]
        cols = [header.index(n) for n in names]
        got = rows[:, cols].reshape(len(rows), -1)
        assert (got == np.asarray(rec[k]).reshape(len(rec[k]), -1)[: len(rows)]).all(), k


# ---------------------------------------------------------------------------- signals


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_record_flushes_and_exits_128_plus_n_on_sigterm_and_sighup(tmp_path, sig):
    rec = raw_records(4000, seed=11)
    with PtyEmulator(rec, "raw", speed=1.0) as emu:  # 50 records/s, real time
        proc = popen("record", emu.path, "rec.csv", "--timeout", "60", cwd=tmp_path)
        try:
            wait_until(lambda: part_lines(tmp_path, "rec.csv") >= 30, "30 lines on disk")
        finally:
            proc.send_signal(sig)
        stderr = proc.communicate(timeout=TIMEOUT)[1]
    assert proc.returncode == 128 + sig, stderr
    assert "Traceback" not in stderr and signal.Signals(sig).name in stderr
    header, rows = raw_rows(tmp_path / "rec.csv")
    assert len(rows) >= 30
    assert_prefix(header, rows, rec)
    assert not list(tmp_path.glob(".*.part"))


@pytest.fixture(scope="module")
def big_csv(tmp_path_factory) -> Path:
    n, k = 400_000, 4_000  # k random rows, repeated under a steady clock (savetxt is slow)
    v = io.StringIO()
    np.savetxt(v, np.random.default_rng(0).normal(size=(k, 3)), fmt="%.17g", delimiter=",")
    rows = v.getvalue().splitlines()
    path = tmp_path_factory.mktemp("big") / "big.csv"
    path.write_text(
        "t_ns,accel_x [g],accel_y [g],accel_z [g]\n"
        + "".join(f"{i * 10_000_000},{rows[i % k]}\n" for i in range(n))
    )
    return path


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_convert_interrupted_discards_its_output(tmp_path, big_csv, sig):
    """convert is all or nothing: a signal leaves no output and no temporary file, and
    the earlier output stays as it was."""
    (tmp_path / "out.csv").write_text("earlier\n")
    proc = popen("convert", str(big_csv), "out.csv", cwd=tmp_path)
    try:
        wait_until(lambda: part_lines(tmp_path, "out.csv") >= 1000, "1000 converted lines")
    finally:
        proc.send_signal(sig)
    stderr = proc.communicate(timeout=TIMEOUT)[1]
    assert proc.returncode == 128 + sig, stderr
    assert "Traceback" not in stderr and "discarded" in stderr
    assert (tmp_path / "out.csv").read_text() == "earlier\n"
    assert not list(tmp_path.glob(".*.part"))


def test_sigint_during_start_up_is_a_message_not_a_traceback(tmp_path):
    proc = popen("validate", "nothing.yaml", cwd=tmp_path)
    proc.send_signal(signal.SIGINT)  # while Python is still importing the command line
    stderr = proc.communicate(timeout=TIMEOUT)[1]
    assert proc.returncode in (130, 2, -signal.SIGINT), stderr  # 2: it had already run
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr


# --------------------------------------------------------------------------- full disk


def _small_disk(folder: Path, size_kb: int):
    """A small tmpfs at ``folder`` when mounting is allowed (root), else None: then the
    child gets RLIMIT_FSIZE, a write that fails on purpose at the same size."""
    folder.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(folder)],
        capture_output=True,
    )
    if r.returncode == 0:
        return None

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size_kb * 1024, size_kb * 1024))

    return limit


def _unmount(folder: Path) -> None:
    subprocess.run(["umount", str(folder)], capture_output=True)


def test_record_on_a_full_disk_keeps_everything_received_and_exits_1(tmp_path):
    disk = tmp_path / "disk"
    limit = _small_disk(disk, 192)
    try:
        rec = raw_records(20000, seed=12)
        with PtyEmulator(rec, "raw", speed=None) as emu:
            proc = popen("record", emu.path, "rec.csv", "--timeout", "60", cwd=disk,
                         preexec_fn=limit)
            stderr = proc.communicate(timeout=TIMEOUT)[1]
        assert proc.returncode == 1, stderr
        assert "Traceback" not in stderr
        (kept,) = disk.glob(".rec.csv.*.part")
        assert f"kept in {kept}" in stderr and "rec.csv was not replaced" in stderr
        header, rows = raw_rows(kept)
        assert_prefix(header, rows, rec)
        # everything up to the point the disk filled: the file fills the disk
        assert kept.stat().st_size >= 150 * 1024 and len(rows) > 1000
        assert not (disk / "rec.csv").exists()
    finally:
        _unmount(disk)


def test_a_failed_run_on_a_full_disk_keeps_the_earlier_output(tmp_path, big_csv):
    disk = tmp_path / "disk"
    limit = _small_disk(disk, 256)
    try:
        good = b"t_ns,accel_x [g]\n" + b"1,2\n" * 20000
        (disk / "out.csv").write_bytes(good)
        (disk / "g.yaml").write_text(
            f"imupipe: 1\nsources: {{imu: {{plugin: csv, path: '{big_csv}'}}}}\n"
            "sinks: {out: {plugin: csv, inputs: [imu], path: out.csv}}\n"
        )
        proc = popen("run", "g.yaml", cwd=disk, preexec_fn=limit)
        stderr = proc.communicate(timeout=TIMEOUT)[1]
        assert proc.returncode == 1, stderr
        assert "Traceback" not in stderr
        assert (disk / "out.csv").read_bytes() == good
    finally:
        _unmount(disk)


# ----------------------------------------------------------------------- output paths

GRAPH = """imupipe: 1
sources: {{imu: {{plugin: csv, path: in.csv}}}}
sinks:
  out: {{plugin: csv, inputs: [imu], path: '{a}'}}
  two: {{plugin: {kind}, inputs: [imu], path: '{b}'}}
"""


def validate(folder: Path, a: str, b: str, kind: str = "csv"):
    (folder / "in.csv").write_text("t_ns,accel_x [g],accel_y [g],accel_z [g]\n1,0,0,1\n")
    (folder / "g.yaml").write_text(GRAPH.format(a=a, b=b, kind=kind))
    res = runner.invoke(app, ["validate", str(folder / "g.yaml")])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    return res


@pytest.mark.parametrize(
    ("a", "b", "kind", "says"),
    [
        ("g.yaml", "o2.csv", "csv", "refusing to overwrite the graph file"),
        ("same.csv", "same.csv", "csv", "is also the output of sink 'out'"),
        ("same.csv", "./x/../same.csv", "csv", "is also the output of sink 'out'"),
        ("sub", "o2.csv", "csv", "is a folder"),
        ("/dev/null", "o2.csv", "csv", "is a device"),
        ("in.csv/x.csv", "o2.csv", "csv", "cannot create the folder"),
        ("in.csv", "o2.csv", "csv", "which source 'imu' reads"),
        ("o.csv", "sub", "mcap", "is a folder"),
    ],
)
def test_outputs_that_must_not_be_written_are_refused_at_build_time(tmp_path, a, b, kind, says):
    (tmp_path / "sub").mkdir()
    (tmp_path / "x").mkdir()
    res = validate(tmp_path, a, b, kind)
    assert res.exit_code == 2, res.output
    assert f"{tmp_path / 'g.yaml'}:" in res.output and says in res.output
    line = next(x for x in res.output.splitlines() if says in x)
    assert line.split(":")[1].isdigit()  # positioned: file:line:column


def test_a_sink_folder_is_created_at_build_time(tmp_path):
    res = validate(tmp_path, "deep/er/o.csv", "o2.csv")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "deep" / "er").is_dir()


def test_a_planted_symlink_at_the_temporary_name_is_not_followed(tmp_path, monkeypatch):
    import secrets

    from imupipe import outputs

    victim = tmp_path / "victim"
    victim.write_text("precious")
    names = iter(["000000000000", "000000000000", "111111111111"])
    monkeypatch.setattr(secrets, "token_hex", lambda n: next(names))
    target = tmp_path / "out.csv"
    planted = tmp_path / ".out.csv.000000000000.part"
    planted.symlink_to(victim)
    fd, tmp = outputs.create_temp(target)
    os.write(fd, b"new")
    os.close(fd)
    assert tmp.name == ".out.csv.111111111111.part"
    assert victim.read_text() == "precious" and planted.is_symlink()


@pytest.mark.parametrize("seed", seeds())
def test_a_crash_leftover_is_never_overwritten(tmp_path, seed, monkeypatch):
    """A .part left by a crashed recording (maybe its only copy) stays untouched, and
    the next run says so."""
    monkeypatch.chdir(tmp_path)
    r = rng(seed, "leftover")
    name = r.choice(["out.csv", "out.mcap"])
    old = r.choice([f".{name}.{r.randbytes(6).hex()}.part", f"{name}.part"])
    content = r.randbytes(r.randint(0, 5000))
    (tmp_path / old).write_bytes(content)
    (tmp_path / "in.csv").write_text("t_ns,accel_x [g],accel_y [g],accel_z [g]\n1,0,0,1\n")
    res = runner.invoke(app, ["convert", "in.csv", name])
    assert res.exit_code == 0, res.output
    assert (tmp_path / old).read_bytes() == content
    assert "an earlier run left" in res.output and old in res.output


def test_record_on_a_port_that_cannot_be_opened_leaves_outputs_untouched(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name, data in (("flight.csv", b"t_ns\n1\n" * 1000), ("flight.mcap", b"\x89MCAP0 x" * 99)):
        (tmp_path / name).write_bytes(data)
        res = runner.invoke(app, ["record", str(tmp_path / "no-such-port"), name, "-q",
                                  "--no-reconnect", "--timeout", "1"])
        assert res.exit_code in (1, 2), res.output
        assert (tmp_path / name).read_bytes() == data
        assert not list(tmp_path.glob(".*.part"))


# -------------------------------------------------------------------- bounded memory

HOSTILE = textwrap.dedent(
    r'''
    import struct, sys, zlib
    from pathlib import Path
    import zstandard
    from typer.testing import CliRunner
    from imupipe.cli.app import app
    d = Path(sys.argv[1])
    lines = ["imupipe: 1", 'a0: &a0 ["x","x","x","x","x","x","x","x","x"]']
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [" + ",".join([f"*a{i-1}"] * 9) + "]")
    lines.append("sources: {s: {plugin: csv, path: x.csv, extra: *a9}}")
    (d / "bomb.yaml").write_text("\n".join(lines) + "\n")
    (d / "rec.yaml").write_text("imupipe: 1\nsources: &s {s: {plugin: csv, path: [*s]}}\n")
    (d / "header.csv").write_text("t_ns," + "a" * (10 << 20) + "\n1,2\n")
    (d / "cols.csv").write_text("t_ns," + ",".join(f"c{i}" for i in range(10**6)) + "\n")
    # 1 GiB of newlines under a CSV header, gzip level 9 (about 1 MB): each MiB is
    # compressed once, after a full flush (which resets the window, so every further
    # MiB compresses to the same bytes), and repeated; compressing it all took 5 s
    head, unit, n = b"t_ns,accel_x [g],accel_y [g],accel_z [g]\n", b"\n" * (1 << 20), 1024
    z = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = z.compress(head + unit) + z.flush(zlib.Z_FULL_FLUSH)
    piece = z.compress(unit) + z.flush(zlib.Z_FULL_FLUSH)
    assert z.compress(unit) + z.flush(zlib.Z_FULL_FLUSH) == piece
    crc = zlib.crc32(head + unit)
    for _ in range(n - 1):
        crc = zlib.crc32(unit, crc)
    (d / "bomb.csv.gz").write_bytes(
        b"\x1f\x8b\x08\x00\0\0\0\0\x02\xff" + first + piece * (n - 1)
        + z.flush(zlib.Z_FINISH) + struct.pack("<II", crc, (len(head) + n * len(unit)) % 2**32)
    )
    MAGIC = b"\x89MCAP0\r\n"
    def rec(op, body): return struct.pack("<BQ", op, len(body)) + body
    def s(x): b = x.encode(); return struct.pack("<I", len(b)) + b
    head = MAGIC + rec(1, s("ros2") + s("x"))
    def chunk(data, usize):
        comp = zstandard.ZstdCompressor().compress(data)
        return rec(6, struct.pack("<QQQI", 0, 10, usize, 0) + s("zstd")
                   + struct.pack("<Q", len(comp)) + comp)
    big = b"\0" * (64 << 20)
    (d / "claims2g.mcap").write_bytes(head + chunk(big, 2 << 30) + MAGIC)
    zeros = b"\0" * (9 * ((60 << 20) // 9))
    (d / "zeros.mcap").write_bytes(head + chunk(zeros, len(zeros)) + MAGIC)
    (d / "zeros_top.mcap").write_bytes(head + zeros + MAGIC)
    '''
)

MEASURE = textwrap.dedent(
    r'''
    import os, sys
    from pathlib import Path
    from typer.testing import CliRunner
    from imupipe.cli.app import app
    def peak_mb():
        # VmHWM, this process's own peak: not ru_maxrss, which after exec starts from
        # the parent's peak (pytest's, hundreds of MB late in a full run)
        status = Path("/proc/self/status").read_text().splitlines()
        return int(next(x for x in status if x.startswith("VmHWM:")).split()[1]) // 1024
    def reset_peak():
        try:
            Path("/proc/self/clear_refs").write_text("5")  # VmHWM := the current RSS
        except OSError:
            pass  # then each peak is the peak so far, which bounds it too
    r = CliRunner()
    cases = [["validate", "bomb.yaml"], ["validate", "rec.yaml"],
             ["convert", "header.csv", "o.mcap"], ["convert", "cols.csv", "o.mcap"],
             ["convert", "bomb.csv.gz", "o.mcap"], ["info", "bomb.csv.gz"],
             ["info", "claims2g.mcap"], ["info", "zeros.mcap"], ["info", "zeros_top.mcap"],
             ["convert", "claims2g.mcap", "o.csv"], ["convert", "zeros.mcap", "o.csv"]]
    os.chdir(sys.argv[1])
    for args in cases:
        reset_peak()
        res = r.invoke(app, args)
        tb = res.exception is not None and not isinstance(res.exception, SystemExit)
        peak = peak_mb()
        last = (res.output.strip().splitlines() or [""])[-1]
        print(f"{' '.join(args)}\t{res.exit_code}\t{tb}\t{peak}\t{last}", flush=True)
    '''
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_hostile_inputs_stay_under_300_mb_with_a_clear_error(tmp_path):
    script = tmp_path / "hostile.py"
    script.write_text(HOSTILE)  # the files, made in a process of their own
    made = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True,
                          text=True, timeout=600)
    assert made.returncode == 0, made.stderr
    script.write_text(MEASURE)
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path)], capture_output=True, text=True,
        timeout=600, cwd=Path(__file__).parents[2],
    )
    assert proc.returncode == 0, proc.stderr
    rows = [line.split("\t") for line in proc.stdout.splitlines()]
    assert len(rows) == 11, proc.stdout
    for args, code, tb, peak, last in rows:
        assert tb == "False", (args, last)
        assert int(peak) <= 300, (args, peak)
        if not args.startswith("info"):
            assert code in ("1", "2") and ("error" in last or "problem" in last), (args, last)
