"""Topic <-> field mapping shared by the ``mcap`` and ``rosbag`` plugins (interfaces.md §5).

The two plugins are thin: they turn their file into an *inventory* (which topics, of
which type, how many messages, what imupipe recorded about them) and a stream of raw
messages; everything else lives here:

* :func:`plan_read` picks the topics to read (``imu_topic``, ``mag_topic``, ...) and
  decides the schema at build time: which field comes from which topic, in which unit.
* :class:`StreamMerger` decodes the messages in vectorised batches, puts every topic in
  header-stamp order (bounded reordering window) and joins the topics onto the rows of
  the primary topic (``join: latest`` sample-and-hold, or ``join: exact`` stamps).
* :func:`plan_write` / :func:`encode_fields` are the sink side: which topics a schema is
  written to (``ros_codec.plan_topics``), the metadata that lets imupipe read its own
  files back exactly (field order, units, fields per topic), and the column arrays.

Time: a row's ``t_ns`` is the primary message's ``header.stamp``; the log time (receive
time) is kept as ``t_host_ns`` when the stream had it when it was written (or with
``log_time: true``). See docs/formats.md for the user-facing description.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import Field as ParamField

from imupipe.errors import DataError, SchemaMismatch
from imupipe.formats import msgs
from imupipe.formats import ros_codec as rc
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.build import ParamError
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.schema import CANONICAL_FIELDS, FLOAT, INT, Field, Schema, canonical_field

__all__ = [
    "DEFAULT_UNITS",
    "LogInventory",
    "LogSinkParams",
    "LogSourceParams",
    "LogTopic",
    "NoImuData",
    "ReadPlan",
    "StreamMerger",
    "WritePlan",
    "encode_fields",
    "norm_type",
    "plan_read",
    "plan_write",
]

log = logging.getLogger("imupipe.logs.streams")

IMU, MAG, TEMP, RAW, ATT = rc.IMU, rc.MAG, rc.TEMP, rc.RAW, rc.ATT

#: Units a log source emits when neither ``units:`` nor the file say otherwise: the
#: units imupipe's stages and the thesis chain work in.
DEFAULT_UNITS: dict[str, str] = {
    "accel": "g",
    "gyro": "deg/s",
    "mag": "uT",
    "temp": "degC",
    "dcm": "1",
    "angles": "deg",
    "angles2": "deg",
}

#: Field order of streams whose file does not record one (ROS 1 bags, foreign logs).
CANONICAL_ORDER = (
    "accel",
    "gyro",
    "mag",
    "mag_ref",
    "temp",
    "dcm",
    "angles",
    "angles2",
    "t_device_ms",
    "t_host_ns",
)

#: The roles a log source reads, each from one topic, and the type that topic must have.
ROLES = ("imu", "mag", "temp", "raw", "attitude")
ROLE_TYPES = {"imu": IMU, "mag": MAG, "temp": TEMP, "raw": RAW, "attitude": ATT}
_STANDARD = {
    "imu": ("/imu/data_raw", "/imu/data"),
    "mag": ("/imu/mag",),
    "temp": ("/imu/temperature",),
    "raw": ("/imupipe/raw",),
    "attitude": ("/imupipe/attitude",),
}
#: Topic names next to an explicitly chosen IMU topic (``/imu1/data_raw`` -> ``/imu1/mag``).
_SIBLINGS = {"mag": ("mag",), "temp": ("temperature", "temp")}
#: Which role provides a field when several could: the first one listed.
_PROVIDERS = {
    "accel": ("imu", "raw"),
    "gyro": ("imu", "raw"),
    "mag": ("mag", "raw"),
    "temp": ("temp", "raw"),
    "dcm": ("attitude", "imu"),
    "angles": ("attitude",),
    "angles2": ("attitude",),
    "mag_ref": ("raw",),
    "t_device_ms": ("raw",),
}
#: Primary topic (one row per message) preference.
_PRIMARY_ORDER = ("imu", "raw", "attitude", "mag", "temp")

#: Channel metadata (MCAP) / custom_data (ROS 2 bag) keys imupipe writes.
META_SCHEMA = "imupipe.schema"  # JSON [[field, unit], ...]: the stream's fields in order
META_FIELDS = "imupipe.fields"  # MCAP channel: comma-separated fields on this topic
META_TOPICS = "imupipe.topics"  # ROS 2 custom_data: JSON {topic: [fields]}

PEEK_MESSAGES = 32  # per topic, decoded at build time (files without imupipe metadata)
SCAN_LIMIT = 50_000  # messages a build-time scan reads at most (files without summary)
MAX_QUEUE = 1 << 18  # messages buffered per topic before the merge is forced on
_NEG = -(2**63)
_POS = 2**63 - 1


class NoImuData(DataError):
    """The log holds no topic imupipe can read as IMU data."""


def norm_type(name: str | None) -> str | None:
    """``sensor_msgs/Imu``, ``sensor_msgs::msg::Imu`` -> ``sensor_msgs/msg/Imu``."""
    if not name:
        return None
    parts = [p for p in name.strip().replace("::", "/").split("/") if p]
    if len(parts) == 2:
        parts.insert(1, "msg")
    return "/".join(parts)


# ------------------------------------------------------------------------ inventory


@dataclass
class LogTopic:
    """One topic of a log, as far as imupipe is concerned."""

    topic: str
    msgtype: str | None  # normalised (pkg/msg/Name), None without schema
    count: int | None = None  # None: unknown (no statistics, not fully scanned)
    ros_version: int | None = None  # 1 or 2 when imupipe can decode it
    reason: str = ""  # why it cannot be decoded
    sample: list[bytes] = field(default_factory=list)  # first payloads (build-time peek)
    recorded: tuple[str, ...] | None = None  # fields imupipe wrote here (from metadata)

    @property
    def decodable(self) -> bool:
        return self.ros_version is not None

    @property
    def is_imu(self) -> bool:
        return self.decodable and self.msgtype in rc.SUPPORTED_MSGTYPES and self.count != 0


@dataclass
class LogInventory:
    """What a log holds: its topics, and the stream schema imupipe recorded (if any)."""

    path: str
    format: str  # "mcap", "bag", "ros2"
    topics: dict[str, LogTopic]
    #: [(field, unit)] of the stream that was written (imupipe files only)
    recorded_schema: list[tuple[str, str]] | None = None
    complete: bool = True  # the build-time look saw every channel (summary or full scan)
    warnings: list[str] = field(default_factory=list)

    def imu_topics(self) -> list[LogTopic]:
        return [t for t in self.topics.values() if t.is_imu]

    def describe(self) -> str:
        if not self.topics:
            return "it has no topics"
        items = []
        for t in sorted(self.topics.values(), key=lambda t: t.topic):
            items.append(f"{t.topic or '(no topic)'} ({t.msgtype or 'no schema'})")
        more = "" if self.complete else ", and maybe more later in the file"
        return "its topics: " + ", ".join(items) + more

    def require_imu(self) -> None:
        if not self.imu_topics():
            raise NoImuData(f"{self.path} holds no IMU data ({self.describe()})")


def parse_schema_meta(text: str | None) -> list[tuple[str, str]] | None:
    if not text:
        return None
    try:
        items = json.loads(text)
        out = [(str(n), str(u)) for n, u in items]
    except (ValueError, TypeError):
        return None
    return out or None


_MSG_FIELD = re.compile(r"^\s*([A-Za-z0-9_/\[\]<=]+)\s+([A-Za-z_][A-Za-z0-9_]*)\s*$")


def same_definition(schema_text: str, msgtype: str) -> bool:
    """Whether a file's schema text for an ``imupipe_msgs`` type has our field names."""
    first = re.split(r"^={10,}\s*$", schema_text, maxsplit=1, flags=re.M)[0]

    def names(text: str) -> list[str]:
        out = []
        for line in text.splitlines():
            line = line.split("#", 1)[0]
            m = _MSG_FIELD.match(line)
            if m:
                out.append(m.group(2))
        return out

    return names(first) == names(msgs.msg_text(msgtype))


