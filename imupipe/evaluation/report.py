"""Shared by the ``evaluate`` sink and ``imupipe evaluate``: accumulate and tabulate."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from imupipe.evaluation.broad import dcm_to_quat_enu, evaluate


@dataclass
class Series:
    """A growing time series of one orientation stream (t_ns + quaternion or DCM)."""

    t: list[np.ndarray] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)
    movement: list[np.ndarray] = field(default_factory=list)

    def add(self, t: np.ndarray, values: np.ndarray, movement: np.ndarray | None = None) -> None:
        self.t.append(np.asarray(t, np.int64))
        self.values.append(np.asarray(values, np.float64))
        if movement is not None:
            self.movement.append(np.asarray(movement).astype(bool))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        t = np.concatenate(self.t) if self.t else np.empty(0, np.int64)
        v = np.concatenate(self.values) if self.values else np.empty((0, 3, 3))
        m = np.concatenate(self.movement) if self.movement else None
        return t, v, m


def truth_quaternions(values: np.ndarray) -> np.ndarray:
    """Truth as ENU quaternions: (n, 4) given, or converted from imupipe DCMs (n, 3, 3)."""
    return values if values.ndim == 2 else dcm_to_quat_enu(values)


def score(
    estimate: Series, truth: Series, *, match: str = "nearest", tolerance_s: float = 0.05
) -> dict:
    te, de, _ = estimate.arrays()
    tt, vt, movement = truth.arrays()
    return evaluate(
        te, de, tt, truth_quaternions(vt), movement, match=match, tolerance_s=tolerance_s
    )


def format_table(results: dict[str, dict]) -> str:
    rows = [["estimate", "total", "heading", "inclination", "samples"]]
    for name, r in results.items():
        rows.append(
            [
                name,
                *(
                    f"{r[k]:.3f}" if not math.isnan(r[k]) else "n/a"
                    for k in ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")
                ),
                str(r["samples"]),
            ]
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(
            c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in rows
    ]
    return "RMSE in degrees (BROAD metric)\n" + "\n".join(lines) + "\n"


def write_json(path: Path, results: dict[str, dict]) -> None:
    def clean(v):
        return None if isinstance(v, float) and math.isnan(v) else v

    data = {name: {k: clean(v) for k, v in r.items()} for name, r in results.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    from imupipe import outputs

    outputs.write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())
