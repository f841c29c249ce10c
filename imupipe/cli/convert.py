"""``imupipe convert IN OUT``: between canonical CSV, MCAP, ROS 1 bags and ROS 2 bags.

The command builds a graph in code, ``source -> [trim] -> sink``, and runs it through
the same build and run path as ``imupipe run`` (so every check, the refusal to
overwrite an input and the atomic output apply).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from imupipe.cli.common import err, guarded
from imupipe.errors import ConfigError, DataError, GraphError
from imupipe.formats.detect import (
    LOG_FORMATS,
    SINK_PLUGIN,
    SOURCE_PLUGIN,
    check_format,
    detect_format,
    output_format,
)
from imupipe.pipeline.build import ParamError, build_graph, same_file
from imupipe.pipeline.executor import DEFAULT_BATCH_SIZE, run_graph
from imupipe.pipeline.graph import GraphSpec, NodeSpec
from imupipe.pipeline.progress import Progress
from imupipe.pipeline.yamlpos import NOWHERE

ROS2_DISTROS = ("humble", "iron", "jazzy", "rolling")


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.resolve().relative_to(parent.resolve())
        return True
    except ValueError:
        return False


def check_not_input(src: Path, dst: Path) -> None:
    """Refuse an output that would overwrite (or delete, or sit inside) the input."""
    clash = same_file(src, dst) or (src.is_dir() and _inside(dst, src)) or _inside(src, dst)
    if clash:
        raise ConfigError(f"refusing to overwrite the input {src} (choose another output)")


def _probe(fmt: str, path: Path) -> None:
    """A log without IMU topics is a data problem (exit 1), said in one sentence."""
    try:
        if fmt == "mcap":
            from imupipe.logs.inventory import mcap_inventory

            inv = mcap_inventory(path)
        elif fmt in ("bag", "ros2"):
            from imupipe.logs.inventory import bag_inventory

            inv, _ = bag_inventory(path)
        else:
            return
    except ParamError as exc:
        raise DataError(str(exc)) from None
    inv.require_imu()


def _parse_fields(text: str | None) -> list[str] | None:
    if text is None:
        return None
    fields = [f.strip() for f in text.split(",") if f.strip()]
    if not fields:
        raise ConfigError("--fields: give field names separated by commas, e.g. accel,gyro")
    return fields


def _number(text: str | None, option: str) -> int | float | None:
    if text is None:
        return None
    t = text.strip()
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        raise ConfigError(
            f"{option} {text!r}: give seconds from the start (e.g. 12.5) or an absolute "
            "t_ns (an integer >= 1e15)"
        ) from None


def build_convert_graph(
    src: Path,
    src_fmt: str,
    dst: Path,
    dst_fmt: str,
    *,
    start: int | float | None = None,
    end: int | float | None = None,
    fields: list[str] | None = None,
    storage: str | None = None,
    source_params: dict | None = None,
    ros2_distro: str | None = None,
    strict: bool = False,
) -> GraphSpec:
    spec = GraphSpec(file="imupipe convert", base_dir=Path.cwd())
    src_params: dict = {"path": str(src), **(source_params or {})}
    if strict:  # any loss the reader meets is an error: nothing is written
        src_params["strict"] = True
    spec.nodes["input"] = NodeSpec(
        "input", "source", NOWHERE, plugin=SOURCE_PLUGIN[src_fmt], params=src_params
    )
    upstream = "input"
    if start is not None or end is not None:
        params = {k: v for k, v in (("start", start), ("end", end)) if v is not None}
        spec.nodes["trim"] = NodeSpec(
            "trim", "stage", NOWHERE, plugin="trim", inputs=[("input", NOWHERE)], params=params
        )
        upstream = "trim"
    sink_params: dict = {"path": str(dst)}
    if fields is not None:
        sink_params["fields"] = fields
    if dst_fmt in ("bag", "ros2"):
        sink_params["format"] = dst_fmt
        if storage is not None:
            sink_params["storage"] = storage
        if ros2_distro is not None and dst_fmt == "ros2":
            sink_params["ros2_distro"] = ros2_distro
    elif storage is not None:
        raise ConfigError("--storage applies to ROS 2 bag output (--to ros2) only")
    spec.nodes["output"] = NodeSpec(
        "output",
        "sink",
        NOWHERE,
        plugin=SINK_PLUGIN[dst_fmt],
        inputs=[(upstream, NOWHERE)],
        params=sink_params,
    )
    return spec


def convert(
    src: Annotated[Path, typer.Argument(metavar="IN", help="the input log", show_default=False)],
    dst: Annotated[
        Path,
        typer.Argument(metavar="OUT", help="the output (written atomically)", show_default=False),
    ],
    from_: Annotated[
        str | None,
        typer.Option("--from", help="input format: csv, mcap, bag, ros2, ulog, dataflash"),
    ] = None,
    to: Annotated[
        str | None, typer.Option("--to", help="output format: csv, mcap, bag, ros2")
    ] = None,
    start: Annotated[
        str | None,
        typer.Option(help="first time kept: seconds from the start, or absolute t_ns (>= 1e15)"),
    ] = None,
    end: Annotated[
        str | None, typer.Option(help="keep samples before this time (same forms as --start)")
    ] = None,
    fields: Annotated[
        str | None, typer.Option(help="fields to write, comma-separated (default: all)")
    ] = None,
    storage: Annotated[
        str | None, typer.Option(help="ROS 2 bag storage: sqlite3 (default) or mcap")
    ] = None,
    topics: Annotated[
        str | None,
        typer.Option(help="bag/ros2/mcap -> bag/ros2/mcap: the topics to copy (globs, by commas)"),
    ] = None,
    exclude_topics: Annotated[
        str | None,
        typer.Option(help="the topics not to copy (globs, by commas, e.g. '/camera/*,/tf')"),
    ] = None,
    ros2_distro: Annotated[
        str | None,
        typer.Option(
            help="ROS 2 output for humble, iron, jazzy or rolling (jazzy, rolling: metadata "
            "version 9); default: version 8, which Humble, Iron and Jazzy all read"
        ),
    ] = None,
    imu_topic: Annotated[
        str | None, typer.Option(help="the IMU topic a CSV output is made of (sensor_msgs/Imu)")
    ] = None,
    time: Annotated[
        str | None,
        typer.Option(
            help="which time becomes t_ns when reading a log into a CSV: header (the header "
            "stamp, default) or log (the receive time)"
        ),
    ] = None,
    columns: Annotated[
        str | None,
        typer.Option(
            help="foreign CSV input: a column map YAML (time:, columns:) or a named layout "
            "(mavlogdump-imu, ulog2csv-sensor_combined, phyphox-*, sensorlogger-*: "
            "docs/formats.md)"
        ),
    ] = None,
    strict: Annotated[
        bool,
        typer.Option(
            help="turn any loss into exit 1 with nothing written: a topic or field left "
            "out, unusable stamps, damaged or cut data"
        ),
    ] = False,
    batch_size: Annotated[int, typer.Option(min=1, help="samples per batch")] = DEFAULT_BATCH_SIZE,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no summary on stderr")] = False,
) -> None:
    """Convert a log between csv, mcap, bag (ROS 1) and ros2 (ROS 2 bag folder).

    PX4 ULog (.ulg) and ArduPilot DataFlash (.bin) logs are read too, found by content.
    Formats come from the names (.csv, .mcap, .bag, a folder with metadata.yaml) or the
    content; --from/--to override. --start/--end keep start <= t < end: seconds from the
    first sample, or absolute t_ns (integers >= 1e15).

    Between bag, ros2 and mcap every topic is copied (names, types, definitions, log
    times, content; see docs/formats.md); --fields selects the IMU stream path instead.

    Example: imupipe convert flight.csv flight.mcap --start 10 --end 70 --fields accel,gyro
    """

    def go() -> None:
        src_fmt = check_format(from_, "--from") or detect_format(src)
        dst_fmt = check_format(to, "--to") or output_format(dst)
        if storage is not None and storage not in ("sqlite3", "mcap"):
            raise ConfigError(f"--storage {storage!r}: use sqlite3 or mcap")
        if ros2_distro is not None and ros2_distro not in ROS2_DISTROS:
            raise ConfigError(f"--ros2-distro {ros2_distro!r}: use {', '.join(ROS2_DISTROS)}")
        if ros2_distro is not None and dst_fmt != "ros2":
            raise ConfigError("--ros2-distro applies to ROS 2 bag output (--to ros2) only")
        if time is not None and time not in ("header", "log"):
            raise ConfigError(f"--time {time!r}: use header or log")
        if src_fmt != "ros2" and not src.exists():
            raise ConfigError(f"no such file: {src}")
        check_not_input(src, dst)
        if src_fmt in LOG_FORMATS and dst_fmt in LOG_FORMATS and fields is None:
            from imupipe.cli._convert_logs import run_copy

            stream_only = (("--imu-topic", imu_topic), ("--time", time), ("--columns", columns))
            for name, value in stream_only:
                if value is not None:
                    raise ConfigError(
                        f"{name} applies to the IMU stream (a CSV output, or with --fields); "
                        "between bag, ros2 and mcap every topic is copied as it is"
                    )

            run_copy(
                src, src_fmt, dst, dst_fmt,
                topics=topics, exclude=exclude_topics, start=start, end=end,
                storage=storage, ros2_distro=ros2_distro, strict=strict, quiet=quiet,
            )  # fmt: skip
            return
        if topics is not None or exclude_topics is not None:
            raise ConfigError(
                "--topics/--exclude-topics apply between bag, ros2 and mcap (without --fields)"
            )
        from imupipe.cli._convert_logs import stream_params

        _probe(src_fmt, src)
        source_params = stream_params(src_fmt, imu_topic, time, strict)
        if columns is not None:
            if src_fmt != "csv":
                raise ConfigError("--columns applies to CSV input")
            from imupipe.formats.csv_layouts import load_column_map

            source_params.update(load_column_map(columns))
        spec = build_convert_graph(
            src,
            src_fmt,
            dst,
            dst_fmt,
            start=_number(start, "--start"),
            end=_number(end, "--end"),
            fields=_parse_fields(fields),
            storage=storage,
            source_params=source_params,
            ros2_distro=ros2_distro,
            strict=strict,
        )
        try:
            built = build_graph(spec)
        except GraphError as exc:
            raise ConfigError("; ".join(d.message for d in exc.diagnostics)) from None
        if src_fmt in LOG_FORMATS:
            from imupipe.cli._convert_logs import report_left_out

            report_left_out(built.sources()["input"], dst_fmt, strict)
        if strict:
            from imupipe.cli._convert_logs import refuse_lost_fields

            refuse_lost_fields(built, "trim" if "trim" in spec.nodes else "input")
        total = None if start or end else built.sources()["input"].total_hint()
        report = run_graph(
            built, batch_size=batch_size, progress=Progress(total), discard_on_error=True
        )
        if not quiet:
            rate = report.samples / report.seconds if report.seconds > 0 else 0.0
            written = report.node_stats.get("output", {}).get("rows", report.samples)
            err(
                f"imupipe: {src} ({src_fmt}) -> {dst} ({dst_fmt}): {written:,} samples "
                f"in {report.seconds:.2f} s ({rate:,.0f}/s)"
            )

    guarded(go)
