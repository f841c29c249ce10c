"""``imupipe record PORT OUT``: a serial -> file graph, built in code, with a status line.

The graph is the one a user would write by hand (``serial`` source -> ``csv``/``mcap``
sink), parsed and built through the same path as ``imupipe run``, so every check and
every exit code is the same. A private status sink, added to this command's registry
only, draws the live status line on stderr (rate, frames ok/bad, resyncs, reconnects).

``--console`` adds a ``console`` sink (the thesis print format): straight on the source
for the ``thesis`` dialect (the blocks as the board printed them, without a header:
the board's header status is in the stats), behind the thesis algorithm
(:data:`THESIS_CHAIN`, as in examples/thesis.yaml) for ``raw``, and a plain line per
sample for the other dialects (or when the console sink or the stages are missing).
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from imupipe.cli.common import err, guarded
from imupipe.errors import ConfigError, GraphError
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import BuiltGraph, build_graph
from imupipe.pipeline.executor import run_graph
from imupipe.pipeline.graph import parse_graph
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Sink
from imupipe.registry import Origin, PluginInfo, Registry, load_registry
from imupipe.serial import make_parser

FORMATS = ("csv", "mcap")
_EXT = {".csv": "csv", ".mcap": "mcap"}
#: sink parameters of a live recording: on disk (fsynced) at least every second
_DURABLE: dict[str, dict[str, Any]] = {
    "csv": {"fsync_interval": 1.0},
    "mcap": {"flush_interval": 1.0, "fsync": True},
}
#: fields the thesis console format prints
_CONSOLE_FIELDS = ("dcm", "angles", "angles2")


class _StatusParams(Params):
    plain_console: bool = False


class RecordStatus(Sink):
    """Private sink of ``imupipe record``: the live status line (and the plain console)."""

    name = "record-status"
    summary = "imupipe record's live status line"
    Params = _StatusParams

    def __init__(self, params: _StatusParams, ctx):
        super().__init__(params, ctx)
        self.source: Any = None  # the serial source node, set after the build
        self.label = ""
        self.stream = sys.stderr
        self.enabled = True
        self.tty = self.stream.isatty()
        self.interval = 0.25 if self.tty else 2.0
        self.samples = 0
        self._t0 = time.monotonic()
        self._last_draw = 0.0
        self._window: list[tuple[float, int]] = []
        self._line_open = False
        self.state = "waiting for data"

    # ------------------------------------------------------------ sink API
    def open(self) -> None:
        self._t0 = time.monotonic()

    def write(self, batch: Batch, input_id: str) -> None:
        self.samples += len(batch)
        self.state = "recording"
        now = time.monotonic()
        self._window.append((now, self.samples))
        while len(self._window) > 2 and now - self._window[0][0] > 2.0:
            self._window.pop(0)
        if self.params.plain_console:
            self._plain(batch)
        if now - self._last_draw >= self.interval:
            self.draw(now)

    def close(self) -> None:
        if self._line_open:
            self.stream.write("\n")
            self.stream.flush()
            self._line_open = False

    # ------------------------------------------------------------ drawing
    def rate(self, now: float) -> float:
        if len(self._window) < 2:  # a single batch so far: the rate since the start
            return self.samples / (now - self._t0) if now > self._t0 else 0.0
        (t0, n0), (t1, n1) = self._window[0], self._window[-1]
        if now - t1 > 1.0:  # nothing arrived for a while
            return 0.0
        return (n1 - n0) / (t1 - t0) if t1 > t0 else 0.0

    def text(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        st = self.source.stats() if self.source is not None else {}
        parts = [
            f"{self.label}: {self.state}",
            f"{self.samples:,} samples",
            f"{self.rate(now):,.1f}/s",
            f"ok {st.get('frames_ok', 0):,}",
            f"bad {st.get('bad_checksum', 0) + st.get('bad_lines', 0):,}",
            f"resyncs {st.get('resyncs', 0):,}",
            f"reconnects {st.get('reconnects', 0)}",
            f"{now - self._t0:.0f} s",
        ]
        return "  ".join(parts)

    def draw(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._last_draw = now
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r\x1b[2K" + self.text(now))
            self._line_open = True
        else:
            self.stream.write(self.text(now) + "\n")
        self.stream.flush()

    def clear_line(self) -> None:
        """Before a log line: wipe the status line (it is redrawn on the next batch)."""
        if self._line_open:
            self.stream.write("\r\x1b[2K")
            self.stream.flush()
            self._line_open = False
            self._last_draw = 0.0

    def on_event(self, kind: str, info: dict) -> None:
        if kind == "disconnected":
            self.state = "disconnected, reconnecting"
            self.draw()
        elif kind == "reconnected":
            self.state = "recording"
            self.draw()

    # ------------------------------------------------------------ plain console
    def _plain(self, batch: Batch) -> None:
        names = [n for n in batch.columns if n not in ("t_host_ns", "t_device_ms", "msg_id")]
        lines = []
        for i in range(len(batch)):
            cells = [f"{batch.t_ns[i] / 1e9:.3f}"]
            for n in names:
                m = batch.present.get(n)
                if m is not None and not m[i]:
                    continue
                v = np.asarray(batch.columns[n][i]).ravel()
                if v.dtype.kind == "f":
                    text = ",".join("nan" if math.isnan(x) else f"{x:.6g}" for x in v)
                else:
                    text = ",".join(str(int(x)) for x in v)
                cells.append(f"{n}={text}")
            lines.append("  ".join(cells))
        if lines:
            self.clear_line()
            sys.stdout.write("\n".join(lines) + "\n")
            sys.stdout.flush()


class _ClearStatus(logging.Filter):
    """A logging filter that wipes the status line before a log record is printed."""

    def __init__(self, status: RecordStatus):
        super().__init__()
        self.status = status

    def filter(self, record: logging.LogRecord) -> bool:
        self.status.clear_line()
        return True


def _registry() -> Registry:
    reg = load_registry()
    info = PluginInfo(
        "sink", RecordStatus.name, RecordStatus, Origin("imupipe", "", __name__, True)
    )
    return replace(reg, plugins={**reg.plugins, ("sink", RecordStatus.name): info})


def _dialect_fields(dialect: str) -> set[str]:
    if dialect == "auto":
        return set()
    return {c.name for c in make_parser(dialect).columns}


#: The thesis algorithm on raw counts (examples/thesis.yaml), for ``--console`` on ``raw``.
THESIS_CHAIN: tuple[tuple[str, dict[str, Any]], ...] = (
    ("scale", {"plugin": "scale", "preset": "arduimu_v3"}),
    ("offset", {"plugin": "offset", "preset": "arduimu_v3"}),
    ("axis_sign", {"plugin": "axis_sign", "preset": "arduimu_v3"}),
    ("dcm_init", {"plugin": "dcm_init"}),
    ("propagate", {"plugin": "propagate"}),
    ("declination", {"plugin": "declination", "preset": "arduimu_v3", "apply_to": "dcm"}),
    ("angles", {"plugin": "angles"}),
)


def console_plan(registry: Registry, dialect: str) -> str:
    """How ``--console`` shows the live data: 'direct' (the console sink on the source),
    'thesis' (the thesis algorithm, then the console sink) or 'plain' (one line a sample)."""
    if registry.get("sink", "console") is None:
        return "plain"
    fields = _dialect_fields(dialect)
    if set(_CONSOLE_FIELDS) <= fields:
        return "direct"
    needed = {"accel", "gyro", "mag", "mag_ref"}
    have_stages = all(registry.get("stage", d["plugin"]) for _, d in THESIS_CHAIN)
    if needed <= fields and have_stages and "arduimu_v3" in registry.presets:
        return "thesis"
    return "plain"


def graph_text(
    port: str,
    out: Path,
    fmt: str,
    source: dict[str, Any],
    console: str | None = None,
    every: int = 1,
    foxglove: int | None = None,
    chain: bool = False,
) -> str:
    """The record graph as YAML text (JSON, which is YAML), for the normal build path.

    ``foxglove``: add a ``foxglove`` sink on this port, fed by the source and (``chain``,
    for the raw dialect) the end of the thesis algorithm."""
    stages: dict[str, dict[str, Any]] = {}
    sinks: dict[str, dict[str, Any]] = {
        "out": {"plugin": fmt, "inputs": ["serial"], "path": str(out), **_DURABLE[fmt]},
        "status": {
            "plugin": RecordStatus.name,
            "inputs": ["serial"],
            "plain_console": console == "plain",
        },
    }
    if console == "direct":  # the board printed its own header; its status is in the stats
        sinks["console"] = {"plugin": "console", "inputs": ["serial"], "header": False}
    up = "serial"
    if console == "thesis" or chain:
        for node_id, params in THESIS_CHAIN:
            stages[node_id] = {**params, "inputs": [up]}
            up = node_id
    if console == "thesis":
        sinks["console"] = {"plugin": "console", "inputs": [up]}
    if foxglove is not None:
        inputs = ["serial"] if up == "serial" else ["serial", up]
        sinks["foxglove"] = {"plugin": "foxglove", "inputs": inputs, "port": foxglove}
    if "console" in sinks and every > 1:
        sinks["console"]["every"] = every
    graph: dict[str, Any] = {
        "imupipe": 1,
        "description": f"imupipe record {port} {out}",
        "sources": {"serial": {"plugin": "serial", "port": port, **source}},
    }
    if stages:
        graph["stages"] = stages
    graph["sinks"] = sinks
    return json.dumps(graph, indent=2) + "\n"


def record(
    port: Annotated[
        str, typer.Argument(help="serial device (/dev/ttyUSB0) or pyserial URL", show_default=False)
    ],
    out: Annotated[Path, typer.Argument(help="output file: .csv, or .mcap", show_default=False)],
    dialect: Annotated[
        str,
        typer.Option("--dialect", "-d", help="raw, thesis, stock-ascii, stock-binary or auto"),
    ] = "raw",
    baud: Annotated[
        int | None,
        typer.Option(
            "--baud", "-b", min=1, help="baud rate (default: 115200 raw/thesis, 38400 stock)"
        ),
    ] = None,
    count: Annotated[
        int | None, typer.Option("--count", "-n", min=1, help="stop after N samples")
    ] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", min=0.001, help="stop after S seconds")
    ] = None,
    timeout: Annotated[
        float, typer.Option(min=0.001, help="fail after S seconds without a valid sample")
    ] = 5.0,
    reconnect: Annotated[
        bool,
        typer.Option(
            "--reconnect/--no-reconnect", help="reopen the port after a disconnect (with back-off)"
        ),
    ] = True,
    console: Annotated[
        bool,
        typer.Option(
            "--console",
            help="also print the live data on stdout: the thesis console format (raw: through "
            "the thesis algorithm; thesis: as received), else one plain line a sample",
        ),
    ] = False,
    every: Annotated[int, typer.Option(min=1, help="with --console: print every Nth block")] = 1,
    foxglove: Annotated[
        bool,
        typer.Option(
            "--foxglove",
            help="also serve the live data to Foxglove (ws://localhost:8765; raw: through "
            "the thesis algorithm too); needs the foxglove extra (foxglove-sdk)",
        ),
    ] = False,
    foxglove_port: Annotated[
        int, typer.Option(min=0, max=65535, help="with --foxglove: the WebSocket port")
    ] = 8765,
    fmt: Annotated[
        str | None,
        typer.Option("--format", "-f", help="csv or mcap (default: from the extension of OUT)"),
    ] = None,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="no status line and no summary")
    ] = False,
) -> None:
    """Record a live board to a file (a serial -> csv/mcap graph), with a status line.

    Ctrl-C ends the recording cleanly: the file holds everything received (exit 130).

    Example: imupipe record /dev/ttyUSB0 flight.csv --dialect raw --duration 60
    """

    def go() -> None:
        from imupipe.serial.dialects import DIALECTS

        if dialect not in DIALECTS:
            raise ConfigError(f"unknown dialect {dialect!r}; expected one of {', '.join(DIALECTS)}")
        kind = fmt or _EXT.get(out.suffix.lower())
        if kind is None:
            raise ConfigError(
                f"cannot tell the output format from {out.name!r}; name it .csv or .mcap, "
                "or give --format csv|mcap"
            )
        if kind not in FORMATS:
            raise ConfigError(f"unknown format {kind!r}; expected csv or mcap")
        registry = _registry()
        if registry.get("sink", kind) is None:
            raise ConfigError(
                f"no '{kind}' sink plugin is installed; record to a .csv file instead"
            )
        source: dict[str, Any] = {"dialect": dialect, "timeout": timeout, "reconnect": reconnect}
        for key, value in (("baud", baud), ("count", count), ("duration", duration)):
            if value is not None:
                source[key] = value
        plan = console_plan(registry, dialect) if console else None
        fox = foxglove_port if foxglove else None
        chain = foxglove and console_plan(registry, dialect) == "thesis"
        text = graph_text(port, out, kind, source, plan, every, fox, chain)
        spec, problems = parse_graph(text, "<imupipe record>", Path.cwd())
        if problems:  # pragma: no cover - the text is generated
            raise GraphError(problems)
        built = build_graph(spec, registry)
        _run(built, port, out, quiet)

    guarded(go)


def _run(built: BuiltGraph, port: str, out: Path, quiet: bool) -> None:
    src = built.nodes["serial"]
    status: RecordStatus = built.nodes["status"]  # type: ignore[assignment]
    status.source = src
    baud = src.reader.baud
    status.label = f"{port} ({src.dialect}, {baud} baud) -> {out}"
    filt = _ClearStatus(status)
    handlers = logging.getLogger().handlers
    status.enabled = not quiet
    if not quiet:
        src.listeners.append(status.on_event)
        for h in handlers:
            h.addFilter(filt)
    t0 = time.monotonic()
    try:
        run_graph(built, progress=None)
    except BaseException:
        kept = built.nodes["out"].stats().get("kept_in")
        if kept:  # a failed recording (a full disk): say where what was received is
            err(
                f"imupipe: the recording failed; the {status.samples:,} samples received "
                f"are kept in {kept} ({out} was not replaced)"
            )
        raise
    finally:
        for h in handlers:
            h.removeFilter(filt)
        if not quiet:
            _summary(src, status, out, time.monotonic() - t0)
            if "foxglove" in built.nodes:  # --foxglove
                st = built.nodes["foxglove"].stats()
                err("  foxglove: " + ", ".join(f"{k}={v}" for k, v in st.items()))


def _summary(src, status: RecordStatus, out: Path, seconds: float) -> None:
    st = src.stats()
    rate = status.samples / seconds if seconds > 0 else 0.0
    err(f"imupipe: recorded {status.samples:,} samples to {out} in {seconds:.2f} s ({rate:,.1f}/s)")
    err("  serial: " + ", ".join(f"{k}={v}" for k, v in st.items()))
