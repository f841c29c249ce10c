"""Copy a whole log between ROS 1 bags, ROS 2 bags and MCAP: every topic, any type.

``imupipe convert`` between ``bag``, ``ros2`` and ``mcap`` goes through here (not the
IMU stream path, which is for CSV targets and graphs): every topic keeps its name, its
type, its message definition, its log times and its content.

- Same serialization on both sides (ROS 1 -> ROS 1 bag or ``ros1`` MCAP, CDR -> ROS 2
  bag or ``cdr`` MCAP): the message bytes are copied.
- ROS 1 <-> CDR: re-serialized by rosbags' typestore, built from the definitions stored
  in the file (standard types from rosbags' own stores where a file has none). As in
  ``rosbags-convert``, ``std_msgs/Header.seq`` (ROS 1 only) is dropped going to ROS 2
  and 0 coming back.
- MCAP output keeps the source's encoding (a ROS 1 bag -> ``ros1`` profile MCAP, a
  ROS 2 bag -> ``ros2`` profile), so nothing is re-encoded that need not be.

Messages are written in log-time order (an MCAP source in file order is put right in a
bounded window). ``topics`` / ``exclude`` are glob patterns (``fnmatch``);
``start_ns`` / ``end_ns`` keep ``start <= log time < end`` on every topic.
"""

from __future__ import annotations

import fnmatch
import heapq
import logging
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from imupipe.errors import ConfigError, DataError

log = logging.getLogger("imupipe.logs.topic_copy")

__all__ = ["CopyReport", "SourceTopic", "copy_log", "list_topics"]

#: messages an MCAP source may be out of log-time order by (file order) and still be
#: written in order; further disorder is written as it comes, with a warning
REORDER_MESSAGES = 50_000
BATCH = 2048  # messages per write call


@dataclass
class SourceTopic:
    """One topic of the source log, as the copy sees it."""

    topic: str
    msgtype: str  # pkg/msg/Name
    encoding: str  # "ros1" or "cdr"
    msgdef: str = ""  # the definition text stored in the file ('' if none)
    digest: str = ""  # ROS 1 md5sum or ROS 2 RIHS01 as stored ('' if none)
    qos: str = ""  # ROS 2 offered_qos_profiles (v8 YAML string) as stored
    count: int | None = None
    keys: list[Any] = field(default_factory=list)  # the source's connection objects
    meta: dict[str, str] = field(default_factory=dict)  # MCAP channel metadata
    #: an MCAP channel that is not ROS (json, protobuf, ...): copied verbatim to MCAP
    #: with its schema (name, encoding, data), and only there
    opaque: tuple[str, str, bytes] | None = None


@dataclass
class CopyReport:
    messages: dict[str, int] = field(default_factory=dict)
    excluded: list[str] = field(default_factory=list)
    out_of_order: int = 0

    @property
    def total(self) -> int:
        return sum(self.messages.values())


def _norm(name: str) -> str:
    parts = [p for p in name.strip().replace("::", "/").split("/") if p]
    if len(parts) == 2:
        parts.insert(1, "msg")
    return "/".join(parts)


# ------------------------------------------------------------------------- sources


class _Source(ABC):
    """A log opened for copying: its topics, and their raw messages (one subclass per
    container: ROS 1 bag, ROS 2 bag folder, MCAP)."""

    topics: dict[str, SourceTopic]
    custom: dict[str, str] = {}  # ROS 2 custom_data (imupipe's stream metadata)

    @abstractmethod
    def messages(self, keep: set[str], lo: int | None, hi: int | None) -> Iterator:
        """(topic, log_time, publish_time, bytes) in log-time order."""

    def close(self) -> None:  # noqa: B027 - optional hook: most sources hold no handle
        pass


