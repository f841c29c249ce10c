"""``imupipe run`` / ``record`` / ``emulate`` as a user runs them: real subprocesses, real
pseudo-terminals, real exit codes (interfaces.md §6: 0 ok, 1 runtime failure, 2 usage,
130 interrupted after every sink was flushed and closed).

The board is a :class:`~imupipe.serial.PtyEmulator` in this process (its ground truth
tells which records were sent intact) or an ``imupipe emulate`` subprocess.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from imupipe.serial import Faults, PtyEmulator
from imupipe.serial.frames import encode_raw_records, fletcher8
from tests.conftest import DATA, CliResult, run_cli_in_process
from tests.serial.records import attitude_records, raw_records
from tests.waiting import wait_until

RAW_FIELDS = ("accel", "temp", "gyro", "mag", "mag_ref")
TIMEOUT = 60  # generous: the machine is shared


def imupipe(*args: str, cwd: Path, timeout: float = TIMEOUT) -> CliResult:
    """``imupipe ARGS`` in this process (the emulator is a thread here); the tests of
    signals and of ``emulate`` start real processes with :func:`popen`."""
    return run_cli_in_process(*args, cwd=cwd, timeout=timeout)


def popen(*args: str, cwd: Path, stdout=subprocess.DEVNULL) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "imupipe", *args],
        cwd=cwd,
        stdout=stdout,
        stderr=subprocess.PIPE,
        text=True,
    )


def write_graph(tmp_path: Path, port: str, **params) -> Path:
    extra = "".join(f", {k}: {v}" for k, v in params.items())
    g = tmp_path / "g.yaml"
    g.write_text(
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: serial, port: '{port}'{extra}}}}}\n"
        "sinks: {out: {plugin: csv, inputs: [imu], path: out.csv}}\n"
    )
    return g


def read_csv(path: Path, dtype=np.int64) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    conv = int if dtype == np.int64 else float
    rows = [[conv(x) for x in line.split(",")] for line in lines[1:]]
    return header, np.array(rows, dtype=dtype).reshape(-1, len(header))


def raw_columns(header: list[str], rows: np.ndarray) -> dict:
    def col(name):
        return rows[:, header.index(name)]

    def vec(name):
        return np.stack([col(f"{name}_{a} [lsb]") for a in "xyz"], axis=1)

    out = {
        "t_ns": rows[:, 0],
        "accel": vec("accel"),
        "temp": col("temp [lsb]"),
        "gyro": vec("gyro"),
        "mag": vec("mag"),
        "mag_ref": vec("mag_ref"),
    }
    if "t_device_ms [ms]" in header:
        out["t_device_ms"] = col("t_device_ms [ms]")
    return out


def assert_raw_rows(path: Path, rec: dict, idx) -> dict:
    header, rows = read_csv(path)
    got = raw_columns(header, rows)
    assert len(rows) == len(idx)
    for k in RAW_FIELDS:
        assert (got[k] == np.asarray(rec[k])[idx]).all(), k
    return got


def wait_sent_and_read(emu: PtyEmulator, k: int) -> None:
    """Until the first ``k`` records were written and the reader has read every byte.

    Bytes the reader has read are parsed before it looks at the stop flag the signal
    sets, so nothing needs time to "settle" after this. The empty input queue must hold
    for a few polls: the pty moves written bytes to it from a kernel work queue."""
    wait_until(lambda: emu.truth.written[:k].all(), f"{k} records written", TIMEOUT)
    quiet = [0]

    def drained() -> bool:
        quiet[0] = quiet[0] + 1 if emu._inq() == 0 else 0
        return quiet[0] >= 3

    wait_until(drained, "the reader to read everything", TIMEOUT)


def interrupt_when_read(proc: subprocess.Popen, *sent: tuple[PtyEmulator, int]) -> str:
    """Ctrl-C to ``proc`` once each emulator's first k records were sent and read; its
    stderr (``proc`` is killed if it does not end in time)."""
    try:
        for emu, k in sent:
            wait_sent_and_read(emu, k)
        proc.send_signal(signal.SIGINT)
        return proc.communicate(timeout=TIMEOUT)[1]
    finally:
        proc.kill()


def first_line(proc: subprocess.Popen, timeout: float = TIMEOUT) -> str:
    fd = proc.stdout.fileno()
    ready, _, _ = select.select([fd], [], [], timeout)
    assert ready, "no line on stdout"
    return proc.stdout.readline().strip()


def no_part_files(folder: Path) -> bool:
    return not list(folder.glob(".*.part"))


# ------------------------------------------------------------------ acceptance: imupipe run


def test_raw_frames_with_noise_arrive_complete_and_bit_exact(tmp_path):
    rec = raw_records(1500, seed=1)
    faults = Faults(
        seed=2,
        garbage_prob=0.3,
        garbage_len=(1, 60),
        bitflip_prob=0.05,
        drop_prob=0.05,
        truncate_prob=0.05,
    )
    with PtyEmulator(rec, "raw", speed=None, faults=faults) as emu:
        expected = np.flatnonzero(emu.truth.status == "intact")
        write_graph(tmp_path, emu.path, count=len(expected))
        r = imupipe("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    intact = emu.truth.intact()
    assert intact.tolist() == expected.tolist() and len(emu.truth.corrupted()) > 150
    got = assert_raw_rows(tmp_path / "out.csv", rec, intact)  # none of the corrupted ones
    assert (got["t_ns"] == rec["t_ns"][intact]).all()
    # bit-exact: the CSV re-encodes to exactly the frames that were sent intact
    assert encode_raw_records(got) == b"".join(emu.units[i] for i in intact)
    assert f"frames_ok={len(intact)}" in r.stderr and "bad_checksum=0" not in r.stderr
    assert "resyncs=" in r.stderr and "bytes_skipped=" in r.stderr


def test_thesis_console_arrives_as_the_printed_digits(tmp_path):
    rec = attitude_records(300, seed=5)
    faults = Faults(seed=6, garbage_prob=0.3, truncate_prob=0.1)
    with PtyEmulator(rec, "thesis", speed=None, faults=faults) as emu:
        expected = np.flatnonzero(emu.truth.status == "intact")
        write_graph(tmp_path, emu.path, dialect="thesis", count=len(expected))
        r = imupipe("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    intact = emu.truth.intact()
    assert intact.tolist() == expected.tolist() and len(emu.truth.corrupted()) > 10
    printed = []
    for i in intact:
        text = emu.units[i].decode().replace("Formula 1:", "").replace("Formula 2:", "")
        for ch in "|[]\r\n":
            text = text.replace(ch, "\t")
        printed.append([float(x) for x in text.split("\t") if x])
    header, rows = read_csv(tmp_path / "out.csv", dtype=np.float64)
    names = (
        [f"dcm_{r}{c} [1]" for r in range(3) for c in range(3)]
        + [f"angles_{a} [deg]" for a in ("roll", "pitch", "yaw")]
        + [f"angles2_{a} [deg]" for a in ("roll", "pitch", "yaw")]
    )
    got = rows[:, [header.index(n) for n in names]]
    assert got.shape == (len(intact), 15)
    assert (got == np.array(printed)).all()
    assert "gyro_ok=True" in r.stderr and "mag_status=ok" in r.stderr


def test_decimal_text_firmware_bug_exits_1_with_a_clear_error(tmp_path):
    units = []
    for i in range(20):
        body = bytes([6, 2]) + np.array([i, -i, 2 * i], "<i2").tobytes()
        units.append(b"DIYd" + "".join(str(x) for x in body + bytes(fletcher8(body))).encode())
    with PtyEmulator(dialect="stock-binary", units=units, speed=None) as emu:
        write_graph(tmp_path, emu.path, dialect="stock-binary")
        r = imupipe("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    assert "decimal text" in r.stderr and "PRINT_BINARY" in r.stderr
    assert "Traceback" not in r.stderr
    # nothing was received: no output, and no temporary file left over either
    assert not (tmp_path / "out.csv").exists() and no_part_files(tmp_path)


def test_hangup_without_reconnect_exits_1_with_the_sink_flushed_and_closed(tmp_path):
    rec = raw_records(400, seed=3)
    with PtyEmulator(rec, "raw", speed=None, faults=Faults(hangups={150: 10.0})) as emu:
        write_graph(tmp_path, emu.path, reconnect="false")
        r = imupipe("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    assert "disconnected" in r.stderr and "reconnect is off" in r.stderr
    assert "Traceback" not in r.stderr
    # a failed run never takes the final name; what was received is kept, and said where
    assert not (tmp_path / "out.csv").exists()
    (kept,) = tmp_path.glob(".out.csv.*.part")
    assert f"kept in {kept}" in r.stderr
    assert_raw_rows(kept, rec, np.arange(150))


def test_timeout_names_baud_rate_and_dialect_and_exits_1(tmp_path):
    from imupipe.serial.emulator import encode_units

    _, units = encode_units(attitude_records(300), "stock-ascii")
    with PtyEmulator(dialect="stock-ascii", units=units, speed=5.0) as emu:
        write_graph(tmp_path, emu.path, baud=57600, timeout=0.5)
        r = imupipe("run", "g.yaml", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    line = next(x for x in r.stderr.splitlines() if "error" in x)
    assert "57600 baud" in line and "'raw'" in line
    assert "wrong baud rate or a wrong dialect" in line and "Traceback" not in r.stderr


def test_sigint_to_run_exits_130_with_everything_received(tmp_path):
    rec = raw_records(400, seed=4)
    k = 250
    with PtyEmulator(rec, "raw", speed=None, faults=Faults(pauses={k: 60.0})) as emu:
        # latency 30 s: the reader holds the samples until the interrupt makes it stop
        write_graph(tmp_path, emu.path, latency=30, timeout="null")
        proc = popen("run", "g.yaml", cwd=tmp_path)
        stderr = interrupt_when_read(proc, (emu, k))
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert_raw_rows(tmp_path / "out.csv", rec, np.arange(k))  # all of it, all valid
    assert no_part_files(tmp_path)


def test_sigint_stops_every_serial_source_of_a_graph(tmp_path):
    rec_a, rec_b = raw_records(300, seed=7), raw_records(300, seed=8)
    ka, kb = 120, 200
    with (
        PtyEmulator(rec_a, "raw", speed=None, faults=Faults(pauses={ka: 60.0})) as a,
        PtyEmulator(rec_b, "raw", speed=None, faults=Faults(pauses={kb: 60.0})) as b,
    ):
        (tmp_path / "g.yaml").write_text(
            "imupipe: 1\n"
            f"sources: {{a: {{plugin: serial, port: '{a.path}', timeout: null, latency: 30}},\n"
            f"          b: {{plugin: serial, port: '{b.path}', timeout: null, latency: 30}}}}\n"
            "sinks: {oa: {plugin: csv, inputs: [a], path: a.csv},\n"
            "        ob: {plugin: csv, inputs: [b], path: b.csv}}\n"
        )
        proc = popen("run", "g.yaml", cwd=tmp_path)
        stderr = interrupt_when_read(proc, (a, ka), (b, kb))
    assert proc.returncode == 130, stderr
    assert_raw_rows(tmp_path / "a.csv", rec_a, np.arange(ka))
    assert_raw_rows(tmp_path / "b.csv", rec_b, np.arange(kb))
    assert no_part_files(tmp_path)


# ------------------------------------------------------------------ imupipe record


def test_sigint_to_record_exits_130_with_everything_received(tmp_path):
    rec = raw_records(300, seed=6)
    k = 180
    with PtyEmulator(rec, "raw", speed=None, faults=Faults(pauses={k: 60.0})) as emu:
        proc = popen("record", emu.path, "rec.csv", "--timeout", "60", cwd=tmp_path)
        stderr = interrupt_when_read(proc, (emu, k))
    assert proc.returncode == 130, stderr
    assert f"recorded {k} samples" in stderr and "frames_ok=180" in stderr
    assert_raw_rows(tmp_path / "rec.csv", rec, np.arange(k))
    assert no_part_files(tmp_path)


def quantized_log(tmp_path: Path, n: int) -> Path:
    """The first ``n`` rows of the bundled recording, t_ns cut to whole ms (what the raw
    frame carries, so a live run and a run on the file see the same time steps)."""
    lines = (DATA / "vectors" / "synth-a.raw.csv").read_text().splitlines()[: n + 1]
    out = [lines[0]]
    for line in lines[1:]:
        t, rest = line.split(",", 1)
        out.append(f"{int(t) // 1_000_000 * 1_000_000},{rest}")
    path = tmp_path / "log.csv"
    path.write_text("\n".join(out) + "\n")
    return path


THESIS_GRAPH = """
imupipe: 1
sources: {{imu: {{plugin: csv, path: '{log}'}}}}
stages:
  scale: {{plugin: scale, inputs: [imu], preset: arduimu_v3}}
  offset: {{plugin: offset, inputs: [scale], preset: arduimu_v3}}
  axis_sign: {{plugin: axis_sign, inputs: [offset], preset: arduimu_v3}}
  dcm_init: {{plugin: dcm_init, inputs: [axis_sign]}}
  propagate: {{plugin: propagate, inputs: [dcm_init]}}
  declination: {{plugin: declination, inputs: [propagate], preset: arduimu_v3, apply_to: dcm}}
  angles: {{plugin: angles, inputs: [declination]}}
