"""The foxglove sink, live: the emulator plays a recording on a real pty, a graph reads
it (serial -> thesis chain -> csv + foxglove) and real WebSocket clients (the
``websockets`` package, Foxglove's subprotocol) connect to the sink's server."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from imupipe.cli.emulate import records_for
from imupipe.errors import GraphError
from imupipe.pipeline.executor import run_graph
from imupipe.serial import PtyEmulator
from imupipe.testing import build_yaml
from tests.conftest import DATA
from tests.formats.test_transforms import (
    assert_same_rotation,
    csv_dcm,
    expected_xyzw,
)
from tests.waiting import wait_until

RAW_CSV = DATA / "vectors" / "synth-a.raw.csv"
SUBPROTOCOL = "foxglove.sdk.v1"
TIMEOUT = 120  # generous: the machine is shared

GRAPH = """\
imupipe: 1
description: live thesis DCM from the emulator
sources:
  imu: {{plugin: serial, port: '{port}', dialect: raw, count: {count}}}
stages:
  scale: {{plugin: scale, inputs: [imu], preset: arduimu_v3}}
  offset: {{plugin: offset, inputs: [scale], preset: arduimu_v3}}
  axis_sign: {{plugin: axis_sign, inputs: [offset], preset: arduimu_v3}}
  dcm_init: {{plugin: dcm_init, inputs: [axis_sign], samples: 20}}
  propagate: {{plugin: propagate, inputs: [dcm_init], mode: thesis}}
  angles: {{plugin: angles, inputs: [propagate]}}
sinks:
  csv: {{plugin: csv, inputs: [angles], path: out.csv}}
  fox: {{plugin: foxglove, inputs: [imu, angles], port: 0{extra}}}
"""

EXPECTED_CHANNELS = {
    "/tf": ("foxglove.FrameTransform", "protobuf", "protobuf"),
    "/imupipe/raw": ("imupipe.RawImu", "json", "jsonschema"),
    "/imu/data": ("imupipe.Imu", "json", "jsonschema"),
    "/imu/temperature": ("imupipe.Temperature", "json", "jsonschema"),
    "/imupipe/attitude": ("imupipe.Attitude", "json", "jsonschema"),
}


class LiveRun:
    """The graph running in a thread, with the emulator feeding its serial source."""

    def __init__(self, tmp_path: Path, speed: float, extra: str = ""):
        rec, _ = records_for(RAW_CSV, "raw")
        self.n = len(rec["t_ns"])
        self.emu = PtyEmulator(rec, "raw", speed=speed)
        text = GRAPH.format(port=self.emu.path, count=self.n, extra=extra)
        self.built = build_yaml(text, tmp_path)
        self.fox = self.built.nodes["fox"]
        self.report = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.report = run_graph(self.built)
        except BaseException as exc:
            self.error = exc

    def __enter__(self) -> LiveRun:
        self.emu.start()
        self.thread.start()

        def server_up() -> bool:  # the server is up once the sink is open
            assert self.thread.is_alive() or self.fox.port, f"the run ended: {self.error}"
            return self.fox.port is not None

        wait_until(server_up, "the foxglove server to start", TIMEOUT)
        return self

    def __exit__(self, *exc) -> None:
        self.thread.join(TIMEOUT)
        self.emu.stop()

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.fox.port}"


def frame_transform_class(schema_b64: str):
    """The FrameTransform message class built from the advertised FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.FrameTransform"))


async def handshake(ws) -> tuple[dict, dict[str, dict]]:
    info = json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))
    assert info["op"] == "serverInfo"
    channels: dict[str, dict] = {}
    while set(channels) != set(EXPECTED_CHANNELS):
        msg = json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))
        if msg["op"] == "advertise":
            channels.update({c["topic"]: c for c in msg["channels"]})
    await ws.send(
        json.dumps(
            {
                "op": "subscribe",
                "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in channels.values()],
            }
        )
    )
    return info, channels


async def read_all(url: str) -> tuple[dict, dict[str, dict], dict[int, list[bytes]]]:
    """Connect, subscribe to every channel and read until the server closes."""
    got: dict[int, list[bytes]] = {}
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        info, channels = await handshake(ws)
        await ws.send(json.dumps({"op": "getParameters", "parameterNames": [], "id": "p"}))
        try:
            async for m in ws:
                if isinstance(m, bytes) and m[0] == 1:  # Message Data
                    sub = int.from_bytes(m[1:5], "little")
                    got.setdefault(sub, []).append(m[13:])
                elif isinstance(m, str) and json.loads(m)["op"] == "parameterValues":
                    info["parameters"] = json.loads(m)["parameters"]
        except websockets.ConnectionClosed:
            pass
    return info, channels, got


async def connect_and_read_all(url: str):
    """read_all, once the server accepts connections (it starts with the command)."""
    t_end = time.monotonic() + TIMEOUT
    while True:
        try:
            return await read_all(url)
        except OSError:
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.05)


