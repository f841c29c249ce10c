"""Reading a calibration recording and running every fit on it.

A recording is accel and gyro (and, if present, mag, mag_ref and temp) in the log's own
units: raw counts (``lsb``, an ArduIMU before ``scale``) or physical units (a bag, an
MCAP, a CSV of any IMU), where the fits find the residual errors. Nominal factors (from
the base preset for raw counts) only set the stillness thresholds; every constant found
is in the log's units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from imupipe.algorithm import calibration_fit as cf
from imupipe.errors import ConfigError, DataError
from imupipe.pipeline.units import can_convert, factor

#: the most samples a recording may have (about 11 h at 50 Hz; memory stays below 1 GB)
MAX_SAMPLES = 2_000_000
#: an ellipsoid fit with a worse (column-normalised) condition is not trusted
MAX_CONDITION = 1000.0
#: fewer than this many distinct static orientations: no full accelerometer model
MIN_FULL_ORIENTATIONS = 9
#: the magnetometer is fitted on the longest motion if it lasts this long (seconds)
MIN_ROTATION_S = 10.0


@dataclass
class Recording:
    """The fields ``imupipe calibrate`` uses, as float arrays in the log's units."""

    t_s: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    units: dict[str, str]
    mag: np.ndarray | None = None
    mag_ref: np.ndarray | None = None
    temp: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def raw(self) -> bool:
        return self.units.get("accel") == "lsb"


def recording_from_columns(
    t_ns: np.ndarray, columns: dict, present: dict, units: dict, source: str
) -> Recording:
    """Rows with accel and gyro; mag/temp rows without a value become NaN (left out)."""
    for f in ("accel", "gyro"):
        if f not in columns:
            have = ", ".join(sorted(columns)) or "no fields"
            raise DataError(f"{source}: the log has no {f} field (it has: {have})")
    keep = np.ones(len(t_ns), dtype=bool)
    for f in ("accel", "gyro"):
        if f in present:
            keep &= np.asarray(present[f], dtype=bool)
    if not keep.any():
        raise DataError(f"{source}: no row has both accel and gyro")

    def col(name: str, width: int) -> np.ndarray | None:
        if name not in columns:
            return None
        v = np.asarray(columns[name], dtype=np.float64).reshape(len(t_ns), -1)
        if v.shape[1] != width:
            return None
        if name in present:
            v = v.copy()
            v[~np.asarray(present[name], dtype=bool)] = np.nan
        v = v[keep]
        return v if width > 1 else v[:, 0]

    t = np.asarray(t_ns, dtype=np.int64)[keep]
    rec = Recording(
        t_s=(t - t[0]) / 1e9,
        accel=col("accel", 3),
        gyro=col("gyro", 3),
        mag=col("mag", 3),
        mag_ref=col("mag_ref", 3),
        temp=col("temp", 1),
        units={k: v for k, v in units.items() if k in ("accel", "gyro", "mag", "mag_ref", "temp")},
        source=source,
    )
    good = np.isfinite(rec.accel).all(axis=1) & np.isfinite(rec.gyro).all(axis=1)
    if not good.all():
        rec = _subset(rec, good)
    if len(rec) < 2:
        raise DataError(f"{source}: fewer than two usable accel+gyro rows")
    return rec


def _subset(rec: Recording, keep: np.ndarray) -> Recording:
    def f(v):
        return None if v is None else v[keep]

    return Recording(
        rec.t_s[keep], rec.accel[keep], rec.gyro[keep], rec.units,
        f(rec.mag), f(rec.mag_ref), f(rec.temp), rec.source,
    )  # fmt: skip


