"""Where a whole ``imupipe run`` spends its time (issue #17: "find what the rest of the 4×
is, with a profile of the whole process").

    python bench/timeline.py GRAPH.yaml [--repeat 3]

Runs ``imupipe run -q GRAPH`` as a whole process, as a user does, with a probe loaded
before the command line that times, from outside imupipe's code (nothing in imupipe
knows about it):

* the phases: interpreter start → imports of the command → graph loaded and built →
  first batch out of each numba kernel (numba's start-up) → run end → process exit;
* per thread, the wall and CPU seconds spent in each stage's ``process``, the sinks'
  ``write``, the CSV sink's rendering (``RowBlock.render``) and the CSV source's block
  parsing (``ChunkParser.parse_block``).

It prints the fastest of ``--repeat`` runs. The probe's own cost is a few clock reads
per batch. Use bench/run.py for the figures the README quotes; this script says where
they come from.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROBE = r"""
import json, os, re, sys, threading, time
T = {"start": time.time()}
ACC = {}

def account(label, f):
    def timed(*a, **k):
        w, c = time.perf_counter(), time.thread_time()
        try:
            return f(*a, **k)
        finally:
            key = re.sub(r"_\d+$", "", threading.current_thread().name) + " | " + label
            s = ACC.setdefault(key, [0.0, 0.0, 0])
            s[0] += time.perf_counter() - w
            s[1] += time.thread_time() - c
            s[2] += 1
    return timed

import imupipe._jit as jit
plain_jit = jit._jit
WRAPPED = {}
def first_call_timed(func):
    if func in WRAPPED:
        return WRAPPED[func]
    kernel = plain_jit(func)
    class FirstCall:
        def __init__(self):
            self.pending = True
        def __call__(self, *a, **k):
            if self.pending:
                self.pending = False
                out = kernel(*a, **k)
                T.setdefault("first kernel out", time.time())
                T["kernel " + func.__name__] = time.time()
                return out
            return kernel(*a, **k)
        def __getattr__(self, name):
            return getattr(kernel, name)
    WRAPPED[func] = wrapper = FirstCall()
    return wrapper
jit._jit = first_call_timed

import imupipe.cli.common as common
from imupipe.formats import csv_codec
csv_codec.RowBlock.render = account("csv render", csv_codec.RowBlock.render)
plain_parse = csv_codec.ChunkParser.parse_block
def parse_listed(self, *a, **k):
    return list(plain_parse(self, *a, **k))
csv_codec.ChunkParser.parse_block = account("csv parse", parse_listed)
plain_build = common.load_and_build
def build_timed(*a, **k):
    T["imports done"] = time.time()
    graph = plain_build(*a, **k)
    T["graph built"] = time.time()
    done = set()
    for node in graph.nodes.values():
        for meth in ("process", "write"):
            cls = type(node)
            if hasattr(cls, meth) and (cls, meth) not in done:
                done.add((cls, meth))
                setattr(cls, meth, account(cls.__name__ + "." + meth, getattr(cls, meth)))
    return graph
common.load_and_build = build_timed
import imupipe.cli.run as run_cmd
run_cmd.load_and_build = build_timed

import atexit
def report():
    T["run end"] = time.time()
    with open(os.environ["IMUPIPE_TIMELINE_OUT"], "w") as fh:
        json.dump({"t": T, "acc": ACC}, fh)
atexit.register(report)
sys.argv = ["imupipe", "run", "-q", sys.argv[1]]
from imupipe.cli.entry import main
main()
"""


def one_run(graph: Path) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json") as out:
        env = {**os.environ, "IMUPIPE_TIMELINE_OUT": out.name}
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        t0 = time.time()
        subprocess.run([sys.executable, "-c", PROBE, str(graph)], check=True, env=env)
        t_exit = time.time()
        data = json.loads(Path(out.name).read_text())
    data["t"] = {"spawn": t0, **data["t"], "exit": t_exit}
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("graph", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    runs = [one_run(args.graph.resolve()) for _ in range(args.repeat)]
    best = min(runs, key=lambda r: r["t"]["exit"] - r["t"]["spawn"])
    t = best["t"]
    print(f"{args.graph}: {t['exit'] - t['spawn']:.2f} s whole process (best of {args.repeat})")
    print("phase                                   at (s)   took (s)")
    previous = t["spawn"]
    for name, stamp in sorted(t.items(), key=lambda kv: kv[1]):
        print(f"  {name:36s} {stamp - t['spawn']:7.3f}  {stamp - previous:8.3f}")
        previous = stamp
    print("thread | work                            wall (s)  CPU (s)   calls")
    for key, (wall, cpu, calls) in sorted(best["acc"].items(), key=lambda kv: -kv[1][0]):
        print(f"  {key:40s} {wall:7.3f}  {cpu:7.3f}  {calls:6d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
