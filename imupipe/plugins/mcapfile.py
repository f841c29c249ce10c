"""The ``mcap`` source and sink: MCAP files, ROS 2 profile (interfaces.md §5, docs/formats.md).

The topic <-> field mapping, the join of several topics into one stream and the write
plan are shared with the ``rosbag`` plugins (:mod:`imupipe.logs.streams`); this
module only knows how to look into an MCAP file and how to stream its messages.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from pydantic import Field as ParamField

from imupipe._jit import auto_backend
from imupipe.formats import transforms as tf
from imupipe.formats.mcap_read import McapChannel, McapScan, MessageBlock
from imupipe.formats.mcap_write import McapLogWriter
from imupipe.hookspecs import hookimpl
from imupipe.logs import streams as ls
from imupipe.logs.inventory import MCAP_ENCODINGS, mcap_inventory
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.plugins._logplugins import LogSink, LogSource
from imupipe.terminal import printable


class McapSourceParams(ls.LogSourceParams):
    pass


class McapSource(LogSource):
    """Reads the imupipe topics (interfaces.md §5) and the standard sensor_msgs topics of
    any MCAP file (ROS 2 cdr or ROS 1 encoding) into one stream: one row per message of
    the primary topic (the Imu topic, else /imupipe/raw), the other topics joined by
    header stamp (join: latest or exact). Damaged and truncated files give every
    complete message, with a warning."""

    name = "mcap"
    summary = "Read IMU topics from an MCAP file (any valid MCAP, also truncated ones)"
    Params = McapSourceParams

    def __init__(self, params: McapSourceParams, ctx):
        super().__init__(params, ctx)
        self._scan: McapScan | None = None

    def input_paths(self) -> list[Path]:
        return [self.path]

    def read_inventory(self) -> ls.LogInventory:
        if not self.path.is_file():
            raise ParamError("path", f"no such file: {self.path}")
        return mcap_inventory(self.path)

    def batches(self, batch_size: int) -> Iterator[Batch]:
        plan = self._plan()
        merger = self.new_merger(batch_size)
        # A long log is read chunk by chunk as arrays (MessageBlock runs, found by a numba
        # kernel); a short one message by message, without starting numba.
        blocks = auto_backend(expected=self.total_hint()) == "numba"
        self._scan = scan = McapScan(self.path, topics=plan.topic_names())
        wanted = {t.topic: (t.msgtype, t.ros_version) for t in plan.topics}
        feeds: dict[int, tuple[Any, Any] | None] = {}

        def feed_for(ch: McapChannel, sch: Any) -> tuple[Any, Any] | None:
            """The merger's appenders for a channel, or None if it is not read."""
            key = id(ch)
            if key not in feeds:
                want = wanted.get(ch.topic)
                ok = (
                    want is not None
                    and sch is not None
                    and ls.norm_type(sch.name) == want[0]
                    and MCAP_ENCODINGS.get(ch.message_encoding) == want[1]
                )
                feeds[key] = merger.appenders(ch.topic) if ok else None
            return feeds[key]

        n_lost = 0

        def sync_losses() -> None:  # damaged chunks the scan met: mask, never carry over
            nonlocal n_lost
            while n_lost < len(scan.lost):
                e = scan.lost[n_lost]
                n_lost += 1
                merger.lose(e["topics"], e["start"], e["end"], e["reason"])

        try:
            last = None
            feed = None
            k = 0
            for m in scan.iter_blocks() if blocks else scan:
                if type(m) is MessageBlock:
                    if feed_for(m.channel, m.schema) is None:
                        continue
                    # in the same rounds of batch_size messages as one by one, so that
                    # the merge (its reorder window) does not depend on the read mode
                    done, n = 0, len(m)
                    while done < n:
                        take = min(n - done, batch_size - k)
                        part = slice(done, done + take)
                        merger.add_block(m.channel.topic, m.log_times[part], m.payloads[part])
                        done += take
                        k += take
                        if k >= batch_size:
                            k = 0
                            sync_losses()
                            yield from merger.ready()
                    continue
                ch = m[0]
                if ch is not last:
                    last = ch
                    feed = feed_for(ch, m[1])
                if feed is None:
                    continue
                feed[0](m[3])
                feed[1](m[5])
                k += 1
                if k >= batch_size:
                    k = 0
                    sync_losses()
                    yield from merger.ready()
            sync_losses()
            yield from merger.finish(scan.truncated)
            for w in scan.warnings:
                self.ctx.log.warning("%s: %s", self.path, printable(w))
            if scan.truncated:
                merger.truncation = f"truncated at byte {scan.truncated_at}"
            merger.report()
        finally:
            scan.close()

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        out.update(super().stats())
        if self._scan is not None and self._scan.truncated:
            out["truncated_at"] = self._scan.truncated_at
        return out

    def close(self) -> None:
        if self._scan is not None:
            self._scan.close()


class McapSinkParams(ls.LogSinkParams):
    compression: Literal["zstd", "lz4", "none"] = ParamField(
        "zstd", description="chunk compression"
    )
    chunk_size: int = ParamField(1 << 20, gt=0, description="uncompressed bytes per chunk")
    flush_interval: float | None = ParamField(
        2.0,
        ge=0,
        description="close the chunk and flush the file every this many seconds (a live "
        "recording that crashes loses at most this much); null: only when a chunk is full",
    )
    transforms: bool = ParamField(
        False,
        description="also write the orientation (dcm) as tf2_msgs/msg/TFMessage on /tf "
        "(world -> frame_id, ENU world), which Foxglove's 3D panel shows as a turning frame",
    )
    fsync: bool = ParamField(
        False, description="fsync the file at every flush (survives a power loss too)"
    )


class McapSink(LogSink):
    """Writes MCAP (ROS 2 profile, zstd chunks, indexes, statistics, summary) with the
    topics of interfaces.md §5: raw lsb fields to /imupipe/raw; physical accel/gyro to
    /imu/data_raw (/imu/data with orientation when there is a dcm); mag to /imu/mag;
    temp to /imu/temperature; dcm/angles/angles2 to /imupipe/attitude. header.stamp and
    publish time are t_ns; the log time is t_host_ns when the stream has it. The file
    is written under a temporary name and renamed when complete."""

    name = "mcap"
    summary = "Write MCAP (ROS 2 profile: sensor_msgs + imupipe_msgs topics)"
    Params = McapSinkParams

    def __init__(self, params: McapSinkParams, ctx):
        super().__init__(params, ctx)
        if self.path.is_dir():
            raise ParamError("path", f"{self.path} is a folder, not an MCAP file")

    def open_writer(self, plan: ls.WritePlan) -> McapLogWriter:
        p = self.params
        w = McapLogWriter(
            self.path,
            chunk_size=p.chunk_size,
            compression=p.compression,
            flush_interval_s=p.flush_interval,
            fsync=p.fsync,
            overwrite=True,
        )
        w.open()
        for topic in plan.topics:
            w.add_channel(topic, metadata=plan.channel_metadata(topic))
        if p.transforms:
            w.add_channel(tf.TF_TOPIC, tf.TF_TYPE)
        return w

    # transforms: true (docs/viewing.md)


@hookimpl
def imupipe_register_plugins(register):
    register(McapSource)
    register(McapSink)