# ------------------------------------------------------------------------- params


class LogSourceParams(Params):
    path: FilePath = ParamField(description="the log (relative to the graph's folder)")
    imu_topic: str | None = ParamField(
        None,
        description="sensor_msgs/Imu topic: accel, gyro (and orientation -> dcm); default "
        "/imu/data_raw, else /imu/data, else the only Imu topic; '' reads none",
    )
    mag_topic: str | None = ParamField(
        None,
        description="sensor_msgs/MagneticField topic -> mag; default /imu/mag (or the "
        "'mag' topic next to an explicit imu_topic); '' reads none",
    )
    temp_topic: str | None = ParamField(
        None,
        description="sensor_msgs/Temperature topic -> temp; default /imu/temperature (or "
        "'temperature' next to imu_topic); '' reads none",
    )
    raw_topic: str | None = ParamField(
        None,
        description="imupipe_msgs/RawImu topic -> raw fields in lsb; default /imupipe/raw",
    )
    attitude_topic: str | None = ParamField(
        None,
        description="imupipe_msgs/Attitude topic -> dcm, angles, angles2; default "
        "/imupipe/attitude",
    )
    join: Literal["latest", "exact"] = ParamField(
        "latest",
        description="how other topics join the primary topic's rows: 'latest' holds each "
        "topic's most recent message (stamp <= the row's), 'exact' needs the same stamp",
    )
    max_age: float | None = ParamField(
        None,
        gt=0,
        description="join: latest: a held value older than this many seconds is missing",
    )
    reorder_window: float = ParamField(
        1.0,
        ge=0,
        description="seconds of header-stamp disorder put right within a topic; later "
        "messages are dropped (with a warning)",
    )
    units: dict[str, str] = ParamField(
        default_factory=dict,
        description="output unit per field, e.g. {accel: m/s^2}; default: the units "
        "recorded by imupipe, else g, deg/s, uT, degC",
    )
    log_time: bool | None = ParamField(
        None,
        description="emit the log (receive) time as field t_host_ns; default: when the "
        "stream had t_host_ns when it was written",
    )
    time: Literal["header", "log"] = ParamField(
        "header",
        description="which time becomes t_ns: 'header' (the header stamp) or 'log' (the "
        "log / receive time). Header stamps that are all 0, constant or running backwards "
        "fall back to the log time, with a warning naming the topic",
    )
    strict: bool = ParamField(
        False,
        description="any loss (damaged chunks, undecodable messages, a truncated file, "
        "dropped messages) or unusable header stamps is an error instead of a warning "
        "or a fallback",
    )


class LogSinkParams(Params):
    path: FilePath = ParamField(description="output file (written atomically)")
    fields: list[str] | None = ParamField(
        None, description="fields to write, in this order (default: every field that fits)"
    )
    frame_id: str | None = ParamField(
        None,
        description="header.frame_id; default: the frame_id of the input's messages (a log "
        "source records it per message type), else imu_link",
    )
    covariances: dict[str, list[float] | float] = ParamField(
        default_factory=dict,
        description="covariance fields to write, e.g. {linear_acceleration_covariance: [9 "
        "values], variance: 0.01}; default: those of the input's messages, else 0 "
        "(unknown) and -1 where a field is not provided",
    )


# ------------------------------------------------------------------------ reading


