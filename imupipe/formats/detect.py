"""Which format a log is in: its first bytes (certain), else its name, else a
canonical CSV header. Shared by ``convert``, ``info``, ``plot``, ``evaluate`` and
``calibrate``, and the plugin names each format is read and written with."""

from __future__ import annotations

from pathlib import Path

from imupipe.errors import ConfigError, DataError

__all__ = [
    "FORMATS",
    "LOG_FORMATS",
    "READ_ONLY",
    "SINK_PLUGIN",
    "SOURCE_PLUGIN",
    "check_format",
    "detect_format",
    "output_format",
]

FORMATS = ("csv", "mcap", "bag", "ros2")
LOG_FORMATS = ("mcap", "bag", "ros2")  # copied topic by topic (imupipe.logs.topic_copy)
SOURCE_PLUGIN = {"csv": "csv", "mcap": "mcap", "bag": "rosbag", "ros2": "rosbag"}
SINK_PLUGIN = {"csv": "csv", "mcap": "mcap", "bag": "rosbag", "ros2": "rosbag"}
_SUFFIX = {".csv": "csv", ".mcap": "mcap", ".bag": "bag", ".db3": "ros2"}
_MCAP_MAGIC = b"\x89MCAP0\r\n"
#: formats that are read, not written (flight logs), by their first bytes
READ_ONLY = {b"ULog\x01\x12\x35": "ulog", b"\xa3\x95\x80": "dataflash"}  # .ulg, .bin
SOURCE_PLUGIN.update({fmt: fmt for fmt in READ_ONLY.values()})


def check_format(value: str | None, option: str) -> str | None:
    """``--from``/``--to`` spelled by a user (aliases: ros1, rosbag, rosbag2) as one of
    the format names, or a ConfigError listing them."""
    if value is None:
        return None
    v = value.strip().lower()
    aliases = {"ros1": "bag", "rosbag": "bag", "rosbag2": "ros2"}
    v = aliases.get(v, v)
    readable = (*FORMATS, *READ_ONLY.values()) if option == "--from" else FORMATS
    if v not in readable:
        raise ConfigError(f"{option} {value!r}: use one of {', '.join(readable)}")
    return v


def detect_format(path: Path) -> str:
    """The format of an existing log: its signature (MCAP, ROS 1 bag, SQLite), else
    its name, else a canonical CSV header."""
    if path.is_dir():
        if (path / "metadata.yaml").is_file() or any(
            p.suffix in (".db3", ".mcap") for p in path.iterdir()
        ):
            return "ros2"
        raise ConfigError(f"{path} is a folder but not a ROS 2 bag (no metadata.yaml)")
    if not path.exists():
        raise ConfigError(f"no such file or folder: {path}")
    try:
        with path.open("rb") as f:
            head = f.read(64)
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror}") from None
    # a binary signature is certain; then the name; then a canonical CSV header
    if head.startswith(_MCAP_MAGIC):
        return "mcap"
    if head.startswith(b"#ROSBAG V2.0"):
        return "bag"
    if head.startswith(b"SQLite format 3\x00"):
        return "ros2"
    for magic, fmt in READ_ONLY.items():
        if head.startswith(magic):
            return fmt
    if path.name.lower().endswith(".csv.gz"):
        return "csv"
    if path.suffix.lower() in _SUFFIX:
        return _SUFFIX[path.suffix.lower()]
    text = head.lstrip(b"\xef\xbb\xbf")
    if text.startswith(b"t_ns"):
        return "csv"
    raise ConfigError(f"cannot tell the format of {path}; give --from ({', '.join(FORMATS)})")


def output_format(path: Path) -> str:
    """The format an output path names (.csv, .mcap, .bag); a ROS 2 folder needs --to."""
    suffix = path.suffix.lower()
    if suffix in (".csv", ".mcap", ".bag"):
        return suffix[1:]
    raise ConfigError(
        f"cannot tell the output format of {path} from its name; give --to "
        f"({', '.join(FORMATS)}; a ROS 2 bag folder is --to ros2)"
    )
