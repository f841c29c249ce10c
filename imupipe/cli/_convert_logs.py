"""The parts of ``imupipe convert`` that are about ROS logs (bag, ros2, mcap).

- :func:`run_copy`: log -> log, every topic (:mod:`imupipe.logs.topic_copy`).
- :func:`stream_params`: the source parameters of the IMU stream path (``--imu-topic``,
  ``--time``, ``--strict``) when a log is read into a CSV (or with ``--fields``).
- :func:`report_left_out`: the one warning (or, with ``--strict``, the error) that
  names every topic the IMU stream path does not carry.
- :func:`refuse_lost_fields`: with ``--strict``, a field of the stream that the output
  sink cannot write (its warning says which) is an error instead.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from imupipe.cli.common import err
from imupipe.errors import ConfigError, DataError


def _globs(text: str | None) -> list[str] | None:
    if text is None:
        return None
    out = [g.strip() for g in text.split(",") if g.strip()]
    if not out:
        raise ConfigError("--topics/--exclude-topics: give topic names or globs, e.g. '/imu/*'")
    return out


def run_copy(
    src: Path,
    src_fmt: str,
    dst: Path,
    dst_fmt: str,
    *,
    topics: str | None,
    exclude: str | None,
    start: str | None,
    end: str | None,
    storage: str | None,
    ros2_distro: str | None,
    strict: bool,
    quiet: bool,
) -> None:
    """Copy every selected topic of a bag / ROS 2 bag / MCAP file to another."""
    import time as _time

    from imupipe.logs.topic_copy import copy_log
    from imupipe.pipeline.build import ParamError
    from imupipe.plugins.trim import parse_time

    if storage is not None and dst_fmt != "ros2":
        raise ConfigError("--storage applies to ROS 2 bag output (--to ros2) only")
    if ros2_distro is not None and dst_fmt != "ros2":
        raise ConfigError("--ros2-distro applies to ROS 2 bag output (--to ros2) only")
    try:
        lo, hi = parse_time(start, "--start"), parse_time(end, "--end")
    except ParamError as exc:
        raise ConfigError(str(exc)) from None
    t0 = _time.perf_counter()
    report = copy_log(
        src,
        src_fmt,
        dst,
        dst_fmt,
        include=_globs(topics),
        exclude=_globs(exclude),
        start=lo,
        end=hi,
        storage=storage,
        ros2_distro=ros2_distro,
        strict=strict,
    )
    if report.excluded and not quiet:
        err(f"imupipe: not copied (--topics/--exclude-topics): {', '.join(report.excluded)}")
    if not quiet:
        dt = _time.perf_counter() - t0
        err(
            f"imupipe: {src} ({src_fmt}) -> {dst} ({dst_fmt}): {report.total:,} messages on "
            f"{len(report.messages)} topic{'s' if len(report.messages) != 1 else ''} in "
            f"{dt:.2f} s"
        )


def stream_params(
    src_fmt: str, imu_topic: str | None, time: str | None, strict: bool
) -> dict[str, Any]:
    """Source parameters for reading a log as one IMU stream."""
    from imupipe.formats.detect import LOG_FORMATS

    if src_fmt not in LOG_FORMATS:
        if imu_topic is not None or time is not None:
            raise ConfigError("--imu-topic and --time apply to bag, ros2 and mcap input")
        return {}
    out: dict[str, Any] = {}
    if imu_topic is not None:
        out["imu_topic"] = imu_topic
    if time is not None:
        out["time"] = time
    if strict:
        out["strict"] = True
    return out


def report_left_out(source: Any, dst_fmt: str, strict: bool) -> None:
    """Name every topic of the log that the IMU stream leaves out (one warning), or
    refuse with ``strict`` (exit 1, before anything is written)."""
    plan = source._plan()
    inv = source.inventory
    read = set(plan.topic_names())
    left = [t for name, t in sorted(inv.topics.items()) if name not in read]
    if not left:
        return
    items = []
    for t in left:
        n = "" if t.count is None else f", {t.count:,} messages"
        items.append(f"{t.topic or '(no topic)'} ({t.msgtype or 'no schema'}{n})")
    kept = " + ".join(plan.topic_names())
    text = f"the {dst_fmt} output keeps one IMU stream ({kept}); left out: {'; '.join(items)}"
    imu_left = [t for t in left if t.is_imu and t.msgtype == "sensor_msgs/msg/Imu"]
    if imu_left:
        text += " (choose the IMU topic with --imu-topic)"
    if strict:
        raise DataError(f"--strict: {text}")
    err(f"imupipe: warning: {text}")


def refuse_lost_fields(built: Any, upstream: str) -> None:
    """``--strict``: exit 1 (before writing) when the sink leaves fields of its input out."""
    sink = built.sinks()["output"]
    plan = getattr(sink, "plan", None)
    if plan is None:  # the csv sink writes every field
        return
    have = built.schemas[upstream]
    lost = [n for n in have.names if n not in plan.schema.names and n != "t_host_ns"]
    if lost:
        raise DataError(f"--strict: the output cannot hold the fields {', '.join(lost)}")