class _Ros1Source(_Source):
    def __init__(self, path: Path):
        from imupipe.formats.rosbag_io import Ros1BagReader

        self.reader = Ros1BagReader(path)
        self.reader.open()
        self.topics = {}
        for c in self.reader.connections:
            t = self.topics.get(c.topic)
            if t is None:
                t = self.topics[c.topic] = SourceTopic(
                    c.topic, c.msgtype, "ros1", c.msgdef, c.digest, count=0
                )
            elif t.msgtype != c.msgtype:
                raise DataError(
                    f"{path}: topic {c.topic} has connections of types {t.msgtype} and "
                    f"{c.msgtype}; imupipe copies one type per topic"
                )
            t.count = (t.count or 0) + c.msgcount
            t.keys.append(c)

    def messages(self, keep, lo, hi):
        conns = [c for t in keep for c in self.topics[t].keys]
        for conn, t, data in self.reader.messages(connections=conns, start=lo, stop=hi):
            yield conn.topic, t, t, data

    def close(self) -> None:
        self.reader.close()


class _Ros2Source(_Source):
    def __init__(self, path: Path):
        from rosbags.rosbag2 import Reader

        from imupipe.formats.ros2_meta import qos_yaml

        self.reader = Reader(path)
        self.reader.open()
        from imupipe.logs.inventory import resolve_bag

        self.custom = resolve_bag(path)[2]
        self.topics = {}
        for c in self.reader.connections:
            t = self.topics.get(c.topic)
            if t is None:
                fmt = c.ext.serialization_format
                if fmt != "cdr":
                    raise DataError(f"{path}: topic {c.topic} is serialized as {fmt!r}, not cdr")
                msgdef = c.msgdef.data if c.msgdef and c.msgdef.format.name == "MSG" else ""
                qos = c.ext.offered_qos_profiles
                t = self.topics[c.topic] = SourceTopic(
                    c.topic,
                    c.msgtype,
                    "cdr",
                    msgdef or "",
                    c.digest or "",
                    qos_yaml(list(qos)) if qos else "",
                    count=0,
                )
            elif t.msgtype != c.msgtype:
                raise DataError(
                    f"{path}: topic {c.topic} has types {t.msgtype} and {c.msgtype}; "
                    "imupipe copies one type per topic"
                )
            t.count = (t.count or 0) + c.msgcount
            t.keys.append(c)

    def messages(self, keep, lo, hi):
        conns = [c for t in keep for c in self.topics[t].keys]
        if not conns:
            return
        for conn, t, data in self.reader.messages(connections=conns, start=lo, stop=hi):
            yield conn.topic, t, t, bytes(data)

    def close(self) -> None:
        self.reader.close()


