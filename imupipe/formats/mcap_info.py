"""What an MCAP log holds: the data behind ``imupipe info`` for MCAP files.

:func:`summarize_mcap` makes one linear pass with :class:`~imupipe.formats.mcap_read.McapScan`
(so it works on every valid MCAP and on truncated ones) and counts every message by
scanning: the Statistics record, when present, is only used as a cross-check (a
mismatch is reported in ``warnings``), because writers that crash or tools that
rewrite files leave it stale or absent.

Memory: per topic the log times are kept as a compact uint64 array (8 bytes a message:
1 M messages = 8 MB), so rates and gaps are exact, including for out-of-order log
times (they are sorted per topic before differencing). Message payloads are never
kept.

Gaps: an interval between consecutive (sorted) log times of one topic longer than
``gap_factor`` (5) times that topic's median positive interval.
"""

from __future__ import annotations

import os
from array import array
from typing import IO, Any

import numpy as np

from imupipe.formats.mcap_read import McapChannel, McapSchema, scan_mcap

__all__ = [
    "IMU_TYPES",
    "fmt_num",
    "format_info_text",
    "gap_lines",
    "is_imu_type",
    "summarize_mcap",
    "text_table",
    "topic_stats",
]

#: Message types that carry IMU data (ROS 2 names; ROS 1 spellings are accepted too).
IMU_TYPES = frozenset(
    {
        "sensor_msgs/msg/Imu",
        "sensor_msgs/msg/MagneticField",
        "sensor_msgs/msg/Temperature",
        "imupipe_msgs/msg/RawImu",
        "imupipe_msgs/msg/Attitude",
    }
)
_IMU_TYPES_NORM = frozenset(t.replace("/msg/", "/") for t in IMU_TYPES)

GAP_FACTOR = 5.0
MAX_GAPS_LISTED = 1000


def is_imu_type(type_name: str | None) -> bool:
    """``sensor_msgs/msg/Imu``, ``sensor_msgs/Imu`` and ``sensor_msgs::msg::Imu`` all count."""
    if not type_name:
        return False
    norm = type_name.strip().replace("::", "/").replace("/msg/", "/")
    return norm in _IMU_TYPES_NORM


def _topic_stats(
    topic: str,
    type_name: str | None,
    encoding: str,
    channel_ids: list[int],
    times: np.ndarray,
    gap_factor: float,
    max_gaps: int,
) -> dict[str, Any]:
    count = int(times.size)
    out: dict[str, Any] = {
        "topic": topic,
        "type": type_name,
        "encoding": encoding,
        "count": count,
        "first_ns": None,
        "last_ns": None,
        "duration_s": None,
        "rate_hz": None,
        "gaps": [],
        "gap_count": 0,
        "median_period_s": None,
        "channel_ids": channel_ids,
    }
    if count == 0:
        return out
    t = np.sort(times, kind="stable")
    first, last = int(t[0]), int(t[-1])
    duration_ns = last - first
    out["first_ns"] = first
    out["last_ns"] = last
    out["duration_s"] = duration_ns / 1e9
    if count >= 2 and duration_ns > 0:
        out["rate_hz"] = (count - 1) / (duration_ns / 1e9)
        d = np.diff(t)
        positive = d[d > 0]
        median = float(np.median(positive))
        out["median_period_s"] = median / 1e9
        idx = np.flatnonzero(d > gap_factor * median)
        out["gap_count"] = int(idx.size)
        out["gaps"] = [{"after_ns": int(t[i]), "length_s": int(d[i]) / 1e9} for i in idx[:max_gaps]]
    return out


def topic_stats(
    topic: str,
    type_name: str | None,
    times: Any,
    *,
    encoding: str = "",
    gap_factor: float = GAP_FACTOR,
    max_gaps: int = MAX_GAPS_LISTED,
) -> dict[str, Any]:
    """One ``topics`` entry of :func:`summarize_mcap` for any log times (ns), e.g. of a
    ROS bag topic or a CSV field (used by ``imupipe info`` for those formats)."""
    t = np.asarray(times, dtype=np.int64).reshape(-1)
    out = _topic_stats(topic, type_name, encoding, [], t, gap_factor, max_gaps)
    del out["channel_ids"]
    return out


