"""Reinforcement and failure rule from what the robot senses."""

import math

import numpy as np
import pytest

from controller.names import Task
from controller.tasks import (
    DoorGeometry,
    TaskError,
    TaskMonitor,
    TaskSettings,
    near_miss,
    reinforcement,
    right_wall_distance_m,
)
from drivers.base import Observation, Pose
from sim.driver import SimDriver

ORIGIN = Pose(0.0, 0.0, 0.0)


def obs(
    sonar: float = 3.0, right: float = 0.3, pose: Pose = ORIGIN, bump: bool = False
) -> Observation:
    s = np.full(16, sonar)
    s[12] = right
    b = np.zeros(20, dtype=bool)
    b[0] = bump
    return Observation(sonar_m=s, bumpers=b, pose=pose, time_s=0.0)


def test_sonar_estimate_matches_the_twins_truth_along_a_wall() -> None:
    drv = SimDriver("training", start=Pose(2.0, 0.55, 0.0), seed=1, noise=False)
    errs = []
    for _ in range(30):
        o = drv.observe_sync()
        errs.append(abs(right_wall_distance_m(o.sonar_m) - drv.twin.right_wall_distance_m()))
        drv.command_sync(0.0)
    # Whole-inch quantisation of the ranges bounds the error.
    assert max(errs) < 0.04


def test_wall_band_and_bumper() -> None:
    assert reinforcement(Task.WALL_FOLLOWING, obs(right=0.3)) == 0.0  # 0.525 m from centre
    assert reinforcement(Task.WALL_FOLLOWING, obs(right=0.05)) == -1.0
    assert reinforcement(Task.WALL_FOLLOWING, obs(right=1.0)) == -1.0
    assert reinforcement(Task.WALL_FOLLOWING, obs(right=0.3, bump=True)) == -1.0


def test_failure_after_five_negatives_or_a_bump() -> None:
    mon = TaskMonitor(Task.WALL_FOLLOWING)
    outs = [mon.step(obs(right=1.5)) for _ in range(5)]
    assert [o.failed for o in outs] == [False] * 4 + [True]
    mon.reset()
    assert not mon.step(obs(right=1.5)).failed
    assert not mon.step(obs()).failed and mon.streak == 0
    assert mon.step(obs(bump=True)).failed


def test_a_near_miss_is_a_contact_only_when_asked_for() -> None:
    # Sonar 12 reads 0.17 m: 0.395 m from the centre, in the band (its lower edge 0.35).
    close = obs(right=0.17)
    assert reinforcement(Task.WALL_FOLLOWING, close) == 0.0
    assert not TaskMonitor(Task.WALL_FOLLOWING).step(close).failed
    rule = TaskSettings(near_miss_m=0.405)
    assert near_miss(close, rule) and not near_miss(obs(right=0.3), rule)
    assert reinforcement(Task.WALL_FOLLOWING, close, settings=rule) == -1.0
    out = TaskMonitor(Task.WALL_FOLLOWING, settings=rule).step(close)
    assert out.failed and out.reward == -1.0
    # Any sonar: a wall just ahead of a robot that still has its wall in the band.
    ahead = obs(right=0.3)
    ahead.sonar_m[0] = 0.16
    assert TaskMonitor(Task.WALL_FOLLOWING, settings=rule).step(ahead).failed
    assert not TaskMonitor(Task.WALL_FOLLOWING).step(ahead).failed


def test_a_near_miss_at_a_door_is_a_contact_too() -> None:
    door = DoorGeometry((1.0, -0.4), (1.0, 0.4))
    close = obs(sonar=0.2, right=3.0)  # facing the door; all but sonar 12 read 0.425 m
    assert reinforcement(Task.DOOR_TRAVERSAL, close, door=door) == 0.0
    rule = TaskSettings(near_miss_m=0.45)
    assert reinforcement(Task.DOOR_TRAVERSAL, close, door=door, settings=rule) == -1.0
    assert TaskMonitor(Task.DOOR_TRAVERSAL, door, rule).step(close).failed


def test_an_episode_started_on_open_floor_searches_for_its_wall() -> None:
    mon = TaskMonitor(Task.WALL_FOLLOWING, settings=TaskSettings(search_ticks=8))
    mon.reset()
    far = [mon.step(obs(right=1.5)) for _ in range(8)]
    # The search may last 8 ticks, each one negative; the eighth fails it.
    assert [o.failed for o in far] == [False] * 7 + [True]
    assert all(o.reward == -1.0 for o in far)
    mon.reset()
    for _ in range(6):
        assert not mon.step(obs(right=1.5)).failed
    assert not mon.step(obs()).failed  # the wall found: from here the paper's rule
    outs = [mon.step(obs(right=1.5)) for _ in range(5)]
    assert [o.failed for o in outs] == [False] * 4 + [True]
    mon.reset()
    assert mon.step(obs(right=1.5, bump=True)).failed  # a contact ends a search too


