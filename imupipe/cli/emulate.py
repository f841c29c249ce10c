"""``imupipe emulate LOG``: play a recorded log as a board on a pseudo-terminal.

The first line on stdout is the port's path (a stable symlink to the pty slave), flushed
at once, so a script can read it and open the port. The log (a canonical imupipe CSV)
is sent in the chosen dialect, in real time, N× faster or as fast as the reader reads,
with optional fault injection (:class:`imupipe.serial.Faults`). The command exits 0
once the reader has read everything, 1 if the emulator failed, 130 on Ctrl-C.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from imupipe.cli.common import err, guarded
from imupipe.errors import ConfigError, ImupipeError

#: dialect -> fields the log must have (all rows without them are skipped)
NEEDS = {
    "raw": ("accel", "temp", "gyro", "mag", "mag_ref"),
    "thesis": ("dcm", "angles", "angles2"),
    "stock-ascii": ("angles",),
    "stock-binary": ("angles",),
}
#: dialect -> optional fields passed on when every kept row has them
OPTIONAL = {
    "raw": ("t_device_ms",),
    "thesis": (),
    "stock-ascii": ("gyro", "accel", "mag", "dcm", "imu_health", "mag_heading_deg"),
    "stock-binary": ("imu_health",),
}
GPS_FIELDS = (
    "gps_lat",
    "gps_lon",
    "gps_alt_m",
    "gps_cog_deg",
    "gps_sog_mps",
    "gps_fix",
    "gps_sat",
    "gps_tow_ms",
)
EMULATED = tuple(NEEDS)


class EmulatorFailed(ImupipeError):
    """The emulator could not stream the log (exit 1)."""


def read_log(path: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict]:
    """A canonical CSV through the ``csv`` source -> (columns with t_ns, masks, units)."""
    from imupipe.pipeline.batch import Batch
    from imupipe.pipeline.plugin import NodeContext
    from imupipe.plugins.csvfile import CsvSource, CsvSourceParams

    params = CsvSourceParams.model_validate({"path": str(path)}, context={"base_dir": Path.cwd()})
    src = CsvSource(params, NodeContext("log"))
    try:
        schema = src.schema()
        batches = [b for b in src.batches(1 << 16) if len(b)]
    finally:
        src.close()
    units = {f.name: f.unit for f in schema.fields}
    if not batches:
        raise ConfigError(f"{path}: the log has no rows")
    b = Batch.concat(batches)
    cols = {"t_ns": np.asarray(b.t_ns), **{k: np.asarray(v) for k, v in b.columns.items()}}
    return cols, dict(b.present), units


def records_for(path: Path, dialect: str) -> tuple[dict[str, np.ndarray], int]:
    """The log's columns that ``dialect`` encodes -> (records, rows skipped)."""
    cols, present, units = read_log(path)
    need = NEEDS[dialect]
    missing = [f for f in need if f not in cols]
    if missing:
        have = ", ".join(k for k in cols if k != "t_ns") or "no fields"
        hint = {
            "raw": "the raw dialect needs the raw sensor counts (accel, temp, gyro, mag, "
            "mag_ref in lsb)",
            "thesis": "the thesis dialect prints dcm, angles and angles2 (run the log "
            "through the algorithm stages first)",
        }.get(dialect, f"the {dialect} dialect needs angles (roll, pitch, yaw in deg)")
        raise ConfigError(
            f"{path}: the log lacks {', '.join(missing)} for dialect {dialect} "
            f"(it has: {have}); {hint}"
        )
    if dialect == "raw":
        for f in need:
            if units.get(f) != "lsb":
                raise ConfigError(
                    f"{path}: field {f} is in {units.get(f)}; the raw dialect sends raw "
                    "counts (lsb)"
                )
            if cols[f].dtype.kind == "f":
                v = cols[f]
                ok = np.isfinite(v) & (v == np.round(v))
                m = present.get(f)
                if not ok[m if m is not None else slice(None)].all():
                    raise ConfigError(f"{path}: field {f} holds non-integer values")
    keep = np.ones(len(cols["t_ns"]), dtype=bool)
    for f in need:
        m = present.get(f)
        if m is not None:
            keep &= m
    skipped = int((~keep).sum())
    if not keep.any():
        raise ConfigError(f"{path}: no row has all of {', '.join(need)}")
    rec = {"t_ns": cols["t_ns"][keep]}
    for f in need:
        rec[f] = cols[f][keep]
    for f in OPTIONAL[dialect]:
        if f in cols:
            m = present.get(f)
            if m is None or m[keep].all():
                rec[f] = cols[f][keep]
    if dialect.startswith("stock"):
        for f in GPS_FIELDS:
            if f in cols:
                v = np.asarray(cols[f], dtype=np.float64).copy()
                m = present.get(f)
                if m is not None:
                    v[~m] = np.nan
                rec[f] = v[keep]
    return rec, skipped


def tile(rec: dict[str, np.ndarray], times: int) -> dict[str, np.ndarray]:
    """The log ``times`` times in a row, time going on (device time is re-derived)."""
    if times == 1:
        return rec
    t = rec["t_ns"]
    step = int(np.median(np.diff(t))) if len(t) > 1 else 20_000_000
    span = int(t[-1] - t[0]) + max(step, 1)
    out = {k: np.concatenate([v] * times) for k, v in rec.items() if k != "t_device_ms"}
    out["t_ns"] = np.concatenate([t + k * span for k in range(times)])
    return out


def _events(values: list[str] | None, option: str) -> dict[int, float]:
    out: dict[int, float] = {}
    for v in values or []:
        idx, sep, sec = v.partition(":")
        try:
            i, s = int(idx), float(sec)
            if not sep or i < 0 or s < 0:
                raise ValueError
        except ValueError:
            raise ConfigError(
                f"{option} {v!r}: expected RECORD_INDEX:SECONDS, e.g. {option} 500:2.0"
            ) from None
        out[i] = s
    return out


