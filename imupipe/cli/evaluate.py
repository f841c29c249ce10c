"""``imupipe evaluate ESTIMATE TRUTH``: orientation error of a log against ground truth."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Annotated, Literal

import typer

from imupipe.cli.common import guarded
from imupipe.formats.detect import SOURCE_PLUGIN, detect_format
from imupipe.pipeline.build import build_graph
from imupipe.pipeline.executor import run_graph
from imupipe.pipeline.graph import GraphSpec, NodeSpec
from imupipe.pipeline.yamlpos import NOWHERE

BROAD_QUAT = ["q_w", "q_x", "q_y", "q_z"]


def truth_source(path: Path) -> tuple[dict, str]:
    """Source parameters and truth field for a truth file.

    A BROAD truth CSV (``t_ns,q_w,q_x,q_y,q_z,movement``) is read through a column map
    as ``quat_enu`` (+ ``movement``); any other log is read as is and must carry a
    ``dcm`` (or a ``quat_enu``) field.
    """
    fmt = detect_format(path)
    if fmt == "csv":
        with path.open(newline="", encoding="utf-8-sig") as fh:
            header = [h.strip() for h in next(csv.reader(fh), [])]
        if all(q in header for q in BROAD_QUAT):
            columns = {"quat_enu": {"columns": BROAD_QUAT, "unit": "1"}}
            if "movement" in header:
                columns["movement"] = {"columns": ["movement"], "unit": "1"}
            params = {
                "path": str(path),
                "time": {"column": "t_ns", "unit": "ns"},
                "columns": columns,
            }
            return {"plugin": "csv", **params}, "quat_enu"
    return {"plugin": SOURCE_PLUGIN[fmt], "path": str(path)}, "dcm"


def build_evaluate_graph(
    estimate: Path, truth: Path, *, match: str, tolerance_s: float, json_path: Path | None
) -> GraphSpec:
    spec = GraphSpec(file="imupipe evaluate", base_dir=Path.cwd())
    est_fmt = detect_format(estimate)
    spec.nodes["estimate"] = NodeSpec(
        "estimate", "source", NOWHERE, plugin=SOURCE_PLUGIN[est_fmt], params={"path": str(estimate)}
    )
    params, truth_field = truth_source(truth)
    plugin = params.pop("plugin")
    spec.nodes["truth"] = NodeSpec("truth", "source", NOWHERE, plugin=plugin, params=params)
    sink = {
        "truth": "truth",
        "truth_field": truth_field,
        "match": match,
        "tolerance_s": tolerance_s,
    }
    if json_path is not None:
        sink["path"] = str(json_path)
    spec.nodes["score"] = NodeSpec(
        "score",
        "sink",
        NOWHERE,
        plugin="evaluate",
        inputs=[("estimate", NOWHERE), ("truth", NOWHERE)],
        params=sink,
    )
    return spec


def evaluate(
    estimate: Annotated[Path, typer.Argument(help="a log with a dcm field (CSV, MCAP, bag)")],
    truth: Annotated[
        Path, typer.Argument(help="ground truth: a BROAD truth CSV, or a log with a dcm field")
    ],
    json_out: Annotated[
        Path | None, typer.Option("--json", help="also write the results as JSON here")
    ] = None,
    match: Annotated[
        Literal["nearest", "interp"], typer.Option(help="time alignment of the two streams")
    ] = "nearest",
    tolerance: Annotated[float, typer.Option(help="largest time offset for a match, s")] = 0.05,
) -> None:
    """Score an orientation estimate against ground truth (BROAD metric); print a table.

    The metric is BROAD's: total, heading and inclination RMSE in degrees, over the
    samples the truth marks as movement.

    Example: imupipe evaluate out/trial02.csv broad/02_undisturbed_slow_rotation_B.truth.csv
    """

    def go() -> None:
        spec = build_evaluate_graph(
            estimate, truth, match=match, tolerance_s=tolerance, json_path=json_out
        )
        run_graph(build_graph(spec))

    guarded(go)
