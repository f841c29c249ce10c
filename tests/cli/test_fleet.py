"""``--each`` beyond one machine: a real Dask cluster (``--executor dask://...``), a
manifest, ``--skip-existing`` after a SIGINT, ``--retry`` for transient I/O errors only,
and inputs/outputs by fsspec URL (``memory://``).

One ``dask.distributed.LocalCluster`` (2 worker processes, one thread each) serves every
test of the module; the inputs are small generated CSV logs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import fsspec
import pytest
from click.testing import CliRunner
from fsspec.implementations.memory import MemoryFileSystem

from imupipe.fleet.manifest import NAME, comparable
from tests.cli.test_each import GRAPH, RAW
from tests.conftest import REPO
from tests.waiting import wait_until

distributed = pytest.importorskip(
    "distributed", reason="the dask extra (in the test extra) is not installed"
)

N = 12
BROKEN = "log-03.csv"


def _generate(logs: Path) -> list[Path]:
    """12 logs of different lengths (2,100..3,000 samples), the fourth one corrupt."""
    header, *rows = RAW.read_text().splitlines(keepends=True)
    logs.mkdir(parents=True)
    made = []
    for i in range(N):
        body = rows[: 2100 + 75 * i]
        if f"log-{i:02d}.csv" == BROKEN:
            body = [*body[:300], "1,2,3\n", *body[300:]]
        p = logs / f"log-{i:02d}.csv"
        p.write_text(header + "".join(body))
        made.append(p)
    return made


def imupipe(*args: str | Path) -> tuple[int, str]:
    """The command line in-process: (exit code, stderr)."""
    import logging

    import typer

    from imupipe.cli.app import app

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        r = CliRunner().invoke(typer.main.get_command(app), [str(a) for a in args])
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
    return r.exit_code, r.stderr


def outputs_of(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.csv"))}


def manifest_of(folder: Path) -> list[dict]:
    """The manifest, comparable across runs: without seconds/finished/worker, and with
    the output folder's path replaced by OUT."""
    lines = (folder / NAME).read_text().splitlines()
    text = "\n".join(json.dumps(comparable(json.loads(x))) for x in lines)
    return [json.loads(x) for x in text.replace(str(folder), "OUT").splitlines()]


@pytest.fixture(scope="module")
def cluster():
    """The one LocalCluster of this module: 2 worker processes, one run each."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, resources={"imupipe": 1},
        dashboard_address=":0", silence_logs=40,
    ) as c:  # fmt: skip
        yield c.scheduler_address


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The graph, the 12 logs, and the process pool's outputs (the reference)."""
    root = tmp_path_factory.mktemp("fleet")
    (root / "graph.yaml").write_text(GRAPH)
    _generate(root / "logs")
    code, stderr = imupipe(
        "run", root / "graph.yaml", "--each", f"{root}/logs/*.csv",
        "--out-dir", root / "pool", "--jobs", "2",
    )  # fmt: skip
    assert code == 1, stderr
    assert f"{N} inputs: {N - 1} ok, 1 failed" in stderr
    return root


def test_dask_outputs_are_the_pools_byte_for_byte(fleet, cluster):
    out = fleet / "dask"
    code, stderr = imupipe(
        "run", fleet / "graph.yaml", "--each", f"{fleet}/logs/*.csv",
        "--out-dir", out, "--executor", cluster.replace("tcp://", "dask://"),
    )  # fmt: skip
    assert code == 1, stderr
    failed = [x for x in stderr.splitlines() if "FAILED" in x]
    assert len(failed) == 1 and BROKEN in failed[0] and ":302: expected 14 columns" in failed[0]
    assert f"{N} inputs: {N - 1} ok, 1 failed" in stderr and f"on dask {cluster}" in stderr
    assert "with 2 jobs" in stderr
    # progress across the cluster: files done/failed/remaining and samples/s
    assert f"[{N}/{N} done, 1 failed, 0 remaining; " in stderr and " samples/s]" in stderr
    pool = outputs_of(fleet / "pool")
    assert len(pool) == 2 * (N - 1) and not any(BROKEN[:-4] in name for name in pool)
    assert outputs_of(out) == pool
    manifest = [json.loads(x) for x in (out / NAME).read_text().splitlines()]
    assert [Path(e["input"]).name for e in manifest] == [f"log-{i:02d}.csv" for i in range(N)]
    by_name = {Path(e["input"]).name: e for e in manifest}
    assert by_name[BROKEN]["status"] == "failed" and "expected 14 columns" in by_name[BROKEN]["error"]
    assert by_name[BROKEN]["outputs"] == []
    good = by_name["log-00.csv"]
    assert good["status"] == "ok" and good["rows"] == 2100 and good["error"] is None
    assert sorted(good["outputs"]) == [str(out / "log-00.attitude.csv"), str(out / "log-00.csv")]
    assert all(e["worker"].startswith("tcp://") for e in manifest)
    assert len({e["worker"] for e in manifest}) <= 2
    # the pool's manifest is the same but for the volatile fields
    assert manifest_of(out) == manifest_of(fleet / "pool")


