"""Gymnasium environments over the twin, so outside RL libraries can drive it.

Importing this module registers:

- ``nomad-learn/WallFollowing-v0``: keep the wall on the right between 0.35 and 0.75 m
  (estimated from the sonars, as the robot must), map ``training`` by default.
- ``nomad-learn/DoorTraversal-v0``: cross the door of map ``door`` from the starts in
  front of it.

Actions are ``Discrete(9)``: turn rates evenly spaced from -40 to +40 deg/s. The
observation is a float32 vector of 17: ``0.15 / range`` for each of the 16 sonars (near
readings get the resolution, 1.0 at the blanking distance) and 1.0 if a bumper is closed.
Rewards follow METHOD.md: -1 on a negative reinforcement, else 0. ``terminated`` on failure
(5 negative ticks in a row, or a bumper contact) or, for the door, on success;
``truncated`` at the episode's tick limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from controller.names import Task
from drivers.base import SONAR_MIN_M
from sim.maps import MapSpec, load_map
from sim.sensing import right_wall_distance_from_sonar
from sim.sonar import N_SONARS
from sim.twin import Twin

ACTIONS_DEG_S = np.linspace(-40.0, 40.0, 9)
ObsArray = npt.NDArray[np.float32]


@dataclass(frozen=True)
class TaskRules:
    """The reinforcement and failure constants of METHOD.md.

    Attributes:
        near_m: right-wall distance below which the robot is too close.
        far_m: right-wall distance above which it is too far.
        fail_streak: consecutive negative ticks that make a failure.
        door_far_m: distance from the door centre, before crossing, that is too far.
        door_facing_deg: bearing to the door centre beyond which the robot no longer faces it.
        door_beyond_m: distance past the door line that counts as success.
    """

    near_m: float = 0.35
    far_m: float = 0.75
    fail_streak: int = 5
    door_far_m: float = 2.0
    door_facing_deg: float = 90.0
    door_beyond_m: float = 1.0


class NomadEnv(gymnasium.Env[ObsArray, np.int64]):
    """One task on the twin.

    Args:
        task: ``"wall-following"`` or ``"door-traversal"``.
        map_name: a built-in map name or a map file path (default by task).
        max_episode_ticks: ticks before ``truncated``.
        noise: sonar noise and drop-outs.
        rules: reinforcement constants.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's API

    def __init__(
        self,
        task: str = Task.WALL_FOLLOWING,
        map_name: str | None = None,
        max_episode_ticks: int = 2000,
        noise: bool = True,
        rules: TaskRules | None = None,
    ) -> None:
        if task not in (Task.WALL_FOLLOWING, Task.DOOR_TRAVERSAL):
            raise ValueError(f"unknown task {task!r}: {Task.WALL_FOLLOWING} or {Task.DOOR_TRAVERSAL}")
        self.task = task
        default_map = "training" if task == Task.WALL_FOLLOWING else "door"
        self.map_spec: MapSpec = load_map(map_name or default_map)
        if task == Task.DOOR_TRAVERSAL and self.map_spec.door is None:
            raise ValueError(f"map {self.map_spec.name!r} has no door for {Task.DOOR_TRAVERSAL}")
        self.max_episode_ticks = max_episode_ticks
        self.noise = noise
        self.rules = rules or TaskRules()
        self.action_space = spaces.Discrete(len(ACTIONS_DEG_S))
        self.observation_space = spaces.Box(0.0, 1.0, shape=(N_SONARS + 1,), dtype=np.float32)
        self.twin: Twin | None = None
        self._ticks = 0
        self._streak = 0
        self._door_side = 0.0
        self._crossed = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsArray, dict[str, Any]]:
        """Start an episode at one of the map's starts (or ``options["start"]``).

        Args:
            seed: seeds the episode's generator (start choice and sonar noise).
            options: ``{"start": (x, y, heading_deg)}`` to choose the start.
        """
        super().reset(seed=seed)
        rng = self.np_random
        if options and "start" in options:
            x, y, h = (float(v) for v in options["start"])
        else:
            x, y, h = self.map_spec.starts[int(rng.integers(len(self.map_spec.starts)))]
        # A fresh twin per episode: same seed, same episode, whatever came before.
        self.twin = Twin(self.map_spec, rng, noise=self.noise)
        self.twin.place(x, y, math.radians(h))
        self._ticks = 0
        self._streak = 0
        self._crossed = False
        if self.map_spec.door is not None:
            self._door_side = math.copysign(1.0, self._door_offset() or 1.0)
        return self._obs(), self._info(0.0)

    def step(
        self, action: np.int64 | int
    ) -> tuple[ObsArray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Hold the action's turn rate for one 300 ms tick."""
        if self.twin is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        self.twin.step(float(ACTIONS_DEG_S[int(action)]))
        self._ticks += 1
        if self.task == Task.WALL_FOLLOWING:
            negative, success = self._wall_following(), False
        else:
            negative, success = self._door_traversal()
        self._streak = self._streak + 1 if negative else 0
        failed = self.twin.bumped or self._streak >= self.rules.fail_streak
        reward = -1.0 if negative else 0.0
        terminated = failed or success
        truncated = not terminated and self._ticks >= self.max_episode_ticks
        info = self._info(reward)
        info["failure"] = failed
        info["success"] = success
        return self._obs(), reward, terminated, truncated, info

    # -- rewards ---------------------------------------------------------------------

    def _wall_following(self) -> bool:
        assert self.twin is not None
        d = right_wall_distance_from_sonar(self.twin.sonar_m())
        return self.twin.bumped or not (self.rules.near_m <= d <= self.rules.far_m)

    def _door_offset(self) -> float:
        """Signed distance of the robot's centre from the door line."""
        assert self.twin is not None and self.map_spec.door is not None
        (ax, ay), (bx, by) = self.map_spec.door.a, self.map_spec.door.b
        x, y, _ = self.twin.pose
        return ((bx - ax) * (y - ay) - (by - ay) * (x - ax)) / math.hypot(bx - ax, by - ay)

    def _door_traversal(self) -> tuple[bool, bool]:
        assert self.twin is not None and self.map_spec.door is not None
        rules = self.rules
        beyond = -self._door_side * self._door_offset()
        if not self._crossed and beyond > 0.0:
            self._crossed = True
        if self._crossed:
            return self.twin.bumped, beyond >= rules.door_beyond_m
        cx, cy = self.map_spec.door.centre
        x, y, h = self.twin.pose
        bearing = math.degrees(math.atan2(cy - y, cx - x) - h)
        bearing = (bearing + 180.0) % 360.0 - 180.0
        too_far = math.hypot(cx - x, cy - y) > rules.door_far_m
        not_facing = abs(bearing) > rules.door_facing_deg
        return self.twin.bumped or too_far or not_facing, False

    # -- observation -----------------------------------------------------------------

    def _obs(self) -> ObsArray:
        assert self.twin is not None
        out = np.empty(N_SONARS + 1, dtype=np.float32)
        out[:N_SONARS] = SONAR_MIN_M / np.maximum(self.twin.sonar_m(), SONAR_MIN_M)
        out[N_SONARS] = 1.0 if self.twin.bumped else 0.0
        return out

    def _info(self, reward: float) -> dict[str, Any]:
        assert self.twin is not None
        x, y, h = self.twin.pose
        return {
            "pose": (x, y, h),
            "time_s": self.twin.time_s,
            "collisions": self.twin.collisions,
            "negative": reward < 0.0,
        }


def _register() -> None:
    for env_id, task in (
        ("nomad-learn/WallFollowing-v0", Task.WALL_FOLLOWING),
        ("nomad-learn/DoorTraversal-v0", Task.DOOR_TRAVERSAL),
    ):
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="controller.runtime.gym_env:NomadEnv", kwargs={"task": task})


_register()
