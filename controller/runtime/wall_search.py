"""Finding a lost wall again: cross open floor to a wall and put it on the right.

A tabular policy has no memory: the state a right-wall follower sees when the wall has
just fallen away at a convex corner (turn right, round the corner) is the state it sees
on open floor long after it lost the wall. A policy that learnt the corner's right turn
then circles open floor for as long as it is driven, and the failure rule that ends a
learning episode after a few negative ticks never lets the learner meet that place.

So where a wall-following policy is driven (``evaluate``, ``run``, every bench drive), the
tick watches the right-wall estimate the task's reinforcement uses. Once it has been past
the band's far edge for all but ``max_glimpses`` of the last ``lost_after_ticks`` (longer
than any convex corner takes: a corner costs a few negative ticks) and is past it now, with
nothing close ahead, the robot is lost, and the search drives instead of the policy. A
share and not a run of ticks in a row: a robot circling between two walls brings one of them
within reach on its right for a tick or two each turn, and a run of 40 is then never reached.
The search:

1. it turns in place to face the nearest echo, the nearest wall (a robot lost in the middle
   of a corridor would otherwise drive its length);
2. straight ahead, across the floor to that wall, until a front sonar reads less than
   ``front_m`` (or the right-wall estimate is back within the band's far edge: the search
   ends there);
3. then it turns in place to the left, away from the side the wall is followed on, until
   the estimate is within the far edge and nothing is within ``front_m`` ahead: the wall
   is then on the right, in the states the policy learnt in, and the policy drives again.

The count then starts again from zero, so a policy that loses the wall once more gets its
``lost_after_ticks`` before the next search; a turn that finds no such heading in
``max_turn_ticks`` hands back all the same. A policy's choice, never a learner's: the
learner meets the paper's failure rule. The collision guard checks the straight line like
any turn (a turn in place sweeps nothing: the body is round). ``--no-search`` (``run``,
``evaluate``, ``bench learning``) and ``[robot] wall_search = false`` drive the policy
without it. Written here: a few lines over the task's own estimate.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from controller.tasks import TaskSettings, right_wall_distance_m
from drivers.base import (
    LINEAR_SPEED_M_S,
    SONAR_MAX_M,
    SONAR_RING_RADIUS_M,
    SONAR_SPACING_DEG,
    Observation,
)

# Sonars 15, 0 and 1 look 22.5 deg right, straight ahead and 22.5 deg left.
_FRONT_SONARS = (15, 0, 1)
# Aimed at the nearest echo once within half the sonars' spacing of its bearing.
_AIMED_RAD = math.radians(SONAR_SPACING_DEG / 2.0)


@dataclass(frozen=True, slots=True)
class WallSearchSettings:
    """When a wall-following robot counts as lost, and when it has found a wall.

    Attributes:
        lost_after_ticks: the ticks looked back over, nearly all with the right-wall
            estimate past the band's far edge, before the search drives: 40 (12 s, 1.8 m of
            travel) is a full circle at 30 deg/s, so a robot that has turned round once
            without meeting its wall is circling. A convex corner costs a few such ticks, a
            recess crossed some dozens; 20 cut the crossing of recesses short and sent
            guarded robots across rooms.
        max_glimpses: ticks of those with the wall within reach that still leave the robot
            lost: a robot circling between two walls (a 1.4 m passage) brings its right side
            within reach for a tick or two a turn, and one wall-following round a corner
            or across a recess for many more. 2, 4 and 8 drove the same policies alike
            (seeds 0-39) but for the circling runs, which each of them finds; with 8 two
            guarded drives touched a wall, and 2 is the nearest to the rule of 40 ticks in
            a row (0).
        front_m: a wall ahead, from the robot's centre: the straight run ends nearer than
            this, and the turn ends with nothing this near ahead (0.6: about the band's
            middle, so that the wall ends up on the right inside the band).
        turn_deg_s: the turn in place (counter-clockwise: away from a right-hand wall).
        max_turn_ticks: the turn hands back to the policy after this many ticks whatever
            it found (two turns round at 40 deg/s).
    """

    lost_after_ticks: int = 40
    max_glimpses: int = 2
    front_m: float = 0.6
    turn_deg_s: float = 40.0
    max_turn_ticks: int = 60

    def __post_init__(self) -> None:
        if self.lost_after_ticks < 1 or self.max_turn_ticks < 1:
            raise ValueError("wall search: lost_after_ticks and max_turn_ticks must be >= 1")
        if not 0 <= self.max_glimpses < self.lost_after_ticks:
            raise ValueError("wall search: max_glimpses must be in [0, lost_after_ticks)")
        if not self.front_m > 0.0 or not self.turn_deg_s > 0.0:
            raise ValueError("wall search: front_m and turn_deg_s must be positive")


class Phase(StrEnum):
    """What the search is doing."""

    OFF = "off"
    AIM = "aim"
    CROSS = "cross"
    TURN = "turn"


class WallSearch:
    """The lost-wall rule of one drive (see the module's docstring).

    Args:
        settings: when the robot is lost and when it has found a wall.
        task: the task's band (the right-wall estimate's limits).
    """

    def __init__(
        self, settings: WallSearchSettings | None = None, task: TaskSettings | None = None
    ) -> None:
        self.settings = settings or WallSearchSettings()
        self._far_edge_m = (task or TaskSettings()).band_m[1]
        # Whether the wall was within reach on each of the last lost_after_ticks ticks.
        self._reach: deque[bool] = deque(maxlen=self.settings.lost_after_ticks)
        self._turn_ticks = 0
        self._target = 0.0
        self.phase = Phase.OFF
        #: Searches begun and ticks driven by the search in this drive.
        self.searches = 0
        self.ticks = 0

    @property
    def searching(self) -> bool:
        """The search, not the policy, drives this tick."""
        return self.phase is not Phase.OFF

    def reset(self) -> None:
        """Forget the ticks looked back over (a new episode, a placed robot)."""
        self._reach.clear()
        self.phase = Phase.OFF

    def _lost(self, within_reach: bool) -> bool:
        """Count this tick; the robot is lost (see the module's docstring)."""
        reach = self._reach
        reach.append(within_reach)
        return (
            not within_reach
            and len(reach) == reach.maxlen
            and sum(reach) <= self.settings.max_glimpses
        )

    def check(self, obs: Observation, turn_deg_s: float) -> tuple[float, float]:
        """The turn and speed to command this tick; ``turn_deg_s`` is the policy's."""
        settings = self.settings
        within_reach = right_wall_distance_m(obs.sonar_m) <= self._far_edge_m
        sonar = np.asarray(obs.sonar_m)
        right, front, left = _FRONT_SONARS
        ahead = float(min(sonar[right], sonar[front], sonar[left]))
        blocked = SONAR_RING_RADIUS_M + ahead < settings.front_m
        if self.phase is Phase.OFF:
            if not self._lost(within_reach) or blocked:
                return turn_deg_s, LINEAR_SPEED_M_S
            self.searches += 1
            self._turn_ticks = 0
            nearest = int(np.argmin(sonar))
            if sonar[nearest] < SONAR_MAX_M:
                self.phase = Phase.AIM
                self._target = obs.pose.heading + math.radians(nearest * SONAR_SPACING_DEG)
            else:
                self.phase = Phase.CROSS
        if self.phase is Phase.AIM:
            error = math.remainder(self._target - obs.pose.heading, math.tau)
            if blocked:
                self._turn()
            elif abs(error) <= _AIMED_RAD or self._turn_ticks >= settings.max_turn_ticks:
                self.phase = Phase.CROSS
            else:
                self._turn_ticks += 1
                self.ticks += 1
                return math.copysign(settings.turn_deg_s, error), 0.0
        if self.phase is Phase.CROSS:
            if within_reach:
                return self._hand_back(turn_deg_s)
            if not blocked:
                self.ticks += 1
                return 0.0, LINEAR_SPEED_M_S
            self._turn()
        if (within_reach and not blocked) or self._turn_ticks >= settings.max_turn_ticks:
            return self._hand_back(turn_deg_s)
        self._turn_ticks += 1
        self.ticks += 1
        return settings.turn_deg_s, 0.0

    def _turn(self) -> None:
        self.phase = Phase.TURN
        self._turn_ticks = 0

    def blocked(self) -> None:
        """The collision guard stopped the straight run: something is near, so turn."""
        if self.phase is Phase.CROSS:
            self._turn()

    def _hand_back(self, turn_deg_s: float) -> tuple[float, float]:
        self.phase = Phase.OFF
        self._reach.clear()
        return turn_deg_s, LINEAR_SPEED_M_S
