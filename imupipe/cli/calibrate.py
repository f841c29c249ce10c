"""``imupipe calibrate``: find a board's constants and write them as a preset file.

Offline from a recording (``imupipe calibrate LOG -o my_board.yaml``), or guided live on a
serial port (``--port``). The report goes to stdout, prompts and the live line to
stderr. The preset is written (atomically) only when every fit is sound; otherwise the
command says what is missing and exits 1.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from imupipe.cli.common import err, guarded
from imupipe.errors import ConfigError, ImupipeError

_MODELS = ("auto", "per-axis", "full")


class CalibrationRefused(ImupipeError):
    """The data do not allow a sound calibration (exit 1); the message says why."""


def calibrate(
    log: Annotated[
        Path | None,
        typer.Argument(
            help="a recording: canonical CSV, MCAP, ROS 1 or ROS 2 bag (not with --port)",
            show_default=False,
        ),
    ] = None,
    output: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="the preset file to write, e.g. my_board.yaml"),
    ] = None,
    port: Annotated[
        str | None,
        typer.Option(help="guided live session on this serial port (raw dialect firmware)"),
    ] = None,
    baud: Annotated[int, typer.Option(help="--port: baud rate")] = 115200,
    yes: Annotated[
        bool,
        typer.Option("--yes", "-y", help="--port: do not wait for Enter between the steps"),
    ] = False,
    samples: Annotated[
        int, typer.Option(min=20, help="--port: still samples to collect per face")
    ] = 200,
    coverage_target: Annotated[
        float,
        typer.Option(min=0.1, max=1.0, help="--port: sphere coverage that ends the rotation"),
    ] = 0.8,
    max_rotation: Annotated[
        float, typer.Option(min=1.0, help="--port: longest rotation step, seconds")
    ] = 180.0,
    save: Annotated[
        Path | None, typer.Option(help="--port: also save the session as a canonical CSV")
    ] = None,
    base: Annotated[
        str,
        typer.Option(
            help="preset giving the nominal scales of raw counts and the other stages' "
            "sections (raw logs only)"
        ),
    ] = "arduimu_v3",
    accel_model: Annotated[
        str, typer.Option(help="auto, per-axis (six faces) or full (3x3 + offset)")
    ] = "auto",
    mag_model: Annotated[
        str, typer.Option(help="auto, per-axis, full (hard + soft iron) or none")
    ] = "auto",
    min_coverage: Annotated[
        float,
        typer.Option(min=0.0, max=1.0, help="least mag sphere coverage a preset is written with"),
    ] = 0.5,
    still_gyro: Annotated[
        float, typer.Option(min=0.0, help="stillness: mean |gyro| below this, deg/s")
    ] = 3.0,
    still_accel: Annotated[
        float, typer.Option(min=0.0, help="stillness: accel spread (std) below this, g")
    ] = 0.02,
    min_still: Annotated[
        float, typer.Option(min=0.1, help="shortest static segment used, seconds")
    ] = 2.0,
    min_temp_span: Annotated[
        float, typer.Option(min=0.0, help="fit the gyro drift when rest spans this many degC")
    ] = 3.0,
) -> None:
    """Find a board's calibration constants and write them as a preset file.

    From a recording with the board held still on each face (and more orientations for
    the full model), then turned slowly through all directions. Use the result in a
    graph with 'preset: ./my_board.yaml'. Exits 1, writing nothing, when the data are
    not enough (the message says what motion is missing).

    Example: imupipe calibrate session.raw.csv -o my_board.yaml
    """

    def go() -> None:
        from imupipe.calibrate.preset import preset_sections
        from imupipe.calibrate.session import Options, analyse, load_recording, report
        from imupipe.presets import load_preset
        from imupipe.presets.files import render_preset

        if (log is None) == (port is None):
            raise ConfigError("give a recording LOG, or --port for a guided live session")
        if output is None:
            raise ConfigError("give the preset file to write: -o my_board.yaml")
        for value, option, allowed in (
            (accel_model, "--accel-model", _MODELS),
            (mag_model, "--mag-model", (*_MODELS, "none")),
        ):
            if value not in allowed:
                raise ConfigError(f"{option} {value!r}: use one of {', '.join(allowed)}")
        try:
            base_preset = load_preset(base)
        except ValueError as exc:
            raise ConfigError(f"--base: {exc}") from None
        opts = Options(
            accel_model=accel_model,
            mag_model=mag_model,
            min_still_s=min_still,
            gyro_still_dps=still_gyro,
            accel_still_g=still_accel,
            min_coverage=min_coverage,
            min_temp_span=min_temp_span,
        )
        if port is not None:
            rec = _guided(
                port, baud, yes, samples, coverage_target, max_rotation, save, base_preset
            )
        else:
            if not log.exists():
                raise ConfigError(f"no such log: {log}")
            rec = load_recording(log)
        cal = analyse(rec, opts, base_preset)
        for line in report(cal):
            typer.echo(line)
        for w in cal.warnings:
            err(f"imupipe: warning: {w}")
        if not cal.ok:
            for p in cal.problems[:-1]:
                err(f"imupipe: {p}")
            raise CalibrationRefused(
                f"{cal.problems[-1]}\nimupipe: no preset written ({len(cal.problems)} "
                f"problem{'s' if len(cal.problems) != 1 else ''})"
            )
        sections, notes = preset_sections(cal, base_preset if rec.raw else None, base)
        text = render_preset(
            sections,
            name=output.stem.replace(" ", "_"),
            description=f"calibrated by imupipe calibrate from {rec.source}",
            header=[
                f"Calibration of one board, by imupipe calibrate from {rec.source}.",
                "Use it in a graph: preset: ./" + output.name + " (relative to the graph).",
                *(
                    [f"Sections other than scale and offset come from the {base} preset."]
                    if rec.raw
                    else ["Residual errors of a log in physical units."]
                ),
            ],
            notes=notes,
        )
        _write_atomic(output, text)
        err(f"imupipe: wrote {output}")

    guarded(go)


def _write_atomic(path: Path, text: str) -> None:
    from imupipe import outputs

    path.parent.mkdir(parents=True, exist_ok=True)
    outputs.write_bytes(path, text.encode("utf-8"))


def _guided(port, baud, yes, samples, coverage, max_rotation, save, base_preset):
    """Run the guided session on ``port``; the recording it collected."""
    import numpy as np

    from imupipe.calibrate.guided import Guided, GuidedOptions
    from imupipe.calibrate.session import recording_from_columns
    from imupipe.serial import SerialReader

    scale = base_preset.get("scale", {})

    def nominal(f: str, default: float) -> float:
        v = (scale.get(f) or {}).get("lsb_per_unit", default)
        return float(np.mean(np.atleast_1d(np.asarray(v, dtype=np.float64))))

    gopts = GuidedOptions(
        samples=samples,
        coverage=coverage,
        max_rotation_s=max_rotation,
        min_rotation_s=min(20.0, max_rotation),
        accel_per_g=nominal("accel", 4096.0),
        gyro_per_dps=nominal("gyro", 131.0),
    )

    def wait_enter(prompt: str) -> None:
        sys.stderr.write(f"  ({prompt})\n")
        sys.stderr.flush()
        line = sys.stdin.readline()
        if line == "" and not sys.stdin.isatty():
            raise ConfigError("stdin ended while waiting for Enter (use --yes to run unattended)")

    reader = SerialReader(port, baud, "raw", timeout_s=10.0, reconnect=False)
    try:
        reader.open()  # a wrong port fails before the first prompt
        err(f"imupipe: guided calibration on {port}")
        session = Guided(reader, sys.stderr, None if yes else wait_enter, gopts)
        data = session.run()
    finally:
        reader.stop()
        reader.close()
    t, cols = data.columns()
    units = dict.fromkeys(cols, "lsb")
    if save is not None:
        _save_csv(save, t, cols)
        err(f"imupipe: saved the session to {save}")
    return recording_from_columns(t, cols, {}, units, f"{port} (guided session)")


def _save_csv(path: Path, t, cols) -> None:
    """The session as a canonical raw CSV (what imupipe calibrate LOG reads back)."""
    import numpy as np

    header, parts = ["t_ns"], [np.asarray(t).reshape(-1, 1)]
    for f in ("accel", "gyro", "mag", "mag_ref", "temp"):
        if f in cols:
            v = np.asarray(cols[f])
            if v.ndim == 1:
                header.append(f"{f} [lsb]")
                parts.append(v.reshape(-1, 1))
            else:
                header += [f"{f}_{a} [lsb]" for a in "xyz"]
                parts.append(v)
    rows = np.concatenate(parts, axis=1).astype(np.int64)
    lines = [",".join(header)] + [",".join(map(str, r)) for r in rows.tolist()]
    _write_atomic(path, "\n".join(lines) + "\n")