def _lines(path: Path) -> int:
    try:
        return sum(1 for x in path.read_text().splitlines() if x.endswith("}"))
    except FileNotFoundError:
        return 0


def test_sigint_then_skip_existing_ends_like_an_uninterrupted_run(fleet, cluster):
    out = fleet / "resumed"
    args = [
        "run", str(fleet / "graph.yaml"), "--each", f"{fleet}/logs/*.csv",
        "--out-dir", str(out), "--executor", cluster, "--batch-size", "128",
    ]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "imupipe", *args],
        cwd=REPO, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
    )  # fmt: skip

    def half_recorded() -> bool:
        assert proc.poll() is None, proc.stderr.read()
        return _lines(out / NAME) >= N // 2

    wait_until(half_recorded, "the run to record half of its inputs")
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    first = [json.loads(x) for x in (out / NAME).read_text().splitlines()]
    assert N // 2 <= len(first) < N, "the run finished before the interrupt"
    done_first = {e["input"] for e in first if e["status"] == "ok"}

    code, stderr = imupipe(*args, "--skip-existing")
    assert code == 1, stderr  # the corrupt input fails again: it is never "done"
    assert f"{len(done_first)} input{'s' if len(done_first) != 1 else ''} done before" in stderr
    ran = {x.split()[2].rstrip(":") for x in stderr.splitlines() if x.startswith(("imupipe: ok ", "imupipe: FAILED "))}
    assert ran == {str(p) for p in sorted((fleet / "logs").glob("*.csv"))} - done_first
    assert f"{N} inputs: {N - 1 - len(done_first)} ok, 1 failed, {len(done_first)} skipped" in stderr

    # the same as an uninterrupted run with the same command line
    whole = fleet / "whole"
    code, _ = imupipe(*[str(whole) if a == str(out) else a for a in args])
    assert code == 1
    assert outputs_of(out) == outputs_of(whole) == outputs_of(fleet / "pool")
    assert manifest_of(out) == manifest_of(whole)

    # and a third run skips every good input
    code, stderr = imupipe(*args, "--skip-existing", "-q")
    assert f"{N} inputs: 0 ok, 1 failed, {N - 1} skipped" in stderr


def test_skip_existing_reruns_what_changed(fleet, cluster, tmp_path):
    """A changed input, a missing output, a changed graph: not skipped."""
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("log-00.csv", "log-01.csv", "log-02.csv"):
        (logs / name).write_bytes((fleet / "logs" / name).read_bytes())
    (tmp_path / "graph.yaml").write_text(GRAPH)
    args = ["run", tmp_path / "graph.yaml", "--each", f"{logs}/*.csv", "--out-dir",
            tmp_path / "out", "--executor", cluster, "--skip-existing"]  # fmt: skip
    assert imupipe(*args)[0] == 0
    with open(logs / "log-00.csv", "a") as f:  # a new row: size and mtime change
        f.write((fleet / "logs" / "log-01.csv").read_text().splitlines()[-1] + "\n")
    (tmp_path / "out" / "log-01.attitude.csv").unlink()
    code, stderr = imupipe(*args)
    assert code == 0, stderr
    assert "1 input done before" in stderr and "3 inputs: 2 ok, 0 failed, 1 skipped" in stderr
    (tmp_path / "graph.yaml").write_text(GRAPH.replace("arduimu_v3}", "arduimu_v3} ", 1))
    code, stderr = imupipe(*args)
    assert "3 inputs: 3 ok, 0 failed;" in stderr


class FlakyFileSystem(MemoryFileSystem):
    """An in-memory store whose first read of each file fails with a reset connection
    (a transient error); it counts every read."""

    protocol = "flaky"
    store: dict = {}
    pseudo_dirs = [""]
    reads: dict[str, int] = {}

    @classmethod
    def _strip_protocol(cls, path):
        return super()._strip_protocol(str(path).removeprefix("flaky://"))

    def _open(self, path, mode="rb", **kwargs):
        path = self._strip_protocol(path)
        if "r" in mode:
            n = self.reads[path] = self.reads.get(path, 0) + 1
            if n == 1:
                raise ConnectionResetError(104, "Connection reset by peer")
        return super()._open(path, mode, **kwargs)


@pytest.fixture
def flaky(fleet):
    fsspec.register_implementation("flaky", FlakyFileSystem, clobber=True)
    FlakyFileSystem.store.clear()
    FlakyFileSystem.reads.clear()
    fs = FlakyFileSystem()
    for name in ("log-00.csv", BROKEN):
        fs.pipe(f"/logs/{name}", (fleet / "logs" / name).read_bytes())
    return fs


