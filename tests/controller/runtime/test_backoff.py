"""Backing away from a bumper contact: the planner, and the loop on the twin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.learning.api import Relocate
from controller.runtime.backoff import BackOff, Outcome
from controller.runtime.brain import LearnerBrain
from controller.runtime.clock import FastClock
from controller.runtime.loop import ControlLoop, TickRecord
from drivers.base import LINEAR_SPEED_M_S, ROBOT_RADIUS_M, Capabilities, Observation, Pose
from sim.driver import SimDriver

from ..fakes import ConstantPolicy

WALL_X = 10.0  # the training map's east wall
SINK_M = 0.012  # the twin's deepest impact (sim/twin.py: about 1 cm at 3 sub-steps)


def _obs(switches: list[int], heading: float = 0.0, sonar_m: float = 2.0) -> Observation:
    bumpers = np.zeros(20, dtype=bool)
    bumpers[switches] = True
    return Observation(np.full(16, sonar_m), bumpers, Pose(0.0, 0.0, heading), 0.0)


def _blind_twin(start: Pose) -> SimDriver:
    driver = SimDriver("training", seed=3, start=start, record=True)
    driver.capabilities = Capabilities(place=False, ground_truth=True)
    return driver


# ---------------------------------------------------------------- the planner


def test_a_contact_ahead_is_faced_then_backed_away_from() -> None:
    backoff = BackOff(_obs([2]))  # 36 deg to the left of the front
    turn, speed = backoff.step(_obs([2])) or (None, None)
    assert speed == 0.0 and turn is not None and turn > 0  # turn in place towards it
    # Once facing it (odometry says so) the robot backs straight up.
    assert backoff.step(_obs([0], heading=math.radians(36))) == (0.0, -0.1)
    assert backoff.direction == -1.0


def test_a_contact_behind_is_driven_away_from_forwards() -> None:
    backoff = BackOff(_obs([10]))  # dead astern
    assert backoff.step(_obs([10])) == (0.0, 0.1)
    assert backoff.direction == 1.0


def test_a_switch_closing_on_the_way_back_blocks_at_once() -> None:
    backoff = BackOff(_obs([0]))
    assert backoff.step(_obs([0])) == (0.0, -0.1)
    assert backoff.step(_obs([0, 10])) is None  # something behind: stop now
    assert backoff.outcome is Outcome.BLOCKED


def test_contacts_all_round_are_boxed_in_but_a_corner_is_not() -> None:
    assert BackOff.boxed_in(_obs([0, 10]))  # in front and behind
    assert BackOff.boxed_in(_obs([0, 7, 13]))  # front and both rear quarters
    assert not BackOff.boxed_in(_obs([0, 5]))  # a concave corner: out to the back right
    assert not BackOff.boxed_in(_obs([19, 0, 1]))
    with pytest.raises(ValueError, match="closed bumper"):
        BackOff(_obs([]))


# ---------------------------------------------------------------- on the twin


async def test_the_back_off_frees_the_twin_after_a_head_on_contact() -> None:
    driver = _blind_twin(Pose(9.0, 3.0, 0.0))  # 1 m from the east wall, facing it
    twin = driver.twin
    trace: list[tuple[TickRecord, tuple[float, float, float], bool]] = []

    def sink(record: TickRecord) -> None:
        trace.append((record, twin.pose, twin.bumped))

    loop = ControlLoop(driver, FastClock(), ConstantPolicy(0.0), sinks=[sink], max_ticks=40)
    async with driver:
        stats = await loop.run()
    assert stats.end_reason.startswith("tick budget")  # not stuck
    assert stats.backoffs >= 1 and twin.collisions >= 1
    start = next(i for i, (r, _, _) in enumerate(trace) if "backoff_start" in r.events)
    end = next(i for i, (r, _, _) in enumerate(trace) if "backoff_free" in r.events)
    # The sink runs after the tick's command: the tick before the back-off's first one
    # ended with the robot stopped at the wall.
    contact_x = trace[start - 1][1][0]
    assert trace[start - 1][2] and trace[start - 1][0].action_deg_s is None
    assert contact_x > WALL_X - ROBOT_RADIUS_M - 0.005  # it was pressed against the wall
    # Backed straight up: the speed commanded, the distance gained, the bumpers clear.
    speeds = dict(driver.speeds)
    backing = [speeds.get(i) for i in range(len(driver.commands))]
    assert -0.1 in backing
    assert min(p[0] for _, p, _ in trace[start:end]) < contact_x - 0.06
    assert not trace[end - 1][2]  # the last back-off tick ends free of the wall
    assert trace[end][0].action_deg_s == 0.0  # and the policy drives again
    # Never into the wall, let alone through it.
    assert max(p[0] for _, p, _ in trace) < WALL_X - ROBOT_RADIUS_M + SINK_M


class Rammer:
    """Drives straight until it hits something, then asks to go back to where it began."""

    def __init__(self) -> None:
        self.path: list[Pose] = []
        self.after: list[Pose] = []
        self.asked = False
        self.retrace_ticks = 0

    def act(self, obs: Observation) -> float | Relocate:
        if self.asked:
            self.after.append(obs.pose)
            return 0.0
        self.path.append(obs.pose)
        if obs.bumped:
            self.asked = True
            return Relocate(self.path[0], tuple(self.path))
        return 0.0

    def note_retrace_ticks(self, n: int) -> None:
        self.retrace_ticks += n

    @property
    def status(self) -> object:
        class S:
            stage, state, reward, converged = "greedy", 0, 0.0, False

        return S()


async def test_retrace_with_place_disabled_completes_after_a_collision() -> None:
    driver = _blind_twin(Pose(8.6, 3.0, 0.0))
    brain = Rammer()
    loop = ControlLoop(
        driver,
        FastClock(),
        LearnerBrain(brain),
        max_ticks=400,
        stop_when=lambda lp: len(brain.after) >= 1,
    )
    async with driver:
        stats = await loop.run()
    assert stats.end_reason == "the run's goal was reached"
    start, back = brain.path[0], brain.after[0]
    assert stats.relocations == 1 and stats.backoffs == 1 and stats.retrace_ticks > 20
    assert driver.twin.collisions == 1  # the one it drove into; none on the way back
    assert math.hypot(back.x - start.x, back.y - start.y) < 0.15
    heading_error = (back.heading - start.heading + math.pi) % (2 * math.pi) - math.pi
    assert abs(math.degrees(heading_error)) < 15
    # The learner is told of every tick it did not see: the back-off's and the retrace's.
    assert brain.retrace_ticks == stats.backoff_ticks + stats.retrace_ticks


def test_the_default_command_is_the_fixed_speed_to_the_last_bit() -> None:
    a = SimDriver("training", seed=5, record=True)
    b = SimDriver("training", seed=5, record=True)
    for k in range(40):
        w = 30.0 * math.sin(k / 5)
        a.command_sync(w)
        b.command_sync(w, speed_m_s=LINEAR_SPEED_M_S)
    assert a.twin.pose == b.twin.pose and a.speeds == b.speeds == []
    x0 = a.twin.pose[0]
    a.command_sync(0.0, speed_m_s=-1.0)  # clipped to the limit, backwards
    assert a.speeds == [(40, -LINEAR_SPEED_M_S)]
    assert a.twin.pose[0] != x0
