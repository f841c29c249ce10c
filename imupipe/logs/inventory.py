"""What a log holds, read cheaply at build time: its topics, their types and counts, and
what imupipe recorded about them (an :class:`~imupipe.logs.streams.LogInventory`).

The ``mcap`` and ``rosbag`` sources plan their read from it, and ``imupipe convert``
and ``info`` ask it whether a log has IMU data, so it lives here rather than in a plugin
module. MCAP: the summary when there is one, plus a bounded scan from the start; bags:
their index or metadata.yaml, plus a peek at the first messages of IMU topics.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ruamel.yaml import YAML

from imupipe.errors import ParamError
from imupipe.formats.mcap_read import McapChannel, McapError, McapScan
from imupipe.formats.rosbag_io import bag_topics, iter_messages
from imupipe.logs import streams as ls

__all__ = ["MCAP_ENCODINGS", "bag_inventory", "mcap_inventory", "resolve_bag"]

#: MCAP message encodings imupipe decodes -> ROS version
MCAP_ENCODINGS = {"cdr": 2, "ros1": 1}


def mcap_summary(path: Path) -> Any | None:
    """The summary section (schemas, channels, statistics) via the mcap package, or None."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            return make_reader(f).get_summary()
    except Exception:  # no/partial summary, truncated file: the scan decides
        return None


def _channel_topic(
    topic: str, encoding: str, metadata: Mapping[str, str], schema: Any | None
) -> ls.LogTopic:
    """A LogTopic for one channel (schema: anything with .name/.encoding/.data)."""
    msgtype = ls.norm_type(schema.name) if schema is not None else None
    t = ls.LogTopic(topic, msgtype)
    if schema is None:
        t.reason = "its channel has no schema"
    elif msgtype not in ls.rc.SUPPORTED_MSGTYPES:
        t.reason = f"{schema.name} is not an IMU message type"
    elif encoding not in MCAP_ENCODINGS:
        t.reason = f"message encoding {encoding!r} (imupipe decodes cdr and ros1)"
    elif (
        msgtype.startswith(ls.msgs.PACKAGE + "/")
        and schema.data
        and not ls.same_definition(bytes(schema.data).decode("utf-8", "replace"), msgtype)
    ):
        t.reason = f"its {msgtype} schema differs from imupipe's definition"
    else:
        t.ros_version = MCAP_ENCODINGS[encoding]
    fields = metadata.get(ls.META_FIELDS)
    if fields is not None:
        t.recorded = tuple(f for f in fields.split(",") if f)
    return t


def mcap_inventory(path: Path) -> ls.LogInventory:
    """Topics, types and counts of an MCAP file: the summary if there is one, plus a
    bounded scan from the start (channels, and a peek at the first messages of IMU
    topics that imupipe did not write)."""
    return _McapInventory(path).build()


class _McapInventory:
    """The steps of :func:`mcap_inventory`, sharing what they found so far."""

    def __init__(self, path: Path):
        self.path = path
        self.inv = ls.LogInventory(str(path), "mcap", {})
        self.recorded_schema: list | None = None
        self.by_channel: dict[int, ls.LogTopic] = {}
        self.counts_known = False

    def build(self) -> ls.LogInventory:
        summary = mcap_summary(self.path)
        complete = summary is not None and bool(summary.channels)
        if complete:
            self._from_summary(summary)
        inv = self.inv
        need_peek = {t.topic for t in inv.topics.values() if t.is_imu and t.recorded is None}
        if complete and not need_peek:
            if not self.counts_known:
                for t in inv.topics.values():
                    t.count = None
        else:
            counted, done = self._scan(complete, need_peek)
            if not self.counts_known:
                for topic, t in inv.topics.items():
                    t.count = counted.get(topic, 0) if done and not complete else None
            inv.complete = complete or done
        inv.recorded_schema = self.recorded_schema
        return inv

    def add(self, cid: int, topic: str, encoding: str, metadata, schema) -> ls.LogTopic:
        """Record channel ``cid``; a topic keeps its first decodable IMU channel."""
        inv = self.inv
        t = _channel_topic(topic, encoding, metadata, schema)
        have = inv.topics.get(topic)
        if have is None or (not have.is_imu and t.decodable):
            inv.topics[topic] = t
        elif have.msgtype != t.msgtype and t.decodable:
            inv.warnings.append(
                f"topic {topic!r} has channels of types {have.msgtype} and {t.msgtype}; "
                f"reading the {have.msgtype} ones"
            )
        if self.recorded_schema is None:
            self.recorded_schema = ls.parse_schema_meta(metadata.get(ls.META_SCHEMA))
        self.by_channel[cid] = inv.topics[topic]
        return inv.topics[topic]

    def _from_summary(self, summary: Any) -> None:
        for cid, ch in summary.channels.items():
            self.add(
                cid, ch.topic, ch.message_encoding, ch.metadata, summary.schemas.get(ch.schema_id)
            )
        if summary.statistics is not None:
            self.counts_known = True
            for cid, k in summary.statistics.channel_message_counts.items():
                if cid in self.by_channel:
                    t = self.by_channel[cid]
                    t.count = (t.count or 0) + k

    def _scan(self, complete: bool, need_peek: set[str]) -> tuple[dict[str, int], bool]:
        """A bounded scan from the start: message counts per topic, and whether the scan
        reached the end of the file; IMU topics get their first messages peeked."""
        try:
            scan = McapScan(self.path, topics=None if not complete else need_peek)
        except McapError as exc:
            raise ParamError("path", str(exc)) from None
        counted: dict[str, int] = {}
        seen: dict[int, ls.LogTopic | None] = {}
        try:
            for n, m in enumerate(scan, start=1):
                ch: McapChannel = m[0]
                counted[ch.topic] = counted.get(ch.topic, 0) + 1
                t = seen[id(ch)] if id(ch) in seen else self._peek_target(ch, m[1], seen)
                if t is not None and len(t.sample) < ls.PEEK_MESSAGES:
                    t.sample.append(m[5])
                if n >= ls.SCAN_LIMIT or (complete and self._peeked_enough(need_peek)):
                    break
            for cid, ch in scan.channels.items():  # channels without messages (so far)
                if cid not in self.by_channel:
                    schema = scan.schemas.get(ch.schema_id)
                    self.add(cid, ch.topic, ch.message_encoding, ch.metadata, schema)
            return counted, scan.done
        finally:
            scan.close()

    def _peek_target(
        self, ch: McapChannel, schema: Any, seen: dict[int, ls.LogTopic | None]
    ) -> ls.LogTopic | None:
        """The topic whose first messages of channel ``ch`` are worth a peek, or None."""
        if ch.id not in self.by_channel:
            self.add(ch.id, ch.topic, ch.message_encoding, ch.metadata, schema)
        t = self.inv.topics[ch.topic]
        same = schema is not None and ls.norm_type(schema.name) == t.msgtype
        seen[id(ch)] = t if same and t.recorded is None and t.is_imu else None
        return seen[id(ch)]

    def _peeked_enough(self, need_peek: set[str]) -> bool:
        return all(len(self.inv.topics[x].sample) >= ls.PEEK_MESSAGES for x in need_peek)


