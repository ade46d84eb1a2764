"""The two tasks' reinforcement and failure rule, from what the robot senses.

Wall following (paper: negative when too close to or too far from the wall on the
right): ``r = -1`` when the right-wall distance estimated from the sonars leaves the
band, or on bumper contact; else 0. Door traversal (paper: negative on collision with
the frame, too far from the door, or no longer facing it): the door's posts come from
the map (twin) or the configuration (robot), in the odometry frame.

Failure (ours): ``fail_streak`` consecutive negative reinforcements, or a bumper contact
(with ``near_miss_m``, an echo that near counts as one).
With ``search_ticks`` (ours, off by default), an episode of wall following that starts with
no wall in the band (on open floor) has that many ticks to reach the band before the streak
counts: the learner then meets what a robot that lost its wall must do, find one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from controller.names import TASKS, Task
from drivers.base import SONAR_RING_RADIUS_M, Observation, Pose
from drivers.errors import NomadLearnError

#: The paper reading's turn rates (deg/s, positive counter-clockwise): nine, evenly spaced
#: within the +-40 deg/s that keeps a 15.24 cm/s robot turning no tighter than a 22 cm
#: radius. ``--paper`` learns with them, and the perception gate's hand-written follower
#: steers with them.
ACTIONS_DEG_S: tuple[float, ...] = tuple(-40.0 + 10.0 * i for i in range(9))

#: Wall following's turn rates: nine, evenly spaced within +-60 deg/s (a 15 cm radius at
#: the tightest), so that a table can take a concave corner before the wall is within
#: the near miss (docs/experiments/competence.md, "The default").
WALL_ACTIONS_DEG_S: tuple[float, ...] = tuple(-60.0 + 15.0 * i for i in range(9))

#: Door traversal's turn rates: left, straight and right. Crossing a door from a few metres
#: in front of it asks for no fine steering, and a table with a third of the actions is
#: searched faster (docs/experiments/turn-rates.md, "Door traversal: three rates").
DOOR_ACTIONS_DEG_S: tuple[float, ...] = (-20.0, 0.0, 20.0)

# Sonars 11, 12, 13 look at 247.5, 270 and 292.5 deg: their cones (25 deg each) cover the
# right-hand normal while the robot is within about 35 deg of parallel to the wall, and
# the nearest echo in a cone that holds the normal is the perpendicular distance.
RIGHT_SONARS = (10, 11, 12, 13, 14)
# The same sonars as a slice: the estimate runs every tick (learning, driving, the search),
# and the minimum of a five-element slice as Python floats costs a tenth of numpy's.
_RIGHT = slice(RIGHT_SONARS[0], RIGHT_SONARS[-1] + 1)
assert tuple(range(16)[_RIGHT]) == RIGHT_SONARS


#: Door traversal: how near the door line ``TaskSettings.door_offset_m`` applies (the
#: last 0.6 m, 13 ticks at 15.24 cm/s: room to come back to the middle).
DOOR_APPROACH_M = 0.6


class TaskError(NomadLearnError, ValueError):
    """An unknown task name or a task without what it needs (a door)."""


@dataclass(frozen=True)
class TaskSettings:
    """Constants of the reinforcement and failure rule (ours).

    Attributes:
        band_m: wall-following band of the right-wall distance from the robot centre.
        fail_streak: consecutive negative reinforcements that make a failure.
        door_far_m: too far from the door centre (before crossing).
        door_facing_deg: "not facing": bearing to the door centre beyond this. 45 deg
            rather than the widest reading, 90 (the door no longer ahead at all): learning
            takes a quarter less robot time, with as many runs touching the frame
            (docs/experiments/door-frame.md#first-settings).
        door_beyond_m: success: this far past the door line after crossing it.
        search_ticks: wall following: ticks an episode that starts outside the band has to
            reach it before negative ticks count towards a failure (0: none, the streak
            counts from the first tick; the paper's starts are all beside a wall).
        door_leave_deg: door traversal, after crossing: negative while the heading is more
            than this from the door line's outward normal, so that a robot through the door
            drives on away from it rather than turning along the wall's far side (None:
            every tick after crossing is 0 but a contact, the paper's rules read literally).
        door_offset_m: door traversal, before crossing: negative within
            :data:`DOOR_APPROACH_M` of the door line while the robot's centre is more than
            this off the door's centre along the line, so that the robot is told to come
            through the middle before a post tells it (None: off).
        near_miss_m: an echo nearer the robot's centre than this, on any sonar, counts as
            a bumper contact: -1 and a failure (None: off, the paper's rule). A learner so
            taught keeps that clearance from everything, on the twin and on a robot alike,
            since it reads the sonars rather than the twin's geometry
            (docs/experiments/near-miss.md; ours).
    """

    band_m: tuple[float, float] = (0.35, 0.75)
    fail_streak: int = 5
    door_far_m: float = 2.0
    door_facing_deg: float = 45.0
    door_beyond_m: float = 1.0
    search_ticks: int = 0
    door_leave_deg: float | None = None
    door_offset_m: float | None = None
    near_miss_m: float | None = None


def near_miss(obs: Observation, settings: TaskSettings) -> bool:
    """True when ``settings.near_miss_m`` is set and some sonar puts an echo nearer the
    robot's centre than that."""
    if settings.near_miss_m is None:
        return False
    nearest = SONAR_RING_RADIUS_M + float(min(np.asarray(obs.sonar_m).tolist()))
    return nearest < settings.near_miss_m


def touched(obs: Observation, settings: TaskSettings) -> bool:
    """A contact, as the task counts one: a bumper closed, or (when set) a near miss."""
    return obs.bumped or near_miss(obs, settings)


def followed_wall_side(task: str) -> str | None:
    """The side a task keeps a wall on: ``"right"`` for wall following, else None."""
    return "right" if task == Task.WALL_FOLLOWING else None


def right_wall_distance_m(sonar_m: npt.NDArray[np.float64]) -> float:
    """Distance from the robot centre to the wall on its right, from the sonars."""
    return SONAR_RING_RADIUS_M + float(min(np.asarray(sonar_m)[_RIGHT].tolist()))


def band_side(right_wall_m: float, settings: TaskSettings) -> int:
    """Wall following: where the wall on the right is against the band: -1 nearer than
    it, 0 within it, 1 beyond it (or no wall in range)."""
    lo, hi = settings.band_m
    return -1 if right_wall_m < lo else (1 if right_wall_m > hi else 0)


@dataclass(frozen=True)
class DoorGeometry:
    """A door in the odometry frame: two posts.

    Attributes:
        a: first post (x, y), metres.
        b: second post (x, y), metres.
    """

    a: tuple[float, float]
    b: tuple[float, float]

    @property
    def centre(self) -> tuple[float, float]:
        """Midpoint of the posts."""
        return ((self.a[0] + self.b[0]) / 2.0, (self.a[1] + self.b[1]) / 2.0)

    def signed_distance(self, x: float, y: float) -> float:
        """Signed distance of a point from the door line (sign gives the side)."""
        ax, ay = self.a
        bx, by = self.b
        length = math.hypot(bx - ax, by - ay)
        return ((bx - ax) * (y - ay) - (by - ay) * (x - ax)) / length

    def offset_from_centre(self, x: float, y: float) -> float:
        """Signed distance along the door line from the door's centre to the point's
        projection on it."""
        ax, ay = self.a
        bx, by = self.b
        cx, cy = self.centre
        length = math.hypot(bx - ax, by - ay)
        return ((x - cx) * (bx - ax) + (y - cy) * (by - ay)) / length

    def within_posts(self, x: float, y: float) -> bool:
        """True when the point's projection on the door line falls between the posts."""
        half_width = math.hypot(self.b[0] - self.a[0], self.b[1] - self.a[1]) / 2.0
        return abs(self.offset_from_centre(x, y)) <= half_width


def door_reinforcement(
    pose: Pose,
    bumped: bool,
    door: DoorGeometry,
    crossed: bool,
    settings: TaskSettings,
    side: float = 0.0,
) -> float:
    """Door traversal: -1 on contact, or before crossing when too far or not facing; with
    ``door_leave_deg``, after crossing when not heading away from the door line (``side``:
    the sign of :meth:`DoorGeometry.signed_distance` where the episode began)."""
    if bumped:
        return -1.0
    if crossed:
        if settings.door_leave_deg is None or side == 0.0:
            return 0.0
        (ax, ay), (bx, by) = door.a, door.b
        length = math.hypot(bx - ax, by - ay)
        # The unit normal on the far side: signed distances grow along (-dy, dx).
        nx, ny = -side * -(by - ay) / length, -side * (bx - ax) / length
        along = math.cos(pose.heading) * nx + math.sin(pose.heading) * ny
        return 0.0 if along >= math.cos(math.radians(settings.door_leave_deg)) else -1.0
    cx, cy = door.centre
    if math.hypot(cx - pose.x, cy - pose.y) > settings.door_far_m:
        return -1.0
    if (
        settings.door_offset_m is not None
        and abs(door.signed_distance(pose.x, pose.y)) < DOOR_APPROACH_M
        and abs(door.offset_from_centre(pose.x, pose.y)) > settings.door_offset_m
    ):
        return -1.0
    bearing = math.atan2(cy - pose.y, cx - pose.x) - pose.heading
    bearing = (bearing + math.pi) % (2.0 * math.pi) - math.pi
    if abs(math.degrees(bearing)) > settings.door_facing_deg:
        return -1.0
    return 0.0


def reinforcement(
    task: str,
    obs: Observation,
    *,
    door: DoorGeometry | None = None,
    crossed: bool = False,
    settings: TaskSettings = TaskSettings(),
    side: float = 0.0,
) -> float:
    """The reinforcement of one observation: 0 or -1.

    Args:
        task: ``"wall-following"`` or ``"door-traversal"``.
        obs: this tick's observation.
        door: the door (door traversal only).
        crossed: door traversal: the robot has already crossed the door line.
        settings: band and door constants.
        side: door traversal: the side of the door line the episode began on.
    """
    bumped = touched(obs, settings)
    if task == Task.WALL_FOLLOWING:
        if bumped:
            return -1.0
        return 0.0 if band_side(right_wall_distance_m(obs.sonar_m), settings) == 0 else -1.0
    if task == Task.DOOR_TRAVERSAL:
        if door is None:
            raise TaskError("door traversal needs the door's posts (map 'door' or config)")
        return door_reinforcement(obs.pose, bumped, door, crossed, settings, side)
    raise TaskError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")


class EpisodeState(NamedTuple):
    """What a :class:`TaskMonitor` holds of the episode so far.

    Attributes:
        streak: consecutive negative reinforcements.
        crossed: door traversal: the door line has been crossed.
        side: door traversal: the sign of :meth:`DoorGeometry.signed_distance` where the
            episode began (0 before its first tick).
        searching: wall following: still looking for the wall (``search_ticks``).
    """

    streak: int
    crossed: bool
    side: float
    searching: bool


@dataclass(frozen=True)
class Outcome:
    """What one tick meant for the episode.

    Attributes:
        reward: the reinforcement, 0 or -1.
        failed: the failure rule fired (the episode ends badly).
        succeeded: the episode ended well (door crossed and left behind).
        streak: consecutive negative reinforcements so far.
    """

    reward: float
    failed: bool
    succeeded: bool
    streak: int


class TaskMonitor:
    """Applies a task's reinforcement and failure rule tick by tick.

    Args:
        task: task name.
        door: the door (door traversal).
        settings: constants.
    """

    def __init__(
        self,
        task: str,
        door: DoorGeometry | None = None,
        settings: TaskSettings = TaskSettings(),
    ) -> None:
        if task not in TASKS:
            raise TaskError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")
        if task == Task.DOOR_TRAVERSAL and door is None:
            raise TaskError("door traversal needs the door's posts (map 'door' or config)")
        self.task = task
        self.door = door
        self.settings = settings
        self.streak = 0
        self.crossed = False
        self._side = 0.0
        self.searching = False

    def reset(self, pose: Pose | None = None) -> None:
        """Start a new episode at ``pose``."""
        self.streak = 0
        self.crossed = False
        # Until the first tick in the band, an episode is searching for its wall.
        self.searching = self.task == Task.WALL_FOLLOWING and self.settings.search_ticks > 0
        if self.door is not None and pose is not None:
            self._side = math.copysign(1.0, self.door.signed_distance(pose.x, pose.y))

    def step(self, obs: Observation) -> Outcome:
        """Score one observation and apply the failure rule."""
        succeeded = False
        if self.task == Task.DOOR_TRAVERSAL and self.door is not None:
            sd = self.door.signed_distance(obs.pose.x, obs.pose.y)
            if self._side == 0.0:
                self._side = math.copysign(1.0, sd) if sd != 0 else 1.0
            beyond = -sd * self._side
            if not self.crossed and beyond > 0 and self.door.within_posts(obs.pose.x, obs.pose.y):
                self.crossed = True
            if self.crossed and beyond >= self.settings.door_beyond_m:
                succeeded = True
        r = reinforcement(
            self.task,
            obs,
            door=self.door,
            crossed=self.crossed,
            settings=self.settings,
            side=self._side,
        )
        self.streak = self.streak + 1 if r < 0 else 0
        if self.searching and r == 0:
            self.searching = False
        limit = self.settings.search_ticks if self.searching else self.settings.fail_streak
        failed = touched(obs, self.settings) or self.streak >= limit
        return Outcome(
            reward=r, failed=failed, succeeded=succeeded and not failed, streak=self.streak
        )

    def episode_state(self) -> EpisodeState:
        """What the next :meth:`step` reads of the episode so far."""
        return EpisodeState(self.streak, self.crossed, self._side, self.searching)

    def restore_episode(self, streak: int, crossed: bool, side: float, searching: bool) -> None:
        """Put back what :meth:`episode_state` gave: a resumed run's episode, or an
        episode that goes on from a pose earlier in its own record."""
        self.streak, self.crossed, self._side = int(streak), bool(crossed), float(side)
        self.searching = bool(searching)


def task_actions(task: str) -> tuple[float, ...]:
    """The turn rates a task's learner chooses among by default."""
    return DOOR_ACTIONS_DEG_S if task == Task.DOOR_TRAVERSAL else WALL_ACTIONS_DEG_S


def paper_actions(task: str) -> tuple[float, ...]:
    """The turn rates ``--paper`` learns with: wall following's the paper reading's nine
    (:data:`ACTIONS_DEG_S`), door traversal's its default three."""
    return DOOR_ACTIONS_DEG_S if task == Task.DOOR_TRAVERSAL else ACTIONS_DEG_S


def default_map(task: str) -> str:
    """The built-in map a task is learnt in. Wall following's is ``training-joined``: the
    training room with its box joined to the south wall, so that nothing stands free and
    the outline has two 1 m bays (docs/experiments/competence.md, "The training room
    joined")."""
    return "door" if task == Task.DOOR_TRAVERSAL else "training-joined"


def default_test_map(task: str) -> str:
    """The built-in map a task's policies are tested in (one they never saw, for walls)."""
    return "door" if task == Task.DOOR_TRAVERSAL else "test"