class _McapSource(_Source):
    _ENC = {"ros1": "ros1", "cdr": "cdr"}

    def __init__(self, path: Path):
        from imupipe.formats.mcap_read import McapScan

        self.path = path
        self.topics = {}
        self.skipped: dict[str, str] = {}
        self._scan_cls = McapScan
        from imupipe.logs.inventory import mcap_summary

        summary = mcap_summary(path)
        if summary is not None and summary.channels:
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            for cid, ch in summary.channels.items():
                self._add(ch, summary.schemas.get(ch.schema_id), counts.get(cid))
        else:  # no summary: one pass for the channels
            scan = McapScan(path)
            try:
                for _m in scan:
                    pass
                for ch in scan.channels.values():
                    self._add(ch, scan.schemas.get(ch.schema_id), None)
            finally:
                scan.close()

    def _add(self, ch, schema, count) -> None:
        enc = self._ENC.get(ch.message_encoding)
        if schema is None:
            self.skipped[ch.topic] = "a channel without schema"
            return
        if enc is None or schema.encoding not in ("ros1msg", "ros2msg", ""):
            have = self.topics.get(ch.topic)
            if have is not None and have.opaque is None:
                raise DataError(f"{self.path}: topic {ch.topic} has ROS and non-ROS channels")
            if have is None:
                self.topics[ch.topic] = SourceTopic(
                    ch.topic,
                    schema.name,
                    ch.message_encoding,
                    count=count,
                    meta=dict(ch.metadata),
                    opaque=(schema.name, schema.encoding, bytes(schema.data)),
                )
            else:
                have.count = None if count is None or have.count is None else have.count + count
            return
        t = self.topics.get(ch.topic)
        msgtype = _norm(schema.name)
        if t is None:
            text = bytes(schema.data).decode("utf-8", "replace")
            t = self.topics[ch.topic] = SourceTopic(
                ch.topic,
                msgtype,
                enc,
                text if schema.encoding in ("ros1msg", "ros2msg") else "",
                ch.metadata.get("md5sum", "") if enc == "ros1" else "",
                ch.metadata.get("offered_qos_profiles", ""),
                count=0,
                meta=dict(ch.metadata),
            )
        elif t.msgtype != msgtype or t.encoding != enc:
            raise DataError(
                f"{self.path}: topic {ch.topic} has channels of types {t.msgtype} and "
                f"{msgtype}; imupipe copies one type per topic"
            )
        t.count = None if count is None or t.count is None else t.count + count

    def messages(self, keep, lo, hi):
        scan = self._scan_cls(self.path, topics=keep)
        self.scan = scan
        heap: list = []
        n = 0
        self.out_of_order = 0
        last = -1
        try:
            for m in scan:
                t = m.log_time
                if (lo is not None and t < lo) or (hi is not None and t >= hi):
                    continue
                heapq.heappush(heap, (t, n, m.topic, m.publish_time, m.data))
                n += 1
                if len(heap) > REORDER_MESSAGES:
                    item = heapq.heappop(heap)
                    if item[0] < last:
                        self.out_of_order += 1
                    last = max(last, item[0])
                    yield item[2], item[0], item[3], item[4]
            while heap:
                item = heapq.heappop(heap)
                if item[0] < last:
                    self.out_of_order += 1
                last = max(last, item[0])
                yield item[2], item[0], item[3], item[4]
        finally:
            scan.close()
        for w in scan.warnings:
            log.warning("%s: %s", self.path, w)


def open_source(path: Path, fmt: str) -> _Source:
    try:
        if fmt == "bag":
            return _Ros1Source(path)
        if fmt == "ros2":
            return _Ros2Source(path)
        if fmt == "mcap":
            return _McapSource(path)
    except (DataError, ConfigError):
        raise
    except Exception as exc:  # rosbags/mcap errors: one line
        raise DataError(f"{path}: cannot read the log ({exc})") from None
    raise ConfigError(f"cannot copy topics from {fmt}")


def list_topics(path: Path, fmt: str) -> dict[str, SourceTopic]:
    """Every topic of a bag / ROS 2 bag / MCAP file with its type and count."""
    src = open_source(path, fmt)
    try:
        return dict(src.topics)
    finally:
        src.close()


# ---------------------------------------------------------------------- typestore


class _Types:
    """rosbags typestores for the conversion: the source's definitions (from the file,
    else rosbags' standard store) and the destination's (the same with the target
    ROS version's std_msgs/Header)."""

    def __init__(self, topics: Sequence[SourceTopic], src_is2: bool):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        std = get_typestore(Stores.ROS2_HUMBLE if src_is2 else Stores.ROS1_NOETIC)
        self.src = get_typestore(Stores.EMPTY)
        for t in topics:
            typs: dict = {}
            if t.msgdef:
                try:
                    typs = get_types_from_msg(t.msgdef, t.msgtype)
                except Exception as exc:
                    log.debug("cannot parse the definition of %s: %s", t.msgtype, exc)
                    typs = {}
            if not typs:
                if t.msgtype not in std.fielddefs:
                    raise DataError(
                        f"topic {t.topic}: no message definition of {t.msgtype} in the file "
                        "and rosbags does not know the type; cannot re-serialize it"
                    )
                typs = {t.msgtype: std.fielddefs[t.msgtype]}
                _deps(std, t.msgtype, typs)
            self.src.register({k: v for k, v in typs.items() if k not in self.src.fielddefs})
        self.src_is2 = src_is2
        other = get_typestore(Stores.ROS1_NOETIC if src_is2 else Stores.ROS2_HUMBLE)
        self.dst = get_typestore(Stores.EMPTY)
        fielddefs = dict(self.src.fielddefs)
        fielddefs["std_msgs/msg/Header"] = other.fielddefs["std_msgs/msg/Header"]
        self.dst.register(fielddefs)

    def converter(self, msgtype: str):
        if self.src_is2:
            return lambda data: bytes(self.src.cdr_to_ros1(data, msgtype))
        return lambda data: bytes(self.dst.ros1_to_cdr(data, msgtype))

    def definition(self, msgtype: str, ros_version: int) -> tuple[str, str]:
        """(definition text, md5sum for ROS 1 / RIHS01 for ROS 2) in the target store."""
        ts = self.dst if (ros_version == 2) != self.src_is2 else self.src
        text, md5 = ts.generate_msgdef(msgtype, ros_version=ros_version)
        return text, md5 if ros_version == 1 else ts.hash_rihs01(msgtype)