def summarize_mcap(
    source: str | os.PathLike[str] | IO[bytes],
    *,
    gap_factor: float = GAP_FACTOR,
    max_gaps: int = MAX_GAPS_LISTED,
) -> dict[str, Any]:
    """Summarize an MCAP file in one streaming pass (the object ``imupipe info --json`` prints).

    Keys: ``path``, ``format`` ("mcap"), ``messages`` (total, counted by scanning),
    ``topics`` (one entry per topic/type/encoding, sorted by topic, with ``topic``,
    ``type`` (schema name or None), ``encoding``, ``count``, ``first_ns``, ``last_ns``,
    ``duration_s``, ``rate_hz``, ``gaps`` [{``after_ns``, ``length_s``}] (at most
    *max_gaps*), ``gap_count``, ``median_period_s``, ``channel_ids``), ``chunks``,
    ``compression`` (distinct chunk compressions, "none" for uncompressed chunks),
    ``summary`` (a summary section is present), ``indexed`` (the summary has chunk
    indexes), ``truncated``, ``truncated_at``, ``attachments``, ``metadata``,
    ``imu_topics``, ``start_ns``, ``end_ns``, ``duration_s``, ``size_bytes``,
    ``profile``, ``library``, ``statistics`` (present), ``warnings``.

    Raises :class:`~imupipe.formats.mcap_read.McapError` if the input is not MCAP and
    ``OSError`` if it cannot be read; damage is reported, never raised.
    """
    scan = scan_mcap(source)
    groups = _topic_groups(scan, _log_times_per_channel(scan))
    topics = []
    for (topic, type_name, enc), (ids, arrs) in sorted(
        groups.items(), key=lambda kv: (kv[0][0], kv[0][1] or "", kv[0][2])
    ):
        if arrs:
            times = np.concatenate([np.frombuffer(a, dtype=np.uint64) for a in arrs])
        else:
            times = np.empty(0, dtype=np.uint64)
        topics.append(_topic_stats(topic, type_name, enc, sorted(ids), times, gap_factor, max_gaps))
    del groups

    firsts = [t["first_ns"] for t in topics if t["first_ns"] is not None]
    lasts = [t["last_ns"] for t in topics if t["last_ns"] is not None]
    start = min(firsts) if firsts else None
    end = max(lasts) if lasts else None
    path = scan.path if scan.path is not None else getattr(source, "name", None)
    header = scan.header or {}
    return {
        "path": os.fspath(path) if isinstance(path, (str, os.PathLike)) else None,
        "format": "mcap",
        "messages": scan.message_count,
        "topics": topics,
        "chunks": scan.chunk_count,
        "compression": sorted({c or "none" for c in scan.compressions}),
        "summary": scan.has_summary,
        "indexed": scan.chunk_index_count > 0,
        "truncated": scan.truncated,
        "truncated_at": scan.truncated_at,
        "attachments": scan.attachment_count,
        "metadata": scan.metadata_count,
        "imu_topics": sorted({t["topic"] for t in topics if is_imu_type(t["type"])}),
        "start_ns": start,
        "end_ns": end,
        "duration_s": None if start is None else (end - start) / 1e9,
        "size_bytes": scan.file_size if scan.file_size is not None else scan.bytes_read,
        "profile": header.get("profile"),
        "library": header.get("library"),
        "statistics": scan.statistics is not None,
        "gap_factor": gap_factor,
        "warnings": [*scan.warnings, *_statistics_warnings(scan)],
    }


def _log_times_per_channel(scan: Any) -> dict[int, tuple[McapChannel, McapSchema | None, array]]:
    """id(channel object) -> (channel, schema, log times), in one pass over the messages;
    the scan hands out one Channel object per definition, so identity is a cheap key on
    the hot path."""
    per_channel: dict[int, tuple[McapChannel, McapSchema | None, array]] = {}
    last_ch: McapChannel | None = None
    append = None
    for m in scan:
        ch = m[0]
        if ch is not last_ch:
            entry = per_channel.get(id(ch))
            if entry is None:
                entry = per_channel[id(ch)] = (ch, m[1], array("Q"))
            append = entry[2].append
            last_ch = ch
        append(m[3])  # type: ignore[misc]
    return per_channel


def _topic_groups(
    scan: Any, per_channel: dict[int, tuple[McapChannel, McapSchema | None, array]]
) -> dict[tuple[str, str | None, str], tuple[list[int], list[array]]]:
    """Channels grouped by what a user sees: topic, type, encoding (channels defined but
    empty too) -> (channel ids, arrays of log times)."""
    groups: dict[tuple[str, str | None, str], tuple[list[int], list[array]]] = {}

    def add(ch: McapChannel, sch: McapSchema | None) -> list[array]:
        key = (ch.topic, sch.name if sch else None, ch.message_encoding)
        ids, arrs = groups.setdefault(key, ([], []))
        if ch.id not in ids:
            ids.append(ch.id)
        return arrs

    seen_ids: set[int] = set()
    for ch, sch, times in per_channel.values():
        add(ch, sch).append(times)
        seen_ids.add(ch.id)
    for ch in scan.channels.values():
        if ch.id not in seen_ids:
            add(ch, scan.schemas.get(ch.schema_id) if ch.schema_id else None)
    return groups


