"""ROS 2 bag metadata that each ROS 2 distro reads: metadata version and QoS profiles.

rosbag2 reads ``metadata.yaml`` by strict rules that changed per distro
(``rosbag2_storage/src/rosbag2_storage/metadata_io.cpp`` and ``yaml.hpp`` on each
branch; the tests in ``tests/formats/test_ros2_distro.py`` encode them):

- Humble reads ``offered_qos_profiles`` (version >= 4) as a YAML *string*; a list (as
  version 9 writes it) fails to convert and the bag does not open.
- Iron also needs ``type_description_hash`` (version >= 7) and ``custom_data``
  (version >= 6).
- Jazzy needs ``ros_distro`` from version 8 on and reads the QoS profiles as a string
  up to version 8, as a list from version 9.

So version 8 with the QoS profiles as a YAML string (what rosbags writes for version
8) is read by Humble, Iron and Jazzy: imupipe's default. ``jazzy`` and ``rolling``
write version 9, as rosbag2 on those distros does.
"""

from __future__ import annotations

from typing import Literal

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

__all__ = ["DISTROS", "Distro", "default_qos", "metadata_version", "qos_yaml"]

Distro = Literal["humble", "iron", "jazzy", "rolling"]
DISTROS: tuple[str, ...] = ("humble", "iron", "jazzy", "rolling")

#: RMW_DURATION_INFINITE as rosbag2 writes it
_INFINITE = QosTime(sec=9223372036, nsec=854775807)


def metadata_version(distro: str | None) -> Literal[8, 9]:
    """The metadata version to write for ``distro`` (None: every supported distro)."""
    if distro is None or distro in ("humble", "iron"):
        return 8
    if distro in ("jazzy", "rolling"):
        return 9
    raise ValueError(f"unknown ROS 2 distro {distro!r} (use one of {', '.join(DISTROS)})")


def default_qos() -> list[Qos]:
    """The offered QoS profile rosbag2 records for an ordinary publisher (reliable,
    volatile, infinite deadline/lifespan/lease), used where the source has none."""
    return [
        Qos(
            history=QosHistory.UNKNOWN,
            depth=0,
            reliability=QosReliability.RELIABLE,
            durability=QosDurability.VOLATILE,
            deadline=_INFINITE,
            lifespan=_INFINITE,
            liveliness=QosLiveliness.AUTOMATIC,
            liveliness_lease_duration=_INFINITE,
            avoid_ros_namespace_conventions=False,
        )
    ]


def qos_yaml(qos: list[Qos] | None = None) -> str:
    """QoS profiles as the YAML string of metadata version <= 8 (integer policies),
    which is also what the ROS 2 MCAP profile's ``offered_qos_profiles`` channel
    metadata holds and what every distro parses."""
    from rosbags.rosbag2.metadata import dump_qos_v8

    return dump_qos_v8(list(default_qos() if qos is None else qos))


def parse_qos(text: str | None) -> list[Qos]:
    """QoS profiles from an ``offered_qos_profiles`` string (empty or broken: [])."""
    if not text:
        return []
    from rosbags.rosbag2.metadata import parse_qos as _parse

    try:
        return _parse(text)
    except Exception:  # a foreign, unparsable profile: the default is written instead
        return []