def _deps(store, msgtype: str, out: dict) -> None:
    from rosbags.interfaces import Nodetype

    for _name, desc in store.fielddefs[msgtype][1]:
        sub = desc[1][0] if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE) else desc
        if sub[0] == Nodetype.NAME and sub[1] not in out:
            out[sub[1]] = store.fielddefs[sub[1]]
            _deps(store, sub[1], out)


# ------------------------------------------------------------------------- copying


def select_topics(
    topics: dict[str, SourceTopic], include: Sequence[str] | None, exclude: Sequence[str] | None
) -> tuple[list[str], list[str]]:
    """(kept, left out) topic names for ``--topics`` / ``--exclude-topics`` globs."""
    keep, out = [], []
    for name in sorted(topics):
        ok = not include or any(fnmatch.fnmatchcase(name, g) for g in include)
        if ok and exclude and any(fnmatch.fnmatchcase(name, g) for g in exclude):
            ok = False
        (keep if ok else out).append(name)
    return keep, out


def copy_log(
    src_path: Path,
    src_fmt: str,
    dst_path: Path,
    dst_fmt: str,
    *,
    include: Sequence[str] | None = None,
    exclude: Sequence[str] | None = None,
    start: tuple[str, int] | None = None,
    end: tuple[str, int] | None = None,
    storage: str | None = None,
    ros2_distro: str | None = None,
    strict: bool = False,
) -> CopyReport:
    """Copy every (selected) topic of ``src_path`` to ``dst_path``; see the module doc.

    ``start``/``end`` are ``("abs", t_ns)`` or ``("rel", ns after the first message)``
    (``imupipe.plugins.trim.parse_time``). The output is written atomically: on any
    error nothing is left at ``dst_path``.
    """
    src = open_source(src_path, src_fmt)
    report = CopyReport()
    try:
        skipped = getattr(src, "skipped", {})
        if skipped:
            text = "; ".join(f"{t} ({why})" for t, why in sorted(skipped.items()))
            if strict:
                raise DataError(f"these topics cannot be copied: {text}")
            log.warning("these topics cannot be copied and are left out: %s", text)
        keep, report.excluded = select_topics(src.topics, include, exclude)
        if dst_fmt != "mcap":
            foreign = [t for t in keep if src.topics[t].opaque is not None]
            if foreign:
                text = "; ".join(
                    f"{t} ({src.topics[t].encoding or 'no'} encoding)" for t in foreign
                )
                if strict:
                    raise DataError(f"a ROS bag cannot hold these topics: {text}")
                log.warning("a ROS bag cannot hold these topics; left out: %s", text)
                keep = [t for t in keep if t not in foreign]
        if not keep:
            have = ", ".join(sorted(src.topics)) or "none"
            raise ConfigError(f"no topic of {src_path} is selected (its topics: {have})")
        lo, hi = _window(src, keep, start, end)
        _write(src, keep, lo, hi, dst_path, dst_fmt, storage, ros2_distro, report)
        report.out_of_order = getattr(src, "out_of_order", 0)
        if report.out_of_order:
            log.warning(
                "%d messages of %s were more than %d messages out of log-time order in the "
                "file and are written in file order",
                report.out_of_order,
                src_path,
                REORDER_MESSAGES,
            )
    finally:
        src.close()
    return report


