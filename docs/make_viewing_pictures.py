"""Makes the pictures of docs/viewing.md from a real live session and a real file.

Live (docs/img/live-view.png): examples/data/synth-a.raw.csv plays on the emulator (a real
pseudo-terminal, 20x real time), a graph reads it (serial -> thesis algorithm -> foxglove
sink), and a WebSocket client in this script connects to the sink's server the way
Foxglove does (subprotocol foxglove.sdk.v1), subscribes to /tf and /imupipe/attitude and
decodes what it receives (FrameTransform with the protobuf schema the server advertises).
matplotlib draws the board frame of the received transforms and the received angles.

File (docs/img/file-view.png): the same recording through the thesis algorithm into an
MCAP with ``transforms: true``; its /tf and /imupipe/attitude are read with mcap_ros2 and
drawn the same way.

    python docs/make_viewing_pictures.py     # needs imupipe[foxglove,plot], mcap-ros2-support
"""

from __future__ import annotations

import asyncio
import base64
import json
import tempfile
import threading
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from imupipe.algorithm.quaternion import rotmat_from_quat
from imupipe.cli.emulate import records_for
from imupipe.pipeline.executor import run_graph
from imupipe.serial import PtyEmulator
from imupipe.testing import build_yaml

REPO = Path(__file__).resolve().parent.parent
RAW = REPO / "examples" / "data" / "synth-a.raw.csv"
IMG = REPO / "docs" / "img"
CHAIN = """\
stages:
  scale: {plugin: scale, inputs: [imu], preset: arduimu_v3}
  offset: {plugin: offset, inputs: [scale], preset: arduimu_v3}
  axis_sign: {plugin: axis_sign, inputs: [offset], preset: arduimu_v3}
  dcm_init: {plugin: dcm_init, inputs: [axis_sign], samples: 20}
  propagate: {plugin: propagate, inputs: [dcm_init], mode: thesis}
  declination: {plugin: declination, inputs: [propagate], preset: arduimu_v3, apply_to: dcm}
  angles: {plugin: angles, inputs: [declination]}
"""


def live_session(tmp: Path) -> tuple[str, list, list]:
    """(url, [(t, xyzw)], [(t, angles)]) received by a WebSocket client."""
    rec, _ = records_for(RAW, "raw")
    n = len(rec["t_ns"])
    with PtyEmulator(rec, "raw", speed=20.0) as emu:
        text = (
            "imupipe: 1\ndescription: synth-a on the emulator, thesis DCM, live\n"
            f"sources:\n  imu: {{plugin: serial, port: '{emu.path}', count: {n}}}\n"
            + CHAIN
            + "sinks:\n  fox: {plugin: foxglove, inputs: [imu, angles], port: 0}\n"
        )
        built = build_yaml(text, tmp, name="live.yaml")
        fox = built.nodes["fox"]
        emu.start()
        th = threading.Thread(target=run_graph, args=(built,), daemon=True)
        th.start()
        while fox.port is None:
            th.join(0.01)
        url = f"ws://127.0.0.1:{fox.port}"

        async def client():
            tfs, atts = [], []
            async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
                json.loads(await ws.recv())  # serverInfo
                chans: dict[str, dict] = {}
                while not {"/tf", "/imupipe/attitude"} <= set(chans):
                    m = json.loads(await ws.recv())
                    chans.update({c["topic"]: c for c in m.get("channels", [])})
                fds = descriptor_pb2.FileDescriptorSet.FromString(
                    base64.b64decode(chans["/tf"]["schema"])
                )
                pool = descriptor_pool.DescriptorPool()
                for f in fds.file:
                    pool.Add(f)
                ft = message_factory.GetMessageClass(
                    pool.FindMessageTypeByName("foxglove.FrameTransform")
                )
                ids = {chans["/tf"]["id"]: "tf", chans["/imupipe/attitude"]["id"]: "att"}
                await ws.send(
                    json.dumps(
                        {
                            "op": "subscribe",
                            "subscriptions": [{"id": i, "channelId": i} for i in ids],
                        }
                    )
                )
                try:
                    async for m in ws:
                        if not isinstance(m, bytes) or m[0] != 1:
                            continue
                        kind = ids[int.from_bytes(m[1:5], "little")]
                        if kind == "tf":
                            x = ft.FromString(m[13:])
                            t = x.timestamp.seconds + x.timestamp.nanos * 1e-9
                            r = x.rotation
                            tfs.append((t, (r.x, r.y, r.z, r.w)))
                        else:
                            a = json.loads(m[13:])
                            t = a["header"]["stamp"]["sec"] + a["header"]["stamp"]["nsec"] * 1e-9
                            atts.append((t, a["angles"]))
                except websockets.ConnectionClosed:
                    pass
            return tfs, atts

        tfs, atts = asyncio.run(client())
        th.join()
    return url, tfs, atts