def test_no_search_by_default_nor_for_door_traversal() -> None:
    assert TaskSettings().search_ticks == 0
    door = DoorGeometry((0.0, 1.0), (0.0, -1.0))
    mon = TaskMonitor(Task.DOOR_TRAVERSAL, door, TaskSettings(search_ticks=50))
    mon.reset(Pose(-5.0, 0.0, 0.0))
    outs = [mon.step(obs(pose=Pose(-5.0, 0.0, 0.0))) for _ in range(5)]
    assert outs[-1].failed


def test_door_traversal() -> None:
    door = DoorGeometry((2.55, 3.5), (3.45, 3.5))
    r = lambda p: reinforcement(Task.DOOR_TRAVERSAL, obs(pose=p), door=door)  # noqa: E731
    assert r(Pose(3.0, 2.0, math.pi / 2)) == 0.0  # facing the door, 1.5 m away
    assert r(Pose(3.0, 2.0, -math.pi / 2)) == -1.0  # back to the door
    assert r(Pose(3.0, 1.0, math.pi / 2)) == -1.0  # 2.5 m away
    mon = TaskMonitor(Task.DOOR_TRAVERSAL, door)
    mon.reset(Pose(3.0, 2.0, math.pi / 2))
    ys = np.arange(2.0, 4.7, 0.1)
    outs = [mon.step(obs(pose=Pose(3.0, float(y), math.pi / 2))) for y in ys]
    assert not any(o.failed for o in outs)
    first = next(i for i, o in enumerate(outs) if o.succeeded)
    assert ys[first] == pytest.approx(4.5, abs=0.051)  # 1 m past the door line
    with pytest.raises(TaskError):
        TaskMonitor(Task.DOOR_TRAVERSAL)
    with pytest.raises(TaskError):
        reinforcement("juggling", obs())


@pytest.mark.parametrize("start_y", [2.0, 5.0])
def test_after_crossing_a_robot_heading_back_or_along_the_wall_is_told_so(start_y: float) -> None:
    door = DoorGeometry((2.55, 3.5), (3.45, 3.5))
    away = math.pi / 2 if start_y < 3.5 else -math.pi / 2  # the far side's outward normal
    for leave, expected in ((None, [0.0, 0.0, 0.0]), (60.0, [0.0, -1.0, -1.0])):
        mon = TaskMonitor(Task.DOOR_TRAVERSAL, door, TaskSettings(door_leave_deg=leave))
        mon.reset(Pose(3.0, start_y, away))
        beyond = 3.5 + (0.3 if start_y < 3.5 else -0.3)
        assert mon.step(obs(pose=Pose(3.0, beyond, away))).reward == 0.0  # crossed
        assert mon.crossed
        # Straight on away from the door, then along the dividing wall, then back at it.
        headings = [away + math.radians(30.0), away + math.radians(90.0), away + math.pi]
        rewards = [mon.step(obs(pose=Pose(3.0, beyond, h))).reward for h in headings]
        assert rewards == expected, (leave, rewards)


def test_door_offset_asks_for_the_middle_only_near_the_door_line() -> None:
    door = DoorGeometry((2.55, 3.5), (3.45, 3.5))
    up = math.pi / 2

    def r(x: float, y: float, offset: float | None) -> float:
        settings = TaskSettings(door_offset_m=offset)
        return reinforcement(
            Task.DOOR_TRAVERSAL, obs(pose=Pose(x, y, up)), door=door, settings=settings
        )

    assert door.offset_from_centre(2.8, 1.0) == pytest.approx(-0.2)
    assert door.offset_from_centre(3.1, 3.4) == pytest.approx(0.1)
    # 0.2 m left of the centre, 0.3 m before the door line: negative only with the setting.
    assert r(2.8, 3.2, None) == 0.0
    assert r(2.8, 3.2, 0.15) == -1.0
    assert r(2.8, 3.2, 0.25) == 0.0
    # Farther than DOOR_APPROACH_M from the line, or in the middle, it does not apply.
    assert r(2.8, 2.7, 0.15) == 0.0
    assert r(3.05, 3.2, 0.15) == 0.0
