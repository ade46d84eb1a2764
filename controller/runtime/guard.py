"""A sonar collision guard for a deployed policy: steer or stop before a contact.

A learnt table meets places in an unseen room that its training never had, and the
task's own answer to a contact comes after it (the bumper stop and the back-off of
:mod:`controller.runtime.loop`). The guard acts before: every tick it checks the arc the chosen
turn would drive over the next ``horizon_ticks`` against the echoes the sonars report,
and when the body would come within ``margin_m`` of one it

1. takes the turn rate nearest the chosen one whose arc stays clear (never within the
   margin, or never nearer than the robot already is; the policy's
   choice bent as little as will do), or, when no forward arc is clear,
2. stops and turns in place until one is (a synchro drive turns in place without
   sweeping anything: the body is round): for a policy that follows a wall on one side,
   towards the other side, so the wall stays where the policy's states see it; else
   away from the nearer echoes.

An echo is a range along a cone, not a point, so each reading stands for points
across its cone at that range (five, edge to edge), the way a reading is
drawn on an occupancy grid. A reading at the module's least range says only that
something is within the blanking distance, so its points are put on the rim: a wall
the robot is sliding along at 2 cm reads the same as one at 15 cm. Echoes are kept,
carried by odometry, until the robot has driven ``memory_m`` past them (at most
``memory_ticks`` ticks): near the body the cones leave gaps between them, so an edge
the robot is about to touch reads as far away in the tick it matters, after reading
near a little way back. Distance, not time, decides, so a turn in place forgets
nothing it has not driven past.

It is not part of learning, which stays the paper's: the guard runs where a policy is
driven (``evaluate --guard``; ``run``'s control loop, where ``[robot] guard`` is on by
default), and the policy alone is always measured beside it. Written here because it is
a few dozen lines of geometry over this robot's own sonar layout; no kept library does
this for a ring of 16 transducers. It runs every tick, so its loops are compiled
(:mod:`controller.guard_kernels`) and its memory is a preallocated ring: the check
costs a few microseconds, not the tens a vectorised form spends on numpy's per-call
overhead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.runtime import guard_kernels
from drivers.base import (
    LINEAR_SPEED_M_S,
    MAX_TURN_DEG_S,
    N_SONARS,
    SONAR_MIN_M,
    SONAR_RING_RADIUS_M,
    SONAR_SPACING_DEG,
    TICK_S,
    Observation,
)

FloatArray = npt.NDArray[np.float64]

# The transducers sit on the rim of the round body: its radius is the ring's.
BODY_RADIUS_M = SONAR_RING_RADIUS_M
_SONAR_BEARINGS = np.radians(np.arange(N_SONARS) * SONAR_SPACING_DEG)
_CONE_OFFSETS = np.radians(np.array([-12.5, -6.25, 0.0, 6.25, 12.5]))
_SUBSTEPS = 3  # positions checked per tick of arc: 5 cm apart at 15.24 cm/s
# The cones' directions and the transducers' places depend on the ring alone: their
# cosines and sines are tabulated once, by numpy; the kernels take no trigonometry.
_CONE_ANGLES = _SONAR_BEARINGS[:, None] + _CONE_OFFSETS[None, :]
_CONE_COS = np.cos(_CONE_ANGLES)
_CONE_SIN = np.sin(_CONE_ANGLES)
_MOUNTS = np.stack(
    [BODY_RADIUS_M * np.cos(_SONAR_BEARINGS), BODY_RADIUS_M * np.sin(_SONAR_BEARINGS)], axis=1
)
_POINTS_PER_TICK = _CONE_ANGLES.size
# Readings up to here are the module's least (6 in, whole inches) and stand for "nearer".
_FLOOR_M = SONAR_MIN_M + 0.0254 / 2


@dataclass(frozen=True, slots=True)
class GuardSettings:
    """How the guard checks a turn.

    Attributes:
        margin_m: clearance kept between the body and any echo.
        horizon_ticks: ticks of the chosen arc checked ahead (one to act on, one of
            slack for the tick the next decision needs).
        memory_m: echoes are kept (odometry-carried) until the robot has driven this
            far since they were heard.
        memory_ticks: and for at most this many earlier ticks (odometry drifts).
        max_range_m: readings beyond this are not obstacles for the guard.
        turn_deg_s: turn rate of a turn in place.
    """

    margin_m: float = 0.08
    horizon_ticks: int = 2
    memory_m: float = 0.3
    memory_ticks: int = 20
    max_range_m: float = 1.5
    turn_deg_s: float = 40.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.margin_m <= 0.5:
            raise ValueError(f"guard margin {self.margin_m} m: expected 0..0.5")
        if not 1 <= self.horizon_ticks <= 20:
            raise ValueError(f"guard horizon {self.horizon_ticks} ticks: expected 1..20")
        if not 0.0 <= self.memory_m <= 2.0:
            raise ValueError(f"guard memory {self.memory_m} m: expected 0..2")
        if not 0 <= self.memory_ticks <= 50:
            raise ValueError(f"guard memory {self.memory_ticks} ticks: expected 0..50")
        if not 0.2 <= self.max_range_m <= 6.5:
            raise ValueError(f"guard range {self.max_range_m} m: expected 0.2..6.5")
        if not 0.0 < self.turn_deg_s <= MAX_TURN_DEG_S:
            raise ValueError(f"guard turn {self.turn_deg_s} deg/s: expected (0, {MAX_TURN_DEG_S}]")


def echo_points(sonar_m: npt.ArrayLike, max_range_m: float) -> FloatArray:
    """Points, in the robot frame, that the readings below ``max_range_m`` stand for.

    A reading at the module's least range stands for points on the rim.

    Args:
        sonar_m: 16 ranges from the transducers on the rim, sonar 0 at the front.
        max_range_m: the farthest reading kept.

    Returns:
        ``(n, 2)`` points, five across each kept cone.
    """
    out = np.empty((_POINTS_PER_TICK, 2))
    n = guard_kernels.echo_points(
        _readings(sonar_m), float(max_range_m), _FLOOR_M, _MOUNTS, _CONE_COS, _CONE_SIN, out
    )
    return out[:n]


def _readings(sonar_m: npt.ArrayLike) -> FloatArray:
    """The 16 ranges as the kernels take them: contiguous float64."""
    r = np.ascontiguousarray(sonar_m, dtype=np.float64)
    if r.shape != (N_SONARS,):
        raise ValueError(f"sonar readings of shape {r.shape}: expected ({N_SONARS},)")
    return r


def arc_positions(turns_deg_s: FloatArray, ticks: int, speed_m_s: float) -> FloatArray:
    """Centre positions along the arc of each turn rate, robot frame.

    Returns:
        ``(len(turns), ticks * substeps, 2)``.
    """
    t = np.arange(1, ticks * _SUBSTEPS + 1) * (TICK_S / _SUBSTEPS)
    w = np.radians(np.asarray(turns_deg_s, dtype=np.float64))[:, None]
    straight = np.abs(w) < 1e-9
    ws = np.where(straight, 1.0, w)
    x = np.where(straight, speed_m_s * t, speed_m_s / ws * np.sin(ws * t))
    y = np.where(straight, 0.0, speed_m_s / ws * (1.0 - np.cos(ws * t)))
    return np.stack([x, y], axis=2)


class CollisionGuard:
    """Checks each chosen turn against the sonars and bends or overrides it.

    Args:
        turns_deg_s: the turn rates the policy may choose (the guard picks among them).
        settings: margins and horizon.
        speed_m_s: the task's forward speed.
        wall_side: the side the policy keeps its wall on (``"right"`` or ``"left"``,
            :func:`controller.tasks.followed_wall_side`): a turn in place goes the
            other way. None: away from the nearer echoes.
        face: a point in the odometry frame a turn in place turns towards, the shorter
            way, instead of the rule of ``wall_side``: for door traversal, the door's
            centre (:func:`controller.runtime.evaluation.policy_guard`). A door policy does
            not see the door: turned away from it, it drives the room and does not come
            back (docs/experiments/turn-rates.md).
    """

    def __init__(
        self,
        turns_deg_s: npt.ArrayLike,
        settings: GuardSettings | None = None,
        *,
        speed_m_s: float = LINEAR_SPEED_M_S,
        wall_side: str | None = None,
        face: tuple[float, float] | None = None,
    ) -> None:
        if wall_side not in (None, "right", "left"):
            raise ValueError(f"guard wall side {wall_side!r}: expected 'right', 'left' or None")
        self.settings = settings or GuardSettings()
        self.wall_side = wall_side
        self.face = face
        self.turns = np.ascontiguousarray(turns_deg_s, dtype=np.float64)
        self.speed_m_s = speed_m_s
        self._arcs = arc_positions(self.turns, self.settings.horizon_ticks, speed_m_s)
        # Echoes farther than this from the centre are clear of every arc by more than
        # the margin: dropped before the arc distances, which they cannot change.
        reach = float(np.sqrt((self._arcs * self._arcs).sum(axis=2)).max())
        self._near_m = reach + BODY_RADIUS_M + self.settings.margin_m
        # The echo memory, a ring of slots preallocated for the longest it may hold
        # (this tick and ``memory_ticks`` earlier ones): world points, the odometer
        # reading when heard, how many points, and [next slot, slots filled].
        slots = self.settings.memory_ticks + 1
        self._world = np.empty((slots, _POINTS_PER_TICK, 2))
        self._heard = np.zeros(slots)
        self._counts = np.zeros(slots, dtype=np.int64)
        self._ring = np.zeros(2, dtype=np.int64)
        self._local = np.empty((slots * _POINTS_PER_TICK, 2))
        self._clear = np.empty(len(self.turns), dtype=np.bool_)
        self._odometer_m = 0.0
        self._last_xy: tuple[float, float] | None = None
        self._spin = 0.0
        #: Ticks on which the guard bent the chosen turn, and ticks it turned in place.
        self.bent = 0
        self.spun = 0

    def reset(self) -> None:
        """Forget the echoes (after a relocation: odometry no longer joins them)."""
        self._ring[1] = 0
        self._last_xy = None
        self._spin = 0.0

    def _points(self, obs: Observation) -> FloatArray:
        """This tick's echoes and the remembered ones, in the current robot frame.

        A view of the guard's own buffer, valid until the next tick.
        """
        x, y, h = float(obs.pose.x), float(obs.pose.y), float(obs.pose.heading)
        if self._last_xy is not None:
            self._odometer_m += math.hypot(x - self._last_xy[0], y - self._last_xy[1])
        self._last_xy = (x, y)
        n = guard_kernels.remember(
            _readings(obs.sonar_m),
            x,
            y,
            math.cos(h),
            math.sin(h),
            self._odometer_m,
            self._odometer_m - self.settings.memory_m,
            self.settings.max_range_m,
            _FLOOR_M,
            _MOUNTS,
            _CONE_COS,
            _CONE_SIN,
            self._world,
            self._heard,
            self._counts,
            self._ring,
            self._local,
        )
        return self._local[:n]

    def clearances(self, points: FloatArray) -> FloatArray:
        """Least gap between the body and any point along each turn's arc, metres."""
        gaps = np.empty(len(self.turns))
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        guard_kernels.arc_gaps(self._arcs, pts, BODY_RADIUS_M, gaps)
        return gaps

    def check(self, obs: Observation, turn_deg_s: float) -> tuple[float, float]:
        """The turn and speed to command for the policy's choice ``turn_deg_s``.

        Returns:
            ``(turn_deg_s, speed_m_s)``: the choice at the task's speed when its arc
            is clear; else the nearest clear turn; else a turn in place (speed 0).
        """
        n = len(self._points(obs))
        # Clear: never within the margin, or, for a robot already inside it, never
        # nearer than it is now (a turn that leads away is not blocked by what it
        # leaves behind). Echoes beyond the arcs' reach plus the margin are dropped first.
        pick, nearest_right = guard_kernels.decide(
            self.turns,
            self._arcs,
            float(turn_deg_s),
            self.settings.margin_m,
            self._near_m**2,
            BODY_RADIUS_M,
            self._local,
            n,
            self._clear,
        )
        if pick == guard_kernels.CHOSEN:
            self._spin = 0.0
            return float(turn_deg_s), self.speed_m_s
        if pick != guard_kernels.BLOCKED:
            self._spin = 0.0
            self.bent += 1
            return float(self.turns[pick]), self.speed_m_s
        self.spun += 1
        if self._spin == 0.0:
            # Kept until a forward arc clears, so the robot does not rock between two
            # sides. A wall follower turns away from its wall's side (left, for a wall
            # on the right): turned the other way, the wall would end up on the side
            # its states do not look at, and the policy, facing open floor, loses it.
            # A door policy turns towards its door, which its states do not see either.
            # Else away from the nearest echo: left, for one on the right or on the axis.
            if self.face is not None:
                pose = obs.pose
                bearing = math.atan2(self.face[1] - pose.y, self.face[0] - pose.x)
                left = math.sin(bearing - pose.heading) >= 0.0
            else:
                left = self.wall_side == "right" if self.wall_side is not None else nearest_right
            self._spin = self.settings.turn_deg_s if left else -self.settings.turn_deg_s
        return self._spin, 0.0
