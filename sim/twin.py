"""The Nomad 200 twin: a pymunk body among static walls, with sonars and bumpers.

The robot is a dynamic disk pulled by a kinematic control body through a pivot joint
(linear velocity) and a gear joint (turn rate), both with bounded force: the pattern of
pymunk's tank example. A wall therefore stops the robot (the contact wins over the
bounded joint force) where a kinematic body would pass through it.

Each :meth:`Twin.step` holds one command for one 300 ms tick, sub-stepping the physics.
Chipmunk moves bodies with the velocities solved in the previous step before solving
new ones, so a command takes effect one sub-step (100 ms) into its tick, as a real motor
controller answers a little after its command; each sub-step's velocity is aimed along
the heading in the middle of the sub-step it drives, so free motion follows the
commanded arc. Sub-steps exist for contacts: with 3 the body sinks at most about 1 cm
into a wall on impact (less than half the sonar's inch), with 2 up to 2 cm, with 1 a
whole tick's travel (4.6 cm); none tunnels (tests check both bounds).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt
import pymunk

from drivers.base import (
    BUMPER_SPACING_DEG,
    LINEAR_SPEED_M_S,
    MAX_TURN_DEG_S,
    N_BUMPERS,
    ROBOT_RADIUS_M,
    TICK_S,
)
from sim import _kernels
from sim.maps import MapSpec
from sim.rng_state import rng_state_in, rng_state_out
from sim.sonar import (
    N_SONARS,
    RAY_TABLES,
    SENSE_CONSTANTS,
    SONAR_ANGLES_RAD,
    SONAR_CONE_DEG,
    SONAR_MAX_M,
    SONAR_MOUNT_M,
    SONAR_SPACING_DEG,
    SonarCaster,
)

# Of the order of a Nomad 200's mass; what matters is its ratio to the joint forces.
ROBOT_MASS_KG = 60.0
# Bounded joint forces: enough to reach the commanded velocities within one sub-step,
# far below what a wall contact can resist. A stronger pivot pushes the body deeper into
# a wall before the contact holds it (2000 N: 2.3 cm at 3 sub-steps; 300 N: 0.8 cm).
PIVOT_MAX_FORCE_N = 300.0
GEAR_MAX_TORQUE_NM = 5000.0
FRICTION = 0.3
SUBSTEPS = 3  # the fewest that keep impacts under 1 cm deep (see the module docstring)
# A bumper switch closes when the body is this close to a wall: the solver leaves the
# disk resting within a millimetre or so of the surface it presses against.
BUMPER_TOLERANCE_M = 0.003
# The largest margin a twin's bumpers may be given (a margin is a learning aid, not a body).
MAX_BUMPER_MARGIN_M = 0.2
# The right-hand sector in which the true right-wall distance is measured: the span of
# the cones of the sonars that the right-wall estimate of controller.tasks reads (10 to 14).
RIGHT_SECTOR_HALF_DEG = 2 * SONAR_SPACING_DEG + SONAR_CONE_DEG / 2
# Sensor noise is drawn this many ticks at a time: one generator call instead of two per
# tick, and the same stream for the same seed.
NOISE_BLOCK_TICKS = 256
# What a snapshot may hold (restore refuses the rest): the robot within this much of the
# map's walls, its headings within this many radians (never wrapped, they grow with turns).
SNAPSHOT_MARGIN_M = 1.0
SNAPSHOT_MAX_ANGLE_RAD = 1e7
_AXES, _RAYS = RAY_TABLES
_RIGHT_FAN = np.radians(-90.0 + np.linspace(-RIGHT_SECTOR_HALF_DEG, RIGHT_SECTOR_HALF_DEG, 231))

Array = npt.NDArray[np.float64]


def check_bumper_margin(margin_m: object) -> float:
    """A bumper margin in metres, 0 to :data:`MAX_BUMPER_MARGIN_M`.

    Raises:
        ValueError: anything else.
    """
    if isinstance(margin_m, bool) or not isinstance(margin_m, (int, float)):
        raise ValueError(f"bumper margin: expected a distance in metres, got {margin_m!r}")
    if not (math.isfinite(margin_m) and 0.0 <= margin_m <= MAX_BUMPER_MARGIN_M):
        raise ValueError(f"bumper margin: 0 to {MAX_BUMPER_MARGIN_M} m, got {margin_m!r}")
    return float(margin_m)


class Twin:
    """The simulated Nomad 200 in a map (synchronous).

    Args:
        map_spec: the world.
        rng: generator for sonar noise and drop-outs.
        noise: False gives noise-free (still quantised) sonar readings.
        substeps: physics sub-steps per 300 ms tick.
        fast_path: drive Chipmunk through pymunk's cffi handles inside a tick, skipping
            the bookkeeping of ``Space.step`` (deferred adds and removals, post-step
            callbacks) that this world never uses; it is two thirds of the physics cost.
            The results are identical (tested); False uses the public API only.
        bumper_margin_m: the bumper switches close this much before the body touches a
            wall (0: at the touch, as the robot's do). A twin that learns with a margin
            teaches a policy to keep that clearance (``CycleSettings.contact_margin_m``);
            the body itself is unchanged.
    """

    def __init__(
        self,
        map_spec: MapSpec,
        rng: np.random.Generator | None = None,
        *,
        noise: bool = True,
        substeps: int = SUBSTEPS,
        fast_path: bool = True,
        bumper_margin_m: float = 0.0,
    ) -> None:
        self.map_spec = map_spec
        # Where a bumper switch closes: the body's edge, the solver's resting gap, the margin.
        self._bumper_reach_m = (
            ROBOT_RADIUS_M + BUMPER_TOLERANCE_M + check_bumper_margin(bumper_margin_m)
        )
        self.rng = rng if rng is not None else np.random.default_rng()
        self.noise = noise
        self.substeps = substeps
        self.time_s = 0.0
        self.collisions = 0
        self._walls = np.asarray(map_spec.walls, dtype=np.float64)
        self._caster = SonarCaster(self._walls)
        self._table = self._caster.table
        self._corners = self._caster.corners
        self._ranges = np.empty(N_SONARS)
        self._normal = np.zeros((NOISE_BLOCK_TICKS, N_SONARS))
        self._uniform = np.ones((NOISE_BLOCK_TICKS, N_SONARS))
        self._noise_row = NOISE_BLOCK_TICKS
        # The noise generator's state before the block in use was drawn: a snapshot
        # carries it and the row, not the block (see snapshot()).
        self._block_rng: Mapping[str, Any] = {}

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
        self._c = _chipmunk_handles(space, self._body, self._control) if fast_path else None

        x, y, h = map_spec.starts[0]
        self._x, self._y, self._h = x, y, math.radians(h)
        self._sonar = np.full(N_SONARS, SONAR_MAX_M)
        self._bumpers = np.zeros(N_BUMPERS, dtype=bool)
        self._bumped = False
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
        self.sense()

    def halt(self) -> None:
        """Stop all motion now, without advancing time."""
        self._body.velocity = (0.0, 0.0)
        self._body.angular_velocity = 0.0
        self._control.velocity = (0.0, 0.0)
        self._control.angular_velocity = 0.0

    def step(
        self, turn_deg_s: float, *, moving: bool = True, speed_m_s: float = LINEAR_SPEED_M_S
    ) -> None:
        """Advance one 300 ms tick holding the command, then take the tick's readings.

        Args:
            turn_deg_s: turn rate, CCW positive; clipped to +-60 deg/s.
            moving: False holds the robot stopped for the tick.
            speed_m_s: linear speed along the heading (negative: backwards, zero: turn
                in place); clipped to +-LINEAR_SPEED_M_S, the fastest the contact
                model is validated for.
        """
        self.advance(turn_deg_s, moving=moving, speed_m_s=speed_m_s)
        was_bumped = self._bumped
        self.sense()
        if self._bumped and not was_bumped:
            self.collisions += 1

    def advance(
        self, turn_deg_s: float, *, moving: bool = True, speed_m_s: float = LINEAR_SPEED_M_S
    ) -> None:
        """The physics of :meth:`step` alone (readings are not refreshed).

        Raises:
            ValueError: a turn rate or speed that is not a finite number.
        """
        turn = float(turn_deg_s)
        if not math.isfinite(turn):
            raise ValueError(f"turn rate must be a finite number of deg/s, got {turn}")
        w = math.radians(max(-MAX_TURN_DEG_S, min(MAX_TURN_DEG_S, turn)))
        v = speed_m_s
        if v != LINEAR_SPEED_M_S:
            # Off the fixed speed (the controller backing away from a contact): checked
            # and clipped here, so the common tick pays one comparison.
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"speed must be a finite number of m/s, got {v}")
            v = max(-LINEAR_SPEED_M_S, min(LINEAR_SPEED_M_S, v))
        if not moving:
            w = v = 0.0
        dt = TICK_S / self.substeps
        half = 0.5 * w * dt
        body, control = self._body, self._control
        if self._bumped:
            # Pressed against a wall, the control body runs ahead of the robot; its
            # position does not enter the joints (max_bias 0) but is kept near.
            control.position = body.position
        control.angular_velocity = w
        # pymunk moves bodies with the velocities solved in the previous step, then solves
        # new ones: the velocity set before a step drives the next sub-step, so it is aimed
        # along the heading in the middle of that sub-step.
        if self._c is not None:
            lib, cspace, cbody, ccontrol = self._c
            for _ in range(self.substeps):
                mid = lib.cpBodyGetAngle(cbody) + lib.cpBodyGetAngularVelocity(cbody) * dt + half
                lib.cpBodySetVelocity(ccontrol, (v * math.cos(mid), v * math.sin(mid)))
                lib.cpSpaceStep(cspace, dt)
            p = lib.cpBodyGetPosition(cbody)
            self._x, self._y = p.x, p.y
            self._h = lib.cpBodyGetAngle(cbody)
        else:
            for _ in range(self.substeps):
                mid = body.angle + body.angular_velocity * dt + half
                control.velocity = (v * math.cos(mid), v * math.sin(mid))
                self._space.step(dt)
            self._x, self._y = body.position
            self._h = body.angle
        self.time_s += TICK_S

    # -- sensors ---------------------------------------------------------------------

    def sonar_m(self) -> Array:
        """The 16 sonar readings of the current tick, metres.

        A new array every tick; do not write to it.
        """
        return self._sonar

    def bumpers(self) -> npt.NDArray[np.bool_]:
        """The 20 bumper switches (switch k at k * 18 deg CCW from the front).

        A new array every tick; do not write to it.
        """
        return self._bumpers

    @property
    def bumped(self) -> bool:
        """True while any bumper switch is closed."""
        return self._bumped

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

        Measured over the span of the right sonars' cones (90 +- 57.5 deg clockwise from
        the heading, 0.5 deg apart), line of sight only; ``inf`` if no wall is there.
        """
        ang = _RIGHT_FAN + self._h
        ox = np.full(ang.shape, self._x)
        oy = np.full(ang.shape, self._y)
        return float(self._caster.first_hits(ox, oy, np.cos(ang), np.sin(ang)).min())

    def sense(self) -> None:
        """Take this tick's sonar and bumper readings at the current pose."""
        x, y, h = self._x, self._y, self._h
        if self.noise:
            if self._noise_row == NOISE_BLOCK_TICKS:
                self._block_rng = self.rng.bit_generator.state
                self._draw_noise_block()
            row = self._noise_row
            self._noise_row = row + 1
        else:
            row = 0
        # Fresh arrays each tick: observations handed out earlier keep their values.
        self._sonar = np.empty(N_SONARS)
        self._bumpers = np.empty(N_BUMPERS, dtype=np.bool_)
        self._bumped = bool(
            _kernels.sense(
                x,
                y,
                h,
                self._table,
                self._corners,
                _AXES,
                _RAYS,
                SENSE_CONSTANTS,
                self._normal[row],
                self._uniform[row],
                self._bumper_reach_m,
                self._ranges,
                self._sonar,
                self._bumpers,
            )
        )

    def _draw_noise_block(self) -> None:
        self._normal = self.rng.standard_normal((NOISE_BLOCK_TICKS, N_SONARS))
        self._uniform = self.rng.random((NOISE_BLOCK_TICKS, N_SONARS))
        self._noise_row = 0

    # -- snapshots -------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any] | None:
        """Everything the next tick reads, as plain numbers; None while it cannot be had.

        The bodies' pose and velocities, the readings, the clock and the noise stream's
        position (the generator's state before the current block, and the row). Chipmunk
        also carries a contact from step to step (its cached impulses, kept a few steps
        after the shapes part), which a snapshot does not hold: while one is cached, that
        is while the robot touches a wall or has just left it, there is no snapshot
        (None), and the caller takes one a tick or two later. Between contacts a twin
        restored from a snapshot goes on exactly as the original, the joints' own cached
        impulses notwithstanding (tested).
        """
        if self._bumped or _cached_contacts(self._space):
            return None
        noise = None
        if self.noise:
            noise = {"rng": rng_state_out(self._block_rng), "row": self._noise_row}
        return {
            "time_s": self.time_s,
            "collisions": self.collisions,
            "pose": [self._x, self._y, self._h],
            "body": _body_out(self._body),
            "control": _body_out(self._control),
            "sonar": [float(r) for r in self._sonar],
            "bumpers": [bool(b) for b in self._bumpers],
            "noise": noise,
        }

    def restore(self, state: object) -> None:
        """Put the twin in the state :meth:`snapshot` took (same map, same noise setting).

        Raises:
            ValueError: ``state`` is not a snapshot of this twin.
        """
        if not isinstance(state, dict):
            raise ValueError("twin: expected a map")
        pose = _floats(state.get("pose"), 3, "pose")
        body = _floats(state.get("body"), 6, "body")
        control = _floats(state.get("control"), 6, "control")
        sonar = _floats(state.get("sonar"), N_SONARS, "sonar")
        self._check_physical(pose, body, control, sonar)
        bumpers = state.get("bumpers")
        if not isinstance(bumpers, list) or len(bumpers) != N_BUMPERS:
            raise ValueError(f"twin: 'bumpers' must be {N_BUMPERS} switch states")
        if not all(isinstance(b, bool) for b in bumpers):
            raise ValueError("twin: 'bumpers' must be true or false")
        time_s = _floats([state.get("time_s")], 1, "time_s")[0]
        if not 0.0 <= time_s <= 1e12:
            raise ValueError("twin: 'time_s' out of range")
        collisions = state.get("collisions")
        if isinstance(collisions, bool) or not isinstance(collisions, int) or collisions < 0:
            raise ValueError("twin: 'collisions' must be a count")
        noise = state.get("noise")
        if (noise is None) == self.noise:
            raise ValueError("twin: the snapshot's noise setting is not this twin's")
        if noise is not None:
            if not isinstance(noise, dict):
                raise ValueError("twin: 'noise' must be a map")
            row = noise.get("row")
            if isinstance(row, bool) or not isinstance(row, int):
                raise ValueError("twin: 'noise.row' must be a row number")
            if not 0 <= row <= NOISE_BLOCK_TICKS:
                raise ValueError(f"twin: 'noise.row' {row} out of 0 to {NOISE_BLOCK_TICKS}")
            rng_state_in(self.rng, noise.get("rng"))
            self._block_rng = self.rng.bit_generator.state
            self._draw_noise_block()
            self._noise_row = row
        _body_in(self._body, body)
        _body_in(self._control, control)
        self._space.reindex_shapes_for_body(self._body)
        self._x, self._y, self._h = pose
        self.time_s = time_s
        self.collisions = collisions
        self._sonar = np.array(sonar, dtype=np.float64)
        self._bumpers = np.array(bumpers, dtype=np.bool_)
        self._bumped = bool(self._bumpers.any())

    def _check_physical(
        self, pose: list[float], body: list[float], control: list[float], sonar: list[float]
    ) -> None:
        """A snapshot's numbers are ones this twin can be in: the robot in its map, at the
        speeds it drives, readings within the sonar's range (else the physics would run
        off to infinity on a crafted file)."""
        walls = self._walls
        lo = np.minimum(walls[:, [0, 1]], walls[:, [2, 3]]).min(axis=0) - SNAPSHOT_MARGIN_M
        hi = np.maximum(walls[:, [0, 1]], walls[:, [2, 3]]).max(axis=0) + SNAPSHOT_MARGIN_M
        for name, (x, y, angle) in (("pose", pose), ("body", body[:3]), ("control", control[:3])):
            if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]):
                raise ValueError(f"twin: {name!r} at ({x:g}, {y:g}) is outside the map")
            if abs(angle) > SNAPSHOT_MAX_ANGLE_RAD:
                raise ValueError(f"twin: {name!r} heading {angle:g} rad is out of range")
        for name, (vx, vy, w) in (("body", body[3:]), ("control", control[3:])):
            if math.hypot(vx, vy) > 2 * LINEAR_SPEED_M_S or abs(w) > 2 * math.radians(
                MAX_TURN_DEG_S
            ):
                raise ValueError(f"twin: {name!r} moves faster than the robot can")
        if not all(0.0 <= r <= SONAR_MAX_M for r in sonar):
            raise ValueError(f"twin: 'sonar' readings must lie within 0 to {SONAR_MAX_M} m")

    def cast_ranges(self, out: Array | None = None) -> Array:
        """Noise-free, unquantised sonar ranges at the current pose (``inf``: no echo)."""
        return self._caster.ranges(self._x, self._y, self._h, out)

    def contacts_reference(self) -> npt.NDArray[np.bool_]:
        """The bumper switches computed with numpy (the reference for the kernel)."""
        walls = self._walls
        ax, ay = walls[:, 0], walls[:, 1]
        ex, ey = walls[:, 2] - ax, walls[:, 3] - ay
        px = self._x - ax
        py = self._y - ay
        s = np.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        qx = s * ex - px  # from the centre to the nearest point of each wall
        qy = s * ey - py
        near = qx * qx + qy * qy < self._bumper_reach_m**2
        out = np.zeros(N_BUMPERS, dtype=bool)
        if near.any():
            rel = np.degrees(np.arctan2(qy[near], qx[near]) - self._h)
            out[np.rint(rel / BUMPER_SPACING_DEG).astype(np.int64) % N_BUMPERS] = True
        return out


