"""``imupipe info LOG``: what a log holds (topics or fields, counts, rates, time span, gaps).

MCAP files are summarized by :func:`imupipe.formats.mcap_info.summarize_mcap`; ROS bags
and canonical CSV files get the same shape (one ``topics`` entry per topic, or per field
for CSV), so ``--json`` output can be read the same way for every format.
"""

from __future__ import annotations

import json
from array import array
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from imupipe.cli.common import guarded
from imupipe.errors import ConfigError, DataError
from imupipe.formats.detect import FORMATS, READ_ONLY, check_format, detect_format
from imupipe.formats.mcap_info import (
    GAP_FACTOR,
    fmt_num,
    format_info_text,
    gap_lines,
    is_imu_type,
    summarize_mcap,
    text_table,
    topic_stats,
)
from imupipe.formats.mcap_read import McapError
from imupipe.pipeline.build import ParamError
from imupipe.terminal import printable


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def _span(topics: list[dict[str, Any]]) -> tuple[int | None, int | None]:
    firsts = [t["first_ns"] for t in topics if t["first_ns"] is not None]
    lasts = [t["last_ns"] for t in topics if t["last_ns"] is not None]
    return (min(firsts) if firsts else None, max(lasts) if lasts else None)


def summarize_bag(path: Path) -> dict[str, Any]:
    """The :func:`summarize_mcap` shape for a ROS 1 bag or a ROS 2 bag folder."""
    from imupipe.formats.rosbag_io import bag_topics, iter_messages
    from imupipe.logs.inventory import resolve_bag

    try:
        kind, target, custom = resolve_bag(path)
        topics = bag_topics(target)
        times: dict[str, array] = {name: array("q") for name in topics}
        for m in iter_messages(target):
            times[m.topic].append(m.log_time_ns)
    except ParamError as exc:
        raise DataError(str(exc)) from None
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"{path}: cannot read the bag ({exc})") from None
    except Exception as exc:  # rosbags' own errors
        raise DataError(f"{path}: cannot read the bag ({exc})") from None
    entries = []
    for name in sorted(topics):
        bt = topics[name]
        enc = "ros1" if kind == "bag" else "cdr"
        e = topic_stats(name, bt.msgtype, np.frombuffer(times[name], np.int64), encoding=enc)
        e["decodable"] = bt.decodable
        entries.append(e)
    start, end = _span(entries)
    out: dict[str, Any] = {
        "path": str(path),
        "format": kind,
        "messages": sum(t["count"] for t in entries),
        "topics": entries,
        "imu_topics": sorted(t["topic"] for t in entries if is_imu_type(t["type"])),
        "start_ns": start,
        "end_ns": end,
        "duration_s": None if start is None else (end - start) / 1e9,
        "size_bytes": _size(path),
        "gap_factor": GAP_FACTOR,
        "warnings": [],
    }
    if kind == "ros2":
        out["storage"] = "mcap" if target.suffix == ".mcap" else "sqlite3"
        if target.is_dir():
            files = sorted(target.glob("*.mcap")) or sorted(target.glob("*.db3*"))
            out["storage"] = "mcap" if any(p.suffix == ".mcap" for p in files) else "sqlite3"
        if custom:
            out["custom_data"] = custom
    return out


def summarize_csv(path: Path, column_map: dict[str, Any] | None = None) -> dict[str, Any]:
    """The :func:`summarize_mcap` shape for a CSV file: one entry per field
    (``column_map``: the csv source's ``time``/``columns`` for a foreign CSV)."""
    from pydantic import ValidationError

    from imupipe.pipeline.plugin import NodeContext
    from imupipe.plugins.csvfile import CsvSource, CsvSourceParams

    try:
        params = CsvSourceParams.model_validate({"path": path, **(column_map or {})})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise ConfigError(f"--columns: {where}: {first['msg']}") from None
    src = CsvSource(params, NodeContext("info"))
    try:
        schema = src.schema()
        all_t: list[np.ndarray] = []
        masked: dict[str, list[np.ndarray]] = {}
        masks_seen: set[str] = set()
        for batch in src.batches(65536):
            all_t.append(batch.t_ns)
            for f in schema.fields:
                m = batch.present.get(f.name)
                if m is not None:
                    masks_seen.add(f.name)
                masked.setdefault(f.name, []).append(batch.t_ns if m is None else batch.t_ns[m])
    except ParamError as exc:
        raise DataError(str(exc)) from None
    finally:
        src.close()
    t = np.concatenate(all_t) if all_t else np.empty(0, np.int64)
    entries = []
    for f in schema.fields:
        ft = np.concatenate(masked[f.name]) if f.name in masks_seen else t
        e = topic_stats(f.name, f"{f.name} [{f.unit}]", ft, encoding="csv")
        e.update({"field": f.name, "unit": f.unit, "shape": list(f.shape), "dtype": f.dtype.name})
        entries.append(e)
    whole = topic_stats("t_ns", None, t)
    start, end = whole["first_ns"], whole["last_ns"]
    return {
        "path": str(path),
        "format": "csv",
        "column_map": column_map is not None,
        "messages": int(t.size),
        "samples": int(t.size),
        "topics": entries,
        "rate_hz": whole["rate_hz"],
        "gaps": whole["gaps"],
        "gap_count": whole["gap_count"],
        "median_period_s": whole["median_period_s"],
        "imu_topics": [],
        "start_ns": start,
        "end_ns": end,
        "duration_s": whole["duration_s"],
        "size_bytes": _size(path),
        "gap_factor": GAP_FACTOR,
        "warnings": ["the last line is incomplete and was skipped"]
        if src.skipped_truncated
        else [],
    }