def _statistics_warnings(scan: Any) -> list[str]:
    """Where a complete file's Statistics record disagrees with what the scan counted."""
    stats = scan.statistics
    if stats is None or scan.truncated:
        return []
    out = []
    if stats["message_count"] != scan.message_count:
        out.append(
            f"the Statistics record says {stats['message_count']} messages but the "
            f"file holds {scan.message_count}"
        )
    if scan.chunk_count and stats["chunk_count"] not in (0, scan.chunk_count):
        out.append(
            f"the Statistics record says {stats['chunk_count']} chunks but the "
            f"file holds {scan.chunk_count}"
        )
    return out


# --------------------------------------------------------------------------- text


def _fmt_size(n: int | None) -> str:
    if n is None:
        return "?"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"


def fmt_num(x: float | None, spec: str) -> str:
    """``x`` formatted with ``spec``, or ``-`` when unknown."""
    return "-" if x is None else format(x, spec)


def text_table(rows: list[list[str]], right: set[int]) -> list[str]:
    """Lines of a plain-text table: columns padded, those in ``right`` right-aligned."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for r in rows:
        cells = [
            c.rjust(w) if i in right else c.ljust(w)
            for i, (c, w) in enumerate(zip(r, widths, strict=True))
        ]
        lines.append("  ".join(cells).rstrip())
    return lines


def gap_lines(
    gap_topics: list[dict[str, Any]], s: dict[str, Any], max_gaps_per_topic: int
) -> list[str]:
    """The report's gap section for the topics (or fields) that have gaps."""
    if not gap_topics:
        return []
    factor = s.get("gap_factor", GAP_FACTOR)
    out = ["", f"gaps (intervals longer than {factor:g}x the topic's median period):"]
    t0 = s.get("start_ns") or 0
    for t in gap_topics:
        for g in t["gaps"][:max_gaps_per_topic]:
            out.append(
                f"  {t['topic']}: {g['length_s']:.3f} s after "
                f"t+{(g['after_ns'] - t0) / 1e9:.3f} s ({g['after_ns']} ns)"
            )
        more = t.get("gap_count", len(t["gaps"])) - min(len(t["gaps"]), max_gaps_per_topic)
        if more > 0:
            out.append(f"  {t['topic']}: ... and {more} more")
    return out


def format_info_text(summary: dict[str, Any], *, max_gaps_per_topic: int = 10) -> str:
    """The human-readable ``imupipe info`` report for a :func:`summarize_mcap` result."""
    s = summary
    out: list[str] = []
    out.append(f"file:        {s.get('path') or '-'}")
    fmt = "MCAP"
    extras = []
    if s.get("profile"):
        extras.append(f"profile {s['profile']}")
    if s.get("library"):
        extras.append(f"library {s['library']}")
    if extras:
        fmt += f" ({', '.join(extras)})"
    out.append(f"format:      {fmt}")
    out.append(f"size:        {_fmt_size(s.get('size_bytes'))}")
    ntopics = len(s["topics"])
    out.append(f"messages:    {s['messages']} on {ntopics} topic{'s' if ntopics != 1 else ''}")
    if s.get("start_ns") is not None:
        out.append(
            f"time span:   {s['duration_s']:.3f} s (log time {s['start_ns']} .. {s['end_ns']} ns)"
        )
    else:
        out.append("time span:   -")
    if s["chunks"]:
        comp = ", ".join(s["compression"]) or "none"
        layout = f"{s['chunks']} chunk{'s' if s['chunks'] != 1 else ''} ({comp})"
    else:
        layout = "not chunked"
    layout += ", indexed" if s["indexed"] else ", not indexed"
    layout += ", summary present" if s["summary"] else ", no summary"
    out.append(f"layout:      {layout}")
    out.append(f"attachments: {s['attachments']}, metadata records: {s['metadata']}")
    if s["truncated"]:
        out.append(
            f"TRUNCATED:   the file ends early (complete records up to byte "
            f"{s.get('truncated_at')}); {s['messages']} messages recovered"
        )

    if s["topics"]:
        out.append("")
        rows = [["topic", "type", "encoding", "count", "rate (Hz)", "span (s)", "gaps"]]
        for t in s["topics"]:
            rows.append(
                [
                    t["topic"] or "(no topic)",
                    t["type"] or "-",
                    t["encoding"] or "-",
                    str(t["count"]),
                    fmt_num(t["rate_hz"], ".2f"),
                    fmt_num(t["duration_s"], ".3f"),
                    str(t.get("gap_count", len(t["gaps"]))),
                ]
            )
        out.extend(text_table(rows, right={3, 4, 5, 6}))

    out += gap_lines([t for t in s["topics"] if t["gaps"]], s, max_gaps_per_topic)

    out.append("")
    if s["imu_topics"]:
        out.append(f"IMU topics:  {', '.join(s['imu_topics'])}")
    else:
        out.append("no IMU topics in this file")
    for w in s.get("warnings", []):
        out.append(f"warning: {w}")
    return "\n".join(out) + "\n"
