"""``--each 's3://...' --out-dir s3://...`` against a real S3 API: moto's server on
loopback (offline), through s3fs, the way a user's run reaches AWS or MinIO."""

from __future__ import annotations

import json

import pytest

from imupipe.fleet.manifest import NAME
from tests.cli.test_each import GRAPH, RAW
from tests.cli.test_fleet import imupipe

moto_server = pytest.importorskip(
    "moto.server", reason="needs moto[server] and s3fs (both in the test extra)"
)
s3fs = pytest.importorskip("s3fs", reason="needs moto[server] and s3fs (both in the test extra)")


@pytest.fixture(scope="module")
def endpoint():
    import logging

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def bucket(endpoint, monkeypatch, tmp_path):
    """A bucket with two logs, one corrupt; credentials and endpoint the fsspec way
    (environment and fsspec's config, as ``FSSPEC_S3='{"endpoint_url": ...}'`` sets)."""
    import fsspec

    for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.setenv(key, "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.setitem(fsspec.config.conf, "s3", {"endpoint_url": endpoint})
    fs = s3fs.S3FileSystem(endpoint_url=endpoint, skip_instance_cache=True)
    fs.mkdir("flights")
    fs.pipe("flights/logs/a.csv", RAW.read_bytes())
    lines = RAW.read_text().splitlines(keepends=True)
    fs.pipe("flights/logs/broken.csv", "".join([*lines[:300], "1,2,3\n", *lines[300:]]).encode())
    (tmp_path / "graph.yaml").write_text(GRAPH)
    yield fs
    fs.rm("flights", recursive=True)


def test_s3_in_and_out_with_a_manifest_and_etags(bucket, tmp_path):
    args = ["run", tmp_path / "graph.yaml", "--each", "s3://flights/logs/*.csv",
            "--out-dir", "s3://flights/out", "--jobs", "1"]  # fmt: skip
    code, stderr = imupipe(*args)
    assert code == 1, stderr
    assert "2 inputs: 1 ok, 1 failed" in stderr
    assert "FAILED s3://flights/logs/broken.csv: " in stderr
    assert "s3://flights/logs/broken.csv:301: expected 14 columns, got 3" in stderr
    bucket.invalidate_cache()
    assert sorted(bucket.ls("flights/out")) == [
        "flights/out/a.attitude.csv", "flights/out/a.csv", "flights/out/" + NAME,
    ]  # fmt: skip
    assert bucket.cat("flights/out/a.csv") == RAW.read_bytes()
    local = tmp_path / "local"
    imupipe("run", tmp_path / "graph.yaml", "--each", str(RAW), "--out-dir", local)
    assert bucket.cat("flights/out/a.attitude.csv") == (local / "synth-a.raw.attitude.csv").read_bytes()
    entries = [json.loads(x) for x in bucket.cat("flights/out/" + NAME).decode().splitlines()]
    assert [e["status"] for e in entries] == ["ok", "failed"]
    assert entries[0]["input_version"] == bucket.info("flights/logs/a.csv")["ETag"].strip('"')

    code, stderr = imupipe(*args, "--skip-existing")
    assert "2 inputs: 0 ok, 1 failed, 1 skipped" in stderr
    bucket.pipe("flights/logs/a.csv", RAW.read_bytes())  # uploaded again, the same bytes
    code, stderr = imupipe(*args, "--skip-existing")
    assert "1 skipped" in stderr  # same content, same etag: still done
    bucket.pipe("flights/logs/a.csv", b"".join(RAW.read_bytes().splitlines(keepends=True)[:2000]))
    code, stderr = imupipe(*args, "--skip-existing")
    assert "2 inputs: 1 ok, 1 failed;" in stderr  # a new etag: run again