def _prob(value: float, option: str) -> float:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{option} {value}: a probability between 0 and 1")
    return value


def emulate(
    log: Annotated[
        Path, typer.Argument(help="a canonical imupipe CSV recording", show_default=False)
    ],
    dialect: Annotated[
        str, typer.Option("--dialect", "-d", help="raw, thesis, stock-ascii or stock-binary")
    ] = "raw",
    speed: Annotated[
        float | None,
        typer.Option(min=0.0001, help="N× real time (record timestamps) (default: 1)"),
    ] = None,
    fast: Annotated[
        bool, typer.Option("--fast", help="as fast as the reader reads (no timing)")
    ] = False,
    link: Annotated[
        Path | None,
        typer.Option(help="where to put the port's symlink (default: in a temporary folder)"),
    ] = None,
    garbage: Annotated[
        float, typer.Option(help="probability of random bytes before a record")
    ] = 0.0,
    bitflip: Annotated[float, typer.Option(help="probability of one flipped bit")] = 0.0,
    drop: Annotated[float, typer.Option(help="probability of dropped bytes")] = 0.0,
    truncate: Annotated[float, typer.Option(help="probability of a cut-off record")] = 0.0,
    pause: Annotated[
        list[str] | None,
        typer.Option(help="IDX:S - stop sending for S seconds before record IDX (repeatable)"),
    ] = None,
    hangup: Annotated[
        list[str] | None,
        typer.Option(
            help="IDX:S - hang up before record IDX, come back S seconds later (repeatable)"
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="seed of the fault injection")] = 0,
    loop: Annotated[int, typer.Option(min=1, help="play the log N times in a row")] = 1,
) -> None:
    """Play a recorded log as a board on a pseudo-terminal; print its path on stdout.

    Another terminal can then read the printed path like a real port (imupipe run,
    imupipe record). Exits 0 once the reader has read everything, 130 on Ctrl-C.

    Example: imupipe emulate examples/data/synth-a.raw.csv --speed 2 --garbage 0.05
    """

    def go() -> None:
        from imupipe.serial import Faults, PtyEmulator

        if dialect not in EMULATED:
            raise ConfigError(f"unknown dialect {dialect!r}; expected one of {', '.join(EMULATED)}")
        if fast and speed is not None:
            raise ConfigError("give --speed or --fast, not both")
        for value, option in (
            (garbage, "--garbage"),
            (bitflip, "--bitflip"),
            (drop, "--drop"),
            (truncate, "--truncate"),
        ):
            _prob(value, option)
        if bitflip + drop + truncate > 1.0:
            raise ConfigError("--bitflip + --drop + --truncate must not exceed 1")
        pauses, hangups = _events(pause, "--pause"), _events(hangup, "--hangup")
        if not log.exists():
            raise ConfigError(f"no such log: {log}")
        rec, skipped = records_for(log, dialect)
        rec = tile(rec, loop)
        n = len(rec["t_ns"])
        faults = Faults(
            seed=seed,
            garbage_prob=garbage,
            bitflip_prob=bitflip,
            drop_prob=drop,
            truncate_prob=truncate,
            pauses=pauses,
            hangups=hangups,
        )
        rate = None if fast else (speed if speed is not None else 1.0)
        if link is not None:
            link.parent.mkdir(parents=True, exist_ok=True)
            if link.exists() and not link.is_symlink():
                raise ConfigError(f"--link {link}: a file that is not a symlink is there")
        emu = PtyEmulator(
            rec, dialect, speed=rate, faults=faults, link_path=None if link is None else str(link)
        )
        previous = signal.signal(signal.SIGTERM, _terminated)  # clean up the pty and link too
        try:
            sys.stdout.write(emu.path + "\n")
            sys.stdout.flush()
            how = "as fast as the reader reads" if rate is None else f"at {rate:g}× real time"
            note = (
                f" ({skipped} rows without {', '.join(NEEDS[dialect])} skipped)" if skipped else ""
            )
            err(
                f"imupipe: emulating a {dialect} board on {emu.path}: {n:,} records from "
                f"{log}{note}, {how}; waiting for a reader (Ctrl-C to stop)"
            )
            emu.start()
            _wait(emu, n)
        finally:
            emu.stop()
            signal.signal(signal.SIGTERM, previous)
        c = emu.truth.corrupted().size
        err(
            f"imupipe: done: {int(emu.truth.written.sum()):,} records sent"
            + (f", {c:,} of them corrupted" if c else "")
            + (f", {emu.hangups_done} hang-ups" if emu.hangups_done else "")
        )

    guarded(go)


def _terminated(signum, frame) -> None:
    err("imupipe: terminated")
    raise typer.Exit(128 + signum)


def _wait(emu, n: int, drain_grace_s: float = 40.0) -> None:
    """Until the reader has read everything; fails if it stops reading at the end."""
    connected = False
    written_at: float | None = None
    while True:
        if not connected and emu.wait_connected(0):
            connected = True
            err(f"imupipe: reader connected on {emu.path}")
        try:
            if emu.wait_done(0.2):
                return
        except ImupipeError:
            raise
        except Exception as e:
            raise EmulatorFailed(f"the emulator failed: {e}") from e
        if written_at is None and n and emu.truth.written.all():
            written_at = time.monotonic()
        if written_at is not None and time.monotonic() - written_at > drain_grace_s:
            raise EmulatorFailed(
                "every record was sent, but the reader did not read them all "
                f"within {drain_grace_s:.0f} s (did it close the port?)"
            )