@dataclass(frozen=True)
class FieldRead:
    out: Field  # the emitted field (name, shape, unit, dtype)
    src_unit: str  # unit of the decoded value


@dataclass
class TopicRead:
    role: str
    topic: str
    msgtype: str
    ros_version: int
    fields: dict[str, FieldRead]  # out field name -> how


@dataclass
class ReadPlan:
    topics: list[TopicRead]  # the primary first
    schema: Schema
    log_time: bool  # emit t_host_ns from the primary's log time

    @property
    def primary(self) -> TopicRead:
        return self.topics[0]

    def topic_names(self) -> list[str]:
        return [t.topic for t in self.topics]


def _namespace(topic: str) -> str:
    return topic.rpartition("/")[0]


def _choose_topics(inv: LogInventory, p: LogSourceParams) -> dict[str, LogTopic]:
    chosen: dict[str, LogTopic] = {}
    explicit_imu = p.imu_topic not in (None, "")
    for role in ROLES:
        value = getattr(p, f"{role}_topic")
        want = ROLE_TYPES[role]
        param = f"{role}_topic"
        if value == "":
            continue
        if value is not None:
            t = inv.topics.get(value)
            if t is None:
                from imupipe.text import did_you_mean

                hint = did_you_mean(value, list(inv.topics))
                raise ParamError(
                    param,
                    f"{inv.path} has no topic {value!r}"
                    + (f" (did you mean {hint!r}?)" if hint else f" ({inv.describe()})"),
                )
            if t.msgtype != want:
                raise ParamError(
                    param, f"topic {value!r} in {inv.path} is a {t.msgtype}, not a {want}"
                )
            if not t.decodable:
                raise ParamError(param, f"topic {value!r} in {inv.path}: {t.reason}")
            chosen[role] = t
            continue
        candidates: list[str] = []
        if role in _SIBLINGS and explicit_imu:
            ns = _namespace(str(p.imu_topic))
            candidates = [f"{ns}/{s}" for s in _SIBLINGS[role]]
        else:
            candidates = list(_STANDARD[role])
        found = next(
            (
                inv.topics[c]
                for c in candidates
                if c in inv.topics and inv.topics[c].msgtype == want and inv.topics[c].is_imu
            ),
            None,
        )
        if found is None and not (role in _SIBLINGS and explicit_imu):
            of_type = [t for t in inv.topics.values() if t.msgtype == want and t.is_imu]
            if len(of_type) == 1:
                found = of_type[0]
            elif len(of_type) > 1 and role == "imu":
                names = ", ".join(sorted(t.topic for t in of_type))
                raise ParamError(
                    "imu_topic",
                    f"{inv.path} has several IMU topics ({names}); choose one with imu_topic",
                )
        if found is not None:
            chosen[role] = found
    return chosen


def _peek(t: LogTopic) -> rc.Decoded | None:
    if not t.sample or t.msgtype is None or t.ros_version is None:
        return None
    try:
        return rc.decode(t.topic, t.sample, ros_version=t.ros_version, msgtype=t.msgtype)
    except Exception:  # a broken first message: decide without the peek
        return None


def _offered(t: LogTopic) -> list[str]:
    """The fields a topic carries: what imupipe recorded, else the type's fields less
    what the first messages show to be absent (no orientation, unused raw fields)."""
    assert t.msgtype is not None
    spec = rc.spec_for(t.topic, t.msgtype)
    names = list(spec.fields)
    if t.recorded is not None:
        return [n for n in t.recorded if n in spec.fields]
    dec = _peek(t)
    if dec is None or not len(dec):
        return names
    return [n for n in names if not _absent(t, n, dec)]


def _absent(t: LogTopic, name: str, dec: rc.Decoded) -> bool:
    """Whether the first messages show ``name`` to be unused on topic ``t``."""
    v = dec.fields[name]
    if t.msgtype == RAW:
        return not np.any(v)  # absent raw fields are written as 0
    if t.msgtype == IMU:
        return bool(np.isnan(v).all())  # covariance[0] = -1: not provided
    if t.msgtype == ATT and name in ("angles", "angles2"):
        return bool(np.isnan(v).all() and not np.isnan(dec.fields["dcm"]).all())
    return False


#: Schema metadata key: per message type (Imu, MagneticField, Temperature), the
#: frame_id and covariances of the source's first message (what a log sink writes back)
META_MESSAGES = "ros_messages"


def message_extras(inv: LogInventory, plan: ReadPlan) -> dict[str, dict[str, Any]]:
    """``{msgtype: {"topic", "frame_id", covariance fields}}`` from the first message of
    each Imu / MagneticField / Temperature topic read (files imupipe did not write; an
    imupipe file's own frame_id and covariances are its sink's)."""
    out: dict[str, dict[str, Any]] = {}
    for tr in plan.topics:
        if tr.msgtype not in rc.COVARIANCES or tr.msgtype in out:
            continue
        t = inv.topics.get(tr.topic)
        if t is None or not t.sample:
            continue
        try:
            msg = _deserialize(t.sample[0], tr.msgtype, tr.ros_version)
        except Exception:  # a broken first message: nothing to carry over
            continue
        info: dict[str, Any] = {"topic": tr.topic, "frame_id": str(msg.header.frame_id)}
        for name in rc.COVARIANCES[tr.msgtype]:
            v = getattr(msg, name)
            info[name] = float(v) if np.ndim(v) == 0 else [float(x) for x in np.ravel(v)]
        out[tr.msgtype] = info
    return out


def _deserialize(data: bytes, msgtype: str, ros_version: int) -> Any:
    from rosbags.typesys import Stores, get_typestore

    if ros_version == 1:
        return get_typestore(Stores.ROS1_NOETIC).deserialize_ros1(data, msgtype)
    return get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(data, msgtype)


