"""The orientation as a transform: ``tf2_msgs/msg/TFMessage`` (ROS 2) and
``foxglove.FrameTransform``, so that Foxglove's 3D panel shows the board as a turning frame.

Convention (the same as the orientation of ``/imu/data``, see :mod:`ros_codec`): the
transform from the parent (world, ENU as REP-103 wants) to the child frame (the board,
``frame_id``) has zero translation and the rotation ``q`` that turns body vectors into
the world: ``R(q) = P^T DCM^T`` with the imupipe DCM (``v_body = DCM v_NWU``). The
quaternion maths lives in :mod:`imupipe.algorithm.quaternion` (reached through
:func:`ros_codec.dcm_nwu_to_quat_enu`, the ROS orientation convention); this module only
lays the numbers out as messages. The live
``foxglove.FrameTransform`` is built by the ``foxglove`` sink from :func:`quaternions`.

A TFMessage with one transform and fixed frame names has a fixed size, so a batch is one
numpy structured array whose rows are the CDR messages (byte-identical to rosbags'
``serialize_cdr``; tested), as in :mod:`ros_codec`.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from imupipe.formats import ros_codec as rc

__all__ = [
    "PARENT_FRAME",
    "TF_TOPIC",
    "TF_TYPE",
    "quaternions",
    "tf_dtype",
    "tf_for_batch",
    "tf_messages",
]

TF_TOPIC = "/tf"
TF_TYPE = "tf2_msgs/msg/TFMessage"
#: The world frame's name: ENU (x east, y north, z up), as the ROS orientation.
PARENT_FRAME = "world"


def quaternions(dcm: Any) -> np.ndarray:
    """(n, 4) x, y, z, w: the rotation world (ENU) <- body of imupipe DCMs (n, 3, 3);
    NaN rows where the DCM is not finite (before DCM0)."""
    return rc.dcm_nwu_to_quat_enu(dcm)


def _string(name: str, offset: int, text: bytes) -> tuple[list, int]:
    """CDR string at ``offset`` (aligned to 4): uint32 length with the NUL, bytes, NUL."""
    offset += -offset % 4
    cols = [(f"{name}#len", "<u4", offset)]
    cols.append((name, f"S{len(text) + 1}", offset + 4))
    return cols, offset + 4 + len(text) + 1


@lru_cache(maxsize=64)
def tf_dtype(parent: str, child: str) -> np.dtype:
    """The CDR layout of a TFMessage holding one transform ``parent`` -> ``child``.

    Offsets count from the end of the 4-byte encapsulation header (CDR alignment)."""
    cols: list[tuple[str, str, int]] = [("transforms#len", "<u4", 0)]
    cols += [("sec", "<i4", 4), ("nanosec", "<u4", 8)]
    s1, pos = _string("frame_id", 12, parent.encode())
    s2, pos = _string("child_frame_id", pos, child.encode())
    cols += s1 + s2
    pos += -pos % 8
    cols += [("translation", ("<f8", (3,)), pos), ("rotation", ("<f8", (4,)), pos + 24)]
    end = pos + 56
    return np.dtype(
        {
            "names": ["_encap", *(c[0] for c in cols)],
            "formats": [("u1", (4,)), *(c[1] for c in cols)],
            "offsets": [0, *(4 + c[2] for c in cols)],
            "itemsize": 4 + end,
        }
    )


def tf_messages(
    t_ns: Any, dcm: Any, *, parent: str = PARENT_FRAME, child: str
) -> tuple[np.ndarray, np.ndarray]:
    """CDR ``tf2_msgs/msg/TFMessage`` rows (one transform each, header stamp ``t_ns``) for
    the samples whose DCM is finite; returns the rows and the mask of those samples."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    q = quaternions(dcm)
    ok = np.isfinite(q).all(axis=1)
    t, q = t[ok], q[ok]
    dt = tf_dtype(parent, child)
    rows = np.zeros(len(t), dtype=dt)
    rows["_encap"] = (0, 1, 0, 0)
    rows["transforms#len"] = 1
    sec, nsec = np.divmod(t, 1_000_000_000)
    if len(t) and (sec.min() < -(2**31) or sec.max() >= 2**31):
        raise ValueError("t_ns is out of the range of a ROS 2 time stamp")
    rows["sec"] = sec
    rows["nanosec"] = nsec
    rows["frame_id#len"] = len(parent) + 1
    rows["frame_id"] = parent.encode()
    rows["child_frame_id#len"] = len(child) + 1
    rows["child_frame_id"] = child.encode()
    rows["rotation"] = q
    return rows, ok


def tf_for_batch(
    batch: Any, log_field: str | None, child: str, parent: str = PARENT_FRAME
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log times, header stamps, TFMessage rows) of a pipeline batch's ``dcm``: the
    samples that have a DCM (present and finite). The log time is ``log_field``
    (``t_host_ns``) where the sample has one, else ``t_ns``, as for the other topics."""
    t = np.asarray(batch.t_ns, dtype=np.int64)
    dcm = np.asarray(batch.columns["dcm"], dtype=np.float64)
    m = batch.mask("dcm")
    if m is not None:
        dcm = np.where(m[:, None, None], dcm, np.nan)
    rows, ok = tf_messages(t, dcm, parent=parent, child=child)
    log = t
    if log_field is not None:
        host = np.asarray(batch.columns[log_field]).astype(np.int64)
        hm = batch.mask(log_field)
        log = host if hm is None else np.where(hm, host, t)
    return log[ok], t[ok], rows
