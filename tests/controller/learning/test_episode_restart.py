"""An episode restarted at a pose of its own record goes on as it stood there.

A local problem of door traversal can start past the door line (the greedy policy crossed
and then touched the dividing wall's far side); its chromosomes must start with the door
crossed, or every one of them is scored as a robot facing away from a door not yet crossed.
"""

import dataclasses
import math
from pathlib import Path

import numpy as np

from controller.learning.api import default_settings
from controller.learning.base import LearnerBase
from controller.learning.methods import make_learner
from controller.policy.file import CHECKPOINT, decode_array, load_policy
from controller.runtime.training import run_learning
from drivers.base import Observation, Pose
from sim.maps import load_map

from .stop_and_resume import stop_and_resume

TASK = "door-traversal"
STRAIGHT = default_settings(TASK).actions_deg_s.index(0.0)


def _obs(x: float, y: float, heading: float) -> Observation:
    return Observation(
        sonar_m=np.full(16, 2.0),
        bumpers=np.zeros(20, dtype=bool),
        pose=Pose(x, y, heading),
        time_s=0.0,
    )


def _door_learner() -> LearnerBase:
    learner = make_learner(TASK, "rlga", 0, load_map("door"), default_settings(TASK))
    assert isinstance(learner, LearnerBase)
    return learner


def _through_the_door(learner: LearnerBase) -> int:
    """Drive the learner's record straight through the door (its line at y = 3.5) and
    turn east past it; the index of the first pose past the line."""
    north = math.pi / 2
    for k in range(25):
        _, out = learner.perceive(_obs(3.0, 2.62 + 0.06 * k, north))
        assert out.reward == 0.0
        learner.command(0, STRAIGHT)
    past = next(i for i, p in enumerate(learner.ep_poses) if p.y > 3.6)
    assert learner.monitor.crossed
    return past


def test_a_start_past_the_door_line_keeps_the_door_crossed() -> None:
    learner = _door_learner()
    past = _through_the_door(learner)
    start = learner.ep_poses[past]
    learner.relocate(start, past)
    # Past the door and facing east, away from the door centre behind it: nothing is
    # wrong with that once the door is crossed.
    _, out = learner.perceive(_obs(start.x, start.y, 0.0))
    assert learner.monitor.crossed and out.reward == 0.0
    # The side the episode began on is kept: 1 m past the line is still a success.
    for k in range(20):
        learner.command(0, STRAIGHT)
        _, out = learner.perceive(_obs(3.0, start.y + 0.06 * (k + 1), math.pi / 2))
        if out.succeeded:
            break
    assert out.succeeded


def test_a_fresh_start_there_does_not() -> None:
    learner = _door_learner()
    past = _through_the_door(learner)
    start = learner.ep_poses[past]
    learner.relocate(start)  # not a pose of the record: a new episode
    _, out = learner.perceive(_obs(start.x, start.y, 0.0))
    assert not learner.monitor.crossed and out.reward < 0.0


def _first_start_past_the_door(seed: int) -> tuple[int, int]:
    """The loop tick at which a chromosome first starts with the door crossed, and the
    whole run's ticks."""
    seen: list[int] = []
    ticks = 0

    def note(learner: LearnerBase) -> None:
        nonlocal ticks
        ticks += 1
        if not seen and learner.ep_monitor and learner.stage == "explore":
            first = learner.ep_monitor[0]
            if first is not None and first.crossed:
                seen.append(ticks)

    whole = run_learning(TASK, "rlga", seed, progress=note, progress_every_s=0.0)
    assert whole.converged and seen
    return seen[0], whole.ticks


def test_a_run_stopped_while_a_start_past_the_door_is_driven_resumes_exactly(
    tmp_path: Path,
) -> None:
    seed = 0
    tick, _ = _first_start_past_the_door(seed)
    settings = default_settings(TASK)
    whole = run_learning(TASK, "rlga", seed, settings=settings)
    checkpoint, resumed = stop_and_resume(
        TASK, seed, settings, tmp_path, stop_after_ticks=tick + 2, max_minutes=300.0
    )
    assert checkpoint.run_state is not None
    # Stopped inside that chromosome's episode, which began with the door crossed.
    records = checkpoint.run_state["learner"]["ep_monitor"]
    crossed = decode_array(records["crossed"], "crossed", "<i8", 1)
    assert crossed.size > 0 and crossed[0] == 1
    assert (resumed.learning_time_s, resumed.ticks, resumed.generations) == (
        whole.learning_time_s,
        whole.ticks,
        whole.generations,
    )


def test_a_checkpoint_from_before_the_records_still_resumes(tmp_path: Path) -> None:
    run_learning(TASK, "rlga", 0, out_dir=tmp_path, stop_after_ticks=400)
    checkpoint = load_policy(tmp_path / CHECKPOINT)
    assert checkpoint.run_state is not None
    learner = {
        k: v
        for k, v in checkpoint.run_state["learner"].items()
        if k not in ("ep_monitor", "pending_episode")
    }
    older = dataclasses.replace(checkpoint, run_state={**checkpoint.run_state, "learner": learner})
    resumed = run_learning(TASK, "rlga", 0, resume=older)
    assert resumed.converged
