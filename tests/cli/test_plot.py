"""``imupipe plot`` and the ``plot`` sink: a valid image with the expected panels."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from imupipe import plotting
from imupipe.cli.plot import build_plot_graph
from imupipe.errors import ConfigError, GraphError
from imupipe.pipeline.executor import run_graph
from imupipe.pipeline.schema import Field, Schema
from imupipe.registry import load_registry
from imupipe.testing import build_yaml, make_batch, make_registry, run_yaml
from tests.conftest import run_cli_in_process

pytest.importorskip("matplotlib")

REPO = Path(__file__).resolve().parents[2]
RAW = REPO / "examples/data/synth-a.raw.csv"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ORIENTATION_PANELS = ["roll [deg]", "pitch [deg]", "yaw [deg]"]
RAW_PANELS = ["accel [lsb]", "gyro [lsb]", "mag [lsb]", "temp [lsb]"]


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG, after checking its signature and IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    assert data.rstrip(b"\x00")[-8:-4] == b"IEND", "the PNG is truncated"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def orientation_csv(tmp_path_factory) -> Path:
    """The thesis graph's orientation output for the bundled recording."""
    out = tmp_path_factory.mktemp("thesis") / "synth-a.orientation.csv"
    graph = str(REPO / "examples/thesis_to_csv.yaml")
    r = run_cli_in_process("run", graph, "--set", f"sinks.out.path={out}")
    assert r.returncode == 0, r.stderr
    return out


def labels(fig) -> list[str]:
    return [ax.get_ylabel() for ax in fig.axes]


# ------------------------------------------------------------- the command


