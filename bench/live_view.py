"""Does a Foxglove client that stops reading slow the pipeline? (issue #19)

The emulator plays examples/data/synth-a.raw.csv (3000 samples, 60 s at 50 Hz) on a
real pty at ``--speed`` x real time; a graph reads it (serial -> thesis algorithm ->
csv + foxglove sink) in three set-ups, run in turn ``--rounds`` times:

- ``none``: no client connected;
- ``reader``: one WebSocket client that subscribes to everything and reads it all;
- ``stalled``: a reading client plus one that subscribes to everything and then never
  reads (4 KiB receive buffer, websockets' queue of one message).

Each run is timed from the start of ``run_graph`` to its end (the sink's close included)
and the median per set-up is compared with ``none``. The issue asks for the same time
within +-20 %. The drops the sink reports are printed too.

    nice python bench/live_view.py [--speed 5] [--rounds 3]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

# bench/serial.py would hide pyserial's ``serial`` from the imports below
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import websockets  # noqa: E402

from imupipe.cli.emulate import records_for  # noqa: E402
from imupipe.pipeline.executor import run_graph  # noqa: E402
from imupipe.serial import PtyEmulator  # noqa: E402
from imupipe.testing import build_yaml  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
RAW = REPO / "examples" / "data" / "synth-a.raw.csv"
GRAPH = """\
imupipe: 1
description: bench/live_view.py
sources:
  imu: {{plugin: serial, port: '{port}', count: {count}}}
stages:
  scale: {{plugin: scale, inputs: [imu], preset: arduimu_v3}}
  offset: {{plugin: offset, inputs: [scale], preset: arduimu_v3}}
  axis_sign: {{plugin: axis_sign, inputs: [offset], preset: arduimu_v3}}
  dcm_init: {{plugin: dcm_init, inputs: [axis_sign], samples: 20}}
  propagate: {{plugin: propagate, inputs: [dcm_init], mode: thesis}}
  angles: {{plugin: angles, inputs: [propagate]}}
sinks:
  csv: {{plugin: csv, inputs: [angles], path: out.csv}}
  fox: {{plugin: foxglove, inputs: [imu, angles], port: 0}}
"""


async def _client(url: str, read: bool, ready: asyncio.Event) -> None:
    sock = None
    if not read:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        host, port = url.removeprefix("ws://").split(":")
        sock.connect((host, int(port)))
    kw = {"max_queue": 1} if not read else {"max_size": None}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], sock=sock, **kw) as ws:
        json.loads(await ws.recv())
        chans: dict = {}
        while len(chans) < 5:
            m = json.loads(await ws.recv())
            chans.update({c["topic"]: c for c in m.get("channels", [])})
        subs = [{"id": c["id"], "channelId": c["id"]} for c in chans.values()]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        ready.set()
        if not read:
            await asyncio.Event().wait()
        try:
            async for _m in ws:
                pass
        except websockets.ConnectionClosed:
            pass


def one_run(setup: str, speed: float, tmp: Path) -> tuple[float, dict]:
    rec, _ = records_for(RAW, "raw")
    n = len(rec["t_ns"])
    # the emulator waits until the graph opens the port, so clients can be connected
    # before the first sample: every set-up streams the same 3000 samples
    with PtyEmulator(rec, "raw", speed=speed) as emu:
        built = build_yaml(GRAPH.format(port=emu.path, count=n), tmp)
        fox = built.nodes["fox"]
        out: dict = {}
        started = threading.Event()
        go = threading.Event()

        def run() -> None:
            fox_open = fox.open

            def open_then_wait() -> None:  # clients connect before the data flows
                fox_open()
                started.set()
                go.wait()

            fox.open = open_then_wait
            t0 = time.perf_counter()
            try:
                out["report"] = run_graph(built)
            except BaseException as exc:
                out["error"] = exc
                started.set()
                raise
            out["seconds"] = time.perf_counter() - t0

        emu.start()
        th = threading.Thread(target=run, daemon=True)
        th.start()
        started.wait()
        if "error" in out:
            raise out["error"]
        url = f"ws://127.0.0.1:{fox.port}"

        async def main() -> None:
            tasks = []
            kinds = {"none": [], "reader": [True], "stalled": [True, False]}[setup]
            for read in kinds:
                ready = asyncio.Event()
                tasks.append(asyncio.create_task(_client(url, read, ready)))
                await ready.wait()
            go.set()
            await asyncio.to_thread(th.join)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run(main())
    return out["seconds"], out["report"].node_stats["fox"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    times: dict[str, list[float]] = {"none": [], "reader": [], "stalled": []}
    last: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.rounds):
            for setup in times:
                s, st = one_run(setup, args.speed, Path(d))
                times[setup].append(s)
                last[setup] = st
    base = statistics.median(times["none"])
    print(f"emulator at {args.speed:g}x real time (3000 samples, {60 / args.speed:.1f} s of data)")
    for setup, ts in times.items():
        med = statistics.median(ts)
        st = last[setup]
        print(
            f"  {setup:8s} median {med:6.2f} s  ({(med / base - 1) * 100:+5.1f} % vs none)  "
            f"runs {', '.join(f'{t:.2f}' for t in ts)}  frames_published="
            f"{st['frames_published']} frames_dropped={st['frames_dropped']} "
            f"clients_max={st['clients_max']} clients_behind={st['clients_behind']}"
        )


if __name__ == "__main__":
    main()
