"""The Nomad 200 twin: a pymunk body among static walls, with sonars and bumpers.

The robot is a dynamic disk pulled by a kinematic control body through a pivot joint
(linear velocity) and a gear joint (turn rate), both with bounded force: the pattern of
pymunk's tank example. A wall therefore stops the robot (the contact wins over the
bounded joint force) where a kinematic body would pass through it.

Each :meth:`Twin.step` holds one command for one 300 ms tick, sub-stepping the physics.
The forward velocity of each sub-step points along the heading at the middle of that
sub-step, so free motion follows the commanded arc exactly at any sub-step count; the
sub-steps exist for contacts.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pymunk

from sim.maps import ROBOT_RADIUS_M, MapSpec
from sim.sonar import (
    N_SONARS,
    SONAR_ANGLES_RAD,
    SONAR_MAX_M,
    SONAR_MOUNT_M,
    SonarCaster,
    quantise_readings,
)

TICK_S = 0.3
LINEAR_SPEED_M_S = 0.1524
MAX_TURN_DEG_S = 60.0
N_BUMPERS = 20
BUMPER_SPACING_DEG = 360.0 / N_BUMPERS
ROBOT_MASS_KG = 60.0
# Bounded joint forces: enough to reach the commanded velocities within one sub-step,
# far below what a wall contact can resist.
PIVOT_MAX_FORCE_N = 300.0
GEAR_MAX_TORQUE_NM = 5000.0
FRICTION = 0.3
SUBSTEPS = 3
# A bumper switch closes when the body is this close to a wall: the solver leaves the
# disk resting within a millimetre or so of the surface it presses against.
BUMPER_TOLERANCE_M = 0.003
# The right-hand sector in which the true right-wall distance is measured: the span of
# the three right sonars' cones (sonars 11, 12, 13).
RIGHT_SECTOR_HALF_DEG = 22.5 + 12.5
_RIGHT_FAN = np.radians(-90.0 + np.linspace(-RIGHT_SECTOR_HALF_DEG, RIGHT_SECTOR_HALF_DEG, 141))

Array = npt.NDArray[np.float64]


class Twin:
    """The simulated Nomad 200 in a map (synchronous).

    Args:
        map_spec: the world.
        rng: generator for sonar noise and drop-outs.
        noise: False gives noise-free (still quantised) sonar readings.
        substeps: physics sub-steps per 300 ms tick.
    """

    def __init__(
        self,
        map_spec: MapSpec,
        rng: np.random.Generator | None = None,
        *,
        noise: bool = True,
        substeps: int = SUBSTEPS,
    ) -> None:
        self.map_spec = map_spec
        self.rng = rng if rng is not None else np.random.default_rng()
        self.noise = noise
        self.substeps = substeps
        self.time_s = 0.0
        self.collisions = 0
        self._walls = np.asarray(map_spec.walls, dtype=np.float64)
        self._caster = SonarCaster(self._walls)
        self._wax = self._walls[:, 0].copy()
        self._way = self._walls[:, 1].copy()
        self._wex = self._walls[:, 2] - self._wax
        self._wey = self._walls[:, 3] - self._way
        self._winv_len2 = 1.0 / (self._wex**2 + self._wey**2)

        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.collision_slop = 0.0005
        self._space = space
        for x1, y1, x2, y2 in self._walls:
            seg = pymunk.Segment(space.static_body, (x1, y1), (x2, y2), 0.0)
            seg.friction = FRICTION
            seg.elasticity = 0.0
            space.add(seg)
        moment = pymunk.moment_for_circle(ROBOT_MASS_KG, 0.0, ROBOT_RADIUS_M)
        self._body = pymunk.Body(ROBOT_MASS_KG, moment)
        self._shape = pymunk.Circle(self._body, ROBOT_RADIUS_M)
        self._shape.friction = FRICTION
        self._shape.elasticity = 0.0
        self._control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        pivot = pymunk.PivotJoint(self._control, self._body, (0.0, 0.0), (0.0, 0.0))
        pivot.max_bias = 0.0  # follow the control body's velocity, never its position
        pivot.max_force = PIVOT_MAX_FORCE_N
        gear = pymunk.GearJoint(self._control, self._body, 0.0, 1.0)
        gear.max_bias = 0.0  # match the turn rate; the heading itself is free
        gear.max_force = GEAR_MAX_TORQUE_NM
        space.add(self._body, self._shape, self._control, pivot, gear)

        x, y, h = map_spec.starts[0]
        self._x, self._y, self._h = x, y, math.radians(h)
        self._sonar = np.full(N_SONARS, SONAR_MAX_M)
        self._bumpers = np.zeros(N_BUMPERS, dtype=bool)
        self.place(x, y, math.radians(h))

    # -- state -----------------------------------------------------------------------

    @property
    def pose(self) -> tuple[float, float, float]:
        """True pose ``(x, y, heading_rad)``, heading wrapped to (-pi, pi]."""
        return (self._x, self._y, _wrap(self._h))

    def place(self, x: float, y: float, heading_rad: float) -> None:
        """Teleport the robot, at rest, and take fresh readings there."""
        for body in (self._body, self._control):
            body.position = (x, y)
            body.angle = heading_rad
            body.velocity = (0.0, 0.0)
            body.angular_velocity = 0.0
        self._space.reindex_shapes_for_body(self._body)
        self._x, self._y, self._h = float(x), float(y), float(heading_rad)
        self._sense()

    def halt(self) -> None:
        """Stop all motion now, without advancing time."""
        self._body.velocity = (0.0, 0.0)
        self._body.angular_velocity = 0.0
        self._control.velocity = (0.0, 0.0)
        self._control.angular_velocity = 0.0

    def step(self, turn_deg_s: float, *, moving: bool = True) -> None:
        """Advance one 300 ms tick, holding the command.

        Args:
            turn_deg_s: turn rate, CCW positive; clipped to +-60 deg/s.
            moving: False holds the robot stopped for the tick.
        """
        w = math.radians(max(-MAX_TURN_DEG_S, min(MAX_TURN_DEG_S, float(turn_deg_s))))
        v = LINEAR_SPEED_M_S
        if not moving:
            w = v = 0.0
        dt = TICK_S / self.substeps
        body, control, space = self._body, self._control, self._space
        control.position = body.position
        control.angular_velocity = w
        half = 0.5 * w * dt
        for _ in range(self.substeps):
            # pymunk moves bodies with the velocities solved in the previous step, then
            # solves new ones: the velocity set now drives the next sub-step, so aim it
            # along the heading in the middle of that sub-step.
            mid = body.angle + body.angular_velocity * dt + half
            control.velocity = (v * math.cos(mid), v * math.sin(mid))
            space.step(dt)
        self.time_s += TICK_S
        self._x, self._y = body.position
        self._h = body.angle
        was_bumped = bool(self._bumpers.any())
        self._sense()
        if self._bumpers.any() and not was_bumped:
            self.collisions += 1

    # -- sensors ---------------------------------------------------------------------

    def sonar_m(self) -> Array:
        """The 16 sonar readings of the current tick, metres (a copy)."""
        return self._sonar.copy()

    def bumpers(self) -> npt.NDArray[np.bool_]:
        """The 20 bumper switches (switch k at k * 18 deg CCW from the front), a copy."""
        return self._bumpers.copy()

    def last_sonar_hits(self) -> Array:
        """(16, 2) points where this tick's readings put an obstacle; NaN at max range.

        Each point lies on its transducer's axis at the reported range, as a plot of real
        sonar data would place it.
        """
        ang = SONAR_ANGLES_RAD + self._h
        r = np.where(self._sonar < SONAR_MAX_M - 0.01, self._sonar + SONAR_MOUNT_M, np.nan)
        return np.stack([self._x + r * np.cos(ang), self._y + r * np.sin(ang)], axis=1)

    def right_wall_distance_m(self) -> float:
        """Ground truth: distance from the robot's centre to the nearest wall on its right.

        Measured over the span of the right sonars' cones (90 +- 35 deg clockwise from the
        heading), line of sight only; ``inf`` if no wall is there.
        """
        ang = _RIGHT_FAN + self._h
        ox = np.full(ang.shape, self._x)
        oy = np.full(ang.shape, self._y)
        return float(self._caster.first_hits(ox, oy, np.cos(ang), np.sin(ang)).min())

    def _sense(self) -> None:
        ranges = self._caster.ranges(self._x, self._y, self._h)
        self._sonar = quantise_readings(ranges, self.rng, noise=self.noise)
        self._bumpers = self._contacts()

    def _contacts(self) -> npt.NDArray[np.bool_]:
        px = self._x - self._wax
        py = self._y - self._way
        s = np.clip((px * self._wex + py * self._wey) * self._winv_len2, 0.0, 1.0)
        qx = s * self._wex - px  # from the centre to the nearest point of each wall
        qy = s * self._wey - py
        near = qx * qx + qy * qy < (ROBOT_RADIUS_M + BUMPER_TOLERANCE_M) ** 2
        out = np.zeros(N_BUMPERS, dtype=bool)
        if near.any():
            rel = np.degrees(np.arctan2(qy[near], qx[near]) - self._h)
            out[np.rint(rel / BUMPER_SPACING_DEG).astype(np.int64) % N_BUMPERS] = True
        return out


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))
