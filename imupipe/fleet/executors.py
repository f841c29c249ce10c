"""Who runs the per-file task (:func:`imupipe.fleet.task.run_task`): a local process
pool (the default) or a Dask cluster (``--executor dask`` / ``dask://HOST:PORT``).

Both implement :class:`Executor`: ``run(jobs, on_result, retries)`` runs every job,
calls ``on_result`` with each result as it completes, and returns the results in the
order of ``jobs``. A failed input never stops the others; a job is run again only for a
transient I/O error (:class:`~imupipe.fleet.task.TransientIOError`), at most
``retries`` times. Dask's own machinery does the work there: futures, ``as_completed``,
``retries=``, and a worker resource ``imupipe=1`` that caps each worker at one run.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from imupipe.errors import ConfigError
from imupipe.fleet.task import TransientIOError, run_task

Result = dict[str, Any]
OnResult = Callable[[Result], None]

#: The worker resource a run holds (workers started with ``--resources imupipe=1``).
RESOURCE = "imupipe"


class Executor(Protocol):
    """Runs jobs of :func:`~imupipe.fleet.batchrun.plan_jobs` somewhere."""

    #: how many runs go at once (for the summary)
    workers: int
    #: e.g. " on dask tcp://10.0.0.5:8786", "" for the local pool
    where: str
    #: the Dask dashboard's address, if there is one
    dashboard: str | None
    #: whether jobs run in this very process (memory:// works only then)
    in_process: bool

    def run(
        self, jobs: Sequence[dict[str, Any]], on_result: OnResult, retries: int = 0
    ) -> list[Result]: ...

    def close(self) -> None: ...


def _failed(job: dict[str, Any], error: str) -> Result:
    from imupipe.fleet.batchrun import failed_result

    return failed_result(job, error)


def _gave_up(job: dict[str, Any], exc: BaseException, retries: int) -> Result:
    tries = f" (after {retries} retr{'y' if retries == 1 else 'ies'})" if retries else ""
    return _failed(job, f"transient I/O error{tries}: {exc}")


class _Base:
    workers = 1
    where = ""
    dashboard: str | None = None
    in_process = False

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        pass


class PoolExecutor(_Base):
    """``n_jobs`` spawned worker processes on this machine (1: in this process)."""

    def __init__(self, n_jobs: int | None = None) -> None:
        self.workers = max(1, n_jobs or os.cpu_count() or 1)
        self.in_process = self.workers == 1

    def run(
        self, jobs: Sequence[dict[str, Any]], on_result: OnResult, retries: int = 0
    ) -> list[Result]:
        results: list[Result | None] = [None] * len(jobs)

        def done(i: int, r: Result) -> None:
            results[i] = r
            on_result(r)

        if self.workers == 1 or len(jobs) <= 1:
            for i, job in enumerate(jobs):
                for attempt in range(retries + 1):
                    try:
                        r = run_task(job)
                    except TransientIOError as exc:
                        if attempt < retries:
                            continue
                        r = _gave_up(job, exc, retries)
                    break
                done(i, r)
            return results  # type: ignore[return-value]

        # spawn: workers import imupipe afresh (no forked locks or threads); each worker
        # runs many inputs, so numba starts once per worker, not once per input.
        ctx = multiprocessing.get_context("spawn")
        pending = [(i, 0) for i in range(len(jobs))]
        n = min(self.workers, len(jobs))
        with ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
            futures: dict[Future, tuple[int, int]] = {}
            try:
                while pending or futures:
                    while pending and len(futures) < 2 * n:
                        i, attempt = pending.pop(0)
                        futures[pool.submit(run_task, jobs[i])] = (i, attempt)
                    finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                    for f in finished:
                        i, attempt = futures.pop(f)
                        try:
                            r = f.result()
                        except TransientIOError as exc:
                            if attempt < retries:
                                pending.append((i, attempt + 1))
                                continue
                            r = _gave_up(jobs[i], exc, retries)
                        except BrokenProcessPool:
                            r = _failed(
                                jobs[i], "the worker process died (out of memory? a crash?)"
                            )
                        except Exception as exc:
                            r = _failed(jobs[i], f"{type(exc).__name__}: {exc}")
                        done(i, r)
            except BrokenProcessPool:
                pass
            except KeyboardInterrupt:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
        # after a broken pool: whatever did not run
        for i, job in enumerate(jobs):
            if results[i] is None:
                done(i, _failed(job, "not run: the process pool broke"))
        return results  # type: ignore[return-value]


DASK_EXTRA = "--executor dask needs Dask: pip install 'imupipe[dask]'"


class DaskExecutor(_Base):
    """A Dask cluster: a new ``LocalCluster`` (``address=None``: ``n_jobs`` worker
    processes of one thread each) or an existing one's scheduler (``tcp://HOST:PORT``)."""

    def __init__(self, address: str | None = None, n_jobs: int | None = None) -> None:
        try:
            import logging
            import warnings

            from distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError(DASK_EXTRA) from None
        self.cluster = None
        if address is None:
            n = max(1, n_jobs or os.cpu_count() or 1)
            with warnings.catch_warnings():  # "port 8787 is in use": we print the link
                warnings.filterwarnings("ignore", "Port .* is already in use", UserWarning)
                self.cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    resources={RESOURCE: 1},
                    silence_logs=logging.ERROR,
                )
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"cannot reach the Dask scheduler {address}: {exc}") from None
        info = self.client.scheduler_info()
        workers = info.get("workers", {}).values()
        # one run per worker process if every worker offers the resource, else let the
        # cluster's threads decide (a resource no worker has would wait forever)
        self.resources = (
            {RESOURCE: 1}
            if workers and all(RESOURCE in w.get("resources", {}) for w in workers)
            else None
        )
        self.workers = (
            sum(int(w.get("resources", {}).get(RESOURCE, 1)) for w in workers)
            if self.resources
            else sum(int(w.get("nthreads", 1)) for w in workers)
        ) or 1
        self.where = f" on dask {info.get('address', address or 'LocalCluster')}"
        self.dashboard = (
            self.client.dashboard_link if "dashboard" in info.get("services", {}) else None
        )

    def run(
        self, jobs: Sequence[dict[str, Any]], on_result: OnResult, retries: int = 0
    ) -> list[Result]:
        import uuid

        from distributed import as_completed

        results: list[Result | None] = [None] * len(jobs)
        token = uuid.uuid4().hex[:8]
        index = {}
        futures = []
        for i, job in enumerate(jobs):
            f = self.client.submit(
                run_task,
                job,
                key=f"imupipe-{token}-{i}",
                pure=False,
                retries=retries,
                resources=self.resources,
            )
            index[f.key] = i
            futures.append(f)
        try:
            for f in as_completed(futures):
                i = index[f.key]
                try:
                    r = f.result()
                except TransientIOError as exc:
                    r = _gave_up(jobs[i], exc, retries)
                except Exception as exc:  # KilledWorker (a worker died), CancelledError, ...
                    line = str(exc).splitlines()[0] if str(exc) else ""
                    r = _failed(jobs[i], f"{type(exc).__name__}: {line}")
                f.release()
                results[i] = r
                on_result(r)
        except BaseException:
            self.client.cancel([f for f in futures if not f.done()])
            raise
        return results  # type: ignore[return-value]

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def parse_executor(spec: str) -> str | None:
    """Check ``--executor``: ``pool``, ``dask`` or a scheduler address (``dask://HOST:PORT``,
    ``tcp://``, ``tls://``); returns the scheduler's address (None for ``pool`` and ``dask``).
    Raises ``ConfigError`` (exit 2) for anything else."""
    if spec == "pool":
        return None
    address = None
    if spec != "dask":
        prefixes = (("dask://", "tcp://"), ("tcp://", "tcp://"), ("tls://", "tls://"))
        address = next(
            (proto + spec[len(p) :] for p, proto in prefixes
             if spec.startswith(p) and len(spec) > len(p)),
            None,
        )  # fmt: skip
    if spec == "dask" or address:
        try:
            import distributed  # noqa: F401  (checked before anything is planned)
        except ImportError:
            raise ConfigError(DASK_EXTRA) from None
        return address
    raise ConfigError(
        f"--executor {spec!r}: use 'pool' (the default), 'dask' or 'dask://HOST:PORT'"
    )


def make_executor(spec: str, n_jobs: int | None) -> Executor:
    """``pool`` (default), ``dask`` (a new LocalCluster of ``n_jobs`` workers) or
    ``dask://HOST:PORT`` (an existing scheduler; ``tcp://``/``tls://`` also work)."""
    address = parse_executor(spec)
    if spec == "pool":
        return PoolExecutor(n_jobs)
    return DaskExecutor(address, n_jobs)
