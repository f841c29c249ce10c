"""How rosbag2 on each distro reads a bag's ``metadata.yaml`` (ROS 2 is not installed
here, so its rules are encoded from its source).

Sources (github.com/ros2/rosbag2, branch ``humble`` / ``iron`` / ``jazzy`` / ``rolling``):
``rosbag2_storage/src/rosbag2_storage/metadata_io.cpp`` (Humble: the ``YAML::convert``
specialisations live there), ``rosbag2_storage/include/rosbag2_storage/yaml.hpp``
(Iron on), ``rosbag2_storage/src/rosbag2_storage/qos.cpp`` (Jazzy on: QoS decode) and
``rosbag2_transport/src/rosbag2_transport/qos.cpp`` (Humble/Iron: the player parses
``offered_qos_profiles``). yaml-cpp semantics: ``node[key].as<T>()`` throws when the key
is missing or the value does not convert; ``as<std::string>`` needs a scalar;
``std::vector`` needs a sequence.

:func:`read_metadata` returns the problems a distro meets (empty: it reads the bag).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ruamel.yaml import YAML, YAMLError


class Bad(Exception):
    pass


def _get(node: Any, key: str, where: str) -> Any:
    if not isinstance(node, dict) or key not in node:
        raise Bad(f"{where}.{key}: missing (yaml-cpp: InvalidNode)")
    return node[key]


def _str(v: Any, where: str) -> str:
    if v is None or isinstance(v, (dict, list)):
        raise Bad(f"{where}: not a scalar, as<std::string> fails (got {type(v).__name__})")
    return str(v)


def _int(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise Bad(f"{where}: not an integer (got {v!r})")
    return v


def _u64(v: Any, where: str) -> int:
    i = _int(v, where)
    if i < 0:
        raise Bad(f"{where}: negative uint64")
    return i


def _bool(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise Bad(f"{where}: not a bool")
    return v


def _seq(v: Any, where: str) -> list:
    if not isinstance(v, list):
        raise Bad(f"{where}: not a sequence")
    return v


def _time(node: Any, where: str) -> None:  # rmw_time_t
    _u64(_get(node, "sec", where), f"{where}.sec")
    _u64(_get(node, "nsec", where), f"{where}.nsec")


def _qos_int(node: Any, where: str) -> None:
    """Humble/Iron Rosbag2QoS decode: every policy an int."""
    for k in ("history", "reliability", "durability", "liveliness", "depth"):
        _int(_get(node, k, where), f"{where}.{k}")
    for k in ("deadline", "lifespan", "liveliness_lease_duration"):
        _time(_get(node, k, where), f"{where}.{k}")
    _bool(_get(node, "avoid_ros_namespace_conventions", where), where)


_POLICY_STRINGS = {
    "history": {"system_default", "keep_last", "keep_all", "unknown"},
    "reliability": {"system_default", "reliable", "best_effort", "unknown", "best_available"},
    "durability": {"system_default", "transient_local", "volatile", "unknown", "best_available"},
    "liveliness": {"system_default", "automatic", "manual_by_topic", "unknown", "best_available"},
}


def _qos_jazzy(node: Any, where: str) -> None:
    """Jazzy convert<rclcpp::QoS>::decode: int policies (v8 form) or strings (v9)."""
    h = _get(node, "history", where)
    ints = isinstance(h, int) and not isinstance(h, bool) and 0 <= h <= 3
    for k in ("reliability", "durability", "liveliness"):
        v = _get(node, k, where)
        if ints:
            _int(v, f"{where}.{k}")
        elif _str(v, f"{where}.{k}") not in _POLICY_STRINGS[k]:
            raise Bad(f"{where}.{k}: unknown policy {v!r}")
    if not ints and _str(h, f"{where}.history") not in _POLICY_STRINGS["history"]:
        raise Bad(f"{where}.history: unknown policy {h!r}")
    _int(_get(node, "depth", where), f"{where}.depth")
    for k in ("deadline", "lifespan", "liveliness_lease_duration"):
        _time(_get(node, k, where), f"{where}.{k}")
    _bool(_get(node, "avoid_ros_namespace_conventions", where), where)


def _qos_string(text: str, where: str, decode) -> None:
    """A YAML string of QoS profiles: '' is none; else a sequence of profiles."""
    if text == "":
        return
    try:
        profiles = YAML(typ="safe").load(text)
    except YAMLError as exc:
        raise Bad(f"{where}: not YAML ({exc})") from None
    for i, p in enumerate(_seq(profiles, where)):
        decode(p, f"{where}[{i}]")


def _topic(node: Any, v: int, distro: str, where: str) -> None:
    for k in ("name", "type", "serialization_format"):
        _str(_get(node, k, where), f"{where}.{k}")
    q = f"{where}.offered_qos_profiles"
    if distro in ("humble", "iron"):
        if v >= 4:
            text = _str(_get(node, "offered_qos_profiles", where), q)
            _qos_string(text, q, _qos_int)  # what the player does with it
    else:
        if v >= 9:
            for i, p in enumerate(_seq(_get(node, "offered_qos_profiles", where), q)):
                _qos_jazzy(p, f"{q}[{i}]")
        elif v >= 4:
            _qos_string(_str(_get(node, "offered_qos_profiles", where), q), q, _qos_jazzy)
    if distro != "humble" and v >= 7:
        _str(_get(node, "type_description_hash", where), f"{where}.type_description_hash")


def check(info: dict, distro: str) -> None:
    """Raise :class:`Bad` where rosbag2 on ``distro`` fails to read ``info``."""
    w = "rosbag2_bagfile_information"
    v = _int(_get(info, "version", w), f"{w}.version")
    _str(_get(info, "storage_identifier", w), f"{w}.storage_identifier")
    _u64(_get(_get(info, "duration", w), "nanoseconds", f"{w}.duration"), "duration")
    st = _get(info, "starting_time", w)
    _u64(_get(st, "nanoseconds_since_epoch", f"{w}.starting_time"), "starting_time")
    _u64(_get(info, "message_count", w), f"{w}.message_count")
    for i, t in enumerate(_seq(_get(info, "topics_with_message_count", w), "topics")):
        where = f"{w}.topics_with_message_count[{i}]"
        _topic(_get(t, "topic_metadata", where), v, distro, f"{where}.topic_metadata")
        _u64(_get(t, "message_count", where), f"{where}.message_count")
    for p in _seq(_get(info, "relative_file_paths", w), f"{w}.relative_file_paths"):
        _str(p, f"{w}.relative_file_paths[]")
    if v >= 3:
        _str(_get(info, "compression_format", w), f"{w}.compression_format")
        _str(_get(info, "compression_mode", w), f"{w}.compression_mode")
    if v >= 5:
        for i, f in enumerate(_seq(_get(info, "files", w), f"{w}.files")):
            fw = f"{w}.files[{i}]"
            _str(_get(f, "path", fw), f"{fw}.path")
            _u64(_get(_get(f, "starting_time", fw), "nanoseconds_since_epoch", fw), fw)
            _u64(_get(_get(f, "duration", fw), "nanoseconds", fw), fw)
            _u64(_get(f, "message_count", fw), fw)
    if distro != "humble" and v >= 6:
        cd = _get(info, "custom_data", w)
        if cd is not None:  # a null node iterates as empty
            if not isinstance(cd, dict):
                raise Bad(f"{w}.custom_data: not a map")
            for k, val in cd.items():
                _str(k, f"{w}.custom_data key")
                _str(val, f"{w}.custom_data[{k}]")
    if distro in ("jazzy", "rolling") and v >= 8:
        _str(_get(info, "ros_distro", w), f"{w}.ros_distro")


def read_metadata(folder: Path, distro: str) -> list[str]:
    """The problems rosbag2 on ``distro`` has reading ``folder/metadata.yaml``."""
    doc = YAML(typ="safe").load((Path(folder) / "metadata.yaml").read_text())
    try:
        check(_get(doc, "rosbag2_bagfile_information", "metadata.yaml"), distro)
    except Bad as exc:
        return [str(exc)]
    return []
