"""The twin behind the driver interface: the controller drives it exactly like a robot.

``command`` holds the turn for one 300 ms tick and advances the physics by that tick, so
the ``observe`` that follows returns the state at the end of the tick. ``stop`` halts the
robot at once without advancing time. Fast training runners skip asyncio with the
``*_sync`` methods, which the async ones call.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import (
    LINEAR_SPEED_M_S,
    Capabilities,
    Driver,
    Observation,
    Pose,
    clip_speed,
    clip_turn,
)
from sim.maps import MapSpec, load_map
from sim.twin import Twin


class SimDriver(Driver):
    """A :class:`Driver` over a :class:`sim.twin.Twin`.

    Args:
        map_spec: a map, a built-in map name or a map file path.
        seed: seed of the sensor-noise generator (ignored when ``rng`` is given).
        start: start pose; default the map's first start.
        rng: the generator to use instead of one seeded from ``seed``.
        noise: False gives noise-free sonar readings.
        record: keep every command in :attr:`commands` (``run --record``, tests); off,
            a long run keeps nothing per tick.
        bumper_margin_m: the twin's bumpers close this much before the body touches
            (:class:`sim.twin.Twin`; 0: at the touch).
    """

    capabilities = Capabilities(place=True, ground_truth=True)

    def __init__(
        self,
        map_spec: MapSpec | str | Path,
        seed: int | None = None,
        start: Pose | None = None,
        *,
        rng: np.random.Generator | None = None,
        noise: bool = True,
        record: bool = False,
        bumper_margin_m: float = 0.0,
    ) -> None:
        self.map_spec = map_spec if isinstance(map_spec, MapSpec) else load_map(map_spec)
        self.rng = rng if rng is not None else np.random.default_rng(seed)
        self.twin = Twin(self.map_spec, self.rng, noise=noise, bumper_margin_m=bumper_margin_m)
        self.record = record
        #: Every command received when recording (turn deg/s, None = stop).
        self.commands: list[float | None] = []
        # The linear speed of each command that was not the fixed one: (index into
        # ``commands``, m/s). Kept apart so the common tick records nothing extra.
        self.speeds: list[tuple[int, float]] = []
        self.connected = False
        self._stopped = False
        if start is None:
            x, y, h = self.map_spec.starts[0]
            start = Pose.from_deg(x, y, h)
        #: Where the robot was put when the driver was made.
        self.start = start
        self.twin.place(start.x, start.y, start.heading)

    # -- synchronous core ------------------------------------------------------------

    def observe_sync(self) -> Observation:
        """This tick's observation (the twin's true pose serves as odometry)."""
        x, y, h = self.twin.pose
        return Observation(
            sonar_m=self.twin.sonar_m(),
            bumpers=self.twin.bumpers(),
            pose=Pose(x, y, h),
            time_s=self.twin.time_s,
        )

    def command_sync(self, turn_deg_s: float, *, speed_m_s: float = LINEAR_SPEED_M_S) -> None:
        """Drive one tick at ``speed_m_s`` turning at ``turn_deg_s`` (both clipped).

        The default speed is the task's fixed one; see :meth:`Driver.command` for who
        passes another.
        """
        w = float(turn_deg_s)
        if not math.isfinite(w):
            # A NaN from a broken policy must not reach the physics; stopping is safe.
            self.stop_sync()
            return
        w = clip_turn(w)
        if speed_m_s != LINEAR_SPEED_M_S:
            v = float(speed_m_s)
            if not math.isfinite(v):
                self.stop_sync()
                return
            v = clip_speed(v)
            if self.record:
                self.speeds.append((len(self.commands), v))
                self.commands.append(w)
            self._stopped = False
            self.twin.step(w, speed_m_s=v)
            return
        if self.record:
            self.commands.append(w)
        self._stopped = False
        self.twin.step(w)

    def stop_sync(self) -> None:
        """Stop at once; time does not advance."""
        if self.record:
            self.commands.append(None)
        self._stopped = True
        self.twin.halt()

    def place_sync(self, pose: Pose) -> None:
        """Teleport the robot to ``pose``, at rest."""
        self.twin.place(pose.x, pose.y, pose.heading)

    def snapshot(self) -> dict[str, Any] | None:
        """The body's state between ticks (see :meth:`Twin.snapshot`); None while the
        twin cannot give one. A recording (``record``) is not part of it."""
        twin = self.twin.snapshot()
        if twin is None:
            return None
        return {"twin": twin, "stopped": self._stopped}

    def restore(self, state: object) -> None:
        """Put the body in the state :meth:`snapshot` took.

        Raises:
            ValueError: ``state`` is not a snapshot of this body.
        """
        if not isinstance(state, dict) or not isinstance(state.get("stopped"), bool):
            raise ValueError("twin driver: expected a map with 'twin' and 'stopped'")
        self.twin.restore(state.get("twin"))
        self._stopped = state["stopped"]

    # -- Driver ----------------------------------------------------------------------

    async def connect(self) -> None:
        """Nothing to open; the twin is ready."""
        self.connected = True

    async def observe(self) -> Observation:
        """See :meth:`observe_sync`."""
        return self.observe_sync()

    async def command(self, turn_deg_s: float, *, speed_m_s: float = LINEAR_SPEED_M_S) -> None:
        """See :meth:`command_sync`."""
        self.command_sync(turn_deg_s, speed_m_s=speed_m_s)

    async def stop(self) -> None:
        """See :meth:`stop_sync`."""
        self.stop_sync()

    async def close(self) -> None:
        """Nothing to release."""
        self.connected = False

    async def place(self, pose: Pose) -> None:
        """See :meth:`place_sync`."""
        self.place_sync(pose)

    @property
    def stopped(self) -> bool:
        """True after ``stop`` until the next command."""
        return self._stopped
