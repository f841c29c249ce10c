"""imupipe.outputs.WriteBehind and commit's fsync: a long output is put on disk while it
is written, on a thread of its own, and the rename comes after an fsync."""

from __future__ import annotations

import os
import threading

import pytest

from imupipe import outputs


def test_syncs_run_beside_the_writer_and_never_make_it_wait(tmp_path, monkeypatch):
    release = threading.Event()
    started = threading.Event()
    calls = []

    def slow_sync(fd):
        calls.append(os.fstat(fd).st_size)
        started.set()
        release.wait(60)  # a slow disk: held until the writer is done

    monkeypatch.setattr(os, "fdatasync", slow_sync)
    with open(tmp_path / "f", "wb") as f:
        behind = outputs.WriteBehind(f, every=10)
        f.write(b"a" * 10)
        behind.wrote(10)
        assert started.wait(60)
        for n in range(20, 100, 10):  # the writer goes on while the sync waits
            f.write(b"a" * 10)
            behind.wrote(n)
        assert calls == [10]  # asked for while one ran: left to the next call
        release.set()
        behind.finish()
    assert behind.syncs == 1


def test_a_sync_error_is_raised_by_finish(tmp_path, monkeypatch):
    def failing(fd):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "fdatasync", failing)
    with open(tmp_path / "f", "wb") as f:
        behind = outputs.WriteBehind(f, every=1)
        f.write(b"abc")
        behind.wrote(3)
        with pytest.raises(OSError, match="Input/output error"):
            behind.finish()


def test_commit_fsyncs_a_file_and_every_file_of_a_folder_before_the_rename(tmp_path, monkeypatch):
    order = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(
        os,
        "fsync",
        lambda fd: (order.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))), real_fsync(fd))[1],
    )
    monkeypatch.setattr(
        os, "replace", lambda a, b: (order.append(("replace", str(a))), real_replace(a, b))[1]
    )
    fd, tmp = outputs.create_temp(tmp_path / "out.csv")
    os.write(fd, b"x\n")
    os.close(fd)
    outputs.commit(tmp, tmp_path / "out.csv")
    assert order[:2] == [("fsync", str(tmp)), ("replace", str(tmp))]
    assert (tmp_path / "out.csv").read_bytes() == b"x\n"

    order.clear()
    folder = outputs.create_temp_dir(tmp_path / "bag")
    (folder / "bag_0.mcap").write_bytes(b"m")
    (folder / "metadata.yaml").write_bytes(b"y")
    outputs.commit(folder, tmp_path / "bag")
    synced = {p for what, p in order[: order.index(("replace", str(folder)))] if what == "fsync"}
    assert {str(folder / "bag_0.mcap"), str(folder / "metadata.yaml")} <= synced
    assert sorted(p.name for p in (tmp_path / "bag").iterdir()) == ["bag_0.mcap", "metadata.yaml"]