def format_other_text(s: dict[str, Any], *, max_gaps_per_topic: int = 10) -> str:
    """The text report for bags and CSV (the same layout as MCAP's)."""
    names = {"bag": "ROS 1 bag", "ros2": "ROS 2 bag", "csv": "CSV (canonical imupipe)"}
    names.update(ulog="PX4 ULog", dataflash="ArduPilot DataFlash")
    out = [f"file:        {s['path']}"]
    fmt = names.get(s["format"], s["format"])
    if s.get("column_map"):
        fmt = "CSV (read with a column map)"
    if s.get("storage"):
        fmt += f" ({s['storage']} storage)"
    out.append(f"format:      {fmt}")
    out.append(f"size:        {s['size_bytes']:,} B")
    is_csv = s["format"] == "csv"
    n = len(s["topics"])
    if is_csv:
        rate = f" at {s['rate_hz']:.2f} Hz" if s.get("rate_hz") else ""
        out.append(f"samples:     {s['messages']}{rate}, {n} field{'s' if n != 1 else ''}")
    else:
        out.append(f"messages:    {s['messages']} on {n} topic{'s' if n != 1 else ''}")
    if s.get("start_ns") is not None:
        what = "t_ns" if is_csv else "log time"
        out.append(
            f"time span:   {s['duration_s']:.3f} s ({what} {s['start_ns']} .. {s['end_ns']} ns)"
        )
    else:
        out.append("time span:   -")
    if s["topics"]:
        out.append("")
        head = ["field", "unit", "count", "rate (Hz)", "span (s)", "gaps"]
        if not is_csv:
            head = ["topic", "type", "count", "rate (Hz)", "span (s)", "gaps"]
        rows = [head]
        for t in s["topics"]:
            rows.append(
                [
                    t["topic"],
                    (t["unit"] if is_csv else t["type"]) or "-",
                    str(t["count"]),
                    fmt_num(t["rate_hz"], ".2f"),
                    fmt_num(t["duration_s"], ".3f"),
                    str(t["gap_count"]),
                ]
            )
        out.extend(text_table(rows, right={2, 3, 4, 5}))
    gap_topics = [t for t in s["topics"] if t["gaps"]]
    if is_csv:
        gap_topics = [{"topic": "t_ns", "gaps": s["gaps"], "gap_count": s["gap_count"]}]
        gap_topics = [g for g in gap_topics if g["gaps"]]
    out += gap_lines(gap_topics, s, max_gaps_per_topic)
    if not is_csv:
        out.append("")
        if s["imu_topics"]:
            out.append(f"IMU topics:  {', '.join(s['imu_topics'])}")
        else:
            out.append("no IMU topics in this file")
    for w in s.get("warnings", []):
        out.append(f"warning: {w}")
    return "\n".join(out) + "\n"


def summarize(path: Path, fmt: str, column_map: dict[str, Any] | None = None) -> dict[str, Any]:
    if fmt == "mcap":
        if path.is_dir():
            raise ConfigError(f"{path} is a folder, not an MCAP file")
        try:
            return summarize_mcap(path)
        except McapError as exc:
            raise DataError(str(exc)) from None
    if fmt in ("bag", "ros2"):
        return summarize_bag(path)
    if fmt in READ_ONLY.values():
        return summarize_flight_log(path, fmt)
    return summarize_csv(path, column_map)


def summarize_flight_log(path: Path, fmt: str) -> dict[str, Any]:
    """PX4 ULog and ArduPilot DataFlash: one entry per topic (message type) instance."""
    if fmt == "ulog":
        from imupipe.formats.ulog import summarize_ulog as summarize_log
    else:
        from imupipe.formats.dataflash import summarize_dataflash as summarize_log
    if path.is_dir():
        raise ConfigError(f"{path} is a folder, not a {fmt} file")
    try:
        return summarize_log(path)
    except ValueError as exc:  # ULogError, DataFlashError
        raise DataError(str(exc)) from None


def info(
    log: Annotated[
        Path,
        typer.Argument(
            help="an MCAP file, a ROS 1 .bag, a ROS 2 bag folder, a CSV, a PX4 .ulg or an "
            "ArduPilot .bin"
        ),
    ],
    json_: Annotated[bool, typer.Option("--json", help="print a JSON object")] = False,
    from_: Annotated[
        str | None,
        typer.Option("--from", help=f"the format: {', '.join((*FORMATS, *READ_ONLY.values()))}"),
    ] = None,
    columns: Annotated[
        str | None,
        typer.Option(
            help="foreign CSV: a column map YAML (time:, columns:) or a named layout "
            "(mavlogdump-imu, ulog2csv-sensor_combined, phyphox-*, sensorlogger-*: "
            "docs/formats.md)"
        ),
    ] = None,
) -> None:
    """Show what a log holds: topics (or CSV fields), counts, rates, time span, gaps.

    Gaps are intervals longer than 5x a topic's median period. --json prints an object
    with "messages" (the total count) and "topics": [{"topic", "type", "count", ...}].

    Example: imupipe info flight.mcap --json
    """

    def go() -> None:
        fmt = check_format(from_, "--from") or detect_format(log)
        column_map = None
        if columns is not None:
            if fmt != "csv":
                raise ConfigError("--columns applies to CSV files")
            from imupipe.formats.csv_layouts import load_column_map

            column_map = load_column_map(columns)
        s = summarize(log, fmt, column_map)
        if json_:
            typer.echo(json.dumps(s, indent=2))
        elif fmt == "mcap":
            typer.echo(printable(format_info_text(s)), nl=False)  # names from the file
        else:
            typer.echo(printable(format_other_text(s)), nl=False)

    guarded(go)
