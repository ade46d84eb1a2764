"""The gymnasium environments: the standard checks, determinism, the task rules."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import controller.runtime.gym_env  # noqa: F401 - registers the environments
from controller.learning.api import WALL_NEAR_MISS_M
from controller.runtime.gym_env import NomadEnv
from controller.tasks import DOOR_ACTIONS_DEG_S, WALL_ACTIONS_DEG_S, TaskSettings

IDS = ["nomad-learn/WallFollowing-v0", "nomad-learn/DoorTraversal-v0"]


@pytest.mark.parametrize(
    ("env_id", "rates"), [(IDS[0], WALL_ACTIONS_DEG_S), (IDS[1], DOOR_ACTIONS_DEG_S)]
)
def test_check_env_passes(env_id: str, rates: tuple[float, ...]) -> None:
    env = gymnasium.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space == gymnasium.spaces.Discrete(len(rates))
    assert env.unwrapped.actions == rates  # the task's learner's own rates
    assert env.observation_space.shape == (17,)


def _rollout(env_id: str, seed: int) -> tuple[list[np.ndarray], list[float]]:
    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    observations, rewards = [obs], []
    for _ in range(120):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        observations.append(obs)
        rewards.append(float(r))
        if term or trunc:
            obs, _ = env.reset()
            observations.append(obs)
    return observations, rewards


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_episode(env_id: str) -> None:
    a, ra = _rollout(env_id, 3)
    b, rb = _rollout(env_id, 3)
    assert ra == rb
    assert all((x == y).all() for x, y in zip(a, b, strict=True))


def test_wall_following_straight_along_the_wall_is_clean_then_truncates() -> None:
    env = NomadEnv(max_episode_ticks=20, noise=False)
    obs, _ = env.reset(seed=0, options={"start": (1.5, 0.5, 0.0)})
    straight = int(np.flatnonzero(np.asarray(WALL_ACTIONS_DEG_S) == 0.0)[0])
    for _k in range(20):
        obs, r, term, trunc, info = env.step(straight)
        assert r == 0.0 and not term
    assert trunc and info["collisions"] == 0
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)


def test_wall_following_drifting_away_fails_after_five_negatives() -> None:
    env = NomadEnv(map_name="training", noise=False)
    env.reset(seed=0, options={"start": (5.0, 0.9, 0.0)})  # 0.9 m: too far from the wall
    rewards, terminated = [], False
    for _ in range(10):
        _, r, terminated, _, info = env.step(4)
        rewards.append(r)
        if terminated:
            break
    # The fifth negative tick is the failure: it carries the learners' terminal value.
    assert rewards == [-1.0] * 4 + [env.failure_reward] and terminated and info["failure"]
    assert env.failure_reward == pytest.approx(-1.0 / (1.0 - 0.95))


def test_door_traversal_straight_through_the_door_succeeds() -> None:
    env = NomadEnv(task="door-traversal", noise=False)
    env.reset(seed=0, options={"start": (3.0, 2.0, 90.0)})
    straight = env.actions.index(0.0)
    for _ in range(60):
        _, r, term, _trunc, info = env.step(straight)
        assert r == 0.0
        if term:
            break
    assert term and info["success"] and not info["failure"]
    assert info["pose"][1] > 3.5 + 1.0


def test_door_traversal_turning_away_is_negative() -> None:
    env = NomadEnv(task="door-traversal", noise=False)
    env.reset(seed=0, options={"start": (3.0, 2.0, 200.0)})  # door 110 deg to the right
    _, r, _, _, _ = env.step(env.actions.index(0.0))
    assert r == -1.0


@pytest.mark.parametrize("env_id", IDS)
def test_the_ids_are_registered_with_the_ten_minute_tick_limit(env_id: str) -> None:
    assert gymnasium.spec(env_id).max_episode_steps == 2000
    env = gymnasium.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps == 2000


def test_a_crossing_beside_the_posts_is_no_success(tmp_path: Path) -> None:
    # An open door line: the posts stand in a room with no wall between them and the
    # sides, so the robot can cross the line beside the posts. The task's rule (one
    # implementation, shared with the learners) counts only a crossing between them.
    room = {
        "name": "open-door",
        "walls": [[0, 0, 6, 0], [6, 0, 6, 7], [6, 7, 0, 7], [0, 7, 0, 0]],
        "starts": [[3.0, 2.0, 90], [1.8, 3.0, 90]],
        "door": {"a": [2.5, 3.5], "b": [3.5, 3.5]},
    }
    path = tmp_path / "open-door.json"
    path.write_text(json.dumps(room))
    outcomes = []
    for start in room["starts"]:
        env = NomadEnv(task="door-traversal", map_name=str(path), noise=False)
        straight = env.actions.index(0.0)
        env.reset(seed=0, options={"start": start})
        for _ in range(60):
            _, _, term, _, info = env.step(straight)
            if term:
                break
        outcomes.append((info["success"], info["failure"]))
    assert outcomes == [(True, False), (False, True)]


def test_a_contact_stops_the_robot_whatever_the_action() -> None:
    # Without the near miss, which would end the episode before the bumper closes.
    env = NomadEnv(noise=False, max_episode_ticks=400, rules=TaskSettings())
    env.reset(seed=0, options={"start": (9.6, 3.0, 0.0)})  # 15 cm from the east wall
    straight = int(np.flatnonzero(np.asarray(WALL_ACTIONS_DEG_S) == 0.0)[0])
    for _ in range(400):
        _, r, term, _, info = env.step(straight)
        if term:
            break
    assert term and info["failure"] and r == env.failure_reward
    assert info["collisions"] == 1


def test_wall_followings_reward_has_its_learners_near_miss() -> None:
    env = NomadEnv(noise=False, max_episode_ticks=400)
    assert env.rules.near_miss_m == WALL_NEAR_MISS_M
    env.reset(seed=0, options={"start": (9.6, 3.0, 0.0)})
    straight = int(np.flatnonzero(np.asarray(WALL_ACTIONS_DEG_S) == 0.0)[0])
    _, r, term, _, info = env.step(straight)
    # 15 cm from the wall is within the near miss: a failure at once, with no contact.
    assert term and info["failure"] and r == env.failure_reward
    assert info["collisions"] == 0
