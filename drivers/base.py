"""The driver interface: what the controller knows of a robot's body.

Every body (the pymunk twin, a Nomad 200 on a serial line) is driven through
:class:`Driver`: one :class:`Observation` per tick in, one turn command per tick
out. The linear velocity is fixed by the task (15.24 cm/s) and policies and learners
choose only the turn rate. The control loop alone may also give a linear speed
(backwards, or zero to turn in place), to free a robot held by a bumper contact.
Extra abilities are declared, not inferred from the class: a learner asks
``driver.capabilities.place`` before teleporting the robot.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, Self, runtime_checkable

import numpy as np
import numpy.typing as npt

from drivers.errors import NomadLearnError

# The Nomad 200's constants, for every body and the controller alike (one place).
ROBOT_RADIUS_M = 0.225  # the round base: 18 in across
N_SONARS = 16
N_BUMPERS = 20
SONAR_SPACING_DEG = 22.5
SONAR_RING_RADIUS_M = ROBOT_RADIUS_M  # the transducers sit on the body's rim
SONAR_MAX_M = 6.48  # 255 in: the range byte's limit
# The Polaroid module's blanking distance: no reading is nearer, so a reading at it (6 in,
# the least the range byte carries) says only that something is within it.
SONAR_MIN_M = 0.15
BUMPER_SPACING_DEG = 360.0 / N_BUMPERS  # switch k at k x 18 degrees CCW from the front
# Switches wholly behind the robot's centre line (|bearing| > 90 deg): what a backwards
# motion can press into. The two at +-90 deg lie beside it, slid along either way.
REAR_BUMPERS: tuple[int, ...] = tuple(range(N_BUMPERS // 4 + 1, 3 * N_BUMPERS // 4))
TICK_S = 0.3
LINEAR_SPEED_M_S = 0.1524  # 6.0 in/s, the paper's constant velocity
MAX_TURN_DEG_S = 60.0  # the Nomad 200's steering limit
# The fastest linear speed, either way, a body is asked for: the task's own. The twin's
# contact model is validated up to it, and backing away from a contact needs no more.
MAX_LINEAR_SPEED_M_S = LINEAR_SPEED_M_S
# The bytes of a bool bumper array with no switch closed, for Observation.bumped.
_NO_CONTACT = bytes(N_BUMPERS)


class DriverError(NomadLearnError):
    """A body could not do what it was asked (lost link, refused command, ...)."""


@dataclass(frozen=True, slots=True)
class Pose:
    """A planar pose: metres and radians, heading counter-clockwise from +x."""

    x: float
    y: float
    heading: float

    @classmethod
    def from_deg(cls, x: float, y: float, heading_deg: float) -> Pose:
        """Build a pose from a heading in degrees (as map files give it)."""
        return cls(x, y, math.radians(heading_deg))


@dataclass(frozen=True, slots=True)
class Observation:
    """What the robot senses in one tick.

    Attributes:
        sonar_m: 16 ranges in metres, sonar 0 at the front, counter-clockwise.
        bumpers: 20 switch states, True while in contact.
        pose: odometry pose (on the twin: the true pose; on a robot: dead reckoning).
        time_s: the robot's own clock.
    """

    sonar_m: npt.NDArray[np.float64]
    bumpers: npt.NDArray[np.bool_]
    pose: Pose
    time_s: float

    @property
    def bumped(self) -> bool:
        """True when any bumper switch is closed.

        A comparison of the array's bytes with all-zero ones: ``ndarray.any()`` costs
        several times as much on 20 switches, and the loop asks every tick.
        """
        raw = self.bumpers.tobytes()
        # Any non-zero byte is a closed switch; a wrong-length array is checked in full.
        return raw != _NO_CONTACT and (len(raw) == N_BUMPERS or any(raw))


@dataclass(frozen=True, slots=True)
class Capabilities:
    """What a body can do beyond observe and command.

    Attributes:
        place: the body can be teleported to a pose (the twin); a real robot cannot,
            so a learner that needs a start position retraces its path instead.
        ground_truth: the body exposes the true pose and wall distance (tests only).
    """

    place: bool = False
    ground_truth: bool = False


class Driver(abc.ABC):
    """An async robot body.

    Use it as an async context manager: ``connect()`` on entry; ``stop()`` then
    ``close()`` on every exit, whatever ended the block.
    """

    capabilities: Capabilities = Capabilities()

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the link and bring the robot to a known, stopped state."""

    @abc.abstractmethod
    async def observe(self) -> Observation:
        """Return this tick's sensor readings."""

    @abc.abstractmethod
    async def command(self, turn_deg_s: float, *, speed_m_s: float = LINEAR_SPEED_M_S) -> None:
        """Move at ``speed_m_s`` turning at ``turn_deg_s`` (CCW positive).

        The command holds until the next one; turn rates beyond +-MAX_TURN_DEG_S and
        speeds beyond +-MAX_LINEAR_SPEED_M_S are clipped by the body.

        Args:
            turn_deg_s: turn rate, degrees per second, counter-clockwise positive.
            speed_m_s: linear speed along the heading, metres per second; negative
                drives backwards, zero turns in place. Policies and learners never pass
                it (the task's speed is fixed); only the control loop's recovery from a
                bumper contact and the retrace do.
        """

    @abc.abstractmethod
    async def stop(self) -> None:
        """Stop all motion now. Must be safe to call at any time, repeatedly."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Release the link. The robot has been stopped before this is called."""

    async def place(self, pose: Pose) -> None:
        """Teleport the robot to ``pose`` (only where ``capabilities.place``)."""
        raise DriverError(f"{type(self).__name__} cannot place the robot; retrace instead")

    @property
    def link_up(self) -> bool:
        """False while the link to the robot is down: the last observation is stale.

        A body whose link cannot fail (the twin) is always up; the Nomad 200's serial
        driver says when its line is lost and when it is back.
        """
        return True

    async def __aenter__(self) -> Self:
        await self.connect()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            await self.stop()
        finally:
            await self.close()


@runtime_checkable
class SyncBody(Protocol):
    """A body that can also be driven without awaiting (the twin on the fast clock).

    Its async methods only call these, so the loop may call them directly and spare
    two coroutines a tick; in real time every call goes through the async API.
    """

    def observe_sync(self) -> Observation:
        """This tick's sensor readings."""
        ...

    def command_sync(self, turn_deg_s: float, *, speed_m_s: float = LINEAR_SPEED_M_S) -> None:
        """Drive one tick (see :meth:`Driver.command`)."""
        ...


def clip_turn(turn_deg_s: float) -> float:
    """Clip a turn rate to what the Nomad 200 can steer."""
    return max(-MAX_TURN_DEG_S, min(MAX_TURN_DEG_S, float(turn_deg_s)))


def clip_speed(speed_m_s: float) -> float:
    """Clip a linear speed (negative: backwards) to +-MAX_LINEAR_SPEED_M_S."""
    return max(-MAX_LINEAR_SPEED_M_S, min(MAX_LINEAR_SPEED_M_S, float(speed_m_s)))