def sink_extras(schema: Schema, params: LogSinkParams) -> dict[str, dict[str, Any]]:
    """Per message type, the ``frame_id`` and ``covariances`` a log sink encodes with:
    its parameters first, then the input's metadata (:data:`META_MESSAGES`)."""
    recorded = schema.metadata.get(META_MESSAGES) or {}
    out: dict[str, dict[str, Any]] = {}
    for msgtype, names in rc.COVARIANCES.items():
        rec = recorded.get(msgtype, {})
        cov = {n: rec[n] for n in names if n in rec}
        cov.update({n: v for n, v in params.covariances.items() if n in names})
        frame = params.frame_id or rec.get("frame_id") or rc.DEFAULT_FRAME_ID
        out[msgtype] = {"frame_id": frame, "covariances": cov or None}
    return out


def plan_read(inv: LogInventory, p: LogSourceParams) -> ReadPlan:
    """Decide the topics to read and the stream schema (build time): which topic plays
    which role, which topic provides each field and in which unit, and the field order."""
    inv.require_imu()
    _check_units(p)
    chosen = _choose_topics(inv, p)
    if not chosen:
        raise NoImuData(
            f"{inv.path}: none of its IMU topics ({', '.join(t.topic for t in inv.imu_topics())}) "
            "is selected by the *_topic parameters"
        )
    recorded_units = dict(inv.recorded_schema or [])
    provider = _providers(chosen)
    reads: dict[str, dict[str, FieldRead]] = {role: {} for role in chosen}
    for fname, role in provider.items():
        reads[role][fname] = _field_read(fname, chosen[role], p, recorded_units)
    for fname in p.units:
        if fname in provider and reads[provider[fname]][fname].src_unit == "lsb":
            raise ParamError(
                "units", f"units: {fname} is read in lsb from {chosen[provider[fname]].topic}"
            )
    used = [role for role in chosen if reads[role]]
    if not used:
        raise NoImuData(f"{inv.path}: the selected topics carry no IMU fields")
    primary = next(role for role in _PRIMARY_ORDER if role in used)
    order = [primary, *(r for r in _PRIMARY_ORDER if r in used and r != primary)]
    topics = [
        TopicRead(
            role,
            chosen[role].topic,
            str(chosen[role].msgtype),
            int(chosen[role].ros_version or 2),
            reads[role],
        )
        for role in order
    ]
    log_time = p.log_time if p.log_time is not None else "t_host_ns" in recorded_units
    schema = _stream_schema(inv, topics, recorded_units, bool(log_time))
    return ReadPlan(topics, schema, bool(log_time))


def _check_units(p: LogSourceParams) -> None:
    """``units:`` names fields with physical units, each in a unit it converts to."""
    for name, unit in p.units.items():
        if name not in DEFAULT_UNITS:
            raise ParamError(
                "units", f"units: {name!r} is not a field with physical units in a log"
            )
        if unit != DEFAULT_UNITS[name] and not rc.convertible(name, unit):
            allowed = ", ".join(u for u in CANONICAL_FIELDS[name][1] if rc.convertible(name, u))
            raise ParamError("units", f"units: {name} cannot be in {unit!r} (use {allowed})")


def _providers(chosen: dict[str, LogTopic]) -> dict[str, str]:
    """field -> the role whose topic provides it (the first role of ``_PROVIDERS``)."""
    offered = {role: _offered(t) for role, t in chosen.items()}
    provider: dict[str, str] = {}
    for fname, roles in _PROVIDERS.items():
        role = next((r for r in roles if r in chosen and fname in offered[r]), None)
        if role is not None:
            provider[fname] = role
    return provider


def _field_read(
    fname: str, t: LogTopic, p: LogSourceParams, recorded_units: dict[str, str]
) -> FieldRead:
    """How field ``fname`` is read from topic ``t``: the unit in the message and the unit
    of the stream (``units:``, else the one imupipe recorded, else the default)."""
    assert t.msgtype is not None
    src_unit = rc.spec_for(t.topic, t.msgtype).fields[fname]
    if src_unit == "lsb":
        return FieldRead(canonical_field(fname, "lsb"), src_unit)
    if fname == "t_device_ms":
        unit = recorded_units.get("t_device_ms", "ms")
        return FieldRead(Field("t_device_ms", (), unit, INT), src_unit)
    unit = p.units.get(fname)
    if unit is None:
        rec = recorded_units.get(fname)
        unit = rec if rec is not None and rc.convertible(fname, rec) else DEFAULT_UNITS[fname]
    return FieldRead(canonical_field(fname, unit).with_unit(unit, FLOAT), src_unit)


def _stream_schema(
    inv: LogInventory, topics: list[TopicRead], recorded_units: dict[str, str], log_time: bool
) -> Schema:
    """The stream's fields, in the order imupipe recorded (else the canonical order)."""
    fields = {fr.out.name: fr.out for t in topics for fr in t.fields.values()}
    if log_time:
        fields["t_host_ns"] = Field("t_host_ns", (), recorded_units.get("t_host_ns", "ns"), INT)
    rank = {n: i for i, (n, _) in enumerate(inv.recorded_schema or [])}
    canon = {n: len(rank) + i for i, n in enumerate(CANONICAL_ORDER)}
    names = sorted(fields, key=lambda n: (rank.get(n, canon.get(n, 10**6)), n))
    return Schema(
        tuple(fields[n] for n in names),
        {"source": inv.path, "topics": [t.topic for t in topics]},
    )


