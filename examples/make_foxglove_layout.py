"""Writes examples/foxglove-layout.json: a Foxglove layout for imupipe's topics.

The 3D panel shows /tf (world -> imu_link) as a turning frame; the plots show roll,
pitch and yaw of both formulas (/imupipe/attitude), the calibrated accelerometer and
gyro (/imu/data, SI units), the raw counts (/imupipe/raw) and the temperature. The same
topics and field paths exist in an MCAP of the mcap sink (with ``transforms: true``)
and on the live ``foxglove`` sink, so one layout serves both.

    python examples/make_foxglove_layout.py    # needs foxglove-sdk (imupipe[foxglove])
"""

from __future__ import annotations

import json
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).with_name("foxglove-layout.json")


def plot(title: str, series: list[tuple[str, str]]) -> fl.PlotPanel:
    return fl.PlotPanel(
        title=title,
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label) for v, label in series],
            show_legend=True,
            legend_display="top",
            time_window_mode="sliding",
            following_view_width=20.0,
        ),
    )


def layout() -> fl.Layout:
    rpy = ("roll", "pitch", "yaw")
    angles = plot(
        "roll / pitch / yaw (deg), formula 1 and 2",
        [(f"/imupipe/attitude.angles[{i}]", f"{n} (formula 1)") for i, n in enumerate(rpy)]
        + [(f"/imupipe/attitude.angles2[{i}]", f"{n} (formula 2)") for i, n in enumerate(rpy)],
    )
    accel = plot(
        "accelerometer (m/s^2)",
        [(f"/imu/data.linear_acceleration.{a}", a) for a in "xyz"],
    )
    gyro = plot("gyro (rad/s)", [(f"/imu/data.angular_velocity.{a}", a) for a in "xyz"])
    raw = plot(
        "raw accelerometer and gyro (lsb)",
        [(f"/imupipe/raw.accel[{i}]", f"accel {a}") for i, a in enumerate("xyz")]
        + [(f"/imupipe/raw.gyro[{i}]", f"gyro {a}") for i, a in enumerate("xyz")],
    )
    temp = plot("temperature (degC)", [("/imu/temperature.temperature", "temperature")])
    three_d = fl.ThreeDeePanel(
        title="board (/tf: world -> imu_link)",
        config=fl.ThreeDeeConfig(
            fixed_frame="world",
            follow_tf="world",
            follow_mode="follow-none",
            camera_state=fl.ThreeDeeCameraState(
                distance=4.0, perspective=True, phi=60.0, theta_offset=45.0
            ),
        ),
    )
    right = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(proportion=1, content=p) for p in (angles, accel, gyro, raw, temp)],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=1, content=three_d),
                fl.SplitItem(proportion=1, content=right),
            ],
        )
    )


def layout_json() -> str:
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    OUT.write_text(layout_json())
    print(OUT)
