"""A drive's score: which negative ticks are the robot too far from its wall."""

import numpy as np

from controller.learning.api import WALL_NEAR_MISS_M
from controller.names import Task
from controller.runtime.score import TaskScore
from controller.tasks import DoorGeometry, TaskMonitor, TaskSettings
from drivers.base import Observation, Pose

ORIGIN = Pose(0.0, 0.0, 0.0)


def obs(right: float, *, front: float = 3.0, bump: bool = False) -> Observation:
    s = np.full(16, front)
    s[10:15] = right
    b = np.zeros(20, dtype=bool)
    b[0] = bump
    return Observation(sonar_m=s, bumpers=b, pose=ORIGIN, time_s=0.0)


def test_only_the_ticks_beyond_the_band_count_as_too_far() -> None:
    rules = TaskSettings(near_miss_m=WALL_NEAR_MISS_M)
    score = TaskScore(TaskMonitor(Task.WALL_FOLLOWING, settings=rules))
    for o in (
        obs(0.3),  # 0.525 m from the centre: in the band
        obs(1.0),  # beyond it
        obs(3.0),  # no wall in range: beyond it too
        obs(0.05),  # nearer than the band
        obs(1.0, bump=True),  # a contact, wherever the wall on the right is
        obs(1.0, front=0.1),  # a near miss ahead: a contact while learning
    ):
        score.score(o)
    assert score.ticks == 6 and score.negative == 5
    assert score.far == 2


def test_door_traversal_has_no_wall_to_be_far_from() -> None:
    door = DoorGeometry((0.0, 1.0), (0.0, -1.0))
    score = TaskScore(TaskMonitor(Task.DOOR_TRAVERSAL, door=door))
    score.reset(Pose(-2.0, 0.0, 0.0))
    score.score(obs(3.0, bump=True))
    assert score.negative == 1 and score.far == 0