def load_recording(path: Path, max_samples: int = MAX_SAMPLES) -> Recording:
    """Read a log (canonical CSV, MCAP, ROS 1 or ROS 2 bag) through imupipe's sources."""
    from imupipe.formats.detect import detect_format
    from imupipe.pipeline.batch import Batch
    from imupipe.pipeline.build import ParamError
    from imupipe.pipeline.plugin import NodeContext
    from imupipe.registry import load_registry

    fmt = detect_format(path)
    plugin = {"csv": "csv", "mcap": "mcap", "bag": "rosbag", "ros2": "rosbag"}[fmt]
    info = load_registry().get("source", plugin)
    if info is None:
        raise ConfigError(f"no '{plugin}' source plugin is installed to read {path}")
    try:
        params = info.cls.Params.model_validate(
            {"path": str(path)}, context={"base_dir": Path.cwd()}
        )
        src = info.cls(params, NodeContext("log"))
    except ParamError as exc:
        raise DataError(f"{path}: {exc}") from None
    except ValueError as exc:
        raise DataError(f"{path}: {exc}") from None
    try:
        schema = src.schema()
        batches, n = [], 0
        for b in src.batches(1 << 16):
            if len(b):
                batches.append(b)
                n += len(b)
                if n > max_samples:
                    raise DataError(
                        f"{path}: more than {max_samples:,} samples; calibrate on an excerpt "
                        "(imupipe convert --start/--end)"
                    )
    finally:
        src.close()
    if not batches:
        raise DataError(f"{path}: the log has no rows")
    b = Batch.concat(batches)
    units = {f.name: f.unit for f in schema.fields}
    return recording_from_columns(
        np.asarray(b.t_ns), dict(b.columns), dict(b.present), units, str(path)
    )


# ------------------------------------------------------------------ options, result


@dataclass
class Options:
    """Thresholds and model choices (``imupipe calibrate --help`` documents each)."""

    accel_model: str = "auto"  # auto, per-axis, full
    mag_model: str = "auto"  # auto, per-axis, full, none
    window_s: float = 0.5
    min_still_s: float = 2.0
    gyro_still_dps: float = 3.0
    accel_still_g: float = 0.02
    min_coverage: float = 0.5
    min_temp_span: float = 3.0
    accel_per_g: float | None = None  # nominal, for raw counts (default: the base preset)
    gyro_per_dps: float | None = None
    temp_lsb: tuple[float, float] | None = None  # (lsb per degC, intercept)


@dataclass
class AccelResult:
    model: str  # "per-axis" or "full"
    offset: np.ndarray  # log units
    scale: np.ndarray  # log units per g (per axis)
    matrix: np.ndarray | None  # full: a[g] = matrix · diag(1/scale) · (x − offset)
    residual_mg: float  # RMS of |a| − 1 g over the segments used
    orientations: int
    condition: float | None = None
    per_axis_residual_mg: float | None = None


@dataclass
class MagResult:
    fit: cf.EllipsoidFit
    coverage: cf.Coverage
    samples: int
    full_condition: float | None


@dataclass
class Calibration:
    rec: Recording
    options: Options
    segments: list[cf.Segment] = field(default_factory=list)
    faces: cf.FaceFit | None = None
    missing_faces: list[str] = field(default_factory=list)
    accel: AccelResult | None = None
    gyro: cf.GyroBias | None = None
    mag: MagResult | None = None
    temp_c: np.ndarray | None = None
    problems: list[str] = field(default_factory=list)  # each refuses the preset
    warnings: list[str] = field(default_factory=list)
    accel_per_g: float = 1.0
    gyro_per_dps: float = 1.0
    mag_span: tuple[int, int] = (0, 0)  # samples the mag fit used

    @property
    def ok(self) -> bool:
        return not self.problems


def nominal_factors(rec: Recording, base: dict | None, options: Options) -> tuple[float, float]:
    """Log units per g and per °/s, for the stillness thresholds only."""

    def nominal(field_name: str, override, physical: str, default: float) -> float:
        unit = rec.units.get(field_name, "")
        if unit == "lsb":
            if override:
                return float(override)
            lsb = ((base or {}).get("scale", {}).get(field_name) or {}).get("lsb_per_unit")
            if lsb is None:
                return default
            return float(np.mean(np.atleast_1d(np.asarray(lsb, dtype=np.float64))))
        if can_convert(unit, physical):
            return factor(physical, unit)
        raise DataError(
            f"{rec.source}: {field_name} is in {unit or 'no unit'}; calibrate reads raw counts "
            f"(lsb) or physical units ({'g, m/s^2' if field_name == 'accel' else 'deg/s, rad/s'})"
        )

    return (
        nominal("accel", options.accel_per_g, "g", 4096.0),
        nominal("gyro", options.gyro_per_dps, "deg/s", 131.0),
    )