def stamp_problem(t: np.ndarray) -> str | None:
    """What is wrong with a topic's first header stamps (None: they look like a clock).

    All zero (simulated or hard-coded publishers), constant (a stamp set once), or
    running backwards (more steps back than forward)."""
    t = np.asarray(t, np.int64)
    if not len(t):
        return None
    if not t.any():
        return f"are all 0 (the first {len(t)} messages)"
    if len(t) >= 3 and (t == t[0]).all():
        return f"are all the same ({int(t[0])} ns, the first {len(t)} messages)"
    if len(t) >= 3:
        d = np.diff(t)
        back, fwd = int((d < 0).sum()), int((d > 0).sum())
        if back > fwd:
            return f"run backwards ({back} of {len(d)} steps go back)"
    return None


@dataclass
class _Part:
    """Messages of one topic, sorted by stamp: stamps, log times, columns, presence."""

    t: np.ndarray
    log: np.ndarray
    cols: dict[str, np.ndarray]
    ok: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def take(self, sel: Any) -> _Part:
        return _Part(
            self.t[sel],
            self.log[sel],
            {k: v[sel] for k, v in self.cols.items()},
            {k: v[sel] for k, v in self.ok.items()},
        )

    @staticmethod
    def cat(parts: Sequence[_Part]) -> _Part:
        parts = [p for p in parts if len(p)]
        if len(parts) == 1:
            return parts[0]
        first = parts[0]
        return _Part(
            np.concatenate([p.t for p in parts]),
            np.concatenate([p.log for p in parts]),
            {k: np.concatenate([p.cols[k] for p in parts]) for k in first.cols},
            {k: np.concatenate([p.ok[k] for p in parts]) for k in first.ok},
        )


def _joined_runs(blocks: list[tuple[np.ndarray, Any]]) -> Iterator[tuple[np.ndarray, Any]]:
    """Consecutive runs of the same payload layout joined: one decode call each."""
    group: list[tuple[np.ndarray, Any]] = []

    def key(payloads: Any) -> int | None:
        return payloads.shape[1] if isinstance(payloads, np.ndarray) else None

    def joined() -> tuple[np.ndarray, Any]:
        times = np.concatenate([t for t, _ in group])
        if key(group[0][1]) is None:
            return times, [d for _, ds in group for d in ds]
        return times, np.concatenate([d for _, d in group])

    for block in blocks:
        if group and key(block[1]) != key(group[-1][1]):
            yield joined()
            group = []
        group.append(block)
    if group:
        yield joined()


def _sorted(t: np.ndarray) -> bool:
    return t.shape[0] < 2 or bool((t[1:] >= t[:-1]).all())


