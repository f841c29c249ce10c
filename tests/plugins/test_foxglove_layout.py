"""examples/foxglove-layout.json: up to date with its generator, and every plot path and
the 3D panel's frame exist in an MCAP the mcap sink writes (``transforms: true``) and on
the live foxglove sink's channels."""

from __future__ import annotations

import importlib.util
import json
import re

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from imupipe.formats import ros_codec as rc
from imupipe.plugins.foxglove import SCHEMAS
from imupipe.testing import run_yaml
from tests.conftest import REPO
from tests.formats.test_transforms import RAW_CSV, THESIS

LAYOUT = REPO / "examples" / "foxglove-layout.json"


def generator():
    spec = importlib.util.spec_from_file_location(
        "make_foxglove_layout", REPO / "examples" / "make_foxglove_layout.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def panels(node):
    if node.get("type") == "panel":
        yield node
    for item in node.get("items", []):
        yield from panels(item["content"])


def plot_paths() -> list[str]:
    doc = json.loads(LAYOUT.read_text())
    return [
        s["value"]
        for p in panels(doc["content"])
        if p["panelType"] == "Plot"
        for s in p["config"]["paths"]
    ]


def resolve(msg, path: str):
    """Follow ``a.b[1].c`` through a decoded message."""
    for part in path.split("."):
        m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", part)
        msg = getattr(msg, m.group(1))
        if m.group(2) is not None:
            msg = msg[int(m.group(2))]
    return msg


def test_layout_file_is_what_the_generator_makes():
    assert LAYOUT.read_text() == generator().layout_json()


def test_every_plot_path_exists_in_an_imupipe_mcap(tmp_path):
    sinks = "  mcap: {plugin: mcap, inputs: [angles], path: out.mcap, transforms: true}\n"
    run_yaml(THESIS.format(raw=RAW_CSV, sinks=sinks), tmp_path)
    paths = plot_paths()
    topics = {p.split(".", 1)[0] for p in paths}
    first: dict = {}
    with (tmp_path / "out.mcap").open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, _m, msg in reader.iter_decoded_messages(topics=[*topics, "/tf"]):
            first.setdefault(ch.topic, msg)
    assert set(first) == topics | {"/tf"}
    for p in paths:
        topic, field = p.split(".", 1)
        assert isinstance(resolve(first[topic], field), float | int), p
    doc = json.loads(LAYOUT.read_text())
    (three_d,) = [p for p in panels(doc["content"]) if p["panelType"] == "ThreeDee"]
    assert three_d["config"]["fixedFrame"] == first["/tf"].transforms[0].header.frame_id


def test_every_plot_path_exists_on_the_live_channels():
    for p in plot_paths():
        topic, field = p.split(".", 1)
        props = SCHEMAS[rc.TOPICS[topic].msgtype]
        head = re.match(r"\w+", field).group(0)
        assert head in props, p
