"""Hostile graphs and CSVs (docs/reliability.md, "Bounded resources", "Messages"): seeded
generators of malformed, oversized and hostile files, run in process. Every case ends
in a one-line message and exit 1 or 2 (or 0 for a harmless one), never a traceback."""

from __future__ import annotations

import gzip
import random

import pytest
from typer.testing import CliRunner

from imupipe.cli.app import app
from tests.fuzz.conftest import rng, seeds

runner = CliRunner()

GOOD_GRAPH = """imupipe: 1
sources:
  imu: {plugin: csv, path: in.csv}
stages:
  n: {plugin: scale, inputs: [imu], preset: arduimu_v3}
sinks:
  out: {plugin: csv, inputs: [imu], path: out.csv}
"""


def invoke(*args: str):
    res = runner.invoke(app, list(args))
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    assert "Traceback" not in res.output
    return res


def hostile_graph(r: random.Random) -> bytes:
    kind = r.choice(
        ["alias", "recursive", "deep", "tag", "utf16", "latin1", "control", "mutate", "bytes"]
    )
    if kind == "alias":
        fan, depth = r.randint(5, 12), r.randint(5, 9)
        lines = ["imupipe: 1", 'a0: &a0 ["' + "x" * r.randint(1, 9) + '"]']
        for i in range(1, depth + 1):
            lines.append(f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * fan) + "]")
        lines.append(f"sources: {{s: {{plugin: csv, path: in.csv, x: *a{depth}}}}}")
        return "\n".join(lines).encode()
    if kind == "recursive":
        return b"imupipe: 1\nsources: &s {s: {plugin: csv, path: [*s]}}\n"
    if kind == "deep":
        d = r.randint(65, 20000)
        o, c = r.choice([("[", "]"), ("{a: ", "}")])
        return f"imupipe: 1\ndescription: {o * d}{c * d}\n".encode()
    if kind == "tag":
        tag = r.choice(["!include x.yaml", "!!python/object/apply:os.system ['true']",
                        "!!binary aGk=", "!custom x", "!!set {a}"])
        return f"imupipe: 1\nsources: {tag}\n".encode()
    if kind == "utf16":
        return GOOD_GRAPH.encode(r.choice(["utf-16", "utf-16-le", "utf-32"]))
    if kind == "latin1":
        return (GOOD_GRAPH + "description: caf\xe9\n").encode("latin-1")
    if kind == "control":
        c = chr(r.choice([0, 1, 7, 8, 0x1B, 0x7F, 0x9B]))
        return (GOOD_GRAPH + f"description: a{c}[2Jb\n").encode("utf-8")
    if kind == "mutate":
        d = bytearray(GOOD_GRAPH.encode())
        for _ in range(r.randint(1, 6)):
            d[r.randrange(len(d))] = r.choice(b"{}[]:,&*!|>'\"#\n -\t%@`")
        return bytes(d)
    return bytes(r.getrandbits(8) for _ in range(r.randint(1, 4000)))


@pytest.mark.parametrize("seed", seeds(15))
def test_hostile_graphs_are_refused_with_a_positioned_line(tmp_path, seed):
    (tmp_path / "in.csv").write_text("t_ns,accel_x [g],accel_y [g],accel_z [g]\n1,0,0,1\n")
    g = tmp_path / "g.yaml"
    g.write_bytes(hostile_graph(rng(seed, "graph")))
    res = invoke("validate", str(g))
    assert res.exit_code in (0, 2), res.output
    if res.exit_code == 2:
        first = res.output.splitlines()[0]
        assert first.startswith(str(g)), res.output  # file[:line:col]: message
        assert "\x1b" not in res.output and "\x07" not in res.output  # escaped


def test_a_yaml_alias_bomb_is_refused_in_bounded_memory(tmp_path):
    g = tmp_path / "g.yaml"
    g.write_bytes(hostile_graph(_Fixed("alias", fan=9, depth=9)))
    res = invoke("validate", str(g))
    assert res.exit_code == 2 and "alias" in res.output


