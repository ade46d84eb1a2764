"""Backing a robot away from a bumper contact that holds it.

The task drives forward only, so a robot stopped against an obstacle in front of it
stays there: neither a policy nor the retrace can drive it free. The loop then takes
the body over for a few ticks, with the two motions a synchro drive has besides the
task's own (it translates along its heading either way, and turns in place):

1. turn in place until the heading lies along the line through the contact (the mean
   bearing of the closed switches), so that the straight move that follows leads
   directly away from it: backwards from a contact in front of the centre line,
   forwards from one behind it;
2. move straight away at a low speed for ``move_ticks`` ticks;
3. turn in place towards the side the sonars say is clearer, so that the robot does
   not drive straight back into what it touched.

Turns use the odometry heading. Turning in place presses a round robot into nothing;
during the straight move the bumpers are watched on every tick, and a switch that
closes on the side the robot is moving towards (a rear one while backing up) ends the
back-off at once: the loop stops the robot in that tick. A back-off that leaves the
robot held, or contacts all round (no direction leads away from all of them), is
reported, and the loop gives up after a few in a row
(:class:`~controller.runtime.loop.RobotStuckError`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from drivers.base import (
    BUMPER_SPACING_DEG,
    MAX_LINEAR_SPEED_M_S,
    MAX_TURN_DEG_S,
    N_BUMPERS,
    TICK_S,
    Observation,
)

_BEARINGS = np.radians(np.arange(N_BUMPERS) * BUMPER_SPACING_DEG)
_COS, _SIN = np.cos(_BEARINGS), np.sin(_BEARINGS)
# Sonars 1-7 look left of the front, 9-15 right (sonar 0 front, counter-clockwise).
_LEFT = slice(1, 8)
_RIGHT = slice(9, 16)
# A closed switch this far (in cosine) from pointing against the way out blocks it: a
# way out along a wall, grazing the switch beside the robot, counts as free.
_GRAZE_COS = 1e-6


@dataclass(frozen=True, slots=True)
class BackOffSettings:
    """How far and how fast a held robot backs away.

    Attributes:
        speed_m_s: speed of the straight move away from the contact.
        move_ticks: ticks of the straight move (0.1 m/s for 4 ticks: about 9 cm, the
            first 100 ms going to the motors' answer).
        turn_deg_s: the fastest turn in place.
        align_tol_deg: a turn in place is done within this of its target heading.
        max_turn_ticks: a turn in place gives up after this many ticks (the robot then
            goes on from the heading it reached).
        turn_away_deg: how far the final turn in place rotates the robot.
        max_attempts: back-offs in a row that leave the robot held before the loop
            gives up on it.
    """

    speed_m_s: float = 0.1
    move_ticks: int = 4
    turn_deg_s: float = 60.0
    align_tol_deg: float = 10.0
    max_turn_ticks: int = 5
    turn_away_deg: float = 45.0
    max_attempts: int = 3

    def __post_init__(self) -> None:
        if not 0.0 < self.speed_m_s <= MAX_LINEAR_SPEED_M_S:
            raise ValueError(f"back-off speed must be in (0, {MAX_LINEAR_SPEED_M_S}] m/s")
        if self.move_ticks < 1 or self.max_turn_ticks < 0 or self.max_attempts < 1:
            raise ValueError(
                "back-off needs move_ticks >= 1, max_turn_ticks >= 0, max_attempts >= 1"
            )
        if not 0.0 < self.turn_deg_s <= MAX_TURN_DEG_S:
            raise ValueError(f"back-off turn rate must be in (0, {MAX_TURN_DEG_S}] deg/s")


class Outcome(Enum):
    """How a back-off ended."""

    FREE = "free"  # no switch closed any more: the brain or the retrace drives again
    BLOCKED = "blocked"  # a switch closed on the side it was moving towards: stop now
    HELD = "held"  # the move is done and a contact is still there


class BackOff:
    """One back-off: call :meth:`step` once per tick until it returns None.

    Args:
        obs: the observation that showed the contact holding the robot.
        settings: speeds and tick counts.

    Raises:
        ValueError: the observation shows no closed switch.

    Attributes:
        bearing_deg: the mean bearing of the closed switches, CCW from the front.
        direction: -1.0 backing up, +1.0 moving forward (away from a rear contact).
        ticks: ticks commanded so far.
        outcome: how it ended (None while it runs).
    """

    def __init__(self, obs: Observation, settings: BackOffSettings | None = None) -> None:
        self.settings = settings or BackOffSettings()
        closed = np.asarray(obs.bumpers, dtype=bool)
        if not closed.any():
            raise ValueError("a back-off starts from an observation with a closed bumper switch")
        # The circular mean of the closed switches: where the obstacle is, as seen from
        # the centre (a wall touched over three switches has its middle one's bearing).
        bearing = math.atan2(float(_SIN[closed].sum()), float(_COS[closed].sum()))
        self.bearing_deg = math.degrees(bearing)
        # Back up from a contact in front (or beside), drive forward from one behind; the
        # heading is first turned by at most 90 deg to put the contact dead ahead or behind.
        if math.cos(bearing) >= -_GRAZE_COS:
            self.direction, turn = -1.0, bearing
        else:
            self.direction, turn = 1.0, _wrap(bearing + math.pi)
        self._align_to = _wrap(obs.pose.heading + turn)
        self._phase = "align"
        self._phase_ticks = 0
        self._away_to: float | None = None
        self.ticks = 0
        self.outcome: Outcome | None = None

    @staticmethod
    def boxed_in(obs: Observation) -> bool:
        """True when no straight line leads away from every closed switch.

        The way out is opposite the switches' mean bearing; it is blocked when one of
        them lies within 90 deg of it, or when the contacts balance out (all round).
        """
        closed = np.asarray(obs.bumpers, dtype=bool)
        mean_x, mean_y = float(_COS[closed].sum()), float(_SIN[closed].sum())
        norm = math.hypot(mean_x, mean_y)
        if norm < 1e-9:
            return bool(closed.any())
        # cos of the angle between each closed switch and the way out (-mean / |mean|).
        along = -(_COS[closed] * mean_x + _SIN[closed] * mean_y) / norm
        return bool((along > -_GRAZE_COS).any())

    def step(self, obs: Observation) -> tuple[float, float] | None:
        """This tick's ``(turn_deg_s, speed_m_s)``, or None when the back-off is over.

        When it returns None, :attr:`outcome` says why; on anything but ``FREE`` the
        robot must be stopped in this tick.
        """
        s = self.settings
        if self._phase == "align":
            turn = self._turn_towards(self._align_to, obs)
            if turn is not None:
                return turn
            self._phase, self._phase_ticks = "move", 0
        closed = np.asarray(obs.bumpers, dtype=bool)
        if self._phase == "move":
            if self._phase_ticks < s.move_ticks:
                # Only a switch on the side of travel blocks the way; the contact being
                # left behind may read closed for a tick or two.
                ahead = (_COS if self.direction > 0 else -_COS)[closed]
                if bool((ahead > _GRAZE_COS).any()):
                    self.outcome = Outcome.BLOCKED
                    return None
                self._phase_ticks += 1
                self.ticks += 1
                return 0.0, self.direction * s.speed_m_s
            if bool(closed.any()):
                self.outcome = Outcome.HELD
                return None
            self._phase, self._phase_ticks = "away", 0
            away = _clearer_side(obs) * math.radians(s.turn_away_deg)
            self._away_to = _wrap(obs.pose.heading + away)
        if bool(closed.any()):
            self.outcome = Outcome.BLOCKED
            return None
        assert self._away_to is not None
        turn = self._turn_towards(self._away_to, obs)
        if turn is None:
            self.outcome = Outcome.FREE
        return turn

    def _turn_towards(self, target: float, obs: Observation) -> tuple[float, float] | None:
        """A turn in place towards ``target`` (radians), or None once there or out of time."""
        s = self.settings
        error = math.degrees(_wrap(target - obs.pose.heading))
        if abs(error) <= s.align_tol_deg or self._phase_ticks >= s.max_turn_ticks:
            return None
        self._phase_ticks += 1
        self.ticks += 1
        rate = max(-s.turn_deg_s, min(s.turn_deg_s, error / TICK_S))
        return rate, 0.0


def _clearer_side(obs: Observation) -> float:
    """+1.0 (left) or -1.0 (right): the side whose nearest sonar echo is farther."""
    left = float(np.min(obs.sonar_m[_LEFT]))
    right = float(np.min(obs.sonar_m[_RIGHT]))
    return 1.0 if left >= right else -1.0


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
