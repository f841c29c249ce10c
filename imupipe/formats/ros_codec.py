"""Vectorised ROS message codecs for the imupipe MCAP / ROS bag layout (interfaces.md §5).

A batch of n messages of one type with one ``frame_id`` has a fixed byte layout, so it
is one numpy structured array of shape (n,) whose rows *are* the serialized messages:
encoding fills columns, decoding is one ``np.frombuffer``. Both ROS 2 CDR (little
endian, with the 4-byte encapsulation header and XCDR1 alignment) and ROS 1
serialisation (packed, ``uint32 seq`` in the header) are supported. Layouts are derived
from rosbags' type definitions, and the output is byte-identical to rosbags'
``serialize_cdr`` / ``serialize_ros1`` (tested).

The topic layout is the :data:`TOPICS` registry:

================== ============================= =========================================
topic              type                          imupipe fields (unit in the message)
================== ============================= =========================================
/imu/data_raw      sensor_msgs/msg/Imu           accel (m/s^2), gyro (rad/s);
                                                 orientation_covariance[0] = -1
/imu/data          sensor_msgs/msg/Imu           accel (m/s^2), gyro (rad/s),
                                                 dcm (as orientation quaternion, ENU world)
/imu/mag           sensor_msgs/msg/MagneticField mag (T)
/imu/temperature   sensor_msgs/msg/Temperature   temp (degC)
/imupipe/raw       imupipe_msgs/msg/RawImu       accel, gyro, mag, mag_ref, temp (lsb,
                                                 int16), t_device_ms (uint32)
/imupipe/attitude  imupipe_msgs/msg/Attitude     dcm (row-major [9]), angles, angles2 (deg)
================== ============================= =========================================

Conventions:

- ``header.stamp`` = ``t_ns`` (``sec = t_ns // 1e9``, ``nanosec = t_ns % 1e9``).
- ``sensor_msgs/Imu``: an estimate that is not available has element 0 of its
  covariance set to -1 (REP-145) and zeros as value: orientation on ``/imu/data_raw``,
  and on ``/imu/data`` for samples whose DCM is NaN (not initialised yet); accel/gyro
  when the field is not in physical units. Decoding turns such rows into NaN. All other
  covariances are 0 ("unknown").
- Orientation: the imupipe DCM maps NWU world vectors to body (v_body = DCM v_NWU);
  the ROS quaternion rotates body vectors into the ENU world (REP-103). With
  v_NWU = P v_ENU, P = [[0,1,0],[-1,0,0],[0,0,1]]: R_ENU<-body = P^T DCM^T. The body
  frame is unchanged. Quaternions are normalised with w >= 0.
- ``imupipe_msgs/Attitude``: fields the producer did not compute are NaN.
- ``imupipe_msgs/RawImu``: raw fields that are absent are written as 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache, lru_cache
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype

from imupipe.algorithm import quaternion
from imupipe.formats import msgs
from imupipe.pipeline import units
from imupipe.pipeline.units import STANDARD_GRAVITY

__all__ = [
    "ROS_UNITS",
    "STANDARD_GRAVITY",
    "TOPICS",
    "Decoded",
    "Layout",
    "TopicSpec",
    "as_payload_list",
    "as_payload_matrix",
    "convert_units",
    "dcm_nwu_to_quat_enu",
    "decode",
    "decode_msgtype",
    "encode",
    "encode_msgtype",
    "layout",
    "plan_topics",
    "quat_enu_to_dcm_nwu",
    "spec_for",
]


IMU = "sensor_msgs/msg/Imu"
MAG = "sensor_msgs/msg/MagneticField"
TEMP = "sensor_msgs/msg/Temperature"
RAW = "imupipe_msgs/msg/RawImu"
ATT = "imupipe_msgs/msg/Attitude"

DEFAULT_FRAME_ID = "imu_link"

# --------------------------------------------------------------------------- units

#: The unit each field has inside the standard ROS messages.
ROS_UNITS: dict[str, str] = {
    "accel": "m/s^2",
    "gyro": "rad/s",
    "mag": "T",
    "temp": "degC",
    "dcm": "1",
    "angles": "deg",
    "angles2": "deg",
}

RAW_FIELDS = ("accel", "gyro", "mag", "mag_ref", "temp")


def convertible(field_name: str, unit: str) -> bool:
    """Whether ``field_name`` in ``unit`` can be converted to its ROS unit."""
    ros = ROS_UNITS.get(field_name)
    return ros is not None and (unit == ros or units.can_convert(unit, ros))


def convert_units(values: Any, field_name: str, from_unit: str, to_unit: str) -> np.ndarray:
    """Convert ``values`` of ``field_name`` between units (float64 result), with
    :func:`imupipe.pipeline.units.convert` (exact up to one rounding each way)."""
    if from_unit == to_unit:
        return np.asarray(values, dtype=np.float64)
    if not (convertible(field_name, from_unit) and convertible(field_name, to_unit)):
        known = units.units_like(ROS_UNITS[field_name]) if field_name in ROS_UNITS else []
        raise ValueError(
            f"cannot convert field {field_name!r} from {from_unit!r} to {to_unit!r}"
            f" (known units: {', '.join(known) or 'none'})"
        )
    return units.convert(values, from_unit, to_unit)


# --------------------------------------------------------------------- orientation

# The maths is imupipe.algorithm.quaternion's; ROS orders a quaternion x, y, z, w.
_XYZW = [1, 2, 3, 0]
_WXYZ = [3, 0, 1, 2]


def dcm_nwu_to_quat_enu(dcm: Any) -> np.ndarray:
    """imupipe DCMs (n,3,3) (v_body = DCM v_NWU) -> ROS orientation quaternions (n,4)
    x, y, z, w with w >= 0, rotating body vectors into the ENU world (REP-103). Rows with
    a non-finite DCM give NaN."""
    d = np.asarray(dcm, dtype=np.float64).reshape(-1, 3, 3)
    return quaternion.quat_enu_from_dcm_nwu(d)[:, _XYZW]


def quat_enu_to_dcm_nwu(quat: Any) -> np.ndarray:
    """ROS orientation quaternions (n,4) x,y,z,w (body -> ENU) -> imupipe DCMs (n,3,3)."""
    q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
    return quaternion.dcm_nwu_from_quat_enu(q[:, _WXYZ])


def quat_to_matrix(quat: Any) -> np.ndarray:
    """ROS quaternions (n,4) x,y,z,w (normalised here) -> rotation matrices (n,3,3)."""
    q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
    return quaternion.rotmat_from_quat(q[:, _WXYZ])


# ------------------------------------------------------------------------ layouts

_PRIMITIVES: dict[str, str] = {
    "bool": "u1",
    "byte": "u1",
    "char": "u1",
    "uint8": "u1",
    "int8": "i1",
    "uint16": "<u2",
    "int16": "<i2",
    "uint32": "<u4",
    "int32": "<i4",
    "uint64": "<u8",
    "int64": "<i8",
    "float32": "<f4",
    "float64": "<f8",
}

_STRLEN = "#len"  # suffix of the length column of a string field


@dataclass(frozen=True)
class Layout:
    """The fixed byte layout of one message type with given string values.

    ``dtype`` is a structured dtype whose itemsize is the serialized message size;
    its field names are dotted paths (``header.stamp.sec``, ``angular_velocity`` (3,),
    ``orientation_covariance`` (9,)). Consecutive primitives of one sub-message with
    the same type are merged into one vector column (``orientation`` = x,y,z,w).
    """

    msgtype: str
    ros_version: int
    strings: tuple[tuple[str, bytes], ...]
    dtype: np.dtype
    #: offset of the first string's uint32 length field (decoders group by its value)
    strlen_offset: int | None
    #: leaf path -> (column, index in the column or None)
    leaves: dict[str, tuple[str, int | None]] = field(repr=False)

    @property
    def size(self) -> int:
        return self.dtype.itemsize


def _walk(store, msgtype: str, prefix: str, out: list) -> None:
    """Flatten ``msgtype`` into (path, kind, numpy format, count) leaves."""
    _consts, fields = store.fielddefs[msgtype]
    for name, desc in fields:
        if name == "structure_needs_at_least_one_member":
            continue
        path = f"{prefix}{name}"
        node, args = desc[0], desc[1]
        if node == Nodetype.BASE:
            typ = args[0]
            if typ == "string":
                out.append((path, "string", None, 1))
            elif typ in _PRIMITIVES:
                out.append((path, "prim", _PRIMITIVES[typ], 1))
            else:
                raise TypeError(f"{msgtype}: unsupported field type {typ!r}")
        elif node == Nodetype.NAME:
            _walk(store, args, f"{path}.", out)
        elif node == Nodetype.ARRAY:
            (subnode, subargs), count = args
            if subnode != Nodetype.BASE or subargs[0] not in _PRIMITIVES:
                raise TypeError(f"{msgtype}: unsupported array field {name!r}")
            out.append((path, "prim", _PRIMITIVES[subargs[0]], count))
        else:
            raise TypeError(f"{msgtype}: variable-length field {name!r} has no fixed layout")


@cache
def _leaves(msgtype: str, ros_version: int) -> tuple:
    out: list = []
    _walk(msgs.typestore(ros_version), msgtype, "", out)
    return tuple(out)


@lru_cache(maxsize=512)
def layout(msgtype: str, ros_version: int = 2, frame_id: str | bytes = DEFAULT_FRAME_ID) -> Layout:
    """The fixed layout of ``msgtype`` whose ``header.frame_id`` is ``frame_id``."""
    if isinstance(frame_id, str):
        frame_id = frame_id.encode()
    strings = {"header.frame_id": frame_id}
    cdr = ros_version == 2
    pos = 0
    cols: list[tuple[str, str, int, int, str | None]] = []  # name, fmt, count, offset, parent
    strlen_offset = None
    for path, kind, fmt, count in _leaves(msgtype, ros_version):
        if kind == "string":
            if path not in strings:
                raise TypeError(f"{msgtype}: string field {path!r} needs a fixed value")
            value = strings[path]
            if cdr:
                pos += -pos % 4
            if strlen_offset is None:
                strlen_offset = pos
            cols.append((path + _STRLEN, "<u4", 1, pos, None))
            pos += 4
            nbytes = len(value) + (1 if cdr else 0)  # CDR strings carry their NUL
            if nbytes:
                cols.append((path, f"S{nbytes}", 1, pos, None))
            pos += nbytes
            continue
        size = np.dtype(fmt).itemsize
        if cdr:
            pos += -pos % size
        parent = path.rpartition(".")[0] if count == 1 else None
        cols.append((path, fmt, count, pos, parent))
        pos += size * count

    # merge runs of scalar siblings of one sub-message with the same type
    merged: list[tuple[str, str, int, int]] = []
    leaves: dict[str, tuple[str, int | None]] = {}
    i = 0
    while i < len(cols):
        name, fmt, count, off, parent = cols[i]
        j = i + 1
        if parent:
            size = np.dtype(fmt).itemsize
            while (
                j < len(cols)
                and cols[j][4] == parent
                and cols[j][1] == fmt
                and cols[j][3] == off + (j - i) * size
            ):
                j += 1
        if j - i > 1 and parent:
            merged.append((parent, fmt, j - i, off))
            for k in range(i, j):
                leaves[cols[k][0]] = (parent, k - i)
        else:
            merged.append((name, fmt, count, off))
            leaves[name] = (name, None)
        i = j

    base = 4 if cdr else 0
    names = ["_encap"] if cdr else []
    formats: list[Any] = [("u1", (4,))] if cdr else []
    offsets = [0] if cdr else []
    for name, fmt, count, off in merged:
        names.append(name)
        formats.append((fmt, (count,)) if count > 1 else fmt)
        offsets.append(base + off)
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": base + pos}
    )
    return Layout(
        msgtype,
        ros_version,
        tuple(strings.items()),
        dtype,
        None if strlen_offset is None else base + strlen_offset,
        leaves,
    )


def _new(
    lay: Layout, n: int, t_ns: np.ndarray, seq0: int = 0, out: np.ndarray | None = None
) -> np.ndarray:
    """A zeroed batch with encapsulation, header stamp, strings (and ROS 1 seq) set.

    ``out``: write into these rows instead (see :func:`encode_msgtype`); they already
    hold :func:`template`, so only the stamps (and ROS 1 seq) are written."""
    t_ns = np.asarray(t_ns)
    if t_ns.shape != (n,):
        raise ValueError(f"t_ns must have shape ({n},), not {t_ns.shape}")
    if out is None:
        arr = np.zeros(n, dtype=lay.dtype)
        if lay.ros_version == 2:
            arr["_encap"] = (0, 1, 0, 0)
    else:
        if out.shape != (n,) or out.dtype.names != lay.dtype.names:
            raise ValueError(f"out must be ({n},) rows of the {lay.msgtype} layout")
        arr = out
    t = t_ns.astype(np.int64, copy=False)
    sec, nsec = np.divmod(t, 1_000_000_000)
    if n and (sec.min() < (0 if lay.ros_version == 1 else -(2**31)) or sec.max() >= 2**31):
        raise ValueError("t_ns out of range for a ROS header stamp")
    arr["header.stamp.sec"] = sec
    arr["header.stamp.nanosec"] = nsec
    if lay.ros_version == 1:
        arr["header.seq"] = (np.arange(n, dtype=np.int64) + seq0) & 0xFFFFFFFF
    if out is None:
        for path, value in lay.strings:
            arr[path + _STRLEN] = len(value) + (1 if lay.ros_version == 2 else 0)
            if value:
                arr[path] = value
    return arr


def template(lay: Layout) -> bytes:
    """The bytes every message of ``lay`` starts from (zeros, encapsulation, strings):
    what ``encode_msgtype(..., out=rows)`` expects ``rows`` to hold already."""
    return _template(lay.msgtype, lay.ros_version, lay.strings)


@lru_cache(maxsize=512)
def _template(msgtype: str, ros_version: int, strings: tuple) -> bytes:
    lay = layout(msgtype, ros_version, dict(strings)["header.frame_id"])
    return _new(lay, 1, np.zeros(1, np.int64)).tobytes()


# ---------------------------------------------------------------- payload helpers


def as_payload_matrix(payloads: Any) -> np.ndarray | None:
    """Payloads as one C-contiguous (n, size) uint8 array, or None if sizes differ.

    Accepts an encoded structured array, a 2-D uint8 array, or a sequence of
    bytes-like objects.
    """
    if isinstance(payloads, np.ndarray):
        if payloads.dtype.names is not None:
            a = np.ascontiguousarray(payloads)
            return a.view(np.uint8).reshape(a.shape[0], a.dtype.itemsize)
        if payloads.ndim == 2 and payloads.dtype == np.uint8:
            return np.ascontiguousarray(payloads)
        raise TypeError(f"cannot use a {payloads.dtype} array of shape {payloads.shape}")
    n = len(payloads)
    if n == 0:
        return np.zeros((0, 0), dtype=np.uint8)
    sizes = set(map(len, payloads))
    if len(sizes) != 1:
        return None
    (size,) = sizes
    return np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(n, size)


def as_payload_list(payloads: Any) -> list[bytes]:
    """Payloads as a list of ``bytes`` (one per message)."""
    if isinstance(payloads, np.ndarray):
        m = as_payload_matrix(payloads)
        assert m is not None
        size = m.shape[1]
        buf = m.tobytes()
        return [buf[i : i + size] for i in range(0, len(buf), size)] if size else [b""] * len(m)
    return [bytes(p) for p in payloads]


# ------------------------------------------------------------ generic structured


def _decode_structured(
    msgtype: str, payloads: Any, ros_version: int
) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """Decode payloads into [(row indices, structured rows)], and the first message's
    frame_id.

    Fast path: equal-length payloads with one frame_id length are one
    ``np.frombuffer``; otherwise messages are grouped by size and frame_id length, and
    only messages that do not match the little-endian layout (e.g. big-endian CDR) go
    through rosbags' per-message deserializer.
    """
    mat = as_payload_matrix(payloads)
    if mat is not None:
        groups = [(None, mat)]
    else:
        by_size: dict[int, list[int]] = {}
        for i, p in enumerate(payloads):
            by_size.setdefault(len(p), []).append(i)
        groups = []
        for idx in by_size.values():
            m = as_payload_matrix([payloads[i] for i in idx])
            groups.append((np.asarray(idx, dtype=np.int64), m))

    out: list[tuple[np.ndarray, np.ndarray]] = []
    frame_id: str | None = None
    probe = layout(msgtype, ros_version, b"")
    off = probe.strlen_offset
    for idx, m in groups:
        n, size = m.shape
        if idx is None:
            idx = np.arange(n, dtype=np.int64)
        if n == 0:
            continue
        if off is None or size < off + 4:
            out.append((idx, _fallback(msgtype, [m[i].tobytes() for i in range(n)], ros_version)))
            if idx[0] == 0:
                frame_id = _first_frame_id(msgtype, m[0].tobytes(), ros_version)
            continue
        slen = m[:, off : off + 4].copy().view("<u4")[:, 0]
        uniform = bool(slen.min() == slen.max())
        for value in slen[:1] if uniform else np.unique(slen):
            sel = np.arange(n) if uniform else np.flatnonzero(slen == value)
            strlen = int(value) - (1 if ros_version == 2 else 0)
            ok = 0 <= strlen <= size
            if ok:
                start = off + 4
                fid = m[sel[0], start : start + strlen].tobytes()
                lay = layout(msgtype, ros_version, fid)
                ok = lay.size == size
            if ok and ros_version == 2:
                ok = bool((m[sel, 0] == 0).all() and (m[sel, 1] == 1).all())
            sub = m if uniform else m[sel]
            first = bool(idx[sel[0]] == 0)  # this group holds the first message
            if ok:
                rows = sub.reshape(-1).view(lay.dtype)
                if first:
                    frame_id = fid.decode(errors="replace")
            else:
                rows = _fallback(msgtype, [r.tobytes() for r in sub], ros_version)
                if first:
                    frame_id = _first_frame_id(msgtype, sub[0].tobytes(), ros_version)
            out.append((idx[sel], rows))
    return out, frame_id if frame_id is not None else ""


def _first_frame_id(msgtype: str, raw: bytes, ros_version: int) -> str:
    store = msgs.typestore(ros_version)
    des = store.deserialize_cdr if ros_version == 2 else store.deserialize_ros1
    return des(raw, msgtype).header.frame_id


def _fallback(msgtype: str, raws: Sequence[bytes], ros_version: int) -> np.ndarray:
    """Per-message rosbags deserialization into the structured layout."""
    store = msgs.typestore(ros_version)
    des = store.deserialize_cdr if ros_version == 2 else store.deserialize_ros1
    lay = layout(msgtype, ros_version, b"")
    rows = np.zeros(len(raws), dtype=lay.dtype)
    leaves = [
        (leaf, col, k)
        for leaf, (col, k) in lay.leaves.items()
        if not leaf.endswith(_STRLEN) and lay.dtype[col].kind != "S"
    ]
    for i, raw in enumerate(raws):
        obj = des(raw, msgtype)
        for leaf, col, k in leaves:
            val = obj
            for part in leaf.split("."):
                val = getattr(val, part)
            if k is None:
                rows[col][i] = val
            else:
                rows[col][i, k] = val
    return rows


def _gather(msgtype: str, payloads: Any, ros_version: int, columns: Sequence[str]):
    """Decode and return ({column: array in message order}, n, frame_id)."""
    parts, frame_id = _decode_structured(msgtype, payloads, ros_version)
    n = sum(len(i) for i, _ in parts)
    cols: dict[str, np.ndarray] = {}
    if len(parts) == 1 and np.array_equal(parts[0][0], np.arange(n)):
        rows = parts[0][1]
        for c in columns:
            cols[c] = np.array(rows[c])
        return cols, n, frame_id
    if not parts:
        empty = np.zeros(0, dtype=layout(msgtype, ros_version).dtype)
        return {c: np.array(empty[c]) for c in columns}, 0, frame_id
    for c in columns:
        first = parts[0][1][c]
        a = np.empty((n, *first.shape[1:]), dtype=first.dtype)
        for idx, rows in parts:
            a[idx] = rows[c]
        cols[c] = a
    return cols, n, frame_id


# ------------------------------------------------------------------ topic registry


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the imupipe layout: its type and the imupipe fields it carries."""

    topic: str
    msgtype: str
    #: imupipe field -> unit of the values as decoded from the message
    fields: Mapping[str, str]
    description: str


