"""Driving a robot that cannot be placed back to a learner's start pose, by odometry.

The GA re-runs each chromosome from the same starting position. The twin teleports
there; a Nomad 200 has to drive. The retrace drives as the task does, forward at the
fixed 15.24 cm/s, turning at most 60 deg/s (a turning radius of 0.146 m); reversing is
kept for freeing the robot from a bumper contact, which is the control loop's job
(:mod:`controller.runtime.backoff`), after which the retrace carries on from where the robot
is. It follows a path it knows to be free, the one it has just driven, the other way
round:

1. turn round (to the side the sonars say is clearer) and follow the recorded odometry
   path backwards to the start position;
2. carry on straight past it for ``lead_in_m`` along the start heading's line, where it
   came from before the start;
3. turn round again and come back along that line, so that it reaches the start
   position heading the way the episode must begin.

Steering is pure pursuit on that polyline: aim at the point ``lookahead_m`` further along
it, curvature ``2 sin(alpha) / lookahead``. The retrace gives up after a bounded number of
ticks (for example when an obstacle blocks the way back); the loop then starts the
episode where the robot is and says so.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.base import LINEAR_SPEED_M_S, MAX_TURN_DEG_S, Observation, Pose


@dataclass(frozen=True, slots=True)
class RetraceSettings:
    """How the retrace steers and when it is done.

    Attributes:
        lookahead_m: pure-pursuit lookahead distance.
        lead_in_m: how far past the start position, back along its heading, the robot
            goes before turning round for the final approach.
        search_m: how far ahead along the path the robot's progress may jump per tick
            (keeps the two passes over the lead-in line apart).
        arrive_m: done when the robot is this close to the end of the path.
        front_clear_m: a front sonar (0, 1 or 15) reading less than this overrides the
            pursuit: turn at the full rate to the clearer side until the way is open.
            The path behind is free, but turning round sweeps ground it never covered.
        ticks_per_m: tick budget per metre of the planned path (1 m takes 22 ticks),
            plus ``extra_ticks`` for the turns.
        extra_ticks: see ``ticks_per_m``.
    """

    lookahead_m: float = 0.2
    lead_in_m: float = 1.0
    search_m: float = 0.4
    arrive_m: float = 0.05
    front_clear_m: float = 0.45
    ticks_per_m: float = 40.0
    extra_ticks: int = 60


# Sonars 1-7 look left of the front, 9-15 right (sonar 0 front, counter-clockwise).
_LEFT = slice(1, 8)
_RIGHT = slice(9, 16)
_FRONT = [15, 0, 1]
_TURN_ROOM_M = 0.6


class Retracer:
    """One retrace: call :meth:`step` once per tick until it returns None.

    Args:
        start: the pose to reach (odometry frame).
        path: odometry poses from ``start`` to the robot's pose now, oldest first.
        here: the robot's pose now.
        settings: steering settings.
    """

    def __init__(
        self,
        start: Pose,
        path: Sequence[Pose],
        here: Pose,
        settings: RetraceSettings | None = None,
    ) -> None:
        self.settings = s = settings or RetraceSettings()
        self.start = start
        u = np.array([math.cos(start.heading), math.sin(start.heading)])
        p0 = np.array([start.x, start.y])
        back = [np.array([here.x, here.y])]
        back += [np.array([p.x, p.y]) for p in reversed(path)]
        back += [p0, p0 - s.lead_in_m * u, p0]
        points = [back[0]]
        for p in back[1:]:
            # Drop repeats (a stopped robot records the same pose): they have no direction.
            if float(np.hypot(*(p - points[-1]))) > 1e-6:
                points.append(p)
        self._points = np.array(points, dtype=np.float64)
        seg = np.diff(self._points, axis=0)
        self._seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self._cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.length_m = float(self._cum[-1])
        self.max_ticks = int(s.ticks_per_m * self.length_m) + s.extra_ticks
        self._progress_m = 0.0
        self._turn_side = 0.0  # +1 / -1 while turning round; 0 when pursuing
        self._avoid_side = 0.0  # +1 / -1 while turning away from something ahead
        self.ticks = 0
        self.reached = False
        self.final_error_m = math.nan
        self.final_heading_error = math.nan

    @property
    def done(self) -> bool:
        """True once the start was reached or the tick budget is spent."""
        return self.reached or self.ticks >= self.max_ticks

    def step(self, obs: Observation) -> float | None:
        """The turn rate (deg/s) for this tick, or None when the retrace is over."""
        pos = np.array([obs.pose.x, obs.pose.y])
        self._progress_m = self._project(pos)
        if self._progress_m >= self.length_m - self.settings.arrive_m:
            self.reached = True
        if self.done:
            self._finish(obs.pose)
            return None
        self.ticks += 1
        if float(np.min(obs.sonar_m[_FRONT])) < self.settings.front_clear_m:
            if self._avoid_side == 0.0:
                self._avoid_side = self._clearer_side(obs)
            self._turn_side = self._avoid_side
            return self._avoid_side * MAX_TURN_DEG_S
        self._avoid_side = 0.0
        target = self._point_at(self._progress_m + self.settings.lookahead_m)
        dx, dy = target - pos
        alpha = _wrap(math.atan2(dy, dx) - obs.pose.heading)
        if abs(alpha) > math.radians(100):
            if self._turn_side == 0.0:
                self._turn_side = self._side(alpha, obs)
            return self._turn_side * MAX_TURN_DEG_S
        self._turn_side = 0.0
        lookahead = max(float(np.hypot(dx, dy)), 1e-3)
        omega = 2.0 * LINEAR_SPEED_M_S * math.sin(alpha) / lookahead
        return max(-MAX_TURN_DEG_S, min(MAX_TURN_DEG_S, math.degrees(omega)))

    # ----------------------------------------------------------------- geometry

    def _project(self, pos: np.ndarray) -> float:
        """Arc length of the nearest path point within ``search_m`` ahead of progress."""
        lo = self._progress_m
        hi = lo + self.settings.search_m
        first = int(np.searchsorted(self._cum, lo, side="right")) - 1
        last = int(np.searchsorted(self._cum, hi, side="right"))
        best_d, best_s = math.inf, lo
        for i in range(max(first, 0), min(last, len(self._seg_len))):
            a = self._points[i]
            ab = self._points[i + 1] - a
            t = float(np.dot(pos - a, ab)) / float(self._seg_len[i]) ** 2
            t = min(1.0, max(0.0, t))
            s = float(self._cum[i]) + t * float(self._seg_len[i])
            s = min(max(s, lo), hi)
            d = float(np.hypot(*(a + t * ab - pos)))
            if d < best_d:
                best_d, best_s = d, s
        return max(lo, best_s)

    def _point_at(self, s: float) -> np.ndarray:
        s = min(max(s, 0.0), self.length_m)
        i = int(np.searchsorted(self._cum, s, side="right")) - 1
        i = min(max(i, 0), len(self._seg_len) - 1)
        t = (s - float(self._cum[i])) / float(self._seg_len[i])
        return self._points[i] + t * (self._points[i + 1] - self._points[i])

    @staticmethod
    def _side(alpha: float, obs: Observation) -> float:
        """Which way to turn round: towards the target, or the clearer side if it is behind."""
        # Turning round sweeps a circle of about 0.52 m beside the robot (twice the
        # 0.146 m turning radius plus the body): turn towards the target only when that
        # side has the room, else to the side with more room.
        toward = 1.0 if alpha > 0 else -1.0
        room = _room(obs, toward)
        if room >= _TURN_ROOM_M or room >= _room(obs, -toward):
            return toward
        return -toward

    @staticmethod
    def _clearer_side(obs: Observation) -> float:
        return 1.0 if _room(obs, 1.0) >= _room(obs, -1.0) else -1.0

    def _finish(self, here: Pose) -> None:
        self.final_error_m = math.hypot(here.x - self.start.x, here.y - self.start.y)
        self.final_heading_error = abs(_wrap(here.heading - self.start.heading))


def _room(obs: Observation, side: float) -> float:
    """The nearest sonar echo on one side (+1 left, -1 right), from the sonar ring."""
    return float(np.min(obs.sonar_m[_LEFT if side > 0 else _RIGHT]))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