def _window(src: _Source, keep, start, end) -> tuple[int | None, int | None]:
    if start is None and end is None:
        return None, None
    first = None
    if (start and start[0] == "rel") or (end and end[0] == "rel"):
        for _topic, t, _p, _d in src.messages(set(keep), None, None):
            first = t
            break
        if first is None:
            first = 0

    def at(spec):
        if spec is None:
            return None
        kind, v = spec
        return v if kind == "abs" else first + v

    return at(start), at(end)


def _write(src, keep, lo, hi, dst_path, dst_fmt, storage, distro, report) -> None:
    topics = [src.topics[t] for t in keep]
    ros = [t for t in topics if t.opaque is None]
    encodings = {t.encoding for t in ros}
    if dst_fmt == "mcap":
        target = {t.topic: t.encoding for t in topics}  # keep the source's encoding
    else:
        enc = "ros1" if dst_fmt == "bag" else "cdr"
        target = {t.topic: enc for t in topics}
    need_conv = [t for t in ros if target[t.topic] != t.encoding]
    types = None
    if ros and (need_conv or dst_fmt != "mcap" or any(not t.msgdef for t in ros)):
        types = _Types(ros, src_is2=encodings == {"cdr"})
    conv = {t.topic: types.converter(t.msgtype) for t in need_conv} if types else {}
    writer = _open_writer(dst_path, dst_fmt, storage, distro, topics, target, types, src)
    report.messages = {t: 0 for t in keep}
    ok = False
    try:
        pending: list = []
        for item in src.messages(set(keep), lo, hi):
            pending.append(item)
            if len(pending) >= BATCH:
                _flush(writer, pending, conv, report)
        _flush(writer, pending, conv, report)
        ok = True
    finally:
        if ok:
            writer.close()
        else:
            writer.abort(keep=False)


def _flush(writer, pending: list, conv: dict, report: CopyReport) -> None:
    if not pending:
        return
    by_topic: dict[str, tuple[list, list, list]] = {}
    for topic, t, pub, data in pending:
        f = conv.get(topic)
        if f is not None:
            data = f(data)
        g = by_topic.setdefault(topic, ([], [], []))
        g[0].append(t)
        g[1].append(pub)
        g[2].append(data)
        report.messages[topic] += 1
    pending.clear()
    writer.write_parts([(k, *v) for k, v in by_topic.items()])


def _imupipe_meta(src: _Source) -> tuple[str | None, dict[str, str]]:
    """imupipe's stream metadata of the source (the recorded field order and units, and
    the fields per topic), so that the copy reads back into the same stream:
    ``(schema JSON or None, {topic: comma-separated fields})``."""
    import json

    from imupipe.logs import streams as ls

    schema = src.custom.get(ls.META_SCHEMA)
    fields: dict[str, str] = {}
    if ls.META_TOPICS in src.custom:
        try:
            fields = {
                str(k): ",".join(map(str, v))
                for k, v in json.loads(src.custom[ls.META_TOPICS]).items()
            }
        except (ValueError, TypeError, AttributeError):
            fields = {}
    for t in src.topics.values():
        schema = schema or t.meta.get(ls.META_SCHEMA)
        if ls.META_FIELDS in t.meta:
            fields[t.topic] = t.meta[ls.META_FIELDS]
    return schema, fields


