"""Finding a board's calibration constants from a recording (``imupipe calibrate``).

Pure numpy, no I/O. Every function works in the units of the data it is given (raw
counts or physical units); the caller converts the results into a preset.

* :func:`static_segments` finds where the board was held still (gyro norm and accel
  spread thresholds over a sliding window, minimum duration).
* :func:`six_face` is the thesis method (chapter 3, Table 2): per axis, the mean
  reading with the axis up and down gives ``offset = (up + down)/2`` and
  ``scale = (up − down)/2`` per g.
* :func:`fit_ellipsoid` fits ``|M (x − c)| = r`` to points (accel segment means, or mag
  samples): the full 3×3 model, or the axis-aligned one (per-axis) as a special case.
  A norm fit cannot see a rotation, so the 3×3 factor is fixed by a convention:
  ``"symmetric"`` (soft iron, physically symmetric) or ``"lower"`` (lower triangular: the
  sensor's x axis is the body x axis and its x-y plane the body x-y plane, the usual
  accelerometer misalignment model).
* :func:`gyro_bias` is the mean rate at rest, with a linear temperature drift when the
  segments span a temperature range.
* :func:`sphere_coverage` says how much of the sphere of directions the mag data cover,
  and what motion is missing when they do not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Coverage",
    "EllipsoidFit",
    "FaceFit",
    "GyroBias",
    "Segment",
    "face_name",
    "fit_ellipsoid",
    "gyro_bias",
    "moving_std",
    "off_axis_deg",
    "six_face",
    "sphere_coverage",
    "static_segments",
    "still_mask",
]

AXES = "XYZ"
#: a static mean within this angle of an axis counts as that face (sensor misalignment
#: and the offsets alone tilt a reading by a few degrees)
FACE_DEG = 15.0
FACE_COS = float(np.cos(np.radians(FACE_DEG)))
#: the six-face method uses, per face, the segments within this angle of its best one
FACE_PICK_DEG = 2.0


# ----------------------------------------------------------------------- segments


@dataclass
class Segment:
    """One interval of stillness: samples ``[start, stop)``."""

    start: int
    stop: int
    t0_s: float
    t1_s: float
    accel: np.ndarray  # mean reading (input units)
    gyro: np.ndarray  # mean reading (input units)
    temp: float | None = None
    accel_std: float = 0.0
    face: str = "tilted"

    @property
    def samples(self) -> int:
        return self.stop - self.start

    @property
    def duration_s(self) -> float:
        return self.t1_s - self.t0_s


def _window_sums(x: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Centred sliding sums of ``x`` and ``x²`` (edges use the shorter window)."""
    n = len(x)
    c1 = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)])
    c2 = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x * x, axis=0)])
    i = np.arange(n)
    lo = np.clip(i - w // 2, 0, n)
    hi = np.clip(i - w // 2 + w, 0, n)
    cnt = (hi - lo).reshape(-1, *([1] * (x.ndim - 1)))
    return (c1[hi] - c1[lo]) / cnt, (c2[hi] - c2[lo]) / cnt


def moving_std(x: np.ndarray, w: int) -> np.ndarray:
    """Centred sliding standard deviation per column, ``w`` samples wide."""
    x = np.asarray(x, dtype=np.float64)
    x = x - np.mean(x, axis=0) if len(x) else x  # cumsum precision
    m1, m2 = _window_sums(x, max(int(w), 1))
    return np.sqrt(np.maximum(m2 - m1 * m1, 0.0))


def still_mask(
    gyro_dps: np.ndarray,
    accel_g: np.ndarray,
    window: int,
    *,
    gyro_max_dps: float = 3.0,
    accel_std_max_g: float = 0.02,
) -> np.ndarray:
    """Per sample: is the board still? The accel spread (largest per-axis standard
    deviation over ``window`` samples) is below ``accel_std_max_g`` and the windowed
    mean of ``|gyro − bias|`` is below ``gyro_max_dps``, ``bias`` being the median rate
    where the accel is quiet (so a large gyro offset is not taken for motion)."""
    acc_quiet = moving_std(accel_g, window).max(axis=1) < accel_std_max_g
    g = np.asarray(gyro_dps, dtype=np.float64)
    bias = np.median(g[acc_quiet], axis=0) if acc_quiet.any() else np.zeros(3)
    rate, _ = _window_sums(np.linalg.norm(g - bias, axis=1), max(int(window), 1))
    return acc_quiet & (rate < gyro_max_dps)


def face_name(v: np.ndarray) -> str:
    """``"Z up"``, ``"X down"``… for an accel mean within ``FACE_DEG`` of an axis, else
    ``"tilted"``
    (at rest the accelerometer reads +1 g along up)."""
    u = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(u)
    if not n > 0:
        return "tilted"
    u = u / n
    i = int(np.argmax(np.abs(u)))
    if abs(u[i]) < FACE_COS:
        return "tilted"
    return f"{AXES[i]} {'up' if u[i] > 0 else 'down'}"


def static_segments(
    t_s: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    *,
    gyro_per_dps: float = 1.0,
    accel_per_g: float = 1.0,
    temp: np.ndarray | None = None,
    window_s: float = 0.5,
    min_duration_s: float = 2.0,
    gyro_max_dps: float = 3.0,
    accel_std_max_g: float = 0.02,
) -> list[Segment]:
    """The still intervals of a recording, at least ``min_duration_s`` long.

    ``gyro_per_dps``/``accel_per_g`` convert the thresholds into the data's units (e.g.
    131 LSB per °/s, 4096 LSB per g; nominal values are enough for detection). Each
    interval loses half a window at both ends, where the motion fades in and out.
    """
    t = np.asarray(t_s, dtype=np.float64)
    n = len(t)
    if n < 2:
        return []
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return []
    w = max(round(window_s / dt), 3)
    still = still_mask(
        np.asarray(gyro, dtype=np.float64) / gyro_per_dps,
        np.asarray(accel, dtype=np.float64) / accel_per_g,
        w,
        gyro_max_dps=gyro_max_dps,
        accel_std_max_g=accel_std_max_g,
    )
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        a, b = a + w // 2, b - w // 2
        if b <= a or t[b - 1] - t[a] < min_duration_s:
            continue
        acc = np.asarray(accel[a:b], dtype=np.float64)
        mean = acc.mean(axis=0)
        out.append(
            Segment(
                start=int(a),
                stop=int(b),
                t0_s=float(t[a]),
                t1_s=float(t[b - 1]),
                accel=mean,
                gyro=np.asarray(gyro[a:b], dtype=np.float64).mean(axis=0),
                temp=None if temp is None else float(np.mean(temp[a:b])),
                accel_std=float(acc.std(axis=0).max()),
                face=face_name(mean),
            )
        )
    return out


# ----------------------------------------------------------------------- six faces


@dataclass
class FaceFit:
    """Per-axis accelerometer model from the six faces: ``a = (x − offset) / scale``."""

    offset: np.ndarray  # input units
    scale: np.ndarray  # input units per g
    faces: dict[str, np.ndarray]  # face -> mean reading used
    used: list[int] = field(default_factory=list)  # indices of the segments used


def off_axis_deg(v: np.ndarray) -> float:
    """Angle between ``v`` and its nearest axis, degrees."""
    u = np.abs(np.asarray(v, dtype=np.float64))
    return float(np.degrees(np.arccos(np.clip(u.max() / np.linalg.norm(u), -1.0, 1.0))))


def _pick_faces(
    segments: list[Segment], center: np.ndarray
) -> tuple[dict[str, np.ndarray], list[int]]:
    faces: dict[str, np.ndarray] = {}
    used: list[int] = []
    for name in (f"{a} {s}" for a in AXES for s in ("up", "down")):
        idx = [i for i, s in enumerate(segments) if face_name(s.accel - center) == name]
        if not idx:
            continue
        tilt = np.array([off_axis_deg(segments[i].accel - center) for i in idx])
        idx = [i for i, d in zip(idx, tilt, strict=True) if d <= tilt.min() + FACE_PICK_DEG]
        w = np.array([segments[i].samples for i in idx], dtype=np.float64)
        faces[name] = np.average(np.stack([segments[i].accel for i in idx]), axis=0, weights=w)
        used += idx
    return faces, sorted(used)


def six_face(segments: list[Segment]) -> tuple[FaceFit | None, list[str]]:
    """The thesis method. Returns ``(fit, missing faces)``; ``fit`` is None when a face
    is missing. The faces are found twice, the second time on readings with the first
    pass's offsets removed; per face, the best-aligned segments are averaged (weighted
    by samples), so a tilted pose near a face does not bias it."""
    center = np.zeros(3)
    for _ in range(2):
        faces, used = _pick_faces(segments, center)
        missing = [f"{a} {s}" for a in AXES for s in ("up", "down") if f"{a} {s}" not in faces]
        if missing:
            return None, missing
        up = np.array([faces[f"{a} up"][i] for i, a in enumerate(AXES)])
        down = np.array([faces[f"{a} down"][i] for i, a in enumerate(AXES)])
        center = (up + down) / 2
    return FaceFit(offset=center, scale=(up - down) / 2, faces=faces, used=used), []


# ----------------------------------------------------------------------- ellipsoid


@dataclass
class EllipsoidFit:
    """``|matrix · (x − center)| ≈ radius`` for the fitted points."""

    center: np.ndarray
    matrix: np.ndarray  # 3×3, dimensionless shape with det = 1
    radius: float  # in the input units
    condition: float  # of the column-normalised design matrix
    model: str  # "full" or "per-axis"
    residual: float = 0.0  # RMS of |calibrated| / radius − 1

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Calibrated points, in the input units (magnitude ≈ ``radius``)."""
        return (np.asarray(x, dtype=np.float64) - self.center) @ self.matrix.T

    def gain(self, target: float) -> np.ndarray:
        """The 3×3 map of ``x − center`` onto vectors of magnitude ``target``."""
        return self.matrix * (target / self.radius)


def _sqrt_factor(q: np.ndarray, convention: str) -> np.ndarray:
    """A factor ``F`` with ``Fᵀ F = q``: symmetric, or lower triangular."""
    if convention == "symmetric":
        w, v = np.linalg.eigh(q)
        return (v * np.sqrt(w)) @ v.T
    if convention == "lower":
        j = np.eye(3)[::-1]
        c = np.linalg.cholesky(j @ q @ j)  # j q j = c cᵀ
        return j @ c.T @ j  # lower triangular L, Lᵀ L = q
    raise ValueError(f"unknown factor convention {convention!r}")


def fit_ellipsoid(
    points: np.ndarray, *, model: str = "full", convention: str = "symmetric"
) -> EllipsoidFit | None:
    """Least-squares quadric ``xᵀAx + 2bᵀx = 1`` on centred, scaled points, turned into
    centre, shape (det 1, see the module doc for ``convention``) and radius.

    ``model="per-axis"`` fits an axis-aligned ellipsoid (diagonal ``A``). Returns None
    when the points do not determine an ellipsoid (too few, degenerate, or the quadric
    is not an ellipsoid); :attr:`EllipsoidFit.condition` tells how well they do.
    """
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    x = x[np.isfinite(x).all(axis=1)]
    need = 9 if model == "full" else 6
    if len(x) < need:
        return None
    mu = x.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((x - mu) ** 2, axis=1))))
    if not s > 0:
        return None
    u = (x - mu) / s
    X, Y, Z = u.T
    if model == "full":
        D = np.column_stack(
            [X * X, Y * Y, Z * Z, 2 * X * Y, 2 * X * Z, 2 * Y * Z, 2 * X, 2 * Y, 2 * Z]
        )
    elif model == "per-axis":
        D = np.column_stack([X * X, Y * Y, Z * Z, 2 * X, 2 * Y, 2 * Z])
    else:
        raise ValueError(f"unknown ellipsoid model {model!r}")
    norms = np.linalg.norm(D, axis=0)
    if not np.all(norms > 0):
        return None
    sv = np.linalg.svd(D / norms, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    v, *_ = np.linalg.lstsq(D, np.ones(len(u)), rcond=None)
    if model == "full":
        A = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
        b = v[6:9]
    else:
        A, b = np.diag(v[:3]), v[3:6]
    try:
        c = -np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return None
    k = 1.0 + c @ A @ c
    Q = A / k
    if not np.all(np.isfinite(Q)) or np.any(np.linalg.eigvalsh(Q) <= 0):
        return None
    F = _sqrt_factor(Q, convention if model == "full" else "symmetric")
    det = float(np.linalg.det(F))
    shape = F / np.cbrt(det)  # det 1
    radius = s * float(np.cbrt(det)) ** -1  # |shape (u − c)| = 1/cbrt(det) in u units
    fit = EllipsoidFit(center=mu + s * c, matrix=shape, radius=radius, condition=cond, model=model)
    r = np.linalg.norm(fit.apply(x), axis=1) / fit.radius - 1.0
    fit.residual = float(np.sqrt(np.mean(r * r)))
    return fit


# ----------------------------------------------------------------------- gyro


@dataclass
class GyroBias:
    """Gyro bias at rest: ``bias + drift · (T − temp_ref)`` (``drift`` None if not fitted)."""

    bias: np.ndarray  # input units
    spread: np.ndarray  # std of the segment means (input units)
    samples: int
    temp_ref: float | None = None
    drift: np.ndarray | None = None  # input units per degC
    temp_span: float = 0.0


def gyro_bias(segments: list[Segment], *, min_temp_span: float = 3.0) -> GyroBias | None:
    """Sample-weighted mean of the segment means; when the segments' temperatures span
    at least ``min_temp_span`` °C (and there are three or more), a weighted straight
    line per axis instead, ``bias`` then being its value at the mean temperature."""
    if not segments:
        return None
    w = np.array([s.samples for s in segments], dtype=np.float64)
    g = np.stack([s.gyro for s in segments])
    mean = np.average(g, axis=0, weights=w)
    spread = np.sqrt(np.average((g - mean) ** 2, axis=0, weights=w))
    out = GyroBias(bias=mean, spread=spread, samples=int(w.sum()))
    temps = [s.temp for s in segments]
    if any(t is None for t in temps):
        return out
    T = np.array(temps, dtype=np.float64)
    out.temp_ref = float(np.average(T, weights=w))
    out.temp_span = float(T.max() - T.min())
    if len(segments) >= 3 and out.temp_span >= min_temp_span:
        dT = T - out.temp_ref
        slope = np.average(dT[:, None] * (g - mean), axis=0, weights=w) / np.average(
            dT * dT, weights=w
        )
        out.drift = slope
        res = g - mean - dT[:, None] * slope
        out.spread = np.sqrt(np.average(res**2, axis=0, weights=w))
    return out


# ----------------------------------------------------------------------- coverage


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (3 - np.sqrt(5)) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


@dataclass
class Coverage:
    """How much of the sphere of directions some vectors cover."""

    fraction: float  # of equal-area cells holding at least ``min_per_cell`` samples
    cells: int
    flatness: float  # smallest eigenvalue of the directions' covariance (1/3·… full)
    axis: np.ndarray  # its eigenvector: the direction the data hardly vary along
    empty: list[str] = field(default_factory=list)  # "+X", "−Z"… with no data near

    def missing_motion(self) -> str:
        """One sentence naming the missing motion ("" when coverage looks complete)."""
        parts = []
        if self.flatness < 0.02:
            i = int(np.argmax(np.abs(self.axis)))
            others = [a for a in AXES if a != AXES[i]]
            parts.append(
                f"the board was turned about one axis only (near its {AXES[i]} axis); "
                f"turn it also about {others[0]} and {others[1]} (roll it onto its sides, "
                "tip it nose up and nose down, turn it upside down)"
            )
        if self.empty:
            parts.append(f"no field direction near {', '.join(self.empty)} (sensor axes)")
        return "; ".join(parts)


def sphere_coverage(v: np.ndarray, *, cells: int = 48, min_per_cell: int = 3) -> Coverage:
    """Coverage of the directions of ``v`` (``(n, 3)``) on ``cells`` equal-area cells
    (a Fibonacci lattice; each direction goes to its nearest centre)."""
    x = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    x = x[np.isfinite(x).all(axis=1)]
    nrm = np.linalg.norm(x, axis=1)
    u = x[nrm > 0] / nrm[nrm > 0, None]
    if len(u) < 3:
        return Coverage(
            0.0, cells, 0.0, np.array([0.0, 0.0, 1.0]), ["+X", "-X", "+Y", "-Y", "+Z", "-Z"]
        )
    centres = _fibonacci_sphere(cells)
    counts = np.zeros(cells, dtype=np.int64)
    for i in range(0, len(u), 65536):  # bounded memory
        np.add.at(counts, np.argmax(u[i : i + 65536] @ centres.T, axis=1), 1)
    w, vec = np.linalg.eigh(np.cov(u.T))
    empty = []
    for i, a in enumerate(AXES):
        for sign, name in ((1, f"+{a}"), (-1, f"-{a}")):
            if not np.any(sign * u[:, i] > 0.7):
                empty.append(name)
    return Coverage(
        fraction=float(np.mean(counts >= min_per_cell)),
        cells=cells,
        flatness=float(w[0]),
        axis=vec[:, 0],
        empty=empty,
    )