class StreamMerger:
    """Decode raw messages of the planned topics and join them into batches of rows.

    Feed ``(topic, log_time_ns, payload)`` in file order with :meth:`add`; iterate
    :meth:`ready` after each feed and :meth:`finish` at the end. Memory is bounded:
    each topic is decoded every ``batch_size`` messages, and rows are released once
    every topic has reached ``reorder_window`` past them (or a topic queue exceeds
    :data:`MAX_QUEUE` messages, when the merge goes on with what has arrived).
    """

    def __init__(
        self,
        plan: ReadPlan,
        *,
        batch_size: int,
        join: str = "latest",
        max_age_s: float | None = None,
        reorder_window_s: float = 1.0,
        logger: logging.Logger | None = None,
        max_queue: int = MAX_QUEUE,
        time: str = "header",
        strict: bool = False,
    ):
        self.plan = plan
        self.time = time  # "header" or "log": what becomes t_ns
        #: any loss, or unusable stamps, is an error (``--strict``); losses are raised by
        #: :meth:`report`, stamps at once
        self.strict = strict
        self._stamps_checked: set[str] = set()
        self.batch_size = batch_size
        self.join = join
        self.max_age = None if max_age_s is None else round(max_age_s * 1e9)
        self.window = round(reorder_window_s * 1e9)
        self.log = logger or log
        self.max_queue = max(int(max_queue), 2)
        self.by_topic = {t.topic: t for t in plan.topics}
        self._raw: dict[str, tuple[list[int], list[bytes]]] = {
            t.topic: ([], []) for t in plan.topics
        }
        # (log times, payloads) runs from add_block, per topic, in arrival order
        self._blocks: dict[str, list[tuple[np.ndarray, Any]]] = {t.topic: [] for t in plan.topics}
        self._n_raw = 0
        self._queue: dict[str, _Part | None] = {t.topic: None for t in plan.topics}
        self._hold: dict[str, _Part | None] = {t.topic: None for t in plan.topics}
        self._max_seen: dict[str, int | None] = {t.topic: None for t in plan.topics}
        self._released = _NEG
        self._forced = False
        self.late = 0
        self.cut = 0
        self.rows = 0
        self.messages = {t.topic: 0 for t in plan.topics}
        #: lost data (damaged chunks): per topic, (first, last) log times of the loss
        self._lost: dict[str, list[tuple[int, int]]] = {t.topic: [] for t in plan.topics}
        self.losses: list[tuple[tuple[str, ...], int | None, int | None, str]] = []
        self.undecodable = 0
        self._last_log = _NEG
        self.truncation: str | None = None  # what the reader said about a cut file

    # -- losses

    def lose(
        self,
        topics: Iterable[str] | None,
        start: int | None,
        end: int | None,
        reason: str = "damaged",
    ) -> None:
        """Messages of ``topics`` (None: unknown, so every topic) with log times in
        ``[start, end]`` were lost (unknown times: at this point of the file). A row
        after the loss never takes a value of those topics from before it."""
        names = [t for t in (topics if topics is not None else self.by_topic) if t in self._lost]
        if topics is not None and not names:
            return  # a topic we do not read
        self._decode_pending()  # what arrived before the loss is placed first
        a = self._last_log if start is None else int(start)
        b = a if end is None else int(end)
        for t in names:
            self._lost[t].append((a, b))
        self.losses.append((tuple(names), start, end, reason))

    def _stale(self, topic: str, sample_log: np.ndarray, row_log: np.ndarray) -> np.ndarray:
        """Rows whose joined sample of ``topic`` is older than a loss the row is after."""
        bad = np.zeros(row_log.shape[0], bool)
        for a, b in self._lost[topic]:
            bad |= (row_log >= a) & (sample_log <= b)
        return bad

    # -- input

    def add(self, topic: str, log_time: int, payload: bytes) -> bool:
        """Queue one message; True when a decode round is due (call :meth:`ready`)."""
        times, datas = self._raw[topic]
        times.append(log_time)
        datas.append(payload)
        self._n_raw += 1
        return self._n_raw >= self.batch_size

    def appenders(self, topic: str) -> tuple[Any, Any]:
        """``(times.append, payloads.append)`` for ``topic``: the fast way to feed
        messages (call :meth:`ready` every ``batch_size`` messages)."""
        times, datas = self._raw[topic]
        return times.append, datas.append

    def add_block(self, topic: str, log_times: np.ndarray, payloads: Any) -> bool:
        """Queue a run of messages at once: their log times and payloads (an (n, size)
        uint8 array or a list of bytes). True when a decode round is due."""
        self._blocks[topic].append((log_times, payloads))
        self._n_raw += len(log_times)
        return self._n_raw >= self.batch_size

    def _decode_pending(self) -> None:
        for topic, (times, datas) in self._raw.items():
            blocks = self._blocks[topic]
            if not datas and not blocks:
                continue
            tr = self.by_topic[topic]
            parts = [self._decode(tr, t, d) for t, d in _joined_runs(blocks)]
            if datas:
                parts.append(self._decode(tr, times, datas))
            part = _Part.cat(parts)
            times.clear()
            datas.clear()
            blocks.clear()
            if len(part):
                self._last_log = max(self._last_log, int(part.log.max()))
            self.messages[topic] += len(part)
            if self.time == "header" and topic not in self._stamps_checked and len(part):
                self._stamps_checked.add(topic)
                problem = stamp_problem(part.t)
                if problem is not None:
                    self._fall_back_to_log_time(topic, problem)
            if self.time == "log":
                part = _Part(part.log, part.log, part.cols, part.ok)
            if self._released != _NEG:
                fresh = part.t > self._released
                if not fresh.all():
                    self.late += int((~fresh).sum())
                    part = part.take(fresh)
            if not len(part):
                continue
            hi = int(part.t.max())
            seen = self._max_seen[topic]
            self._max_seen[topic] = hi if seen is None else max(seen, hi)
            q = self._queue[topic]
            if q is not None and len(q):
                part = _Part.cat([q, part])
            if not _sorted(part.t):
                part = part.take(np.argsort(part.t, kind="stable"))
            self._queue[topic] = part
        self._n_raw = 0

    def _fall_back_to_log_time(self, topic: str, problem: str) -> None:
        """Every topic of the stream takes the log time as t_ns from now on (one clock
        for the join); what is queued already is re-keyed."""
        text = f"{topic}: the header stamps {problem}"
        if self.strict:
            raise DataError(f"{text} (strict: not falling back to the log time)")
        self.log.warning("%s; t_ns is the log (receive) time instead", text)
        self.time = "log"
        for name, q in self._queue.items():
            if q is not None and len(q):
                q = _Part(q.log, q.log, q.cols, q.ok)
                if not _sorted(q.t):
                    q = q.take(np.argsort(q.t, kind="stable"))
                self._queue[name] = q
                self._max_seen[name] = int(q.t.max())

    def _decode(self, tr: TopicRead, times: Any, datas: Any) -> _Part:
        try:
            dec = rc.decode_msgtype(
                tr.msgtype, datas, ros_version=tr.ros_version, fields=tuple(tr.fields)
            )
        except (ValueError, IndexError, KeyError, TypeError, OverflowError):
            # some payload does not decode: drop those messages, one by one, and count
            # them as lost (never decoded into values)
            times, datas = self._decodable(tr, times, datas)
            dec = rc.decode_msgtype(
                tr.msgtype, datas, ros_version=tr.ros_version, fields=tuple(tr.fields)
            )
        n = len(dec)
        cols: dict[str, np.ndarray] = {}
        ok: dict[str, np.ndarray] = {}
        for name, fr in tr.fields.items():
            v = dec.fields[name]
            f = fr.out
            if f.dtype == INT:
                v = v.astype(np.int64)
                ok[name] = np.ones(n, bool)
            else:
                if fr.src_unit != f.unit:
                    v = rc.convert_units(v, name, fr.src_unit, f.unit)
                else:
                    v = np.asarray(v, np.float64)
                flat = v.reshape(n, -1)
                ok[name] = ~np.isnan(flat).all(axis=1)
            cols[name] = v.reshape(n, *f.shape)
        return _Part(
            np.asarray(dec.t_ns, np.int64), np.asarray(times, np.int64).reshape(n), cols, ok
        )

    def _decodable(self, tr: TopicRead, times: Any, datas: Any) -> tuple[list[int], list]:
        keep_t: list[int] = []
        keep_d: list = []
        for t, d in zip(np.asarray(times).tolist(), rc.as_payload_list(datas), strict=True):
            try:
                rc.decode_msgtype(tr.msgtype, [d], ros_version=tr.ros_version)
            except (ValueError, IndexError, KeyError, TypeError, OverflowError):
                self.undecodable += 1
                self._lost[tr.topic].append((int(t), int(t)))
                self.losses.append(((tr.topic,), int(t), int(t), "undecodable message"))
                continue
            keep_t.append(int(t))
            keep_d.append(d)
        return keep_t, keep_d

    # -- output

    def _bound(self) -> int:
        b = _POS
        for topic in self._queue:
            seen = self._max_seen[topic]
            if seen is None:
                b = _NEG
                break
            b = min(b, seen - self.window)
        for topic, q in self._queue.items():
            if q is not None and len(q) > self.max_queue:
                forced = int(q.t[len(q) - self.max_queue // 2])
                if forced > b:
                    b = forced
                    if not self._forced:
                        self._forced = True
                        lagging = [
                            t for t, s in self._max_seen.items() if s is None or s - self.window < b
                        ]
                        self.log.warning(
                            "%s lag%s far behind %s in the file; merging with what has arrived",
                            ", ".join(lagging) or "some topics",
                            "s" if len(lagging) == 1 else "",
                            topic,
                        )
        return max(_NEG, min(b, _POS))

    def ready(self) -> Iterator[Batch]:
        """Rows that are final now (call after :meth:`add` returned True)."""
        self._decode_pending()
        b = self._bound()
        if b > self._released:
            yield from self._emit(b)

    def finish(self, truncated: bool = False) -> Iterator[Batch]:
        """Everything that is left; for a truncated file, only rows whose other topics
        were not cut off (a clean prefix)."""
        self._decode_pending()
        b = _POS
        if truncated:
            seen = [s for t, s in self._max_seen.items() if t != self.plan.primary.topic]
            seen = [s for s in seen if s is not None]
            if seen:
                b = min(seen)
        yield from self._emit(b)
        q = self._queue[self.plan.primary.topic]
        if q is not None and len(q):
            self.cut = len(q)
            self._queue[self.plan.primary.topic] = None

    def _emit(self, b: int) -> Iterator[Batch]:
        primary = self.plan.primary
        q = self._queue[primary.topic]
        rows = None
        if q is not None and len(q):
            k = int(np.searchsorted(q.t, b, "right"))
            rows, self._queue[primary.topic] = q.take(slice(0, k)), q.take(slice(k, None))
        columns: dict[str, np.ndarray] = {}
        present: dict[str, np.ndarray] = {}
        if rows is not None and len(rows):
            columns.update(rows.cols)
            present.update(rows.ok)
        for tr in self.plan.topics[1:]:
            sq = self._queue[tr.topic]
            head = None
            if sq is not None and len(sq):
                j = int(np.searchsorted(sq.t, b, "right"))
                head, self._queue[tr.topic] = sq.take(slice(0, j)), sq.take(slice(j, None))
            parts = [p for p in (self._hold[tr.topic], head) if p is not None and len(p)]
            s = _Part.cat(parts) if parts else None
            if rows is not None and len(rows):
                self._join(rows, s, tr, columns, present)
            if s is not None and len(s):
                self._hold[tr.topic] = s.take(slice(len(s) - 1, None))
        self._released = max(self._released, b)
        if rows is None or not len(rows):
            return
        if self.plan.log_time:
            columns["t_host_ns"] = rows.log
        names = self.plan.schema.names
        n = len(rows)
        for name in names:
            f = self.plan.schema[name]
            m = present.get(name)
            if m is not None and not m.all():
                col = columns[name].copy()
                col[~m] = np.nan if f.dtype == FLOAT else 0
                columns[name] = col
        batch = Batch(
            rows.t,
            {name: columns[name] for name in names},
            {k: v for k, v in present.items() if k in columns and not v.all()},
        )
        self.rows += n
        for start in range(0, n, self.batch_size):
            yield batch.slice(start, start + self.batch_size) if n > self.batch_size else batch

    def _join(
        self,
        rows: _Part,
        s: _Part | None,
        tr: TopicRead,
        columns: dict[str, np.ndarray],
        present: dict[str, np.ndarray],
    ) -> None:
        n = len(rows)
        if s is None or not len(s):
            for name, fr in tr.fields.items():
                f = fr.out
                fill = np.nan if f.dtype == FLOAT else 0
                columns[name] = np.full((n, *f.shape), fill, f.dtype)
                present[name] = np.zeros(n, bool)
            return
        idx = np.searchsorted(s.t, rows.t, "right") - 1
        hit = idx >= 0
        safe = np.where(hit, idx, 0)
        if self.join == "exact":
            hit &= s.t[safe] == rows.t
        elif self.max_age is not None:
            hit &= rows.t - s.t[safe] <= self.max_age
        if self._lost[tr.topic]:
            hit &= ~self._stale(tr.topic, s.log[safe], rows.log)
        for name in tr.fields:
            columns[name] = s.cols[name][safe]
            present[name] = hit & s.ok[name][safe]

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rows": self.rows}
        out["messages"] = dict(self.messages)
        if self.late:
            out["late_dropped"] = self.late
        if self.cut:
            out["cut_rows_dropped"] = self.cut
        if self.losses:
            out["damaged_dropped"] = len(self.losses)
        return out

    def loss_text(self) -> list[str]:
        """One sentence per kind of loss: which topics, which time range."""
        out = []
        if self.losses:
            by_topics: dict[tuple[str, ...], list] = {}
            for topics, a, b, reason in self.losses:
                by_topics.setdefault(topics, []).append((a, b, reason))
            for topics, items in by_topics.items():
                known = [(a, b) for a, b, _ in items if a is not None and b is not None]
                counts: dict[str, int] = {}
                for _, _, r in items:
                    counts[r] = counts.get(r, 0) + 1
                reasons = [f"{k} x {r}" for r, k in sorted(counts.items())]
                when = (
                    f"log times {min(a for a, _ in known)} .. {max(b for _, b in known)} ns"
                    f" ({(max(b for _, b in known) - min(a for a, _ in known)) / 1e9:.3f} s)"
                    if known
                    else "an unknown time range"
                )
                if len(known) < len(items) and known:
                    when += " and an unknown range"
                out.append(
                    f"dropped damaged data ({', '.join(reasons)}): "
                    f"{', '.join(topics) or 'no topic read'} lost "
                    f"over {when}; their fields are missing (not carried over) in the rows "
                    "after the loss until a new message arrives"
                )
        return out

    def report(self) -> None:
        """Log what was dropped (call once at the end); with :attr:`strict`, any loss
        is a :class:`DataError` (so that nothing is written)."""
        for text in self.loss_text():
            self.log.warning("%s", text)
        if self.late:
            self.log.warning(
                "%d message%s arrived more than reorder_window (%g s) out of stamp order "
                "and were dropped",
                self.late,
                "" if self.late == 1 else "s",
                self.window / 1e9,
            )
        if self.cut:
            self.log.warning(
                "dropped the last %d sample%s of %s: the file ends before their other "
                "topics' messages",
                self.cut,
                "" if self.cut == 1 else "s",
                self.plan.primary.topic,
            )
        if self.strict:
            what = []
            if self.losses:
                what.append(f"{len(self.losses)} damaged chunk(s) or message(s)")
            if self.truncation:
                what.append("a truncated file")
            if self.late:
                what.append(f"{self.late} out-of-order message(s)")
            if self.cut:
                what.append(f"{self.cut} sample(s) cut at the end")
            if what:
                raise DataError(f"--strict: data was lost ({', '.join(what)}); nothing written")


def merge_messages(
    messages: Iterable[tuple[str, int, bytes]],
    merger: StreamMerger,
    truncated: Any = None,
) -> Iterator[Batch]:
    """Run ``messages`` through ``merger``; ``truncated()`` is asked at the end."""
    add = merger.add
    for topic, log_time, payload in messages:
        if add(topic, log_time, payload):
            yield from merger.ready()
    yield from merger.finish(bool(truncated()) if callable(truncated) else bool(truncated))
    merger.report()


# ------------------------------------------------------------------------ writing


@dataclass
class WritePlan:
    schema: Schema  # the fields written (after ``fields:``)
    topics: dict[str, tuple[str, ...]]  # topic -> fields
    units: dict[str, str]
    log_field: str | None  # "t_host_ns" when present

    def schema_json(self) -> str:
        return json.dumps([[f.name, f.unit] for f in self.schema.fields])

    def channel_metadata(self, topic: str) -> dict[str, str]:
        return {META_SCHEMA: self.schema_json(), META_FIELDS: ",".join(self.topics[topic])}

    def topics_json(self) -> str:
        return json.dumps({t: list(f) for t, f in self.topics.items()})


def plan_write(schema: Schema, fields: list[str] | None, logger: logging.Logger) -> WritePlan:
    """Which topics a stream is written to (interfaces.md §5); raises SchemaMismatch for
    ``fields:`` that are missing or cannot be written, warns about skipped fields."""
    if fields is not None:
        missing = [f for f in fields if f not in schema]
        if missing:
            raise SchemaMismatch(
                f"fields {missing} are not in its input (it has: {', '.join(schema.names)})",
                param="fields",
            )
        schema = schema.select(fields)
    units = {f.name: f.unit for f in schema.fields}
    for f in schema.fields:
        if f.name in CANONICAL_FIELDS and f.shape != CANONICAL_FIELDS[f.name][0]:
            raise SchemaMismatch(f"field '{f.name}' has shape {f.shape}", field=f.name)
    topics, skipped = rc.plan_topics(units)
    log_field = "t_host_ns" if "t_host_ns" in units else None
    skipped = tuple(s for s in skipped if s != log_field)
    if skipped:
        why = []
        for name in skipped:
            u = units[name]
            if name == "t_device_ms":
                why.append(f"{name} (goes to /imupipe/raw, which only raw lsb fields fill)")
            elif name in rc.ROS_UNITS:
                why.append(f"{name} [{u}] (not convertible to {rc.ROS_UNITS[name]})")
            else:
                why.append(f"{name} [{u}] (no topic carries it)")
        text = "; ".join(why)
        if fields is not None:
            raise SchemaMismatch(f"cannot write {text}", field=skipped[0], param="fields")
        logger.warning("these fields are not written: %s", text)
    if not topics:
        have = ", ".join(schema.names) or "no fields"
        raise SchemaMismatch(f"none of the fields of its input can be written (it has: {have})")
    schema = schema.select([n for n in schema.names if n not in skipped])
    return WritePlan(schema, topics, units, log_field)


def encode_fields(batch: Batch, plan: WritePlan) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The field arrays to encode (missing values -> NaN, or 0 in raw fields) and the
    log times (``t_host_ns`` where present, else ``t_ns``)."""
    out: dict[str, np.ndarray] = {}
    for f in plan.schema.fields:
        if f.name == plan.log_field:
            continue
        col = batch.columns[f.name]
        m = batch.present.get(f.name)
        if m is not None and not m.all():
            col = col.astype(np.float64 if f.unit != "lsb" else col.dtype, copy=True)
            col[~m] = np.nan if f.unit != "lsb" else 0
        out[f.name] = col
    t = batch.t_ns
    if plan.log_field is None:
        return out, t
    host = np.asarray(batch.columns[plan.log_field]).astype(np.int64)
    m = batch.present.get(plan.log_field)
    if m is not None:
        host = np.where(m, host, t)
    return out, host