_STORAGE_SUFFIXES = (".db3", ".mcap")


def resolve_bag(path: Path) -> tuple[str, Path, dict[str, str]]:
    """(kind "bag"/"ros2", what rosbags opens, ROS 2 custom_data) of a bag path.

    A ROS 2 bag folder needs ``metadata.yaml``; a folder without it but with exactly
    one storage file (``*.db3`` / ``*.mcap``) is read from that file."""
    if path.is_dir():
        meta = path / "metadata.yaml"
        if meta.is_file():
            custom: dict[str, str] = {}
            try:
                doc = YAML(typ="safe").load(meta.read_text(encoding="utf-8")) or {}
                info = doc.get("rosbag2_bagfile_information", {}) or {}
                custom = {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}
            except Exception:  # a broken metadata.yaml: rosbags reports it when opening
                pass
            return "ros2", path, custom
        files = sorted(p for p in path.iterdir() if p.suffix in _STORAGE_SUFFIXES)
        if len(files) == 1:
            return "ros2", files[0], {}
        if not files:
            raise ParamError("path", f"{path} is a folder without metadata.yaml: not a ROS 2 bag")
        raise ParamError(
            "path",
            f"{path} has no metadata.yaml and {len(files)} storage files; "
            "recreate it with 'ros2 bag reindex'",
        )
    if not path.exists():
        raise ParamError("path", f"no such file or folder: {path}")
    if path.suffix in _STORAGE_SUFFIXES:
        return "ros2", path, {}
    with path.open("rb") as f:
        head = f.read(13)
    if path.suffix == ".bag" or head == b"#ROSBAG V2.0\n":
        return "bag", path, {}
    raise ParamError("path", f"{path} is neither a ROS 1 .bag file nor a ROS 2 bag folder")


def bag_inventory(path: Path) -> tuple[ls.LogInventory, Path]:
    """The topics of a bag (counts from its index/metadata) and the path to open."""
    kind, target, custom = resolve_bag(path)
    ros_version = 1 if kind == "bag" else 2
    try:
        topics = bag_topics(target)
    except (OSError, ValueError, KeyError) as exc:
        raise ParamError("path", f"{path}: cannot read the bag ({exc})") from None
    except Exception as exc:  # rosbags' ReaderError and friends
        raise ParamError("path", f"{path}: cannot read the bag ({exc})") from None
    inv = ls.LogInventory(str(path), kind, {})
    recorded_topics: dict[str, list[str]] = {}
    if ls.META_TOPICS in custom:
        try:
            import json

            recorded_topics = {
                str(k): list(v) for k, v in json.loads(custom[ls.META_TOPICS]).items()
            }
        except (ValueError, TypeError, AttributeError):
            recorded_topics = {}
    inv.recorded_schema = ls.parse_schema_meta(custom.get(ls.META_SCHEMA))
    for name, bt in topics.items():
        msgtype = ls.norm_type(bt.msgtype)
        t = ls.LogTopic(name, msgtype, count=bt.count)
        if msgtype not in ls.rc.SUPPORTED_MSGTYPES:
            t.reason = f"{bt.msgtype} is not an IMU message type"
        elif not bt.decodable:
            t.reason = f"its {msgtype} definition differs from imupipe's"
        else:
            t.ros_version = ros_version
        if name in recorded_topics:
            t.recorded = tuple(recorded_topics[name])
        inv.topics[name] = t
    need = {t.topic for t in inv.topics.values() if t.is_imu and t.recorded is None}
    if need:
        n = 0
        gen = iter_messages(target, need)
        try:
            for m in gen:
                t = inv.topics[m.topic]
                if len(t.sample) < ls.PEEK_MESSAGES and ls.norm_type(m.msgtype) == t.msgtype:
                    t.sample.append(bytes(m.data))
                n += 1
                if n >= ls.SCAN_LIMIT or all(
                    len(inv.topics[x].sample) >= ls.PEEK_MESSAGES for x in need
                ):
                    break
        finally:
            gen.close()
    return inv, target