class _Fixed(random.Random):
    """A generator whose first choice is ``kind`` (a named hostile case)."""

    def __init__(self, kind, fan=9, depth=9):
        super().__init__(0)
        self.kind, self.ints = kind, [fan, depth]

    def choice(self, seq):
        return self.kind if self.kind in seq else super().choice(seq)

    def randint(self, a, b):
        return self.ints.pop(0) if self.ints else super().randint(a, b)


HEADER = "t_ns,accel_x [g],accel_y [g],accel_z [g]\n"


def hostile_csv(r: random.Random, folder) -> str:
    kind = r.choice(["long_header", "columns", "field", "gzip", "binary", "cut", "mutate",
                     "blank", "bom16"])
    if kind == "long_header":
        (folder / "x.csv").write_text("t_ns," + "a" * r.randint(1 << 20, 3 << 20) + "\n1,2\n")
    elif kind == "columns":
        n = r.randint(4097, 60000)
        (folder / "x.csv").write_text("t_ns," + ",".join(f"c{i}" for i in range(n)) + "\n")
    elif kind == "field":
        (folder / "x.csv").write_text(HEADER + '1,1,"' + "9" * r.randint(140000, 900000)
                                      + '",1\n')
    elif kind == "gzip":
        with gzip.open(folder / "x.csv.gz", "wb") as f:
            f.write(HEADER.encode())
            for _ in range(r.randint(20, 40)):
                f.write(r.choice([b"\n", b"1,0,0,1\n"]) * (1 << 20))
        return "x.csv.gz"
    elif kind == "binary":
        (folder / "x.csv").write_bytes(HEADER.encode() + r.randbytes(r.randint(1, 1 << 16)))
    elif kind == "blank":
        (folder / "x.csv").write_text(HEADER + "\n" * r.randint(1, 1 << 22) + "1,0,0,1\n")
    elif kind == "bom16":
        (folder / "x.csv").write_bytes((HEADER + "1,0,0,1\n").encode("utf-16"))
    else:
        rows = "".join(f"{i * 10_000_000},{i % 7},0.5,-1e-3\n" for i in range(2000))
        text = (HEADER + rows).encode()
        if kind == "cut":
            text = text[: r.randrange(len(HEADER), len(text))]
        else:
            d = bytearray(text)
            for _ in range(r.randint(1, 5)):
                d[r.randrange(len(d))] = r.getrandbits(8)
            text = bytes(d)
        (folder / "x.csv").write_bytes(text)
    return "x.csv"


@pytest.mark.parametrize("seed", seeds(10))
def test_hostile_csvs_end_in_one_line_never_a_traceback(tmp_path, seed, monkeypatch):
    monkeypatch.chdir(tmp_path)
    name = hostile_csv(rng(seed, "csv"), tmp_path)
    res = invoke("convert", name, "out.mcap", "-q")
    assert res.exit_code in (0, 1, 2), res.output
    if res.exit_code:
        assert res.output.strip().splitlines()[-1].startswith("imupipe: error:"), res.output
        assert not (tmp_path / "out.mcap").exists()
    assert not list(tmp_path.glob(".*.part"))
    res = invoke("info", name)
    assert res.exit_code in (0, 1, 2), res.output


@pytest.mark.parametrize("seed", seeds())
def test_names_from_files_are_escaped_on_the_terminal(tmp_path, seed, monkeypatch):
    """A CSV header (or topic) holding escape sequences is printed escaped, never raw."""
    monkeypatch.chdir(tmp_path)
    r = rng(seed, "escape")
    evil = "".join(r.choice(["\x1b[2J", "\x1b]0;owned\x07", "\x9b31m", "\x07", "\r", "x"])
                   for _ in range(r.randint(1, 6)))
    (tmp_path / "x.csv").write_text(
        f"t_ns,accel_x [g],accel_y [g],accel_z [g],{evil}name [g]\n1,0,0,1,5\n"
    )
    for args in (["info", "x.csv"], ["convert", "x.csv", "out.mcap"]):
        res = invoke(*args)
        assert not any(c in res.output for c in "\x1b\x07\x9b\r"), (args, res.output)