async def never_read(url: str, subscribed: asyncio.Event) -> None:
    """A client that subscribes to everything and then stops reading: a tiny receive
    buffer and a one-message queue, so the server's outbox for it overflows."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    host, port = url.removeprefix("ws://").split(":")
    sock.connect((host, int(port)))
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], sock=sock, max_queue=1) as ws:
        await handshake(ws)
        subscribed.set()
        await asyncio.Event().wait()  # never reads again; cancelled at the end


def test_live_transforms_equal_the_csv_dcm_and_a_stalled_client_does_not_stall(tmp_path):
    with LiveRun(tmp_path, speed=10.0, extra=", backlog: 256") as run:

        async def main():
            subscribed = asyncio.Event()
            stalled = asyncio.create_task(never_read(run.url, subscribed))
            await asyncio.wait_for(subscribed.wait(), TIMEOUT)
            reader = asyncio.create_task(read_all(run.url))
            await asyncio.to_thread(run.thread.join, TIMEOUT)  # the run ends by itself
            result = await asyncio.wait_for(reader, TIMEOUT)
            stalled.cancel()
            return result

        info, channels, got = asyncio.run(main())
    assert run.error is None, run.error
    assert not run.thread.is_alive()

    # advertised channels and their schemas
    assert info["name"] == "imupipe"
    params = {p["name"]: p["value"] for p in info["parameters"]}
    assert params["imupipe.description"] == "live thesis DCM from the emulator"
    assert json.loads(params["imupipe.schema.angles"])[-1] == ["angles2", "deg"]
    for topic, (schema_name, encoding, schema_encoding) in EXPECTED_CHANNELS.items():
        c = channels[topic]
        assert (c["schemaName"], c["encoding"], c["schemaEncoding"]) == (
            schema_name,
            encoding,
            schema_encoding,
        ), topic
        assert c["metadata"]["imupipe.description"] == "live thesis DCM from the emulator"
    att = json.loads(channels["/imupipe/attitude"]["schema"])
    assert set(att["properties"]) == {"header", "dcm", "angles", "angles2"}
    imu = json.loads(channels["/imu/data"]["schema"])
    assert set(imu["properties"]) >= {"linear_acceleration", "angular_velocity", "orientation"}

    # the transforms equal the DCM the csv sink wrote, sample by sample
    FrameTransform = frame_transform_class(channels["/tf"]["schema"])
    t_csv, dcm = csv_dcm(tmp_path / "out.csv")
    want = dict(zip(t_csv.tolist(), expected_xyzw(dcm), strict=True))
    tfs = [FrameTransform.FromString(b) for b in got[channels["/tf"]["id"]]]
    assert len(tfs) > 500
    stamps = [m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos for m in tfs]
    assert len(set(stamps)) == len(stamps)
    assert {(m.parent_frame_id, m.child_frame_id) for m in tfs} == {("world", "imu_link")}
    q = np.array([[m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w] for m in tfs])
    assert_same_rotation(q, np.array([want[t] for t in stamps]))

    # the other topics: JSON with the ROS field names, the same samples
    atts = [json.loads(b) for b in got[channels["/imupipe/attitude"]["id"]]]
    a = atts[-1]
    t_last = a["header"]["stamp"]["sec"] * 1_000_000_000 + a["header"]["stamp"]["nsec"]
    row = int(np.flatnonzero(t_csv == t_last)[0])
    assert np.array_equal(np.array(a["dcm"]).reshape(3, 3), dcm[row])
    raws = [json.loads(b) for b in got[channels["/imupipe/raw"]["id"]]]
    assert set(raws[0]) == {"header", "accel", "gyro", "mag", "mag_ref", "temp", "device_time_ms"}

    # the stalled client: the run completed, and its drops are reported
    stats = run.report.node_stats["fox"]
    assert stats["clients_max"] == 2
    assert stats["clients_behind"] >= 1  # the SDK reports at most one client per 30 s
    assert "frames_dropped" in stats
    assert stats["frames_published"] + stats["frames_dropped"] <= run.n


def test_port_in_use_is_a_clear_error(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        text = (
            "imupipe: 1\n"
            f"sources: {{imu: {{plugin: csv, path: {RAW_CSV}}}}}\n"
            f"sinks: {{fox: {{plugin: foxglove, inputs: [imu], port: {port}}}}}\n"
        )
        built = build_yaml(text, tmp_path)
        with pytest.raises(Exception, match=f"cannot serve on 127.0.0.1:{port}"):
            run_graph(built)


def test_no_client_means_nothing_encoded(tmp_path):
    text = (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: csv, path: {RAW_CSV}}}}}\n"
        "sinks: {fox: {plugin: foxglove, inputs: [imu], port: 0}}\n"
    )
    report = run_graph(build_yaml(text, tmp_path))
    st = report.node_stats["fox"]
    assert st["frames_published"] == 0 and st["frames_dropped"] == 0
    assert st["clients_max"] == 0


def test_bad_port_is_refused_at_build_time(tmp_path):
    text = (
        "imupipe: 1\n"
        f"sources: {{imu: {{plugin: csv, path: {RAW_CSV}}}}}\n"
        "sinks: {fox: {plugin: foxglove, inputs: [imu], port: 70000}}\n"
    )
    with pytest.raises(GraphError, match="port"):
        build_yaml(text, tmp_path)


def test_record_foxglove_serves_the_board(tmp_path, monkeypatch):
    """``imupipe record PORT OUT --foxglove`` on the emulator: the foxglove sink is fed by
    the serial source and the thesis chain; a client sees /tf while it records."""
    from typer.testing import CliRunner

    from imupipe.cli.app import app

    monkeypatch.chdir(tmp_path)
    with socket.socket() as s:  # a free port for the server
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec, _ = records_for(RAW_CSV, "raw")
    n = len(rec["t_ns"])
    with PtyEmulator(rec, "raw", speed=10.0) as emu:
        emu.start()
        args = ["record", emu.path, "rec.mcap", "--foxglove", "--foxglove-port", str(port)]
        result: dict = {}

        def go():
            result["r"] = CliRunner().invoke(app, [*args, "--count", str(n)])

        th = threading.Thread(target=go, daemon=True)
        th.start()
        _info, channels, got = asyncio.run(connect_and_read_all(f"ws://127.0.0.1:{port}"))
        th.join(TIMEOUT)
    r = result["r"]
    assert r.exit_code == 0, r.stderr
    assert "/tf" in channels and got[channels["/tf"]["id"]]
    assert "foxglove: url=ws://localhost:" in r.stderr
    assert (tmp_path / "rec.mcap").is_file()
