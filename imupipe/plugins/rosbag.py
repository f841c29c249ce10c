"""The ``rosbag`` source and sink: ROS 1 ``.bag`` files and ROS 2 bag folders.

Same topics, types and field mapping as the ``mcap`` plugins (interfaces.md §5; the
shared logic is :mod:`imupipe.logs.streams`); the bag I/O is
:mod:`imupipe.formats.rosbag_io` (rosbags underneath, sqlite3 or mcap storage).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from pydantic import Field as ParamField

from imupipe.formats import transforms as tf
from imupipe.formats.rosbag_io import BagWriter, iter_messages
from imupipe.hookspecs import hookimpl
from imupipe.logs import streams as ls
from imupipe.logs.inventory import bag_inventory
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.plugins._logplugins import LogSink, LogSource


class RosbagSourceParams(ls.LogSourceParams):
    pass


class RosbagSource(LogSource):
    """Reads the imupipe topics (interfaces.md §5) and standard sensor_msgs topics of a
    ROS 1 .bag or a ROS 2 bag folder (sqlite3 or mcap storage) into one stream, exactly
    like the mcap source: one row per message of the primary topic, the other topics
    joined by header stamp."""

    name = "rosbag"
    summary = "Read IMU topics from a ROS 1 .bag or a ROS 2 bag folder"
    Params = RosbagSourceParams

    def __init__(self, params: RosbagSourceParams, ctx):
        super().__init__(params, ctx)
        self._target: Path | None = None

    def input_paths(self) -> list[Path]:
        if self.path.is_dir():
            return [self.path, *sorted(self.path.iterdir())]
        return [self.path]

    def read_inventory(self) -> ls.LogInventory:
        inventory, self._target = bag_inventory(self.path)
        return inventory

    def batches(self, batch_size: int) -> Iterator[Batch]:
        plan = self._plan()
        merger = self.new_merger(batch_size)
        assert self._target is not None
        wanted = {t.topic: t.msgtype for t in plan.topics}
        norm: dict[str, str | None] = {}

        report: dict[str, Any] = {}

        def messages() -> Iterator[tuple[str, int, bytes]]:
            gen = iter_messages(self._target, list(wanted), report=report)
            lost = report.setdefault("lost", [])
            synced = 0
            try:
                for m in gen:
                    while synced < len(lost):  # a chunk that could not be read: mask it
                        a, b, topics, why = lost[synced]
                        synced += 1
                        merger.lose(topics or None, a, b, why)
                    mt = norm.get(m.msgtype)
                    if mt is None:
                        mt = norm[m.msgtype] = ls.norm_type(m.msgtype)
                    if wanted[m.topic] == mt:
                        yield m.topic, m.log_time_ns, m.data
            finally:
                gen.close()
            for a, b, topics, why in lost[synced:]:
                merger.lose(topics or None, a, b, why)

        def truncated() -> bool:
            if not report.get("truncated"):
                return False
            merger.truncation = report.get("where", "truncated")
            self.ctx.log.warning(
                "%s: the bag is cut short: %s; recovered %d complete message%s%s",
                self.path,
                report.get("where", "it ends early"),
                report.get("messages", 0),
                "" if report.get("messages", 0) == 1 else "s",
                " (ROS 1 bags carry no checksums: damage inside a message cannot be "
                "detected)"
                if report.get("ros1")
                else "",
            )
            return True

        yield from ls.merge_messages(messages(), merger, truncated)


class RosbagSinkParams(ls.LogSinkParams):
    format: Literal["bag", "ros2"] | None = ParamField(
        None, description="'bag' (ROS 1) or 'ros2' (bag folder); default: bag for *.bag"
    )
    storage: Literal["sqlite3", "mcap"] = ParamField("sqlite3", description="ROS 2 storage plugin")
    compression: Literal["none", "lz4", "bz2", "zstd"] | None = ParamField(
        None,
        description="ROS 1: none, lz4 or bz2 chunks; ROS 2: none or zstd; default: none "
        "(zstd chunks for ROS 2 mcap storage)",
    )
    transforms: bool = ParamField(
        False,
        description="ROS 2: also write the orientation (dcm) as tf2_msgs/msg/TFMessage on /tf "
        "(world -> frame_id, ENU world), which Foxglove's 3D panel shows as a turning frame",
    )
    ros2_distro: Literal["humble", "iron", "jazzy", "rolling"] | None = ParamField(
        None,
        description="ROS 2 distro the bag's metadata.yaml is written for (jazzy, rolling: "
        "version 9); default: version 8, which Humble, Iron and Jazzy all read",
    )


class RosbagSink(LogSink):
    """Writes a ROS 1 .bag or a ROS 2 bag folder with the topics of interfaces.md §5
    (the same as the mcap sink), ROS 1 / ROS 2 message definitions embedded. The bag
    time is t_host_ns when the stream has it, else t_ns; header stamps are t_ns. The
    output appears only when complete (written under a temporary name, then renamed)."""

    name = "rosbag"
    summary = "Write a ROS 1 .bag or a ROS 2 bag folder (sqlite3 or mcap storage)"
    Params = RosbagSinkParams

    def __init__(self, params: RosbagSinkParams, ctx):
        super().__init__(params, ctx)
        fmt = params.format or ("bag" if self.path.suffix == ".bag" else "ros2")
        self.kind = "ros1" if fmt == "bag" else "ros2"
        comp = params.compression
        if self.kind == "ros1" and comp == "zstd":
            raise ParamError("compression", "ROS 1 bags compress with lz4 or bz2, not zstd")
        if self.kind == "ros2" and comp in ("lz4", "bz2"):
            raise ParamError("compression", f"ROS 2 bags compress with zstd, not {comp}")
        self.compression = "default" if comp is None else (None if comp == "none" else comp)
        self.folder_output = self.kind == "ros2"  # a ROS 2 bag is a folder
        if self.path.is_dir():
            if self.kind == "ros1":
                raise ParamError("path", f"{self.path} is a folder, not a .bag file")
            if any(self.path.iterdir()) and not (self.path / "metadata.yaml").exists():
                raise ParamError(
                    "path", f"refusing to replace {self.path}: a folder that is not a ROS 2 bag"
                )
        elif self.path.exists() and self.kind == "ros2":
            raise ParamError("path", f"{self.path} is a file; a ROS 2 bag is a folder")
        if params.transforms and self.kind == "ros1":
            raise ParamError("transforms", "/tf is written to ROS 2 bags (format: ros2) only")

    def output_paths(self) -> list[Path]:
        if self.path.is_dir():
            return [self.path, *sorted(self.path.iterdir())]
        return [self.path]

    def open_writer(self, plan: ls.WritePlan) -> BagWriter:
        w = BagWriter(
            self.path,
            kind=self.kind,  # type: ignore[arg-type]
            storage=self.params.storage,
            compression=self.compression,
            distro=self.params.ros2_distro,
            overwrite=True,
        )
        w.open()
        for topic in plan.topics:
            w.add_topic(topic)
        w.set_custom_data(ls.META_SCHEMA, plan.schema_json())
        w.set_custom_data(ls.META_TOPICS, plan.topics_json())
        if self.params.transforms:
            w.add_topic(tf.TF_TOPIC, tf.TF_TYPE)
        return w

    # transforms: true (docs/viewing.md)


@hookimpl
def imupipe_register_plugins(register):
    register(RosbagSource)
    register(RosbagSink)