def temperature_c(rec: Recording, base: dict | None, options: Options) -> np.ndarray | None:
    if rec.temp is None:
        return None
    unit = rec.units.get("temp")
    if unit == "degC":
        return rec.temp
    if unit == "lsb":
        if options.temp_lsb is not None:
            lsb, icp = options.temp_lsb
        else:
            t = (base or {}).get("scale", {}).get("temp")
            if not t:
                return None
            lsb, icp = float(t["lsb_per_unit"]), float(t.get("intercept", 0.0))
        return rec.temp / lsb + icp
    return None


def analyse(
    rec: Recording, options: Options | None = None, base: dict | None = None
) -> Calibration:
    """Every fit the recording allows; ``problems`` says why no preset may be written."""
    opt = options or Options()
    cal = Calibration(rec, opt)
    cal.accel_per_g, cal.gyro_per_dps = nominal_factors(rec, base, opt)
    cal.temp_c = temperature_c(rec, base, opt)
    cal.segments = cf.static_segments(
        rec.t_s,
        rec.gyro,
        rec.accel,
        gyro_per_dps=cal.gyro_per_dps,
        accel_per_g=cal.accel_per_g,
        temp=cal.temp_c,
        window_s=opt.window_s,
        min_duration_s=opt.min_still_s,
        gyro_max_dps=opt.gyro_still_dps,
        accel_std_max_g=opt.accel_still_g,
    )
    if not cal.segments:
        cal.problems.append(
            f"no static segment of at least {opt.min_still_s:g} s (gyro under "
            f"{opt.gyro_still_dps:g} deg/s and accel spread under {opt.accel_still_g:g} g): "
            "hold the board still on each face for a few seconds"
        )
        return cal
    _accel(cal)
    cal.gyro = cf.gyro_bias(cal.segments, min_temp_span=opt.min_temp_span)
    if opt.mag_model != "none":
        _mag(cal)
    return cal


def _distinct_orientations(segments: list[cf.Segment]) -> int:
    """Static means more than 10° apart from each other."""
    dirs: list[np.ndarray] = []
    for s in segments:
        u = s.accel / np.linalg.norm(s.accel)
        if all(u @ d < np.cos(np.radians(10.0)) for d in dirs):
            dirs.append(u)
    return len(dirs)


def _accel(cal: Calibration) -> None:
    segs = cal.segments
    cal.faces, cal.missing_faces = cf.six_face(segs)
    per_axis = None
    if cal.faces is not None:
        f = cal.faces
        pts = np.stack(list(f.faces.values()))
        r = np.linalg.norm((pts - f.offset) / f.scale, axis=1) - 1.0
        per_axis = AccelResult(
            "per-axis", f.offset, f.scale, None, 1000 * float(np.sqrt(np.mean(r * r))), 6
        )
    full = None
    n_dir = _distinct_orientations(segs)
    if n_dir >= MIN_FULL_ORIENTATIONS:
        fit = cf.fit_ellipsoid(np.stack([s.accel for s in segs]), convention="lower")
        if fit is not None and fit.condition < MAX_CONDITION:
            gain = fit.gain(1.0)  # a[g] = gain (x − c)
            scale = np.linalg.norm(np.linalg.inv(gain), axis=1)  # log units per g, per axis
            matrix = gain * scale  # gain · diag(scale): near identity
            pts = np.stack([s.accel for s in segs])
            r = np.linalg.norm((pts - fit.center) @ gain.T, axis=1) - 1.0
            full = AccelResult(
                "full", fit.center, scale, matrix, 1000 * float(np.sqrt(np.mean(r * r))),
                len(segs), condition=fit.condition,
            )  # fmt: skip
    want = cal.options.accel_model
    faces_seen = sorted({s.face for s in segs if s.face != "tilted"})
    need = (
        f"the six faces (missing: {', '.join(cal.missing_faces)})"
        if cal.missing_faces
        else "the six faces"
    )
    found = (
        f"{len(segs)} static segment{'s' if len(segs) != 1 else ''} in {n_dir} "
        f"orientation{'s' if n_dir != 1 else ''}"
        + (f" ({', '.join(faces_seen)})" if faces_seen else "")
    )
    if want == "full" and full is None:
        cal.problems.append(
            f"accelerometer: the full model needs at least {MIN_FULL_ORIENTATIONS} varied "
            f"static orientations; found {found}"
        )
    elif want == "per-axis" and per_axis is None:
        cal.problems.append(f"accelerometer: the six-face method needs {need}; found {found}")
    elif per_axis is None and full is None:
        cal.problems.append(
            f"accelerometer: found {found}; hold the board still on {need}, or in at least "
            f"{MIN_FULL_ORIENTATIONS} varied orientations for the full model"
        )
    if full is not None and per_axis is not None:
        full.per_axis_residual_mg = per_axis.residual_mg
    cal.accel = {"full": full, "per-axis": per_axis}.get(want) or full or per_axis