TOPICS: dict[str, TopicSpec] = {
    s.topic: s
    for s in (
        TopicSpec(
            "/imu/data_raw",
            IMU,
            {"accel": "m/s^2", "gyro": "rad/s"},
            "linear_acceleration m/s^2, angular_velocity rad/s; no orientation "
            "(orientation_covariance[0] = -1)",
        ),
        TopicSpec(
            "/imu/data",
            IMU,
            {"accel": "m/s^2", "gyro": "rad/s", "dcm": "1"},
            "as /imu/data_raw plus orientation: quaternion body -> ENU world (REP-103)",
        ),
        TopicSpec("/imu/mag", MAG, {"mag": "T"}, "magnetic_field in tesla"),
        TopicSpec("/imu/temperature", TEMP, {"temp": "degC"}, "temperature in degC"),
        TopicSpec(
            "/imupipe/raw",
            RAW,
            {
                "accel": "lsb",
                "gyro": "lsb",
                "mag": "lsb",
                "mag_ref": "lsb",
                "temp": "lsb",
                "t_device_ms": "ms",
            },
            "lossless raw record: int16 sensor readings, uint32 device time (ms)",
        ),
        TopicSpec(
            "/imupipe/attitude",
            ATT,
            {"dcm": "1", "angles": "deg", "angles2": "deg"},
            "DCM (row-major, NWU world), roll/pitch/yaw formula 1 and 2 (deg); NaN if absent",
        ),
    )
}

