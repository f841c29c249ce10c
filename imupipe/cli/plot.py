"""``imupipe plot LOG -o out.png``: orientation and sensors over time, as an image.

The log is read through the framework: the command builds a two-node graph in code,
a source for the log's format (``csv``; ``mcap``/``rosbag`` when those source
plugins are installed) feeding the ``plot`` sink (:mod:`imupipe.plugins.plot`), and
runs it like ``imupipe run`` would.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Any

import typer

from imupipe.cli.common import err, guarded
from imupipe.errors import ConfigError, Diagnostic, GraphError, ImupipeError
from imupipe.pipeline.build import BuiltGraph, build_graph
from imupipe.pipeline.executor import run_graph
from imupipe.pipeline.graph import parse_graph
from imupipe.plotting import DEFAULT_MAX_POINTS, image_format, require_matplotlib
from imupipe.registry import Registry, load_registry

#: --from value -> source plugin
SOURCE_PLUGINS = {"csv": "csv", "mcap": "mcap", "bag": "rosbag", "ros2": "rosbag"}
FORMAT_ALIASES = {"ros1": "bag", "rosbag": "bag", "rosbag2": "ros2"}


def detect_format(log: Path) -> str:
    """The log's format (csv, mcap, bag, ros2): the same detection as ``imupipe convert``
    (file name, else the first bytes), with a fallback on the file name."""
    try:
        from imupipe.formats.detect import detect_format as detect
    except ImportError:  # pragma: no cover - convert is part of imupipe
        detect = None
    if detect is not None:
        try:
            return str(detect(log))
        except ImupipeError:
            raise
        except Exception:  # fall back on our own guess
            pass
    suffix = log.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".bag":
        return "bag"
    if log.is_dir() and (log / "metadata.yaml").exists():
        return "ros2"
    raise ConfigError(
        f"cannot tell the format of {log} from its name; give --from csv|mcap|bag|ros2"
    )


def plot_graph_text(
    log: Path,
    out: Path,
    source_plugin: str,
    *,
    fields: list[str] | None = None,
    title: str | None = None,
    max_points: int = DEFAULT_MAX_POINTS,
) -> str:
    """The graph ``imupipe plot`` runs: ``log`` (a source) -> ``plot`` (the plot sink)."""
    sink: dict[str, Any] = {
        "plugin": "plot",
        "inputs": ["log"],
        "path": str(out),
        "max_points": max_points,
    }
    if fields:
        sink["fields"] = fields
    if title is not None:
        sink["title"] = title
    lines = [
        "imupipe: 1",
        f"description: {json.dumps(f'imupipe plot {log}')}",
        "sources:",
        f"  log: {json.dumps({'plugin': source_plugin, 'path': str(log)})}",
        "sinks:",
        f"  plot: {json.dumps(sink)}",
    ]
    return "\n".join(lines) + "\n"


def build_plot_graph(
    log: Path,
    out: Path,
    *,
    fmt: str | None = None,
    fields: list[str] | None = None,
    title: str | None = None,
    max_points: int = DEFAULT_MAX_POINTS,
    registry: Registry | None = None,
) -> BuiltGraph:
    """Build (not run) the log -> plot graph; problems are reported against ``log``."""
    require_matplotlib()
    image_format(out)
    if fmt is not None:
        fmt = FORMAT_ALIASES.get(fmt.strip().lower(), fmt.strip().lower())
        if fmt not in SOURCE_PLUGINS:
            raise ConfigError(f"--from {fmt!r}: use one of {', '.join(SOURCE_PLUGINS)}")
    fmt = fmt or detect_format(log)
    registry = registry or load_registry()
    plugin = SOURCE_PLUGINS[fmt]
    if registry.get("source", plugin) is None:
        raise ConfigError(f"no '{plugin}' source plugin is installed to read {log} ({fmt})")
    if not log.exists():
        raise ConfigError(f"no such log: {log}")
    if out.resolve() == log.resolve():
        raise ConfigError(f"the output {out} would overwrite the log")
    text = plot_graph_text(log, out, plugin, fields=fields, title=title, max_points=max_points)
    spec, problems = parse_graph(text, "<imupipe plot>", Path.cwd())
    try:
        if problems:  # pragma: no cover - the text is generated
            raise GraphError(problems)
        return build_graph(spec, registry)
    except GraphError as exc:  # locate the problems in the user's files, not our graph text
        raise GraphError([_relocate(d, log, out) for d in exc.diagnostics]) from None


_NODE_LABEL = re.compile(r"^(source 'log'|sink 'plot')(?: \(plugin '[^']*'\))?: ")


def _relocate(d: Diagnostic, log: Path, out: Path) -> Diagnostic:
    m = _NODE_LABEL.match(d.message)
    if m is None:
        return Diagnostic(str(log), 0, 0, d.message)
    message = d.message[m.end() :]
    target = out if m.group(1).startswith("sink") and str(out) in message else log
    return Diagnostic(str(target), 0, 0, message)


def _fields(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    return [f.strip() for v in values for f in v.split(",") if f.strip()] or None


def plot(
    log: Annotated[
        Path,
        typer.Argument(
            help="the log: a canonical imupipe CSV (or MCAP, ROS bag)", show_default=False
        ),
    ],
    output: Annotated[
        Path | None,
        typer.Option(
            "--output", "-o", help="the image: .png, .svg or .pdf (default: LOG with .png)"
        ),
    ] = None,
    fields: Annotated[
        list[str] | None,
        typer.Option(
            "--fields",
            "-f",
            help="fields to draw, comma-separated or repeated (default: angles, angles2, "
            "accel, gyro, mag, temp, those present)",
        ),
    ] = None,
    fmt: Annotated[
        str | None,
        typer.Option("--from", help="the log's format: csv, mcap, bag or ros2 (default: detected)"),
    ] = None,
    title: Annotated[
        str | None, typer.Option(help="figure title (default: the log's file name)")
    ] = None,
    max_points: Annotated[
        int, typer.Option(min=100, help="at most this many samples per series (decimated)")
    ] = DEFAULT_MAX_POINTS,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no summary on stderr")] = False,
) -> None:
    """Plot a log: roll/pitch/yaw and the sensors over time, one panel each, units on the axes.

    Needs matplotlib, from imupipe's plot extra (see docs/install.md).

    Example: imupipe plot examples/out/synth-a.orientation.csv -o orientation.png
    """

    def go() -> None:
        out = output if output is not None else log.with_suffix(".png")
        built = build_plot_graph(
            log, out, fmt=fmt, fields=_fields(fields), title=title, max_points=max_points
        )
        report = run_graph(built)
        if not quiet:
            sink = built.nodes["plot"]
            names = ", ".join(getattr(sink, "names", []))
            err(f"imupipe: plotted {report.samples:,} samples ({names}) to {out}")

    guarded(go)