def _rotation(cal: Calibration) -> tuple[int, int]:
    """The longest stretch of motion between static segments: the slow rotation."""
    cuts = [0]
    for s in cal.segments:
        cuts += [s.start, s.stop]
    cuts.append(len(cal.rec))
    runs = [(cuts[i], cuts[i + 1]) for i in range(0, len(cuts), 2) if cuts[i + 1] - cuts[i] > 1]
    if not runs:
        return 0, len(cal.rec)
    t = cal.rec.t_s
    return max(runs, key=lambda r: t[r[1] - 1] - t[r[0]])


def _mag(cal: Calibration) -> None:
    rec, opt = cal.rec, cal.options
    if rec.mag is None:
        if opt.mag_model in ("full", "per-axis"):
            cal.problems.append("magnetometer: the log has no mag field")
        return
    a, b = _rotation(cal)
    if (rec.t_s[b - 1] - rec.t_s[a]) < MIN_ROTATION_S:
        a, b = 0, len(rec)
        cal.warnings.append(
            f"magnetometer: no motion of at least {MIN_ROTATION_S:g} s between the static "
            "segments (the slow rotation); the fit uses every sample"
        )
    cal.mag_span = (a, b)
    x = rec.mag[a:b]
    x = x[np.isfinite(x).all(axis=1)]
    full = cf.fit_ellipsoid(x, model="full", convention="symmetric")
    full_ok = full is not None and full.condition < MAX_CONDITION
    per = cf.fit_ellipsoid(x, model="per-axis")
    want = opt.mag_model
    fit = (full if full_ok else None) if want in ("auto", "full") else per
    if want == "auto" and fit is None:
        fit = per
    # coverage of the field's directions, on the best centre available
    center = fit.center if fit is not None else (np.mean(x, axis=0) if len(x) else np.zeros(3))
    shape = fit.matrix if fit is not None else np.eye(3)
    cov = cf.sphere_coverage((x - center) @ shape.T)
    motion = cov.missing_motion()
    if cov.fraction < opt.min_coverage or cov.flatness < 0.02:
        cal.problems.append(
            f"magnetometer: the data cover {100 * cov.fraction:.0f} % of the sphere of "
            f"directions (at least {100 * opt.min_coverage:.0f} % needed)"
            + (f": {motion}" if motion else ": turn the board slowly through all directions")
        )
    elif want == "full" and not full_ok:
        cal.problems.append(
            "magnetometer: the full (soft-iron) fit is ill-conditioned on these data "
            f"(condition {full.condition if full else float('inf'):.3g}); turn the board "
            "through more directions, or use --mag-model per-axis"
        )
    elif fit is None:
        cal.problems.append("magnetometer: the data do not determine an ellipsoid")
    elif want == "auto" and not full_ok:
        cal.warnings.append(
            "magnetometer: the full soft-iron fit is ill-conditioned; the per-axis model is used"
        )
    if fit is not None:
        cal.mag = MagResult(fit, cov, len(x), full.condition if full is not None else None)


# ------------------------------------------------------------------ report


def _vec(v, fmt="{:9.3f}") -> str:
    return " ".join(fmt.format(float(x)) for x in v)