sinks: {{screen: {{plugin: console, inputs: [angles], path: ref.txt}}}}
"""


def test_record_console_on_raw_prints_the_thesis_console_of_the_live_data(tmp_path):
    from imupipe.testing import run_yaml

    log = quantized_log(tmp_path, 300)
    run_yaml(THESIS_GRAPH.format(log=log), tmp_path)
    reference = (tmp_path / "ref.txt").read_bytes()
    rec = raw_columns(*read_csv(log))
    with PtyEmulator(rec, "raw", speed=None) as emu:
        r = imupipe("record", emu.path, "out.csv", "-n", "300", "--console", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = r.stdout_bytes
    assert out.count(b"Formula 1:") == 281  # DCM0 from the first 20 samples, then 280
    assert out == reference  # byte for byte what the thesis graph prints for the file


def test_record_console_on_thesis_reprints_the_received_blocks(tmp_path):
    rec = attitude_records(100, seed=9)
    with PtyEmulator(rec, "thesis", speed=None) as emu:
        r = imupipe("record", emu.path, "out.csv", "-d", "thesis", "-n", "20", "--console",
                    cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    stderr = r.stderr
    assert "recorded 20 samples" in stderr and "samples=20" in stderr
    assert "gyro_ok=True" in stderr  # the board's header status is in the stats
    assert r.stdout_bytes == b"".join(emu.units[:20])  # the blocks as the board printed them
    assert len((tmp_path / "out.csv").read_text().splitlines()) == 21


def test_record_console_plain_line_without_orientation(tmp_path):
    from imupipe.serial.emulator import encode_units

    _, units = encode_units(attitude_records(50, seed=2), "stock-binary")
    with PtyEmulator(dialect="stock-binary", units=units, speed=None) as emu:
        r = imupipe(
            "record", emu.path, "out.csv", "-d", "stock-binary", "-n", "20", "--console",
            cwd=tmp_path,
        )  # fmt: skip
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stdout.splitlines() if x.strip()]
    assert len(lines) == 20 and all("angles=" in x and "rpy_ned=" in x for x in lines)


def cli_inprocess(*args: str) -> tuple[int, str]:
    """Usage errors that never reach a port: run the app in-process (faster)."""
    from imupipe.cli.app import app

    r = CliRunner().invoke(app, list(args))
    return r.exit_code, r.stderr


def test_record_refuses_an_unknown_output_format(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, stderr = cli_inprocess("record", "/dev/does-not-exist", "out.txt")
    assert code == 2 and "--format" in stderr
    code, stderr = cli_inprocess("record", "/dev/does-not-exist", "out.csv", "-d", "rwa")
    assert code == 2 and "unknown dialect" in stderr
    assert not list(tmp_path.iterdir())


def test_record_to_mcap_when_the_mcap_sink_exists(tmp_path):
    from imupipe.registry import load_registry

    rec = raw_records(50)
    has_mcap = load_registry().get("sink", "mcap") is not None
    with PtyEmulator(rec, "raw", speed=None) as emu:
        r = imupipe("record", emu.path, "out.mcap", "-n", "50", cwd=tmp_path, timeout=TIMEOUT)
        emu.stop()
    if not has_mcap:
        assert r.returncode == 2 and "no 'mcap' sink plugin" in r.stderr
        return
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out.mcap").stat().st_size > 0 and "recorded 50 samples" in r.stderr
    info = imupipe("info", "out.mcap", "--json", cwd=tmp_path)
    if info.returncode == 0:  # `imupipe info` is a colleague's command; check when present
        import json

        topics = {t["topic"]: t["count"] for t in json.loads(info.stdout)["topics"]}
        assert topics.get("/imupipe/raw") == 50


# ------------------------------------------------------------------ imupipe emulate


def small_log(tmp_path: Path, n: int) -> Path:
    lines = (DATA / "vectors" / "synth-a.raw.csv").read_text().splitlines()[: n + 1]
    path = tmp_path / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_emulate_then_record_with_count(tmp_path):
    log = small_log(tmp_path, 75)
    emu = popen(
        "emulate", str(log), "--fast", "--loop", "2", "--garbage", "0.1", "--hangup", "60:0.2",
        "--seed", "3", cwd=tmp_path, stdout=subprocess.PIPE,
    )  # fmt: skip
    try:
        path = first_line(emu)
        assert path.endswith("ttyIMU") and Path(path).exists()
        r = imupipe("record", path, "out.csv", "--count", "150", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        _, emu_err = emu.communicate(timeout=TIMEOUT)
    finally:
        emu.kill()
    assert emu.returncode == 0, emu_err  # the reader read everything
    assert "150 records sent" in emu_err and "1 hang-ups" in emu_err
    assert "reconnects=1" in r.stderr
    got = raw_columns(*read_csv(tmp_path / "out.csv"))
    want = raw_columns(*read_csv(log))  # the log as recorded, twice: bit-exact
    assert len(got["t_ns"]) == 150
    for name in RAW_FIELDS:
        assert (got[name] == np.concatenate([want[name]] * 2)).all(), name
    ms = want["t_ns"] // 1_000_000
    assert (got["t_device_ms"][:75] == ms).all()
    assert (np.diff(got["t_device_ms"]) > 0).all()  # the second pass goes on in time


def test_emulate_sigint_exits_130_and_removes_the_port(tmp_path):
    log = DATA / "vectors" / "synth-a.raw.csv"  # 60 s at real time
    link = tmp_path / "ttyTEST"
    emu = popen("emulate", str(log), "--link", str(link), cwd=tmp_path, stdout=subprocess.PIPE)
    try:
        assert first_line(emu) == str(link)
        r = imupipe("record", str(link), "out.csv", "--count", "25", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        emu.send_signal(signal.SIGINT)
        _, emu_err = emu.communicate(timeout=TIMEOUT)
    finally:
        emu.kill()
    assert emu.returncode == 130, emu_err
    assert not os.path.lexists(link)
    header, rows = read_csv(tmp_path / "out.csv")
    assert len(rows) == 25  # a count, not a duration: the same on a busy machine
    got, want = raw_columns(header, rows), raw_columns(*read_csv(log))
    for name in RAW_FIELDS:
        assert (got[name] == want[name][: len(rows)]).all(), name


def test_emulate_refuses_a_log_without_the_dialects_fields(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    log = str(DATA / "vectors" / "synth-a.raw.csv")
    code, stderr = cli_inprocess("emulate", log, "-d", "thesis")
    assert code == 2 and "lacks dcm, angles, angles2 for dialect thesis" in stderr
    code, stderr = cli_inprocess("emulate", "missing.csv")
    assert code == 2 and "no such log" in stderr
    code, stderr = cli_inprocess("emulate", log, "--pause", "x")
    assert code == 2 and "RECORD_INDEX:SECONDS" in stderr
    code, stderr = cli_inprocess("emulate", log, "--fast", "--speed", "2")
    assert code == 2 and "not both" in stderr


@pytest.mark.parametrize("command", ["record", "emulate"])
def test_help_has_an_example(command):
    from imupipe.cli.app import app

    r = CliRunner().invoke(app, [command, "--help"])
    assert r.exit_code == 0 and "Example: imupipe " + command in r.output
