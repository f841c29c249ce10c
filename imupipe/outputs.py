"""Safe output files: every writer's temporary file, its commit and its leftovers.

One home for the rules of docs/reliability.md that concern files on disk:

- A temporary file (or folder) is created *in the target's folder* (so the final
  ``os.replace`` is atomic), under a random name ``.<name>.<random>.part``, with
  ``O_CREAT | O_EXCL | O_NOFOLLOW``: it can never be an existing file, and a symlink
  planted at that name is refused rather than followed.
- The final name is replaced only by :func:`commit`, which a writer calls once its
  output is complete (fsynced, then renamed, then the folder fsynced); a long output is
  put on disk as it is written (:class:`WriteBehind`), so that fsync is short.
- A temporary file left by an earlier run that crashed (perhaps the only copy of a
  recording) is never touched: :func:`warn_leftovers` says it is there, and it stays.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import stat
import threading
from pathlib import Path

log = logging.getLogger("imupipe.outputs")

#: suffix of every temporary output (a crash leaves files ending in it)
PART = ".part"
_ATTEMPTS = 16


def temp_name(path: Path) -> Path:
    """A fresh random temporary name beside ``path`` (not created)."""
    return path.with_name(f".{path.name}.{secrets.token_hex(6)}{PART}")


def leftovers(path: Path) -> list[Path]:
    """Temporary files of ``path`` that an earlier run left behind (oldest first)."""
    folder = path.parent
    try:
        found = [
            p
            for p in folder.glob(f".{_glob_escape(path.name)}.*{PART}")
            if len(p.name) == len(path.name) + 2 + 12 + len(PART)
        ]
        old = path.with_name(path.name + PART)  # the name older versions used
        if old.exists() or old.is_symlink():
            found.append(old)
    except OSError:
        return []

    def mtime(p: Path) -> float:
        try:
            return p.lstat().st_mtime
        except OSError:
            return 0.0

    return sorted(found, key=mtime)


def _glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[]" else c for c in name)


def warn_leftovers(path: Path, logger: logging.Logger | None = None) -> list[Path]:
    """Say (once per output) that a crashed run left temporary files; they are kept."""
    found = leftovers(path)
    if found:
        names = ", ".join(str(p) for p in found)
        (logger or log).warning(
            "%s: an earlier run left %s (it crashed, or is still running); kept it, "
            "untouched: recover or delete it yourself",
            path,
            names,
        )
    return found


def create_temp(path: Path) -> tuple[int, Path]:
    """Create a new, empty temporary file beside ``path``; return ``(fd, temp path)``.

    ``O_EXCL | O_NOFOLLOW``: never an existing file, never through a symlink. The
    folder must exist (sinks' folders are made when the graph is built)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    flags |= getattr(os, "O_CLOEXEC", 0)
    for _ in range(_ATTEMPTS):
        tmp = temp_name(path)
        try:
            return os.open(tmp, flags, 0o600), tmp
        except FileExistsError:
            continue  # a name clash (or a planted file or symlink): pick another name
    raise FileExistsError(f"{path}: could not create a fresh temporary file beside it")


def create_temp_dir(path: Path) -> Path:
    """Create a new, empty temporary folder beside ``path`` (``mkdir`` never follows a
    symlink and fails on any existing name)."""
    for _ in range(_ATTEMPTS):
        tmp = temp_name(path)
        try:
            tmp.mkdir(0o700)
            return tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{path}: could not create a fresh temporary folder beside it")


def open_temp(path: Path, buffering: int = 1 << 20):
    """:func:`create_temp` as a binary file object; returns ``(file, temp path)``."""
    fd, tmp = create_temp(path)
    try:
        return os.fdopen(fd, "wb", buffering=buffering), tmp
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise


def _public_mode(p: Path) -> None:
    """The mode a plain ``open`` would have given (temporary files start private)."""
    umask = os.umask(0)
    os.umask(umask)
    mode = 0o777 if p.is_dir() else 0o666
    with contextlib.suppress(OSError):
        os.chmod(p, mode & ~umask)


def fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (power loss)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


#: Bytes a long output gets between two background syncs (:class:`WriteBehind`).
SYNC_BYTES = 32 << 20


class WriteBehind:
    """Puts a long output on disk while it is still being written, on a thread of its
    own, so that the fsync of :func:`commit` at the end of the run (which the user waits
    for) finds at most :data:`SYNC_BYTES` not yet on disk.

    Why: on this project's 2-core machine a 306 MB CSV output took 0.26 s to fsync at
    the end, whatever write-back hint came before (``posix_fadvise``, even
    ``sync_file_range`` with waits: ext4's delayed allocation is only committed by an
    fsync); with an ``fdatasync`` every 32 MB while it is written, 0.01-0.04 s. The
    syncs wait for the disk, not the CPU, and the writer never waits for them: a sync
    asked for while one runs is left to the next call.

    The writer calls :meth:`wrote` with the bytes written so far (from the thread that
    writes, which flushes its buffer first) and :meth:`finish` before it closes the
    file; an error of a sync (``EIO``) is raised by :meth:`finish`."""

    def __init__(self, handle, every: int | None = None):
        self.handle = handle
        self.every = every or SYNC_BYTES
        self._asked = 0  # a sync was last asked for at this many bytes
        self._cond = threading.Condition()
        self._busy = False
        self._stopping = False
        self._error: OSError | None = None
        self._thread: threading.Thread | None = None
        self.syncs = 0  # done so far (for tests and the bench)

    def wrote(self, position: int) -> None:
        """The file has ``position`` bytes; start a sync if :attr:`every` more were
        written since the last one was asked for and none is running."""
        if position - self._asked < self.every or self._busy:
            return
        self.handle.flush()
        self._asked = position
        with self._cond:
            self._busy = True
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="sync behind", daemon=True
                )
                self._thread.start()
            self._cond.notify()

    def _run(self) -> None:
        fd = self.handle.fileno()
        sync = getattr(os, "fdatasync", os.fsync)  # macOS and Windows have no fdatasync
        while True:
            with self._cond:
                while not self._busy and not self._stopping:
                    self._cond.wait()
                if not self._busy:
                    return
            try:
                sync(fd)
                self.syncs += 1
            except OSError as exc:
                self._error = self._error or exc
            with self._cond:
                self._busy = False
                self._cond.notify_all()

    def finish(self) -> None:
        """Wait for a running sync and stop the thread; raise a sync's error."""
        if self._thread is not None:
            with self._cond:
                self._stopping = True
                self._cond.notify_all()
            self._thread.join()
            self._thread = None
        if self._error is not None:
            raise self._error