def report(cal: Calibration) -> list[str]:
    """What was found, figure by figure (docs/calibration.md explains each)."""
    rec, opt = cal.rec, cal.options
    u = rec.units
    out = []
    dur = float(rec.t_s[-1] - rec.t_s[0]) if len(rec) > 1 else 0.0
    rate = (len(rec) - 1) / dur if dur > 0 else 0.0
    out.append(f"recording: {rec.source}: {len(rec):,} samples, {dur:.1f} s at {rate:.1f} Hz")
    out.append(
        f"static segments (gyro < {opt.gyro_still_dps:g} deg/s, accel spread < "
        f"{opt.accel_still_g:g} g, at least {opt.min_still_s:g} s): {len(cal.segments)}"
    )
    six = set(cal.faces.used) if cal.faces is not None else set()
    full = cal.accel is not None and cal.accel.model == "full"
    out.append("    #     start   length  face      off axis  temperature  used for")
    for i, s in enumerate(cal.segments):
        temp = f"{s.temp:6.2f} degC" if s.temp is not None else "      -    "
        tilt = cf.off_axis_deg(s.accel - (cal.faces.offset if cal.faces else 0))
        used = [u for u, yes in (("six faces", i in six), ("full", full), ("gyro", True)) if yes]
        out.append(
            f"  {i + 1:3d}  {s.t0_s:7.2f} s {s.duration_s:5.2f} s  {s.face:8s} "
            f"{tilt:5.1f} deg  {temp}  {', '.join(used)}"
        )
    a = cal.accel
    if cal.faces is not None:
        f = cal.faces
        out.append(f"accelerometer, six faces (thesis method), in {u['accel']}:")
        out.append(f"  offset        {_vec(f.offset)}")
        out.append(f"  scale per g   {_vec(f.scale)}")
    if a is not None and a.model == "full":
        out.append(
            f"accelerometer, full model (ellipsoid fit on {a.orientations} static "
            f"segments, condition {a.condition:.1f}), in {u['accel']}:"
        )
        out.append(f"  offset        {_vec(a.offset)}")
        out.append(f"  scale per g   {_vec(a.scale)}")
        axes = np.linalg.inv(a.matrix)  # the sensor's axes in the body frame (rows)
        axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        mis = np.degrees(np.arcsin(np.clip(axes, -1, 1)))
        pairs = [(i, j) for i in range(3) for j in range(3) if i > j]
        angles = ", ".join(f"{AX[i]}{AX[j]} {mis[i, j]:+.2f} deg" for i, j in pairs)
        out.append(f"  misalignment  {angles}")
    if a is not None:
        more = (
            f" (six faces: {a.per_axis_residual_mg:.2f} mg)"
            if a.per_axis_residual_mg is not None
            else ""
        )
        out.append(
            f"  |g| residual  {a.residual_mg:.2f} mg RMS over {a.orientations} orientations "
            f"with the {a.model} model{more}"
        )
    gb = cal.gyro
    if gb is not None:
        k = cal.gyro_per_dps
        out.append(f"gyroscope, at rest ({gb.samples:,} samples), in deg/s:")
        out.append(f"  bias          {_vec(gb.bias / k, '{:9.4f}')}")
        out.append(f"  spread        {_vec(gb.spread / k, '{:9.4f}')}  (segment means)")
        if gb.drift is not None:
            out.append(
                f"  drift         {_vec(gb.drift / k, '{:9.4f}')}  per degC, over "
                f"{gb.temp_span:.1f} degC (bias at {gb.temp_ref:.2f} degC)"
            )
        elif gb.temp_ref is not None:
            out.append(
                f"  temperature   spans {gb.temp_span:.1f} degC: no drift fitted (needs "
                f"{opt.min_temp_span:g} degC)"
            )
    m = cal.mag
    if m is not None:
        fit = m.fit
        cond = f"condition {fit.condition:.1f}"
        a, b = cal.mag_span
        out.append(
            f"magnetometer, {fit.model} ellipsoid fit on {m.samples:,} samples from "
            f"{rec.t_s[a]:.1f} s to {rec.t_s[b - 1]:.1f} s ({cond}), in {u.get('mag', '?')}:"
        )
        out.append(f"  hard iron     {_vec(fit.center)}")
        out.append(f"  field radius  {fit.radius:.3f}")
        for i, row in enumerate(fit.matrix):
            out.append(f"  {'soft iron' if i == 0 else '':13s} {_vec(row, '{:9.5f}')}")
        out.append(f"  |B| residual  {100 * fit.residual:.2f} % RMS")
        c = m.coverage
        out.append(
            f"  coverage      {100 * c.fraction:.0f} % of {c.cells} sphere cells"
            + (f" ({c.missing_motion()})" if c.missing_motion() else "")
        )
    return out


AX = "xyz"
