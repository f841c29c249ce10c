"""Plots of IMU streams: orientation and raw sensors over time.

matplotlib is optional (the ``imupipe[plot]`` extra) and imported only when a figure
is drawn, on the Agg canvas (no display, no global pyplot state), so importing this
module, building a graph or running ``imupipe --help`` never needs it.

The pieces, used by the ``plot`` sink (:mod:`imupipe.plugins.plot`) and ``imupipe
plot`` (:mod:`imupipe.cli.plot`):

* :class:`Decimator` keeps a bounded, evenly strided subset of a stream (at most
  ``max_points`` rows, whatever the length of the input);
* :func:`select_fields` picks the fields to draw from a schema;
* :func:`make_figure` draws them: roll, pitch and yaw on one panel each (formula 1
  ``angles`` and formula 2 ``angles2`` together, when both are present), then one
  panel per sensor field (accel, gyro, mag, temp, …), every y label with its unit,
  time in seconds on x;
* :func:`save_figure` writes the image atomically (temporary file, then rename).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from imupipe.errors import ConfigError
from imupipe.pipeline.schema import Schema, column_suffixes

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

#: What to install when matplotlib is missing.
PLOT_EXTRA = "imupipe[plot]"
#: Fields drawn when none are asked for, in panel order (those present).
DEFAULT_FIELDS = ("angles", "angles2", "accel", "gyro", "mag", "temp")
#: The orientation fields; they share the roll, pitch and yaw panels.
ANGLE_FIELDS = {"angles": "formula 1 (angles)", "angles2": "formula 2 (angles2)"}
ANGLE_NAMES = ("roll", "pitch", "yaw")
#: Image formats the Agg canvas writes (by file extension).
IMAGE_FORMATS = ("png", "svg", "pdf", "jpg", "jpeg", "webp", "tif", "tiff")
DEFAULT_MAX_POINTS = 20_000


def matplotlib_available() -> bool:
    """Whether matplotlib can be imported (checked without importing it)."""
    return importlib.util.find_spec("matplotlib") is not None


def missing_matplotlib_message() -> str:
    return (
        "plotting needs matplotlib, which is not installed; "
        f"install the plot extra: pip install '{PLOT_EXTRA}'"
    )


def require_matplotlib() -> None:
    """Raise :class:`ConfigError` naming the ``imupipe[plot]`` extra if matplotlib is missing."""
    if not matplotlib_available():
        raise ConfigError(missing_matplotlib_message())


def image_format(path: Path) -> str:
    """The image format from ``path``'s extension; ConfigError if Agg cannot write it."""
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in IMAGE_FORMATS:
        raise ConfigError(
            f"cannot tell the image format from the extension of {path.name} "
            f"(use one of: {', '.join('.' + f for f in IMAGE_FORMATS)})"
        )
    return fmt


# ------------------------------------------------------------------ accumulating