def file_session(tmp: Path) -> tuple[Path, list, list]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    text = (
        "imupipe: 1\ndescription: synth-a, thesis DCM, to MCAP with /tf\n"
        f"sources:\n  imu: {{plugin: csv, path: '{RAW}'}}\n"
        + CHAIN
        + "sinks:\n  out: {plugin: mcap, inputs: [angles], path: synth-a.mcap, "
        "transforms: true}\n"
    )
    run_graph(build_yaml(text, tmp, name="file.yaml"))
    path = tmp / "synth-a.mcap"
    tfs, atts = [], []
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, _m, msg in reader.iter_decoded_messages(topics=["/tf", "/imupipe/attitude"]):
            if ch.topic == "/tf":
                x = msg.transforms[0]
                t = x.header.stamp.sec + x.header.stamp.nanosec * 1e-9
                r = x.transform.rotation
                tfs.append((t, (r.x, r.y, r.z, r.w)))
            else:
                t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                atts.append((t, list(msg.angles)))
    return path, tfs, atts


def draw(tfs: list, atts: list, title: str, out: Path) -> None:
    t = np.array([x[0] for x in tfs])
    q = np.array([x[1] for x in tfs])  # x, y, z, w
    r = rotmat_from_quat(q[:, [3, 0, 1, 2]])  # columns: the board's axes in the world (ENU)
    fig = plt.figure(figsize=(12, 6.4))
    fig.suptitle(title, fontsize=10)
    picks = np.linspace(0, len(t) - 1, 4).round().astype(int)
    for k, i in enumerate(picks):
        ax = fig.add_subplot(2, 4, k + 1, projection="3d")
        for axis in range(3):
            e = np.zeros(3)
            e[axis] = 1.0
            ax.plot(*zip(np.zeros(3), 1.2 * e, strict=True), color="0.75", lw=1)
        for axis, color in zip(range(3), ("tab:red", "tab:green", "tab:blue"), strict=True):
            ax.quiver(0, 0, 0, *r[i][:, axis], color=color, lw=2.5, arrow_length_ratio=0.15)
        ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xlabel="E", ylabel="N", zlabel="U")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_zticks([])
        ax.set_title(f"/tf world -> imu_link, t = {t[i]:.1f} s", fontsize=8)
    ta = np.array([a[0] for a in atts])
    ang = np.array([a[1] for a in atts], dtype=float)
    ax = fig.add_subplot(2, 1, 2)
    for j, name in enumerate(("roll", "pitch", "yaw")):
        ax.plot(ta, ang[:, j], label=f"/imupipe/attitude.angles[{j}] ({name})", lw=1)
    ax.set(xlabel="header stamp (s)", ylabel="deg")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    print(out, f"{len(tfs)} transforms, {len(atts)} attitude messages")


def main() -> None:
    IMG.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        url, tfs, atts = live_session(Path(d))
        draw(
            tfs,
            atts,
            f"received live from the foxglove sink at {url} by a WebSocket client "
            f"(emulator, 20x real time): {len(tfs)} FrameTransforms; drawn with matplotlib",
            IMG / "live-view.png",
        )
        path, tfs, atts = file_session(Path(d))
        draw(
            tfs,
            atts,
            f"read from {path.name} (mcap sink, transforms: true) with mcap_ros2: "
            f"{len(tfs)} tf2_msgs/TFMessage on /tf; drawn with matplotlib",
            IMG / "file-view.png",
        )


if __name__ == "__main__":
    main()