def _chipmunk_handles(space: pymunk.Space, body: pymunk.Body, control: pymunk.Body) -> Any:
    """``(lib, space, body, control)`` Chipmunk handles, or None if pymunk hides them."""
    try:
        from pymunk._chipmunk_cffi import lib

        handles = (lib, space._space, body._body, control._body)
        lib.cpBodyGetAngle(handles[2])
    except (ImportError, AttributeError):  # another pymunk layout: use the public API
        return None
    return handles


def _cached_contacts(space: pymunk.Space) -> int:
    """Contacts Chipmunk holds in its cache (one it may warm-start from if they touch again)."""
    try:
        return len(space._get_arbiters())
    except AttributeError:  # another pymunk layout: no way to tell, so assume one
        return 1


def _body_out(body: pymunk.Body) -> list[float]:
    x, y = body.position
    vx, vy = body.velocity
    return [float(x), float(y), float(body.angle), float(vx), float(vy), body.angular_velocity]


def _body_in(body: pymunk.Body, values: list[float]) -> None:
    x, y, angle, vx, vy, w = values
    body.position = (x, y)
    body.angle = angle
    body.velocity = (vx, vy)
    body.angular_velocity = w


def _floats(raw: object, n: int, name: str) -> list[float]:
    if not isinstance(raw, list) or len(raw) != n:
        raise ValueError(f"twin: {name!r} must be {n} numbers")
    out = []
    for v in raw:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"twin: {name!r} must be {n} finite numbers")
        out.append(float(v))
    return out


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))