def test_retry_is_for_transient_io_errors_only(fleet, flaky, tmp_path):
    base = ["run", fleet / "graph.yaml", "--each", "flaky://logs/*.csv", "--jobs", "1"]
    code, stderr = imupipe(*base, "--out-dir", tmp_path / "no-retry")
    assert code == 1
    assert "transient I/O error: cannot read flaky:///logs/log-00.csv: ConnectionResetError" in stderr
    flaky.reads.clear()
    code, stderr = imupipe(*base, "--out-dir", tmp_path / "retry", "--retry", "3")
    assert code == 1, stderr
    assert "2 inputs: 1 ok, 1 failed" in stderr
    assert flaky.reads == {"/logs/log-00.csv": 2, f"/logs/{BROKEN}": 2}  # 1 failed read + 1
    failed = [x for x in stderr.splitlines() if "FAILED" in x]
    assert len(failed) == 1 and "expected 14 columns" in failed[0]  # a data error: not retried
    assert (tmp_path / "retry" / "log-00.csv").read_bytes() == (fleet / "pool" / "log-00.csv").read_bytes()


def test_memory_urls_in_and_out(fleet):
    fs = fsspec.filesystem("memory")
    for name in ("log-00.csv", "log-01.csv", BROKEN):
        fs.pipe(f"/fleet/logs/{name}", (fleet / "logs" / name).read_bytes())
    args = ["run", fleet / "graph.yaml", "--each", "memory://fleet/logs/*.csv",
            "--out-dir", "memory://fleet/out"]  # fmt: skip
    code, stderr = imupipe(*args)
    assert code == 1, stderr
    assert "copied to a local temporary file" in stderr
    assert "3 inputs: 2 ok, 1 failed" in stderr and "with 1 job" in stderr
    failed = [x for x in stderr.splitlines() if "FAILED" in x]
    assert f"FAILED memory:///fleet/logs/{BROKEN}: " in failed[0]
    assert f"memory:///fleet/logs/{BROKEN}:302: expected 14 columns" in failed[0]  # not the temp copy
    names = sorted(p.rsplit("/", 1)[1] for p in fs.ls("/fleet/out", detail=False))
    assert names == ["imupipe-manifest.jsonl", "log-00.attitude.csv", "log-00.csv",
                     "log-01.attitude.csv", "log-01.csv"]  # fmt: skip  # no temporaries left
    for name in names[1:]:
        assert fs.cat(f"/fleet/out/{name}") == (fleet / "pool" / name).read_bytes()
    entries = [json.loads(x) for x in fs.cat("/fleet/out/" + NAME).decode().splitlines()]
    assert [e["status"] for e in entries] == ["ok", "ok", "failed"]
    assert entries[0]["outputs"] == ["memory://fleet/out/log-00.attitude.csv", "memory://fleet/out/log-00.csv"]
    code, stderr = imupipe(*args, "--skip-existing")
    assert "3 inputs: 0 ok, 1 failed, 2 skipped" in stderr
    fs.rm("/fleet", recursive=True)


def test_memory_urls_need_one_process(fleet):
    code, stderr = imupipe("run", fleet / "graph.yaml", "--each", "memory://x/*.csv",
                           "--out-dir", "memory://y", "--executor", "dask")  # fmt: skip
    assert code == 2
    assert "matches no file" in stderr  # checked first; then with a file:
    fsspec.filesystem("memory").pipe("/x/a.csv", RAW.read_bytes())
    code, stderr = imupipe("run", fleet / "graph.yaml", "--each", "memory://x/*.csv",
                           "--out-dir", "memory://y", "--executor", "dask")  # fmt: skip
    assert code == 2 and "memory:// lives in one process" in stderr
    fsspec.filesystem("memory").rm("/x", recursive=True)


def test_without_dask_the_message_names_the_extra(fleet, tmp_path):
    blocked = (
        "import sys; sys.modules['distributed'] = None; "
        "from imupipe.cli.app import main; sys.argv[0] = 'imupipe'; main()"
    )
    r = subprocess.run(
        [sys.executable, "-c", blocked, "run", str(fleet / "graph.yaml"), "--each",
         f"{fleet}/logs/log-00.csv", "--out-dir", str(tmp_path), "--executor", "dask"],
        capture_output=True, text=True, timeout=120, env={**os.environ},
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        "imupipe: error: --executor dask needs Dask: pip install 'imupipe[dask]'"
    )


def test_unknown_executor_is_a_usage_error(fleet, tmp_path):
    code, stderr = imupipe("run", fleet / "graph.yaml", "--each", f"{fleet}/logs/log-00.csv",
                           "--out-dir", tmp_path, "--executor", "ray")  # fmt: skip
    assert code == 2 and "--executor 'ray'" in stderr