def fsync_contents(tmp: Path) -> None:
    """fsync a finished temporary file, or every file of a temporary folder (a ROS 2
    bag), so that the rename of :func:`commit` never puts an empty or partial file under
    the final name after a power loss."""
    files = [tmp] if not tmp.is_dir() else sorted(p for p in tmp.rglob("*") if p.is_file())
    for f in files:
        # Windows flushes a file only through a handle that may write to it
        mode = os.O_RDWR if os.name == "nt" else os.O_RDONLY
        fd = os.open(f, mode | getattr(os, "O_NOFOLLOW", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    if tmp.is_dir():
        fsync_dir(tmp)


def commit(tmp: Path, path: Path) -> Path:
    """Put the finished ``tmp`` under its final name ``path``, durably: its contents
    fsynced (:func:`fsync_contents`; short after a :class:`WriteBehind`), the rename
    (atomic), then the folder fsynced."""
    _public_mode(tmp)
    fsync_contents(tmp)
    os.replace(tmp, path)
    fsync_dir(path.parent)
    return path


def discard(tmp: Path) -> None:
    """Remove a temporary file or folder of ours (never anything else)."""
    with contextlib.suppress(OSError):
        if tmp.is_dir() and not tmp.is_symlink():
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)


def kept(tmp: Path, path: Path, logger: logging.Logger | None = None, what: str = "") -> Path:
    """The run failed: leave ``tmp`` where it is (``path`` stays as it was) and say so."""
    _public_mode(tmp)
    fsync_dir(tmp.parent)
    (logger or log).warning(
        "%s was not replaced (the run failed); what was written%s is kept in %s",
        path,
        f" ({what})" if what else "",
        tmp,
    )
    return tmp


def write_bytes(path: Path, data: bytes) -> Path:
    """Write a small file atomically: temporary file, then :func:`commit`."""
    f, tmp = open_temp(path)
    try:
        with f:
            f.write(data)
    except BaseException:
        discard(tmp)
        raise
    return commit(tmp, path)


def is_special(path: Path) -> str | None:
    """What ``path`` is if it cannot be an output file: 'a folder', 'a device', ..."""
    try:
        st = path.stat()
    except OSError:
        return None
    if stat.S_ISDIR(st.st_mode):
        return "a folder"
    if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode):
        return "a device"
    if stat.S_ISFIFO(st.st_mode):
        return "a pipe (FIFO)"
    if stat.S_ISSOCK(st.st_mode):
        return "a socket"
    return None


__all__ = [
    "PART",
    "SYNC_BYTES",
    "WriteBehind",
    "commit",
    "create_temp",
    "create_temp_dir",
    "discard",
    "fsync_contents",
    "fsync_dir",
    "is_special",
    "kept",
    "leftovers",
    "open_temp",
    "temp_name",
    "warn_leftovers",
    "write_bytes",
]