#: Fields decoded from a message type on a topic that is not in :data:`TOPICS`.
_MSGTYPE_FIELDS: dict[str, Mapping[str, str]] = {
    IMU: TOPICS["/imu/data"].fields,
    MAG: TOPICS["/imu/mag"].fields,
    TEMP: TOPICS["/imu/temperature"].fields,
    RAW: TOPICS["/imupipe/raw"].fields,
    ATT: TOPICS["/imupipe/attitude"].fields,
}

SUPPORTED_MSGTYPES = tuple(_MSGTYPE_FIELDS)


def spec_for(topic: str, msgtype: str | None = None) -> TopicSpec:
    """The spec of ``topic``; for other topics, a spec from the message type alone."""
    spec = TOPICS.get(topic)
    if spec is not None and (msgtype is None or msgtype == spec.msgtype):
        return spec
    if msgtype in _MSGTYPE_FIELDS:
        return TopicSpec(topic, msgtype, _MSGTYPE_FIELDS[msgtype], f"{msgtype} on {topic}")
    raise KeyError(f"no imupipe codec for topic {topic!r} of type {msgtype!r}")


def plan_topics(units: Mapping[str, str]) -> tuple[dict[str, tuple[str, ...]], tuple[str, ...]]:
    """Which topics a stream with these fields (field -> unit) is written to.

    Returns ({topic: fields written there}, fields written nowhere). Rules (§5):
    fields in ``lsb`` (and ``t_device_ms``) go to ``/imupipe/raw``; physical accel/gyro
    to ``/imu/data`` if the stream has a ``dcm``, else to ``/imu/data_raw``; ``dcm``
    also to ``/imu/data``; mag (gauss/uT/T) to ``/imu/mag``; temp (degC) to
    ``/imu/temperature``; ``dcm``/``angles``/``angles2`` to ``/imupipe/attitude``.
    """
    plan: dict[str, list[str]] = {}
    used: set[str] = set()

    def put(topic: str, f: str) -> None:
        plan.setdefault(topic, []).append(f)
        used.add(f)

    for f in RAW_FIELDS:
        if units.get(f) == "lsb":
            put("/imupipe/raw", f)
    if "/imupipe/raw" in plan and "t_device_ms" in units:
        put("/imupipe/raw", "t_device_ms")
    imu_topic = "/imu/data" if "dcm" in units else "/imu/data_raw"
    for f in ("accel", "gyro"):
        if f in units and convertible(f, units[f]):
            put(imu_topic, f)
    if "dcm" in units:
        put("/imu/data", "dcm")
    if "mag" in units and convertible("mag", units["mag"]):
        put("/imu/mag", "mag")
    if "temp" in units and convertible("temp", units["temp"]):
        put("/imu/temperature", "temp")
    for f in ("dcm", "angles", "angles2"):
        if f in units:
            put("/imupipe/attitude", f)
    skipped = tuple(f for f in units if f not in used and f != "t_ns")
    return {t: tuple(v) for t, v in plan.items()}, skipped


