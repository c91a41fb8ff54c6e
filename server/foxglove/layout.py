"""The saved Foxglove layout (``docs/foxglove-layout.json``), built with the SDK's layout model
from the channel names in ``channels.py``, so the file cannot name a topic or field the
console does not send (tests/test_foxglove_layout.py compares the file with this).

Left: the 3D panel in ``world`` (fixed) following ``base_link``, with the scene, both poses
and a 1 m grid. Right, top to bottom: the commanded twist (m/s and deg/s), the commanded and
applied duty of each ball, and the link's round-trip time.

    .venv/bin/python -m omniball.server.foxglove.layout > docs/foxglove-layout.json
"""

from __future__ import annotations

import json

import foxglove.layouts as fl
from omniball.server.foxglove.channels import (
    BASE_LINK,
    TOPIC_DUTY,
    TOPIC_POSE_MEASURED,
    TOPIC_POSE_PLANNED,
    TOPIC_SCENE,
    TOPIC_TELEMETRY,
    TOPIC_TWIST,
    WORLD,
)

#: Balls shown in the duty plot (the diamond-4 and the 3-ball presets fit).
DUTY_PLOT_BALLS = 4


def _plot(title: str, series: list[tuple[str, str]]) -> fl.PlotPanel:
    return fl.PlotPanel(
        title=title,
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime")
                for path, label in series
            ],
            show_legend=True,
            legend_display="top",
            is_synced=True,
            x_axis_val="timestamp",
        ),
    )


def layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(
        title="robot",
        config=fl.ThreeDeeConfig(
            follow_tf=BASE_LINK,
            fixed_frame=WORLD,
            follow_mode="follow-position",
            topics={
                TOPIC_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                TOPIC_POSE_MEASURED: fl.BaseRendererPoseTopicSettings(visible=True),
                TOPIC_POSE_PLANNED: fl.BaseRendererPoseTopicSettings(visible=True),
            },
            layers={"grid": fl.BaseRendererGridLayerSettings(frame_id=WORLD, size=20, divisions=20)},
            camera_state=fl.ThreeDeeCameraState(distance=8.0, perspective=True, phi=45.0),
        ),
    )
    twist = _plot(
        "commanded twist",
        [
            (f"{TOPIC_TWIST}.vx_m_s", "vx (m/s)"),
            (f"{TOPIC_TWIST}.vy_m_s", "vy (m/s)"),
            (f"{TOPIC_TWIST}.wz_deg_s", "wz (deg/s)"),
        ],
    )
    duty = _plot(
        "duty (fraction of full scale)",
        [(f"{TOPIC_DUTY}.duty_frac[{i}]", f"cmd {i}") for i in range(DUTY_PLOT_BALLS)]
        + [(f"{TOPIC_TELEMETRY}.applied_duty_frac[{i}]", f"applied {i}") for i in range(DUTY_PLOT_BALLS)],
    )
    link = _plot("link", [(f"{TOPIC_TELEMETRY}.rtt_ms", "round trip (ms)")])
    plots = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(content=twist), fl.SplitItem(content=duty), fl.SplitItem(content=link)],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=plots)],
        )
    )


def layout_json() -> str:
    """The layout file's text: indented JSON, one trailing newline."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