def test_plot_raw_recording_writes_a_png(cli, tmp_path):
    r = cli("plot", str(RAW), "-o", "raw.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "plotted 3,000 samples (accel, gyro, mag, temp) to raw.png" in r.stderr
    width, height = png_size(tmp_path / "raw.png")
    assert (width, height) == (1100, round((0.9 + 1.9 * 4) * 100))  # 4 panels at 100 dpi
    assert (tmp_path / "raw.png").stat().st_size > 20_000
    assert not list(tmp_path.glob(".*.part"))


def test_plot_orientation_csv_writes_a_png(cli, tmp_path, orientation_csv):
    r = cli("plot", str(orientation_csv), "-o", "or.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert png_size(tmp_path / "or.png") == (1100, round((0.9 + 1.9 * 3) * 100))


def test_output_defaults_to_the_log_name_with_png(cli, tmp_path):
    log = tmp_path / "flight.csv"
    log.write_bytes(RAW.read_bytes())
    r = cli("plot", "flight.csv", "--fields", "gyro", "-q", cwd=tmp_path)
    assert r.returncode == 0 and r.stderr == ""
    png_size(tmp_path / "flight.png")


def test_usage_errors_exit_2_with_one_clear_line(cli, tmp_path):
    r = cli("plot", str(RAW), "-o", "x.png", "--fields", "accel,nope", cwd=tmp_path)
    assert r.returncode == 2
    assert "no field 'nope' to plot (the stream has: accel, gyro, mag, mag_ref, temp)" in r.stderr
    assert "<imupipe plot>" not in r.stderr and "Traceback" not in r.stderr
    r = cli("plot", str(RAW), "-o", "x.gif", cwd=tmp_path)
    assert r.returncode == 2 and "image format from the extension of x.gif" in r.stderr
    r = cli("plot", "missing.csv", cwd=tmp_path)
    assert r.returncode == 2 and "missing.csv" in r.stderr
    assert not list(tmp_path.iterdir())


def test_mcap_logs_plot_too(cli, tmp_path):
    assert load_registry().get("source", "mcap") is not None
    r = cli("convert", str(RAW), "raw.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = cli("plot", "raw.mcap", "-o", "m.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    png_size(tmp_path / "m.png")


# ------------------------------------------------------------- the figure


def test_raw_figure_has_one_panel_per_sensor_with_units(tmp_path):
    built = build_plot_graph(RAW, tmp_path / "raw.png")
    run_graph(built)
    fig = built.nodes["plot"].figure
    assert labels(fig) == RAW_PANELS
    assert fig.axes[-1].get_xlabel() == "time [s]"
    assert all(ax.get_xlabel() == "" for ax in fig.axes[:-1])  # shared time axis
    assert [len(ax.lines) for ax in fig.axes] == [3, 3, 3, 1]
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["x", "y", "z"]
    t = fig.axes[0].lines[0].get_xdata()
    assert t[0] == 0.0 and 59 < t[-1] < 61  # seconds from the first sample
    assert fig.get_suptitle() == "synth-a.raw.csv"


def test_orientation_figure_has_both_formulas_on_roll_pitch_yaw(tmp_path, orientation_csv):
    built = build_plot_graph(orientation_csv, tmp_path / "or.png")
    run_graph(built)
    fig = built.nodes["plot"].figure
    assert labels(fig) == ORIENTATION_PANELS
    for ax in fig.axes:
        names = [t.get_text() for t in ax.get_legend().get_texts()]
        assert names == ["formula 1 (angles)", "formula 2 (angles2)"]
    yaw1 = fig.axes[2].lines[0].get_ydata()
    assert np.isnan(yaw1[0]) and np.isfinite(yaw1[-1])  # no orientation before DCM init
    assert abs(yaw1[np.isfinite(yaw1)][0] - 30.0) < 1.0  # the recording starts at yaw 30°


def test_an_empty_log_gives_empty_panels(tmp_path):
    log = tmp_path / "empty.csv"
    log.write_text(RAW.read_text().splitlines()[0] + "\n")
    built = build_plot_graph(log, tmp_path / "e.png")
    assert run_graph(built).samples == 0
    assert labels(built.nodes["plot"].figure) == RAW_PANELS
    png_size(tmp_path / "e.png")


def test_plot_sink_at_the_end_of_the_thesis_graph(tmp_path):
    """Orientation and calibrated sensors from one graph: 7 panels, physical units."""
    graph = (REPO / "examples/thesis_to_csv.yaml").read_text()
    graph = graph.replace("path: data/", f"path: {RAW.parent}/").split("sinks:")[0]
    graph += (
        "sinks:\n  fig: {plugin: plot, inputs: [angles], path: all.png, "
        "fields: [angles, angles2, accel, gyro, mag, temp], max_points: 500}\n"
    )
    result = run_yaml(graph, tmp_path, registry=make_registry())
    fig = result.graph.nodes["fig"].figure
    assert labels(fig) == [
        *ORIENTATION_PANELS,
        "accel [g]",
        "gyro [deg/s]",
        "mag [au]",
        "temp [degC]",
    ]
    stats = result.report.node_stats["fig"]
    assert stats["samples"] == 3000 and stats["points"] <= 500 and stats["stride"] == 8
    assert png_size(tmp_path / "all.png")[0] == 1100


def test_plot_sink_refuses_unknown_fields_and_formats_at_build_time(tmp_path):
    data = {"imu": make_batch(10)}
    for sink, message in [
        ("{plugin: plot, inputs: [imu], path: a.png, fields: [dcm]}", "no field 'dcm' to plot"),
        ("{plugin: plot, inputs: [imu], path: a.bmp}", "extension of a.bmp"),
    ]:
        text = (
            f"imupipe: 1\nsources: {{imu: {{plugin: memory, data: imu}}}}\nsinks: {{fig: {sink}}}\n"
        )
        with pytest.raises(GraphError, match=message) as info:
            build_yaml(text, tmp_path, data=data)
        assert info.value.diagnostics[0].line == 3


def test_missing_matplotlib_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setattr(plotting, "matplotlib_available", lambda: False)
    with pytest.raises(ConfigError, match=r"pip install 'imupipe\[plot\]'"):
        build_plot_graph(RAW, tmp_path / "x.png")
    import imupipe.plugins.plot as sink_module

    monkeypatch.setattr(sink_module, "matplotlib_available", lambda: False)
    text = (
        "imupipe: 1\nsources: {imu: {plugin: memory, data: imu}}\n"
        "sinks: {fig: {plugin: plot, inputs: [imu], path: a.png}}\n"
    )
    with pytest.raises(GraphError, match=r"imupipe\[plot\]"):
        build_yaml(text, tmp_path, data={"imu": make_batch(5)})


# ------------------------------------------------------------- bounded memory


def test_decimator_keeps_at_most_max_points_evenly_spaced():
    n = 100_003
    t = np.arange(n, dtype=np.int64) * 10
    x = np.arange(n, dtype=np.float64)
    whole = plotting.Decimator(["x"], max_points=1000)
    whole.add(t, {"x": x})
    chunked = plotting.Decimator(["x"], max_points=1000)
    for start in range(0, n, 777):
        chunked.add(t[start : start + 777], {"x": x[start : start + 777]})
    for d in (whole, chunked):
        assert 500 <= len(d) <= 1000 and d.stride == 128
        kept = d.values("x")[:, 0]
        np.testing.assert_array_equal(kept, np.arange(0, n, d.stride, dtype=np.float64))
        np.testing.assert_array_equal(d.t_ns(), kept.astype(np.int64) * 10)


def test_decimator_turns_absent_rows_into_gaps():
    d = plotting.Decimator(["a"], max_points=10)
    d.add(np.arange(4, dtype=np.int64), {"a": np.ones((4, 3))}, {"a": np.array([1, 0, 1, 1], bool)})
    assert np.isnan(d.values("a")[1]).all() and np.isfinite(d.values("a")[[0, 2, 3]]).all()


def test_select_fields_defaults_and_checks():
    schema = Schema(
        (Field("accel", (3,)), Field("dcm", (3, 3)), Field("angles", (3,), "deg"), Field("x"))
    )
    assert plotting.select_fields(schema) == ["angles", "accel"]
    assert plotting.select_fields(schema, ["dcm,x", "accel"]) == ["dcm", "x", "accel"]
    with pytest.raises(ValueError, match="no field 'y'"):
        plotting.select_fields(schema, ["y"])
    assert plotting.panel_titles(["angles2", "gyro"]) == [
        "roll [?]",
        "pitch [?]",
        "yaw [?]",
        "gyro [?]",
    ]
