"""``--near-miss``: the learner's failure rule takes it, wall following's default has it
and 0 turns it off; a distance no sonar can meet is refused before anything runs."""

from __future__ import annotations

import argparse

import pytest

from controller.cli.learner_flags import add_learner_flags, learner_settings_from_flags
from controller.cli.main import main
from controller.learning.api import WALL_NEAR_MISS_M, SettingsError
from controller.learning.methods import make_learner
from sim.maps import load_map


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="wall-following")
    add_learner_flags(parser)
    return parser


def test_the_flag_reaches_the_learners_failure_rule() -> None:
    parser = _parser()
    default = learner_settings_from_flags(parser.parse_args([]), None)
    assert default.task.near_miss_m == WALL_NEAR_MISS_M
    for args in (["--near-miss", "0"], ["--paper"]):
        assert learner_settings_from_flags(parser.parse_args(args), None).task.near_miss_m is None
    door = learner_settings_from_flags(parser.parse_args(["--task", "door-traversal"]), None)
    assert door.task.near_miss_m is None
    on = learner_settings_from_flags(
        parser.parse_args(["--near-miss", "0.405", "--search-ticks", "30"]), None
    )
    assert on.task.near_miss_m == 0.405 and on.task.search_ticks == 30
    learner = make_learner("wall-following", "rlga", 0, load_map("training"), settings=on)
    assert learner.monitor.settings.near_miss_m == 0.405


@pytest.mark.parametrize("bad", ["0.3", "1.2", "nan"])
def test_a_distance_no_sonar_can_meet_is_refused(
    bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SettingsError, match="--near-miss"):
        learner_settings_from_flags(_parser().parse_args(["--near-miss", bad]), None)
    assert main(["train", "--near-miss", bad, "--max-minutes", "1", "--quiet"]) == 2
    assert "--near-miss" in capsys.readouterr().err
