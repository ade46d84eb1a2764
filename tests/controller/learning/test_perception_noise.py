"""Perception noise while learning: its own stream, off by default, and resumed exactly."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from controller.cli.settings_grid import GridError, parse_grid
from controller.learning.api import LearnerSettings, default_settings
from controller.learning.base import LearnerBase
from controller.learning.methods import make_learner
from controller.runtime.training import run_learning
from drivers.base import Observation, Pose
from sim.maps import load_map

from .stop_and_resume import stop_and_resume

TASK = "door-traversal"


def _noisy(sigma: float) -> LearnerSettings:
    base = default_settings(TASK)
    return dataclasses.replace(base, cycle=dataclasses.replace(base.cycle, perception_noise=sigma))


def test_the_noise_reaches_the_states_and_not_the_reinforcement() -> None:
    spec = load_map("door")
    quiet = make_learner(TASK, "rlga", 3, spec, _noisy(0.0))
    noisy = make_learner(TASK, "rlga", 3, spec, _noisy(0.05))
    assert isinstance(quiet, LearnerBase) and isinstance(noisy, LearnerBase)
    rng = np.random.default_rng(0)
    differ = 0
    for _ in range(200):
        scan = rng.uniform(0.3, 2.5, 16)
        obs = Observation(
            sonar_m=scan,
            bumpers=np.zeros(20, dtype=bool),
            pose=Pose(3.0, 2.0, np.pi / 2),
            time_s=0.0,
        )
        s0, out0 = quiet.perceive(obs)
        s1, out1 = noisy.perceive(obs)
        assert s0 == quiet.perception.state(scan)  # off: the ranges as sensed
        assert out0.reward == out1.reward  # the reinforcement reads the sensed ranges
        differ += s0 != s1
    assert differ > 10
    # Its own stream: the learner's generator is where it would be without the noise.
    assert quiet.rng.bit_generator.state == noisy.rng.bit_generator.state


def test_a_run_with_perception_noise_resumes_exactly(tmp_path: Path) -> None:
    settings = _noisy(0.02)
    whole = run_learning(TASK, "rlga", 2, max_minutes=150.0, settings=settings)
    assert whole.converged
    plain = run_learning(TASK, "rlga", 2, max_minutes=150.0)
    assert (plain.ticks, plain.learning_time_s) != (whole.ticks, whole.learning_time_s)
    checkpoint, resumed = stop_and_resume(
        TASK, 2, settings, tmp_path, stop_after_ticks=whole.ticks // 2, max_minutes=150.0
    )
    assert checkpoint.learner_state is not None and "noise_rng" in checkpoint.learner_state
    assert (resumed.learning_time_s, resumed.ticks, resumed.generations) == (
        whole.learning_time_s,
        whole.ticks,
        whole.generations,
    )


def test_a_grid_refuses_negative_noise() -> None:
    assert parse_grid("perception_noise=0,0.02").values == (0.0, 0.02)
    with pytest.raises(GridError, match="noise"):
        parse_grid("perception_noise=-0.01")
