"""The gymnasium environments: the standard checks, determinism, the task rules."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import controller.runtime.gym_env  # noqa: F401 - registers the environments
from controller.runtime.gym_env import ACTIONS_DEG_S, NomadEnv

IDS = ["nomad-learn/WallFollowing-v0", "nomad-learn/DoorTraversal-v0"]


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes(env_id: str) -> None:
    env = gymnasium.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space == gymnasium.spaces.Discrete(9)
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
    straight = int(np.flatnonzero(ACTIONS_DEG_S == 0.0)[0])
    for _k in range(20):
        obs, r, term, trunc, info = env.step(straight)
        assert r == 0.0 and not term
    assert trunc and info["collisions"] == 0
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)


def test_wall_following_drifting_away_fails_after_five_negatives() -> None:
    env = NomadEnv(noise=False)
    env.reset(seed=0, options={"start": (5.0, 0.9, 0.0)})  # 0.9 m: too far from the wall
    rewards, terminated = [], False
    for _ in range(10):
        _, r, terminated, _, info = env.step(4)
        rewards.append(r)
        if terminated:
            break
    assert rewards == [-1.0] * 5 and terminated and info["failure"]


def test_door_traversal_straight_through_the_door_succeeds() -> None:
    env = NomadEnv(task="door-traversal", noise=False)
    env.reset(seed=0, options={"start": (3.0, 2.0, 90.0)})
    for _ in range(60):
        _, r, term, _trunc, info = env.step(4)
        assert r == 0.0
        if term:
            break
    assert term and info["success"] and not info["failure"]
    assert info["pose"][1] > 3.5 + 1.0


def test_door_traversal_turning_away_is_negative() -> None:
    env = NomadEnv(task="door-traversal", noise=False)
    env.reset(seed=0, options={"start": (3.0, 2.0, 200.0)})  # door 110 deg to the right
    _, r, _, _, _ = env.step(4)
    assert r == -1.0
