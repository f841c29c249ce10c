"""Where inputs and outputs live: local paths, or URLs through fsspec (``s3://``,
``gs://``, ``memory://``, ...; ``file://`` is a local path).

The graph's sources and sinks open local files (the MCAP and rosbag readers need random
access; the CSV reader could stream, but takes a path like the others), so a remote
input is *copied* to a local temporary file in fixed-size blocks (memory bounded, disk =
the file's size) and a remote output is written locally, then uploaded. Uploads are
atomic where the target filesystem allows it (see :func:`publish`).
"""

from __future__ import annotations

import glob
import os
import shutil
import uuid
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

#: Object stores: an object appears whole once its upload completes (a PUT, or a
#: multipart upload's completion, is atomic), and a "move" is a copy plus a delete.
OBJECT_STORES = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl"})
BLOCK = 1 << 20


@dataclass(frozen=True)
class Found:
    """An input file and what identifies its version (for ``--skip-existing``)."""

    url: str
    size: int | None
    version: str | None


def protocol(location: str) -> str:
    """``s3`` for ``s3://b/k``, ``file`` for a local path or ``file://`` URL."""
    if "://" not in location:
        return "file"
    proto = location.split("://", 1)[0].lower()
    return "file" if proto in ("file", "local") else proto


def is_remote(location: str) -> bool:
    return protocol(location) != "file"


def local_path(location: str) -> str:
    """A local path for a local location (``file:///a/b`` -> ``/a/b``)."""
    return location.split("://", 1)[1] if "://" in location else location


def name_of(location: str) -> str:
    return PurePosixPath(
        local_path(location) if not is_remote(location) else location.split("://", 1)[1]
    ).name


def join(directory: str, name: str) -> str:
    """``directory/name`` for a folder given as a path or a URL."""
    if is_remote(directory):
        return directory.rstrip("/") + "/" + name
    return str(Path(local_path(directory)).resolve() / name)


def normalise_dir(directory: str) -> str:
    return (
        directory.rstrip("/")
        if is_remote(directory)
        else str(Path(local_path(directory)).expanduser().resolve())
    )


def filesystem(location: str):
    """The fsspec filesystem and path of a URL (a clear one-line error without fsspec
    or without the protocol's package, e.g. s3fs)."""
    from imupipe.errors import ConfigError

    try:
        import fsspec
    except ImportError:  # pragma: no cover - fsspec comes with the dask extra
        raise ConfigError(
            f"{location}: URLs need fsspec: pip install 'imupipe[dask]' (or fsspec)"
        ) from None
    try:
        return fsspec.core.url_to_fs(location)
    except (ImportError, ValueError) as exc:
        raise ConfigError(f"{location}: {exc}") from None


def _version(info: dict[str, Any]) -> str | None:
    """An etag where the store gives one, else the modification time."""
    for key in ("ETag", "etag", "md5Hash", "mtime", "LastModified", "updated", "created"):
        value = info.get(key)
        if value is not None:
            if isinstance(value, datetime):
                return value.isoformat()
            return str(value).strip('"')
    return None


def expand(patterns: list[str] | tuple[str, ...]) -> list[Found]:
    """The files matching the glob patterns (``**`` recurses), sorted, without repeats.
    Raises ``EachError`` for a pattern that matches nothing."""
    from imupipe.fleet.batchrun import EachError

    found: list[Found] = []
    seen: set[str] = set()
    for pattern in patterns:
        if is_remote(pattern):
            fs, path = filesystem(pattern)
            fs.invalidate_cache()  # a long-lived process must see today's files and etags
            try:
                listing = fs.glob(path, detail=True)
            except OSError as exc:
                raise EachError(f"--each {pattern!r}: {exc}") from None
            items = [
                Found(fs.unstrip_protocol(p), info.get("size"), _version(info))
                for p, info in sorted(listing.items())
                if info.get("type", "file") != "directory"
            ]
        else:
            items = []
            expanded = os.path.expanduser(local_path(pattern))
            for m in sorted(glob.glob(expanded, recursive=True)):
                p = Path(m).resolve()
                st = p.stat()
                items.append(Found(str(p), st.st_size, str(st.st_mtime_ns)))
        if not items:
            raise EachError(f"--each {pattern!r} matches no file")
        for item in items:
            if item.url not in seen:
                seen.add(item.url)
                found.append(item)
    return found


def size_of(location: str) -> int | None:
    """Bytes of a file, or of every file in a folder (a ROS 2 bag); None if absent."""
    if is_remote(location):
        fs, path = filesystem(location)
        if not fs.exists(path):
            return None
        return int(fs.du(path, total=True))
    p = Path(local_path(location))
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return p.stat().st_size if p.is_file() else None


def stage(url: str, directory: str) -> str:
    """Copy a remote input to ``directory`` in blocks; returns the local path."""
    fs, path = filesystem(url)
    target = os.path.join(directory, PurePosixPath(path).name)
    with fs.open(path, "rb", block_size=BLOCK) as src, open(target, "wb") as dst:
        shutil.copyfileobj(src, dst, BLOCK)
    return target


def publish(local: str, url: str) -> None:
    """Upload a finished local output to ``url``, replacing what is there.

    On an object store the upload goes straight to the final key (the object appears
    whole, or not at all: a partial upload is never visible). Elsewhere (``memory://``,
    ``sftp://``, ``hdfs://``, ...) it goes to a temporary name beside the target and
    is moved into place, atomic where the filesystem's move is a rename."""
    fs, path = filesystem(url)
    recursive = os.path.isdir(local)
    parent = path.rsplit("/", 1)[0] if "/" in path else ""
    if protocol(url) in OBJECT_STORES:
        fs.put(local, path, recursive=recursive)
        return
    if parent:
        fs.makedirs(parent, exist_ok=True)
    name = path.rsplit("/", 1)[-1]
    temp = f"{parent}/.{name}.{uuid.uuid4().hex[:8]}.part" if parent else f".{name}.part"
    try:
        fs.put(local, temp, recursive=recursive)
        if fs.exists(path):
            fs.rm(path, recursive=True)
        fs.mv(temp, path, recursive=recursive)
    except BaseException:
        if fs.exists(temp):
            fs.rm(temp, recursive=True)
        raise


def makedirs(directory: str) -> None:
    if is_remote(directory):
        fs, path = filesystem(directory)
        fs.makedirs(path, exist_ok=True)
    else:
        Path(local_path(directory)).mkdir(parents=True, exist_ok=True)
