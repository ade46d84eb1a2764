"""Gymnasium environments over the twin, so outside RL libraries can drive it.

Importing this module registers, each with ``max_episode_steps`` of 2,000 ticks (ten
robot-minutes, the paper's convergence window):

- ``nomad-learn/WallFollowing-v0``: keep the wall on the right between 0.35 and 0.75 m
  (estimated from the sonars, as the robot must), map ``training`` by default.
- ``nomad-learn/DoorTraversal-v0``: cross the door of map ``door`` from the starts in
  front of it, between its posts.

Actions are the task's turn rates (:func:`~controller.tasks.task_actions`): ``Discrete(9)``,
-60 to +60 deg/s, for wall following and ``Discrete(3)`` for door traversal. The
observation is a float32 vector of 17: ``0.15 / range`` for each of the 16 sonars (near
readings get the resolution, 1.0 at the blanking distance) and 1.0 if a bumper is closed.

The env is the same ground the project's learners stand on: each action is commanded
through the control loop's tick (:class:`~controller.runtime.step.TickStep`: a bumper
stops the robot whatever the action), and the reinforcement, failure and success are the
task's own rules (:class:`~controller.tasks.TaskMonitor`). The reward is the
reinforcement, -1 or 0, except on a failure (5 negative ticks in a row, a contact, or for
wall following a near miss),
which ends the episode with the value the learners give a failure's successor,
``-1 / (1 - gamma)``: with a bare -1, ending an episode early on a contact collects fewer
negative ticks than carrying on, and an outside learner learns to crash. ``terminated``
on failure or (door) success; ``truncated`` at the tick limit.
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from controller.learning.api import Decision, default_settings
from controller.learning.ttd import TTDSettings
from controller.names import TASKS, Task
from controller.runtime.evaluation import door_of
from controller.runtime.step import Command, Move, Place, TickStep
from controller.tasks import TaskMonitor, TaskSettings, default_map, task_actions
from drivers.base import N_SONARS, SONAR_MIN_M, Observation, Pose
from sim.driver import SimDriver
from sim.maps import MapSpec, load_map

ObsArray = npt.NDArray[np.float32]
#: Ticks before an episode is truncated: the paper's ten-minute window.
MAX_EPISODE_TICKS = 2000


class _Action:
    """The agent's chosen turn, as a brain the tick can drive (never guarded)."""

    guarded = False
    policy_id = ""
    __slots__ = ("turn_deg_s",)

    def __init__(self) -> None:
        self.turn_deg_s = 0.0

    def propose(self, obs: Observation) -> Decision:
        return self.turn_deg_s

    def report(self) -> tuple[int | None, float | None, str]:
        return None, None, "gym"

    def note_unseen_ticks(self, n: int) -> None:
        """The agent keeps its own clock."""


class NomadEnv(gymnasium.Env[ObsArray, np.int64]):
    """One task on the twin.

    Args:
        task: ``"wall-following"`` or ``"door-traversal"``.
        map_name: a built-in map name or a map file path (default by task).
        max_episode_ticks: ticks before ``truncated`` (for direct use; the registered
            ids leave it to Gymnasium's ``TimeLimit``).
        noise: sonar noise and drop-outs.
        rules: reinforcement and failure constants (default: the task's learners' own,
            with wall following's near miss).
        gamma: the discount whose ``-1 / (1 - gamma)`` a failure is worth (the
            learners' TTD discount by default).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's API

    def __init__(
        self,
        task: str = Task.WALL_FOLLOWING,
        map_name: str | None = None,
        max_episode_ticks: int | None = None,
        noise: bool = True,
        rules: TaskSettings | None = None,
        gamma: float = TTDSettings().gamma,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}: one of {', '.join(TASKS)}")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")
        self.task = task
        self.map_spec: MapSpec = load_map(map_name or default_map(task))
        self.door = door_of(task, self.map_spec)
        self.max_episode_ticks = max_episode_ticks
        self.noise = noise
        self.rules = rules or default_settings(task).task
        self.failure_reward = TTDSettings(gamma=gamma).terminal_failure_value
        self.actions = task_actions(task)
        self.action_space = spaces.Discrete(len(self.actions))
        self.observation_space = spaces.Box(0.0, 1.0, shape=(N_SONARS + 1,), dtype=np.float32)
        self.driver: SimDriver | None = None
        self._action = _Action()
        self._step: TickStep | None = None
        self._monitor: TaskMonitor | None = None
        self._obs: Observation | None = None
        self._ticks = 0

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
        start = Pose(x, y, math.radians(h))
        # A fresh twin per episode: same seed, same episode, whatever came before.
        self.driver = SimDriver(self.map_spec, start=start, rng=rng, noise=self.noise)
        self._step = TickStep(can_place=True, backoff=None, stuck_after_ticks=None)
        self._monitor = TaskMonitor(self.task, self.door, self.rules)
        self._monitor.reset(start)
        self._ticks = 0
        self._obs = self.driver.observe_sync()
        return self._observation(self._obs), self._info(0.0)

    def step(
        self, action: np.int64 | int
    ) -> tuple[ObsArray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Hold the action's turn rate for one 300 ms tick."""
        if self.driver is None or self._step is None or self._monitor is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        assert self._obs is not None
        self._action.turn_deg_s = self.actions[int(action)]
        result = self._step.tick(self._obs, self._action, self._ticks)
        if result.fault is not None:
            raise result.fault
        for command in result.commands:
            _apply(self.driver, command)
        self._ticks += 1
        self._obs = obs = self.driver.observe_sync()
        outcome = self._monitor.step(obs)
        reward = self.failure_reward if outcome.failed else outcome.reward
        terminated = outcome.failed or outcome.succeeded
        truncated = (
            not terminated
            and self.max_episode_ticks is not None
            and self._ticks >= self.max_episode_ticks
        )
        info = self._info(outcome.reward)
        info["failure"] = outcome.failed
        info["success"] = outcome.succeeded
        return self._observation(obs), reward, terminated, truncated, info

    def _observation(self, obs: Observation) -> ObsArray:
        out = np.empty(N_SONARS + 1, dtype=np.float32)
        out[:N_SONARS] = SONAR_MIN_M / np.maximum(obs.sonar_m, SONAR_MIN_M)
        out[N_SONARS] = 1.0 if obs.bumped else 0.0
        return out

    def _info(self, reinforcement: float) -> dict[str, Any]:
        assert self.driver is not None
        twin = self.driver.twin
        x, y, h = twin.pose
        return {
            "pose": (x, y, h),
            "time_s": twin.time_s,
            "collisions": twin.collisions,
            "negative": reinforcement < 0.0,
        }


def _apply(driver: SimDriver, command: Command) -> None:
    """Tell the twin one of the tick's commands."""
    if type(command) is Move:
        driver.command_sync(command.turn_deg_s, speed_m_s=command.speed_m_s)
    elif type(command) is Place:
        driver.place_sync(command.pose)
    else:
        driver.stop_sync()


def _register() -> None:
    for env_id, task in (
        ("nomad-learn/WallFollowing-v0", Task.WALL_FOLLOWING),
        ("nomad-learn/DoorTraversal-v0", Task.DOOR_TRAVERSAL),
    ):
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="controller.runtime.gym_env:NomadEnv",
                kwargs={"task": str(task)},
                max_episode_steps=MAX_EPISODE_TICKS,
            )


_register()
