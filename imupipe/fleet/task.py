"""The per-file task every executor runs: :func:`run_task` (a local process pool and a
Dask cluster run the very same function).

It wraps :func:`imupipe.fleet.batchrun.run_job` with what a worker elsewhere needs:
a remote input is first copied to a local temporary file, remote outputs are written
locally and uploaded once the run succeeded (:mod:`.locations`), and the result says
which worker ran it and the size of every output (``--skip-existing`` checks them).

A *transient* failure (an I/O error that may well not happen again: a reset connection,
a timeout, EIO) raises :class:`TransientIOError`, so that the executor's retries
(``--retry N``: Dask's own ``retries=``) run it again. Everything else, and every data
error, is a result with ``ok: False``: retrying a corrupt file only fails it again.
"""

from __future__ import annotations

import errno
import os
import socket
import tempfile
from typing import Any

from imupipe.fleet import locations

#: OSErrors that will not go away by trying again.
_PERMANENT = (
    FileNotFoundError,
    PermissionError,
    IsADirectoryError,
    NotADirectoryError,
    FileExistsError,
)
_PERMANENT_ERRNOS = frozenset(
    {errno.ENOENT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EINVAL,
     errno.ENAMETOOLONG, errno.EISDIR, errno.ENOTDIR, errno.EEXIST}
)  # fmt: skip


class TransientIOError(Exception):
    """An input failed with an I/O error worth retrying (the message is one line)."""


def is_transient(exc: BaseException | None) -> bool:
    """Whether ``exc``, or an error it was raised from, is a retryable I/O error."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, OSError) and not isinstance(exc, _PERMANENT):
            return exc.errno not in _PERMANENT_ERRNOS
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


def worker_name() -> str:
    """The Dask worker's address, else host:pid."""
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def _one_line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def run_task(job: dict[str, Any]) -> dict[str, Any]:
    """Run one job of :func:`~imupipe.fleet.batchrun.plan_jobs` wherever this is
    called; returns :func:`run_job`'s result plus ``worker`` and ``output_sizes``, with
    the job's own input and output locations (URLs stay URLs). Raises
    :class:`TransientIOError` for a retryable I/O error, nothing else."""
    from imupipe.fleet.batchrun import run_job

    paths: dict[str, str] = job["paths"]
    remote = {k: v for k, v in paths.items() if locations.is_remote(v)}
    if not remote:
        result = run_job(**job)
        return _finish(result, job)
    with tempfile.TemporaryDirectory(prefix="imupipe-task-") as tmp:
        local = dict(paths)
        uploads: dict[str, str] = {}
        rename: dict[str, str] = {}
        os.makedirs(os.path.join(tmp, "in"))
        os.makedirs(os.path.join(tmp, "out"))
        for key, url in remote.items():
            if key.startswith("sources."):
                try:
                    local[key] = locations.stage(url, os.path.join(tmp, "in"))
                except Exception as exc:
                    return _io_failure(job, f"cannot read {url}: {_one_line(exc)}", exc)
            else:
                local[key] = os.path.join(tmp, "out", locations.name_of(url))
                uploads[local[key]] = url
            rename[local[key]] = url
        result = run_job(**{**job, "input": local.get(_source_key(job), job["input"]),
                            "paths": local})  # fmt: skip
        if result["ok"]:
            for path, url in uploads.items():
                try:
                    locations.publish(path, url)
                except Exception as exc:
                    return _io_failure(job, f"cannot write {url}: {_one_line(exc)}", exc)
        for path, url in rename.items():  # messages name the job's locations
            if result["error"]:
                result["error"] = result["error"].replace(path, url)
        result["input"] = job["input"]
        result["outputs"] = [v for k, v in paths.items() if k.startswith("sinks.")]
        result["staged"] = any(k.startswith("sources.") for k in remote)
        return _finish(result, job, sizes_from=local)


def _source_key(job: dict[str, Any]) -> str:
    return next(k for k in job["paths"] if k.startswith("sources."))


def _finish(
    result: dict[str, Any], job: dict[str, Any], sizes_from: dict[str, str] | None = None
) -> dict[str, Any]:
    if result.get("transient"):
        raise TransientIOError(f"{job['input']}: {result['error']}")
    paths = sizes_from or job["paths"]
    result["output_sizes"] = (
        [locations.size_of(v) for k, v in paths.items() if k.startswith("sinks.")]
        if result["ok"]
        else []
    )
    result["worker"] = worker_name()
    result.setdefault("staged", False)
    return result


def _io_failure(job: dict[str, Any], message: str, exc: BaseException) -> dict[str, Any]:
    if is_transient(exc):
        raise TransientIOError(message) from None
    from imupipe.fleet.batchrun import failed_result

    result = failed_result(job, message)
    result["worker"] = worker_name()
    result["output_sizes"] = []
    return result