class _McapOut:
    def __init__(self, path: Path, topics, target, types, src):
        from imupipe.logs import streams as ls

        schema_json, fields = _imupipe_meta(src)
        from imupipe.formats.mcap_write import McapLogWriter

        encs = set(target.values())
        profile = {frozenset({"cdr"}): "ros2", frozenset({"ros1"}): "ros1"}.get(
            frozenset(encs), ""
        )
        self.w = McapLogWriter(path, profile=profile, overwrite=True)
        self.w.open()
        for t in topics:
            enc = target[t.topic]
            if t.opaque is not None:  # verbatim: schema and channel as they were
                name, sch_enc, data = t.opaque
                self.w.add_channel(
                    t.topic,
                    name,
                    schema=data,
                    schema_encoding=sch_enc,
                    message_encoding=enc,
                    metadata=t.meta,
                )
                continue
            text = t.msgdef
            if not text and types is not None:
                text, _ = types.definition(t.msgtype, 1 if enc == "ros1" else 2)
            meta = {k: v for k, v in t.meta.items() if k != "offered_qos_profiles"}
            if schema_json and t.topic in fields:
                meta[ls.META_SCHEMA] = schema_json
                meta[ls.META_FIELDS] = fields[t.topic]
            if enc == "cdr" and t.qos:
                meta["offered_qos_profiles"] = t.qos
            if enc == "ros1":
                name = t.msgtype.replace("/msg/", "/")
                if t.digest:
                    meta["md5sum"] = t.digest
            else:
                name = t.msgtype
            self.w.add_channel(
                t.topic,
                name,
                schema=text.encode(),
                schema_encoding="ros1msg" if enc == "ros1" else "ros2msg",
                message_encoding=enc,
                metadata=meta,
            )

    def write_parts(self, parts) -> None:
        self.w.write_multi([(topic, t, pub, datas) for topic, t, pub, datas in parts])

    def close(self) -> None:
        self.w.close()

    def abort(self, keep: bool) -> None:
        self.w.abort(keep=keep)


class _BagOut:
    def __init__(self, path: Path, dst_fmt, storage, distro, topics, target, types, src):
        from imupipe.formats.ros2_meta import parse_qos
        from imupipe.formats.rosbag_io import BagWriter

        self.w = BagWriter(
            path,
            kind="ros1" if dst_fmt == "bag" else "ros2",
            storage=storage or "sqlite3",  # type: ignore[arg-type]
            distro=distro,
            overwrite=True,
        )
        self.w.open()
        v = 1 if dst_fmt == "bag" else 2
        for t in topics:
            same = target[t.topic] == t.encoding
            if same and t.msgdef and t.digest:
                text, digest = t.msgdef, t.digest
            else:
                assert types is not None
                text, digest = types.definition(t.msgtype, v)
                if same and t.msgdef:
                    text = t.msgdef
            self.w.add_topic(
                t.topic, t.msgtype, msgdef=text, digest=digest, qos=parse_qos(t.qos) or None
            )
        if dst_fmt == "ros2":
            import json

            from imupipe.logs import streams as ls

            custom = dict(src.custom)
            schema_json, fields = _imupipe_meta(src)
            kept = {k: v.split(",") for k, v in fields.items() if k in {t.topic for t in topics}}
            if schema_json and kept:
                custom[ls.META_SCHEMA] = schema_json
                custom[ls.META_TOPICS] = json.dumps(kept)
            for k, v in custom.items():
                self.w.set_custom_data(k, v)

    def write_parts(self, parts) -> None:
        for topic, t, _pub, datas in parts:
            self.w.write_batch(topic, t, datas)

    def close(self) -> None:
        self.w.close()

    def abort(self, keep: bool) -> None:
        self.w.abort(keep=keep)


def _open_writer(dst_path, dst_fmt, storage, distro, topics, target, types, src):
    if dst_fmt == "mcap":
        return _McapOut(dst_path, topics, target, types, src)
    if dst_fmt in ("bag", "ros2"):
        return _BagOut(dst_path, dst_fmt, storage, distro, topics, target, types, src)
    raise ConfigError(f"cannot copy topics to {dst_fmt}")
