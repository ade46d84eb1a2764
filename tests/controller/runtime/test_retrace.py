"""Retrace: a body that cannot be placed drives back to the learner's start by odometry."""

import math

import numpy as np

from controller.learning.api import Relocate
from controller.runtime.brain import LearnerBrain
from controller.runtime.clock import FastClock
from controller.runtime.loop import ControlLoop
from controller.runtime.retrace import Retracer
from controller.tasks import right_wall_distance_m
from drivers.base import LINEAR_SPEED_M_S, TICK_S, Capabilities, Observation, Pose
from sim.driver import SimDriver


def wall_follower(obs: Observation) -> float:
    """A crude proportional right-wall follower on the sonars (as in docs/method.md)."""
    if min(obs.sonar_m[0], obs.sonar_m[1], obs.sonar_m[15]) < 0.8:
        return 40.0
    d = right_wall_distance_m(obs.sonar_m)
    return max(-40.0, min(40.0, math.degrees(-4.0 * (d - 0.55))))


class ScriptedLearner:
    """Follows the wall for ``episode`` ticks, then asks to go back to where it began."""

    def __init__(self, episode: int) -> None:
        self.episode = episode
        self.path: list[Pose] = []
        self.after: list[Pose] = []
        self.retrace_ticks = 0

    def act(self, obs: Observation) -> float | Relocate:
        if len(self.path) < self.episode:
            self.path.append(obs.pose)
            return wall_follower(obs)
        if not self.after:
            self.after.append(obs.pose)  # first observation after the relocation
            if self.retrace_ticks == 0:
                return Relocate(self.path[0], tuple(self.path))
        self.after.append(obs.pose)
        return wall_follower(obs)

    def note_retrace_ticks(self, n: int) -> None:
        self.retrace_ticks = n

    @property
    def status(self) -> object:
        class S:
            stage, state, reward, converged = "greedy", 0, 0.0, False

        return S()


async def test_retrace_on_the_twin_with_place_disabled_returns_to_the_start() -> None:
    driver = SimDriver("training", seed=4, record=True)
    driver.capabilities = Capabilities(place=False, ground_truth=True)
    brain = ScriptedLearner(episode=120)
    loop = ControlLoop(
        driver,
        FastClock(),
        LearnerBrain(brain),
        max_ticks=600,
        stop_when=lambda lp: len(brain.after) >= 2,
    )
    async with driver:
        stats = await loop.run()
    start, back = brain.path[0], brain.after[1]
    assert stats.relocations == 1 and stats.retrace_ticks == brain.retrace_ticks > 100
    assert driver.twin.collisions == 0
    assert math.hypot(back.x - start.x, back.y - start.y) < 0.15
    heading_error = (back.heading - start.heading + math.pi) % (2 * math.pi) - math.pi
    assert abs(math.degrees(heading_error)) < 15
    # Nothing teleported the twin: it drove every metre (stop, then turns, no place).
    assert None in driver.commands


def _drive(pose: Pose, turn_deg_s: float) -> Pose:
    x, y, h = pose.x, pose.y, pose.heading
    for _ in range(10):
        x += LINEAR_SPEED_M_S * TICK_S / 10 * math.cos(h)
        y += LINEAR_SPEED_M_S * TICK_S / 10 * math.sin(h)
        h += math.radians(turn_deg_s) * TICK_S / 10
    return Pose(x, y, h)


def test_retracer_reaches_the_start_pose_of_winding_paths() -> None:
    rng = np.random.default_rng(0)
    for trial in range(4):
        start = Pose(0.0, 0.0, float(rng.uniform(-math.pi, math.pi)))
        pose, path = start, [start]
        for k in range(int(rng.integers(30, 200))):
            pose = _drive(pose, 25.0 * math.sin(k / 12 + trial))
            path.append(pose)
        retracer = Retracer(start, path, pose)
        while (
            turn := retracer.step(Observation(np.full(16, 3.0), np.zeros(20, bool), pose, 0.0))
        ) is not None:
            pose = _drive(pose, turn)
        assert retracer.reached
        assert retracer.final_error_m < 0.08
        assert math.degrees(retracer.final_heading_error) < 8
