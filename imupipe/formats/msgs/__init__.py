"""The ``imupipe_msgs`` ROS message package, shipped as ROS 2 ``.msg`` text.

``RawImu.msg`` and ``Attitude.msg`` in this folder are the source of truth. Everything
else (the ROS 2 schema text embedded in MCAP files, the ROS 1 message definitions and
md5 sums of ``.bag`` connections, the ROS 2 RIHS01 type hashes) is generated from them
with rosbags' type system, together with the definitions of their dependencies
(``std_msgs/Header`` and ``builtin_interfaces/Time``; in ROS 1 the header gains
``uint32 seq`` and a ``time`` stamp).

Example::

    ts = typestore(2)                       # ROS 2 (Humble) types + imupipe_msgs
    text, rihs01 = definition("imupipe_msgs/msg/RawImu", ros_version=2)
    text1, md5 = definition("imupipe_msgs/msg/RawImu", ros_version=1)
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import TYPE_CHECKING

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = [
    "MSG_TYPES",
    "PACKAGE",
    "definition",
    "msg_text",
    "register_types",
    "types_dict",
    "typestore",
]

PACKAGE = "imupipe_msgs"
#: Fully qualified names (rosbags/ROS 2 style) of the shipped message types.
MSG_TYPES: tuple[str, ...] = (f"{PACKAGE}/msg/RawImu", f"{PACKAGE}/msg/Attitude")

#: The base typestore for each ROS version. The standard message types used by imupipe
#: (sensor_msgs Imu/MagneticField/Temperature, std_msgs/Header) are identical across
#: ROS 2 distributions.
_BASE_STORES = {1: Stores.ROS1_NOETIC, 2: Stores.ROS2_HUMBLE}


def _short(msgtype: str) -> str:
    pkg, _, name = msgtype.rpartition("/")
    if not pkg.startswith(PACKAGE):
        raise KeyError(f"{msgtype!r} is not an {PACKAGE} message type")
    return name


def msg_text(msgtype: str) -> str:
    """The shipped ``.msg`` text (with comments) of ``imupipe_msgs/msg/<Name>``."""
    name = _short(msgtype)
    return resources.files(__name__).joinpath(f"{name}.msg").read_text(encoding="utf-8")


@cache
def types_dict() -> dict:
    """The parsed ``imupipe_msgs`` types, ready for ``Typestore.register``."""
    types: dict = {}
    for msgtype in MSG_TYPES:
        types.update(get_types_from_msg(msg_text(msgtype), msgtype))
    return types


def register_types(store: Typestore) -> Typestore:
    """Register the ``imupipe_msgs`` types into a rosbags typestore (idempotent)."""
    store.register(types_dict())
    return store


@cache
def typestore(ros_version: int = 2) -> Typestore:
    """A shared typestore (ROS 1 Noetic or ROS 2 Humble) with ``imupipe_msgs`` registered.

    The instance is cached and shared: register extra types into a store of your own
    (``register_types(get_typestore(...))``) rather than into this one.
    """
    if ros_version not in _BASE_STORES:
        raise ValueError(f"ros_version must be 1 or 2, not {ros_version!r}")
    return register_types(get_typestore(_BASE_STORES[ros_version]))


@cache
def definition(msgtype: str, ros_version: int = 2) -> tuple[str, str]:
    """Full message definition text (with dependencies) and type hash of ``msgtype``.

    ROS 2: the ``ros2msg`` schema text (``====`` separated ``MSG:`` sections, as rosbag2
    writes it into MCAP) and the RIHS01 type hash. ROS 1: the connection
    ``message_definition`` text and its md5sum.
    """
    store = typestore(ros_version)
    text, md5 = store.generate_msgdef(msgtype, ros_version=ros_version)
    if ros_version == 1:
        return text, md5
    return text, store.hash_rihs01(msgtype)
