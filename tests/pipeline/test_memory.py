"""Memory stays flat with the stream length (issue #6): no timing here, only peak RSS.

The thesis graph (CSV -> CSV) runs over a short and a four times longer recording, each
in a fresh process; the peak RSS of the long run may exceed the short one's only by a
little (batches are bounded, nothing accumulates per sample).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import orjson
import pytest

from tests.conftest import REPO

RAW = REPO / "examples" / "data" / "synth-a.raw.csv"
EXAMPLE = REPO / "examples" / "thesis_to_csv.yaml"  # the thesis graph, CSV -> CSV


def thesis_graph() -> str:
    """The example graph reading raw.csv and writing out.csv (in the run's folder)."""
    text = EXAMPLE.read_text(encoding="utf-8")
    for old, new in (
        ("data/synth-a.raw.csv", "raw.csv"),
        ("out/synth-a.orientation.csv", "out.csv"),
    ):
        assert old in text, f"{EXAMPLE} no longer names {old}"
        text = text.replace(old, new)
    return text


CHILD = """
import json, sys
from pathlib import Path
from imupipe.pipeline.build import build_graph
from imupipe.pipeline.executor import run_graph
from imupipe.pipeline.graph import load_graph
report = run_graph(build_graph(load_graph(sys.argv[1])))
hwm = [l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith("VmHWM")]
print(json.dumps({"samples": report.samples, "rss_kb": int(hwm[0].split()[1])}))
"""


def write_recording(path, n: int) -> None:
    """``n`` samples: the bundled recording's counts repeated, on a steady 50 Hz clock."""
    rows = np.loadtxt(RAW, delimiter=",", skiprows=1, dtype=np.int64)
    reps = -(-n // len(rows))
    data = np.tile(rows, (reps, 1))[:n]
    data[:, 0] = 20_000_000 + 20_000_000 * np.arange(n, dtype=np.int64)
    header = RAW.read_text().splitlines()[0]
    text = orjson.dumps(data, option=orjson.OPT_SERIALIZE_NUMPY)[2:-2].replace(b"],[", b"\n")
    path.write_bytes(header.encode() + b"\n" + text + b"\n")


def peak_rss_kb(folder, n: int) -> int:
    folder.mkdir()
    write_recording(folder / "raw.csv", n)
    (folder / "graph.yaml").write_text(thesis_graph())
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(folder / "graph.yaml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["samples"] == n
    return result["rss_kb"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_peak_rss_does_not_grow_with_the_stream_length(tmp_path):
    short = peak_rss_kb(tmp_path / "short", 200_000)
    long = peak_rss_kb(tmp_path / "long", 800_000)
    assert long - short < 30 * 1024, f"peak RSS {short / 1024:.0f} MB -> {long / 1024:.0f} MB"
