"""States read from each sonar's lesser of its last two readings (``min2``)."""

from pathlib import Path

import numpy as np
import pytest

from controller.learning.methods import make_learner
from controller.names import Task
from controller.perception.model import Perception, PerceptionError, paper_perception
from controller.policy.file import CHECKPOINT, PolicyFile, load_policy
from controller.policy.greedy import GreedyPolicy
from controller.runtime.training import run_learning
from controller.tasks import ACTIONS_DEG_S
from drivers.base import SONAR_MAX_M, Observation, Pose
from sim.maps import load_map

MIN2 = paper_perception().with_min2()
# A wall 0.4 m off on the right, and the same scan with sonar 12's echo lost for a tick.
WALL = np.full(16, 2.0)
WALL[[11, 12, 13]] = [0.45, 0.4, 0.45]
DROPPED = WALL.copy()
DROPPED[12] = SONAR_MAX_M


def _obs(scan: np.ndarray) -> Observation:
    return Observation(scan, np.zeros(20, dtype=bool), Pose(0.0, 0.0, 0.0), 0.0)


def test_the_option_is_a_parameter_of_the_model() -> None:
    assert not paper_perception().min2 and MIN2.min2
    assert Perception.from_params(MIN2.params).min2
    assert MIN2.content_hash != paper_perception().content_hash
    assert MIN2.n_states == paper_perception().n_states


@pytest.mark.parametrize("bad", [1, "yes", None])
def test_a_malformed_option_is_refused(bad: object) -> None:
    with pytest.raises(PerceptionError, match="min2"):
        Perception.from_params(paper_perception().params | {"min2": bad})


def test_the_ranges_read_are_the_lesser_of_two_scans() -> None:
    assert np.array_equal(MIN2.steadied(DROPPED, WALL), WALL)
    assert np.array_equal(MIN2.steadied(WALL, DROPPED), WALL)
    # A first scan, and any scan of a model without the option, is read as it is.
    assert MIN2.steadied(DROPPED, None) is DROPPED
    assert paper_perception().steadied(DROPPED, WALL) is DROPPED


def test_a_driven_policy_does_not_see_a_drop_out_for_a_tick() -> None:
    assert MIN2.state(DROPPED) != MIN2.state(WALL)  # the drop-out alone moves the state
    table = np.arange(MIN2.n_states) % len(ACTIONS_DEG_S)
    policy = GreedyPolicy(_policy_file(MIN2, table))
    policy.decide(_obs(WALL))
    policy.decide(_obs(DROPPED))
    assert policy.last_state == MIN2.state(WALL)
    # Two ticks on, the drop-out is the tick before and the lesser reading is the wall's.
    policy.decide(_obs(WALL))
    assert policy.last_state == MIN2.state(WALL)
    plain = GreedyPolicy(_policy_file(paper_perception(), table))
    plain.decide(_obs(WALL))
    plain.decide(_obs(DROPPED))
    assert plain.last_state == paper_perception().state(DROPPED)


def _policy_file(model: Perception, table: np.ndarray) -> PolicyFile:
    return PolicyFile.of_table(model, Task.WALL_FOLLOWING, ACTIONS_DEG_S, table)


def test_the_learner_keeps_the_scan_before_and_its_run_state_holds_it() -> None:
    spec = load_map("training")
    learner = make_learner("wall-following", "ttd", 2, spec, perception=MIN2)
    # An episode's first scan is read as it is; the next one with it.
    first, _ = learner.perceive(_obs(DROPPED))
    assert first == MIN2.state(DROPPED)
    learner.command(first, 0)
    second, _ = learner.perceive(_obs(WALL))
    learner.command(second, 0)
    assert second == MIN2.state(WALL)
    third, _ = learner.perceive(_obs(DROPPED))
    learner.command(third, 0)
    assert third == MIN2.state(WALL)
    assert learner.previous_scan is not None
    state = learner.run_state()
    again = make_learner("wall-following", "ttd", 2, spec, perception=MIN2)
    again.restore_run_state(state)
    assert again.previous_scan is not None
    assert np.array_equal(again.previous_scan, learner.previous_scan)
    # A run state written before the option existed holds no scan.
    older = make_learner("wall-following", "ttd", 2, spec, perception=MIN2)
    older.restore_run_state({k: v for k, v in state.items() if k != "previous_scan"})
    assert older.previous_scan is None


def test_a_stopped_run_resumes_exactly(tmp_path: Path) -> None:
    whole = run_learning("wall-following", "ttd", 2, max_minutes=15.0, perception=MIN2)
    stopped = run_learning(
        "wall-following",
        "ttd",
        2,
        max_minutes=15.0,
        perception=MIN2,
        out_dir=tmp_path,
        stop_after_ticks=1234,
    )
    assert stopped.ticks < whole.ticks
    checkpoint = load_policy(tmp_path / CHECKPOINT)
    assert checkpoint.run_state is not None
    assert checkpoint.run_state["learner"]["previous_scan"] is not None  # the scan it kept
    resumed = run_learning(
        "wall-following",
        "ttd",
        2,
        max_minutes=15.0,
        perception=Perception.from_params(checkpoint.perception),
        out_dir=tmp_path,
        resume=checkpoint,
    )
    assert (resumed.ticks, resumed.robot_time_s, resumed.failures) == (
        whole.ticks,
        whole.robot_time_s,
        whole.failures,
    )
