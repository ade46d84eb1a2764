"""The channels a run publishes (live and in recordings), and the frames they use.

One place for the names: the view publishes on them, the shipped layout shows them,
and the tests read them back.
"""

from __future__ import annotations

from typing import NamedTuple

#: The fixed frame: the map's (on a robot, the odometry's origin).
MAP_FRAME = "map"
#: The robot's body frame: ground truth on the twin, odometry on a robot.
BASE_FRAME = "base_link"
#: The body frame from odometry, beside the true one (the twin).
ODOMETRY_FRAME = "base_link_odometry"


class Topic(NamedTuple):
    """A channel: its topic and the name of its schema."""

    topic: str
    schema: str


MAP = Topic("/map", "foxglove.SceneUpdate")
ROBOT = Topic("/robot", "foxglove.SceneUpdate")
POSE = Topic("/pose", "foxglove.PoseInFrame")
TRAJECTORY = Topic("/trajectory", "foxglove.PosesInFrame")
TF = Topic("/tf", "foxglove.FrameTransform")
TF_ODOMETRY = Topic("/tf/odometry", "foxglove.FrameTransform")
SONAR = Topic("/sonar", "foxglove.LaserScan")
TICK = Topic("/tick", "nomad_learn.Tick")
PROGRESS = Topic("/progress", "nomad_learn.Progress")


def published(*, ground_truth: bool) -> tuple[Topic, ...]:
    """Every channel a run publishes; a body with ground truth adds the odometry frame."""
    base = (MAP, ROBOT, POSE, TRAJECTORY, TF, SONAR, TICK, PROGRESS)
    return (*base, TF_ODOMETRY) if ground_truth else base
