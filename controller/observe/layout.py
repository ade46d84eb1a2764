"""The Foxglove layout for a run's channels, shipped as ``docs/foxglove-layout.json``.

Built with the SDK's own layout types from the topic names the view publishes, so the
two cannot drift apart (a test compares the shipped file with :func:`layout_json`). Left:
the 3D panel (the map, the robot, the sonar ring and the trajectory, following the
robot); right: a plot of the reinforcement and the clean-run length above the tick's
raw messages.
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from controller.observe import topics


def layout() -> fl.Layout:
    """The layout: 3D view, plot and raw messages."""
    three_d = fl.ThreeDeePanel(
        title="map, robot, sonar, trajectory",
        config=fl.ThreeDeeConfig(
            follow_tf=topics.BASE_FRAME,
            follow_mode="follow-position",
            topics={
                topics.MAP.topic: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                topics.ROBOT.topic: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                topics.SONAR.topic: fl.BaseRendererLaserScanTopicSettings(
                    visible=True, point_size=8.0
                ),
                topics.TRAJECTORY.topic: fl.BaseRendererPosesTopicSettings(
                    visible=True, type="line", line_width=0.03
                ),
                topics.POSE.topic: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow"),
            },
        ),
    )
    plot = fl.PlotPanel(
        title="reinforcement and clean run",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(
                    value=f"{topics.TICK.topic}.reward",
                    label="reinforcement",
                    line_interpolation="step",
                ),
                fl.PlotSeries(
                    value=f"{topics.PROGRESS.topic}.clean_run",
                    label="clean run (ticks)",
                    use_right_y_axis=True,
                ),
            ],
            show_legend=True,
        ),
    )
    raw = fl.RawMessagesPanel(
        title="the tick",
        config=fl.RawMessagesConfig(topic_path=topics.TICK.topic, expansion="all"),
    )
    right = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(content=plot), fl.SplitItem(content=raw)],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(content=right)],
        )
    )


def layout_json() -> str:
    """The layout file's text, indented for reading and review."""
    return json.dumps(json.loads(layout().to_json()), indent=2, sort_keys=True) + "\n"
