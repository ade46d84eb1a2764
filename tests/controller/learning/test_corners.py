"""A convergence window that must take a concave and a convex corner."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import pytest

from controller.cli.learner_flags import add_learner_flags, learner_settings_from_flags
from controller.learning.api import WALL_WINDOW_CORNERS_DEG, SettingsError, default_settings
from controller.learning.corners import CORNER_TICKS, CORNER_WAIT_TICKS, CornerCertificate
from controller.policy.file import PolicyFileError
from controller.runtime.training import run_learning

from .stop_and_resume import stop_and_resume

TASK = "wall-following"


def _turn(cert: CornerCertificate, start_deg: float, deg_per_tick: float, ticks: int) -> float:
    heading = start_deg
    for _ in range(ticks):
        cert.step(0.0, math.radians(heading))
        heading += deg_per_tick
    return heading


def test_off_certifies_every_window() -> None:
    cert = CornerCertificate(0.0)
    assert not cert.enabled and cert.certified
    cert.step(0.0, 1.0)
    assert cert.certified


def test_a_window_needs_a_left_and_a_right_turn_within_the_span() -> None:
    cert = CornerCertificate(70.0)
    # Straight on, then 90 deg to the right over 15 ticks: a convex corner only.
    heading = _turn(cert, 0.0, 0.0, 50)
    heading = _turn(cert, heading, -6.0, 15)
    assert cert.right and not cert.left and not cert.certified
    # Left at 2 deg a tick: 60 deg within the span, not a corner; then one sharp enough.
    heading = _turn(cert, heading, 0.0, CORNER_TICKS)
    heading = _turn(cert, heading, 2.0, CORNER_TICKS)
    assert not cert.left
    _turn(cert, heading, 5.0, 20)
    assert cert.left and cert.certified


def test_turns_across_the_heading_wrap_count_as_turns() -> None:
    cert = CornerCertificate(70.0)
    # From 170 deg, 10 deg a tick to the left: through 180 / -180 without a jump.
    _turn(cert, 170.0, 10.0, 9)
    assert cert.left and not cert.right


def test_a_new_window_or_a_move_starts_over() -> None:
    cert = CornerCertificate(70.0)
    _turn(cert, 0.0, -10.0, 10)
    assert cert.right
    cert.step(5.0, 0.0)  # another window began
    assert not cert.right
    # A move between two headings is not a turn.
    cert.step(5.0, 0.0)
    cert.moved()
    cert.step(5.0, math.radians(120.0))
    assert not cert.left


def test_its_state_goes_on_exactly_or_is_refused() -> None:
    a = CornerCertificate(70.0)
    _turn(a, 10.0, 3.3, 17)
    b = CornerCertificate(70.0)
    b.restore(a.state())
    for cert in (a, b):
        _turn(cert, 66.1, -4.7, 25)
    assert a.state() == b.state()
    for bad in (None, {"deltas": []}, {**a.state(), "left": 1}, {**a.state(), "turned": "x"}):
        with pytest.raises(PolicyFileError, match="corners"):
            CornerCertificate(70.0).restore(bad)


def test_a_run_with_the_rule_resumes_exactly(tmp_path: Path) -> None:
    base = default_settings(TASK)
    settings = dataclasses.replace(
        base, cycle=dataclasses.replace(base.cycle, window_corners_deg=70.0)
    )
    whole = run_learning(TASK, "rlga", 1, max_minutes=120.0, settings=settings)
    assert whole.converged
    # Stopped inside the window that converges, and resumed from its checkpoint.
    checkpoint, resumed = stop_and_resume(
        TASK, 1, settings, tmp_path, stop_after_ticks=whole.ticks - 300, max_minutes=120.0
    )
    assert checkpoint.run_state is not None
    assert "corners" in checkpoint.run_state["learner"]
    assert (resumed.learning_time_s, resumed.ticks, resumed.generations) == (
        whole.learning_time_s,
        whole.ticks,
        whole.generations,
    )


def test_the_flag_sets_the_rule_and_refuses_a_turn_that_cannot_be() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default=TASK)
    add_learner_flags(parser)
    args = parser.parse_args(["--window-corners", "90"])
    assert learner_settings_from_flags(args, None).cycle.window_corners_deg == 90.0
    default = learner_settings_from_flags(parser.parse_args([]), None)
    assert default.cycle.window_corners_deg == WALL_WINDOW_CORNERS_DEG == 70.0
    for off in (["--window-corners", "0"], ["--paper"]):
        settings = learner_settings_from_flags(parser.parse_args(off), None)
        assert settings.cycle.window_corners_deg == 0
    for bad in ("-5", "400", "nan"):
        with pytest.raises(SettingsError, match="--window-corners"):
            learner_settings_from_flags(parser.parse_args(["--window-corners", bad]), None)


def test_a_room_without_a_convex_corner_converges_once_the_wait_is_over() -> None:
    # `room` is a plain rectangle: a right-wall follower inside it turns left at every
    # corner. Seed 1's window there never turns right: it holds its 2,000 ticks, then
    # CORNER_WAIT_TICKS more, and converges. (A policy that weaves may turn right 70 deg on
    # a straight wall and so converge with the 2,000: seed 0's does.)
    settings = default_settings(TASK)
    assert settings.cycle.window_corners_deg == WALL_WINDOW_CORNERS_DEG
    plain = run_learning(TASK, "rlga", 1, map_name="room", max_minutes=60.0, settings=settings)
    assert plain.converged and plain.learning_time_s is not None
    window = plain.ticks - round(plain.learning_time_s / 0.3)
    assert window == settings.cycle.converge_ticks + CORNER_WAIT_TICKS + 1
    # In `training`, which has both kinds, a window converges once it has both.
    both = run_learning(TASK, "rlga", 1, map_name="training", max_minutes=60.0, settings=settings)
    assert both.converged and both.learning_time_s is not None
    assert both.ticks - round(both.learning_time_s / 0.3) < window