# ------------------------------------------------------------------------ encode


def _vec(fields: Mapping[str, Any], name: str, n: int, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(fields[name])
    if a.shape != (n, *shape):
        a = a.reshape(n, *shape)
    return a


def _phys(fields, units, name: str, n: int) -> np.ndarray | None:
    if name not in fields:
        return None
    unit = units.get(name, ROS_UNITS[name])
    return convert_units(_vec(fields, name, n, (3,)), name, unit, ROS_UNITS[name])


def _int_column(values: Any, name: str, dtype: str) -> np.ndarray:
    a = np.asarray(values)
    info = np.iinfo(dtype)
    if a.dtype.kind == "f":
        if a.size and not (np.isfinite(a).all() and (a == np.round(a)).all()):
            raise ValueError(f"raw field {name!r} has non-integer values")
    elif a.dtype.kind not in "iub":
        raise ValueError(f"raw field {name!r} has dtype {a.dtype}, expected integers")
    if a.size and (a.min() < info.min or a.max() > info.max):
        raise ValueError(f"raw field {name!r} is out of the {dtype} range")
    return a.astype(dtype)


def encode(
    topic: str,
    t_ns: Any,
    fields: Mapping[str, Any],
    units: Mapping[str, str] | None = None,
    *,
    frame_id: str = DEFAULT_FRAME_ID,
    ros_version: int = 2,
    seq0: int = 0,
    msgtype: str | None = None,
    covariances: Mapping[str, Any] | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Encode a batch for ``topic`` (see :data:`TOPICS`); returns the structured rows.

    ``fields`` maps imupipe field names to column arrays, ``units`` their units
    (default: the ROS unit; raw fields ``lsb``). Only the fields of the topic are used;
    fields it carries but ``fields`` lacks are marked unavailable (Imu), NaN (Attitude)
    or 0 (RawImu). ``ros_version=1`` gives ROS 1 serialisation (``seq`` from ``seq0``).
    Use :func:`as_payload_matrix` / :func:`as_payload_list` for the bytes.
    """
    spec = spec_for(topic, msgtype)
    use = {k: v for k, v in fields.items() if k in spec.fields}
    if spec.topic == "/imu/data_raw":
        use.pop("dcm", None)
    return encode_msgtype(
        spec.msgtype,
        t_ns,
        use,
        units,
        frame_id=frame_id,
        ros_version=ros_version,
        seq0=seq0,
        covariances=covariances,
        out=out,
    )


#: covariance fields ``encode`` takes (``covariances=``), per message type
COVARIANCES = {
    IMU: (
        "orientation_covariance",
        "angular_velocity_covariance",
        "linear_acceleration_covariance",
    ),
    MAG: ("magnetic_field_covariance",),
    TEMP: ("variance",),
}


def encode_msgtype(
    msgtype: str,
    t_ns: Any,
    fields: Mapping[str, Any],
    units: Mapping[str, str] | None = None,
    *,
    frame_id: str = DEFAULT_FRAME_ID,
    ros_version: int = 2,
    seq0: int = 0,
    covariances: Mapping[str, Any] | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Encode imupipe ``fields`` as ``msgtype`` messages (all fields it can carry).

    ``covariances``: values for the type's covariance fields (:data:`COVARIANCES`), e.g.
    from the source's messages; a value that is not provided (``-1`` first entry) is
    still marked so where the field has no data. ``out``: n rows with the fields of the
    layout (a view into a wider record, e.g. the MCAP writer's chunk rows) that hold
    :func:`template` already; the messages are written there, in place (no copy of
    the batch), and ``out`` is returned."""
    units = units or {}
    t_ns = np.asarray(t_ns)
    n = t_ns.shape[0]
    lay = layout(msgtype, ros_version, frame_id)
    arr = _new(lay, n, t_ns, seq0, out)
    for name, value in (covariances or {}).items():
        if name in COVARIANCES.get(msgtype, ()):
            arr[name] = np.asarray(value, np.float64).reshape(arr[name].shape[1:])
    if msgtype == IMU:
        for name, col in (("accel", "linear_acceleration"), ("gyro", "angular_velocity")):
            v = _phys(fields, units, name, n)
            if v is None:
                arr[col + "_covariance"][:, 0] = -1.0
            else:
                arr[col] = v
                cov = arr[col + "_covariance"]
                cov[cov[:, 0] == -1.0] = 0.0  # a given "not provided" does not apply here
        if "dcm" in fields:
            q = dcm_nwu_to_quat_enu(_vec(fields, "dcm", n, (3, 3)))
            bad = ~np.isfinite(q).all(axis=1)
            q[bad] = 0.0
            arr["orientation"] = q
            cov = arr["orientation_covariance"]
            cov[cov[:, 0] == -1.0] = 0.0
            cov[bad, 0] = -1.0
        else:
            arr["orientation_covariance"][:, 0] = -1.0
    elif msgtype == MAG:
        v = _phys(fields, units, "mag", n)
        if v is None:
            raise ValueError("MagneticField needs the field 'mag'")
        arr["magnetic_field"] = v
    elif msgtype == TEMP:
        if "temp" not in fields:
            raise ValueError("Temperature needs the field 'temp'")
        unit = units.get("temp", "degC")
        arr["temperature"] = convert_units(
            np.asarray(fields["temp"]).reshape(n), "temp", unit, "degC"
        )
    elif msgtype == RAW:
        for name in RAW_FIELDS:
            if name in fields:
                unit = units.get(name, "lsb")
                if unit != "lsb":
                    raise ValueError(f"/imupipe/raw carries {name!r} in lsb, not {unit!r}")
                shape = () if name == "temp" else (3,)
                arr[name] = _int_column(_vec(fields, name, n, shape), name, "<i2")
        if "t_device_ms" in fields:
            v = np.asarray(fields["t_device_ms"]).reshape(n)
            arr["device_time_ms"] = _int_column(v, "t_device_ms", "<u4")
    elif msgtype == ATT:
        arr["dcm"] = _vec(fields, "dcm", n, (3, 3)).reshape(n, 9) if "dcm" in fields else np.nan
        for name in ("angles", "angles2"):
            if name in fields:
                unit = units.get(name, "deg")
                arr[name] = convert_units(_vec(fields, name, n, (3,)), name, unit, "deg")
            else:
                arr[name] = np.nan
    else:
        raise KeyError(f"no imupipe codec for message type {msgtype!r}")
    return arr


# ------------------------------------------------------------------------ decode


@dataclass
class Decoded:
    """A decoded batch: header stamps, imupipe fields (with units), the first
    message's frame_id."""

    msgtype: str
    t_ns: np.ndarray
    fields: dict[str, np.ndarray]
    units: dict[str, str]
    frame_id: str

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


def decode(topic: str, payloads: Any, *, ros_version: int = 2, msgtype: str | None = None):
    """Decode messages of ``topic`` into the fields of its spec (:data:`TOPICS`)."""
    spec = spec_for(topic, msgtype)
    return decode_msgtype(spec.msgtype, payloads, ros_version=ros_version, fields=spec.fields)


_COLUMNS = {
    IMU: (
        "orientation",
        "orientation_covariance",
        "angular_velocity",
        "angular_velocity_covariance",
        "linear_acceleration",
        "linear_acceleration_covariance",
    ),
    MAG: ("magnetic_field",),
    TEMP: ("temperature",),
    RAW: (*RAW_FIELDS, "device_time_ms"),
    ATT: ("dcm", "angles", "angles2"),
}


def decode_msgtype(
    msgtype: str, payloads: Any, *, ros_version: int = 2, fields: Any = None
) -> Decoded:
    """Decode ``msgtype`` messages into the imupipe fields the type carries (or the
    subset ``fields``, in the type's order)."""
    if msgtype not in _COLUMNS:
        raise KeyError(f"no imupipe codec for message type {msgtype!r}")
    cols, n, frame_id = _gather(
        msgtype,
        payloads,
        ros_version,
        ("header.stamp.sec", "header.stamp.nanosec", *_COLUMNS[msgtype]),
    )
    if n == 0:
        t_ns = np.zeros(0, dtype=np.int64)
    else:
        t_ns = cols["header.stamp.sec"].astype(np.int64) * 1_000_000_000 + cols[
            "header.stamp.nanosec"
        ].astype(np.int64)
    f: dict[str, np.ndarray] = {}
    if n == 0:
        shapes = {"dcm": (3, 3), "temp": (), "t_device_ms": ()}
        for name in _MSGTYPE_FIELDS[msgtype]:
            dt = np.int16 if _MSGTYPE_FIELDS[msgtype][name] == "lsb" else np.float64
            if name == "t_device_ms":
                dt = np.uint32
            f[name] = np.zeros((0, *shapes.get(name, (3,))), dtype=dt)
    elif msgtype == IMU:
        for name, col in (("accel", "linear_acceleration"), ("gyro", "angular_velocity")):
            v = cols[col].astype(np.float64)
            v[cols[col + "_covariance"][:, 0] == -1.0] = np.nan
            f[name] = v
        if fields is None or "dcm" in fields:
            q = cols["orientation"].astype(np.float64)
            q[cols["orientation_covariance"][:, 0] == -1.0] = np.nan
            f["dcm"] = quat_enu_to_dcm_nwu(q)
    elif msgtype == MAG:
        f["mag"] = cols["magnetic_field"].astype(np.float64)
    elif msgtype == TEMP:
        f["temp"] = cols["temperature"].astype(np.float64)
    elif msgtype == RAW:
        for name in RAW_FIELDS:
            f[name] = cols[name].astype(np.int16)
        f["t_device_ms"] = cols["device_time_ms"].astype(np.uint32)
    else:  # ATT
        f["dcm"] = cols["dcm"].astype(np.float64).reshape(n, 3, 3)
        f["angles"] = cols["angles"].astype(np.float64)
        f["angles2"] = cols["angles2"].astype(np.float64)
    names = [k for k in _MSGTYPE_FIELDS[msgtype] if fields is None or k in fields]
    f = {k: f[k] for k in names}
    units = {k: _MSGTYPE_FIELDS[msgtype][k] for k in names}
    return Decoded(msgtype, t_ns, f, units, frame_id)
