"""How a driven policy is scored, tick by tick, by its task's own rules.

The same score is kept wherever a policy drives (``evaluate``, ``run``, every bench and
re-drive), from each observation the body reports: the reinforcement
(:mod:`controller.tasks`), negative ticks, failures (the policy then carries on, as on
a real floor), the longest stretch without one, and where the robot touched something.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from controller.names import Task
from controller.tasks import Outcome, TaskMonitor, band_side, right_wall_distance_m, touched
from drivers.base import Observation, Pose


@dataclass(slots=True)
class TaskScore:
    """A policy's score in one drive.

    Args:
        monitor: the task's reinforcement and failure rule (with the door, if any).

    Attributes:
        ticks: observations scored.
        negative: ticks with a negative reinforcement.
        failures: times the failure rule fired.
        successes: episodes that ended well (a door crossed and left behind).
        longest_run: the longest stretch of ticks without a failure.
        longest_negative: the longest stretch of ticks with a negative reinforcement in a
            row, counted across failures: a robot that lost its wall and circles open floor
            shows here as a stretch as long as its circling, where one that finds its wall
            again shows a few seconds.
        contacts: the robot's centre ``(x, y)``, in metres, at each tick a bumper closed
            after a tick it was open: the places a policy meets walls.
        far: wall following: the negative ticks with the wall on the right beyond the
            band, or none in range (the others are too near it, a near miss or a
            contact): how much of a policy's shortfall is drifting off its wall.
    """

    monitor: TaskMonitor
    ticks: int = 0
    negative: int = 0
    failures: int = 0
    successes: int = 0
    longest_run: int = 0
    longest_negative: int = 0
    contacts: list[tuple[float, float]] = field(default_factory=list)
    far: int = 0
    _run: int = 0
    _negative_run: int = 0
    _was_bumped: bool = False

    def reset(self, pose: Pose) -> None:
        """A new episode starts at ``pose`` (the drive's start, or after a success)."""
        self.monitor.reset(pose)
        self._was_bumped = False

    def score(self, obs: Observation) -> Outcome:
        """Score one observation; returns what it meant for the episode."""
        bumped = obs.bumped
        if bumped and not self._was_bumped:
            self.contacts.append((round(obs.pose.x, 3), round(obs.pose.y, 3)))
        self._was_bumped = bumped
        out = self.monitor.step(obs)
        self.ticks += 1
        if out.reward < 0:
            self.negative += 1
            self.far += self._too_far(obs)
            self._negative_run += 1
            self.longest_negative = max(self.longest_negative, self._negative_run)
        else:
            self._negative_run = 0
        if out.failed:
            self.failures += 1
            self.longest_run = max(self.longest_run, self._run)
            self._run = 0
            # The failure is counted and the policy drives on: a new streak begins.
            self.monitor.streak = 0
        else:
            self._run += 1
        if out.succeeded:
            self.successes += 1
        return out

    def _too_far(self, obs: Observation) -> bool:
        """A negative tick of wall following's with the robot too far from its wall."""
        m = self.monitor
        return (
            m.task == Task.WALL_FOLLOWING
            and not touched(obs, m.settings)
            and band_side(right_wall_distance_m(obs.sonar_m), m.settings) > 0
        )

    def count_lost(self, ticks: int) -> None:
        """``ticks`` the drive could not run (the robot stuck): each counts as negative."""
        self.negative += ticks

    @property
    def clean_run(self) -> int:
        """Ticks since the last failure."""
        return self._run

    def finish(self) -> None:
        """Close the last stretch into :attr:`longest_run`."""
        self.longest_run = max(self.longest_run, self._run)