@dataclass
class Decimator:
    """Keeps every ``stride``-th row of a stream, at most ``max_points`` rows.

    Rows are kept at global indices 0, stride, 2·stride, …; when more than
    ``max_points`` are held, every other one is dropped and the stride doubles, so
    memory stays bounded and the kept rows stay evenly spaced over the whole stream.
    Values are stored as float64 with NaN where a row has no value (a presence mask),
    which matplotlib draws as a gap.
    """

    names: Sequence[str]
    max_points: int = DEFAULT_MAX_POINTS
    stride: int = 1
    seen: int = 0
    _t: list[np.ndarray] = field(default_factory=list, repr=False)
    _cols: dict[str, list[np.ndarray]] = field(default_factory=dict, repr=False)
    _count: int = 0

    def __post_init__(self) -> None:
        if self.max_points < 2:
            raise ValueError("max_points must be at least 2")
        self._cols = {n: [] for n in self.names}

    def __len__(self) -> int:
        return self._count

    def add(
        self,
        t_ns: np.ndarray,
        columns: Mapping[str, np.ndarray],
        present: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        n = len(t_ns)
        if n == 0:
            return
        first = (-self.seen) % self.stride
        rows = np.arange(first, n, self.stride)
        self.seen += n
        if rows.size == 0:
            return
        self._t.append(np.asarray(t_ns[rows], np.int64))
        for name in self.names:
            col = np.asarray(columns[name], np.float64)[rows].reshape(rows.size, -1)
            mask = (present or {}).get(name)
            if mask is not None:
                col = col.copy()
                col[~np.asarray(mask, bool)[rows]] = np.nan
            self._cols[name].append(col)
        self._count += rows.size
        while self._count > self.max_points:
            self._halve()

    def _halve(self) -> None:
        t = np.concatenate(self._t)[::2]
        self._t = [t]
        for name in self.names:
            self._cols[name] = [np.concatenate(self._cols[name])[::2]]
        self._count = len(t)
        self.stride *= 2

    def t_ns(self) -> np.ndarray:
        return np.concatenate(self._t) if self._t else np.empty(0, np.int64)

    def values(self, name: str) -> np.ndarray:
        """The kept rows of ``name``, shape (rows, components), float64."""
        parts = self._cols[name]
        return np.concatenate(parts) if parts else np.empty((0, 1))


# ------------------------------------------------------------------ choosing


@dataclass(frozen=True)
class Series:
    """One field to draw: its values (rows × components), unit and component labels."""

    name: str
    unit: str
    values: np.ndarray
    labels: tuple[str, ...]


def plottable(schema: Schema) -> list[str]:
    """Fields of ``schema`` that hold numbers."""
    return [f.name for f in schema.fields if f.dtype.kind in "iufb"]


def select_fields(schema: Schema, fields: Sequence[str] | None = None) -> list[str]:
    """The fields to draw: ``fields`` (checked), else the defaults present, else all.

    Raises :class:`ValueError` naming unknown or non-numeric fields.
    """
    numeric = plottable(schema)
    if fields:
        wanted = [f.strip() for item in fields for f in item.split(",") if f.strip()]
        unknown = [f for f in wanted if f not in schema]
        if unknown:
            raise ValueError(
                f"no field {', '.join(map(repr, unknown))} to plot "
                f"(the stream has: {', '.join(schema.names) or 'no fields'})"
            )
        odd = [f for f in wanted if f not in numeric]
        if odd:
            raise ValueError(f"field {', '.join(map(repr, odd))} holds no numbers to plot")
        return list(dict.fromkeys(wanted))
    chosen = [f for f in DEFAULT_FIELDS if f in numeric]
    if not chosen:
        chosen = numeric
    if not chosen:
        raise ValueError("the stream has no numeric field to plot")
    return chosen


def component_labels(schema: Schema, name: str) -> tuple[str, ...]:
    suffixes = column_suffixes(schema[name])
    return tuple(suffixes) if suffixes else (name,)


# ------------------------------------------------------------------ drawing


def panel_titles(names: Sequence[str]) -> list[str]:
    """The y label of every panel :func:`make_figure` draws for ``names`` (in order)."""
    return [label for label, _ in _panels(names, {n: "?" for n in names})]


def _panels(names: Sequence[str], units: Mapping[str, str]) -> list[tuple[str, list[str]]]:
    """(y label, fields on the panel) for every panel, orientation first."""
    panels: list[tuple[str, list[str]]] = []
    angles = [n for n in names if n in ANGLE_FIELDS]
    if angles:
        unit = units[angles[0]]
        panels += [(f"{a} [{unit}]", angles) for a in ANGLE_NAMES]
    panels += [(f"{n} [{units[n]}]", [n]) for n in names if n not in ANGLE_FIELDS]
    return panels


def make_figure(
    t_ns: np.ndarray,
    series: Sequence[Series],
    *,
    title: str | None = None,
    width_in: float = 11.0,
    panel_height_in: float = 1.9,
) -> Figure:
    """A figure with one panel per quantity, sharing the time axis (seconds).

    ``series`` holding ``angles`` and/or ``angles2`` become three panels, roll, pitch
    and yaw, each with one line per formula; every other field gets a panel of its own
    with one line per component (x, y, z, …). The y labels carry the units, e.g.
    ``gyro [deg/s]``; x is the time since the first sample, in seconds.
    """
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    by_name = {s.name: s for s in series}
    names = [s.name for s in series]
    panels = _panels(names, {s.name: s.unit for s in series})
    n = max(len(panels), 1)
    fig = Figure(figsize=(width_in, 0.9 + panel_height_in * n), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    t_ns = np.asarray(t_ns, np.int64)
    t_s = (t_ns - t_ns[0]) / 1e9 if len(t_ns) else np.empty(0)

    for ax, (label, fields) in zip(axes, panels, strict=False):
        if fields[0] in ANGLE_FIELDS:
            k = ANGLE_NAMES.index(label.split(" ")[0])
            for f in fields:
                ax.plot(t_s, _column(by_name[f].values, k, len(t_s)), lw=0.9, label=ANGLE_FIELDS[f])
        else:
            s = by_name[fields[0]]
            for j, comp in enumerate(s.labels):
                ax.plot(t_s, _column(s.values, j, len(t_s)), lw=0.8, label=comp)
        ax.set_ylabel(label)
        ax.grid(True, lw=0.4, alpha=0.5)
        if ax.lines and (len(ax.lines) > 1 or fields[0] in ANGLE_FIELDS):
            ax.legend(loc="upper right", fontsize="small", ncols=min(len(ax.lines), 5))
    axes[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    return fig


def _column(values: np.ndarray, j: int, n: int) -> np.ndarray:
    """Component ``j`` of ``values`` (rows × components); NaN when there is none."""
    values = np.asarray(values, np.float64)
    if n == 0 or values.size == 0:
        return np.full(n, np.nan)
    values = values.reshape(n, -1)
    return values[:, j] if j < values.shape[1] else np.full(n, np.nan)


def save_figure(fig: Figure, path: Path, *, dpi: int = 100) -> None:
    """Write ``fig`` to ``path`` atomically (temporary file beside it, then rename)."""
    fmt = image_format(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from imupipe import outputs

    fh, tmp = outputs.open_temp(path)
    try:
        with fh:
            fig.savefig(fh, format=fmt, dpi=dpi)
    except BaseException:
        outputs.discard(tmp)
        raise
    outputs.commit(tmp, path)


__all__ = [
    "DEFAULT_FIELDS",
    "PLOT_EXTRA",
    "Decimator",
    "Series",
    "image_format",
    "make_figure",
    "matplotlib_available",
    "panel_titles",
    "require_matplotlib",
    "save_figure",
    "select_fields",
]
