"""The learner settings ``train`` and ``bench learning`` both take as flags."""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

from controller.learning.api import (
    DOOR_CONTACT_MARGIN_M,
    WALL_NEAR_MISS_M,
    WALL_REFLEX_VISITS,
    WALL_WINDOW_CORNERS_DEG,
    ActionsError,
    LearnerSettings,
    SettingsError,
    check_actions,
    check_contact_margin,
    check_progress,
    check_reflex_visits,
    default_settings,
    near_miss_or_off,
    paper_settings,
)
from controller.perception.model import Perception, default_perception, paper_perception
from controller.tasks import DOOR_ACTIONS_DEG_S


def add_learner_flags(parser: argparse.ArgumentParser, *, resumable: bool = False) -> None:
    """Add ``--extend-pins``, ``--adopt-at-progress``, ``--reuse-greedy-drive``,
    ``--progress``, ``--contact-margin``, ``--near-miss``, ``--window-segment`` and
    ``--actions`` to ``parser``.

    With ``resumable``, the help says what a resumed run keeps.
    """
    parser.add_argument(
        "--paper",
        action="store_true",
        help="start from the paper's method read literally (argmax-Q greedy policy, no "
        "adoption, every steady-vector state a gene, one-stretch window; for wall "
        "following the states fitted in training alone, turn rates within +-40 deg/s, no "
        "near miss, no corner window) instead of the task's defaults; the other learner "
        "flags still apply on top",
    )
    parser.add_argument(
        "--extend-pins",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="RL+GA: a state no solution pinned takes the pinned action of the nearest "
        "pinned state, not its argmax Q (default: on for wall following, off for door "
        "traversal)",
    )
    parser.add_argument(
        "--adopt-at-progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="RL+GA: a chromosome that gets --progress metres past its local problem "
        "becomes the greedy policy there and then, not after running on (default: on for "
        "wall following, off for door traversal)",
    )
    parser.add_argument(
        "--reuse-greedy-drive",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="RL+GA: a local problem's first generation takes the greedy chromosome's "
        "fitness from the greedy drive that met the problem instead of driving it there "
        "again (default: on for wall following, off for door traversal)",
    )
    parser.add_argument(
        "--progress",
        type=float,
        default=None,
        metavar="M",
        help="RL+GA: metres past a local problem's failure point that solve it (default: "
        "0.5 for wall following, 2.0 for door traversal)",
    )
    parser.add_argument(
        "--contact-margin",
        type=float,
        default=None,
        metavar="M",
        help="learning on the twin, its bumpers close M metres before the body touches, so "
        f"that a near miss is a contact (default: {DOOR_CONTACT_MARGIN_M:g} for door "
        "traversal, 0 for wall following; the drives that score a policy feel the body's "
        "own)",
    )
    parser.add_argument(
        "--near-miss",
        type=float,
        default=None,
        metavar="M",
        help="an echo within M metres of the robot's centre, on any sonar, is a contact "
        "while learning: a failure, on the twin and on a robot alike; 0 turns it off "
        f"(default: {WALL_NEAR_MISS_M:g} for wall following, off for door traversal; "
        "docs/experiments/near-miss.md)",
    )
    parser.add_argument(
        "--window-segment",
        type=int,
        default=0,
        metavar="N",
        help="put the robot at a random start every N clean ticks of a greedy window, so "
        "that the 2000-tick window must hold in several places (twin; default 0: one "
        "stretch, the paper's)",
    )
    parser.add_argument(
        "--window-corners",
        type=float,
        default=None,
        metavar="DEG",
        help="wall following: a greedy window converges only once it has also taken a "
        "left and a right turn of DEG degrees within 30 ticks (a concave and a convex "
        "corner), moving to a random start every 500 clean ticks until it has, 2,000 at "
        "most; 0 turns it "
        f"off (default: {WALL_WINDOW_CORNERS_DEG:g} for wall following, off for door "
        "traversal and the paper's)",
    )
    parser.add_argument(
        "--reflex-visits",
        type=int,
        default=None,
        metavar="N",
        help="a policy file gives the states the learner left fewer than N times, never "
        "pinned and not passed by the convergence window, the hand-written follower's "
        "turn if something is close ahead in them (its hardest left) or a near miss is "
        "read in them (its most frequent turn there); 0 turns it off "
        f"(default: {WALL_REFLEX_VISITS} for wall following, off for door traversal and "
        "the paper's; the learning run itself is the same)",
    )
    parser.add_argument(
        "--all-genes",
        action="store_true",
        help="RL+GA: a chromosome's genes are every state the steady vector keeps (and not "
        "learnt), the paper's chromosome read literally, not only its local problem's",
    )
    parser.add_argument(
        "--search-ticks",
        type=int,
        default=None,
        metavar="N",
        help="wall following: an episode that starts with no wall in the band has N ticks "
        "to reach it before negative ticks count towards a failure, so starts on open "
        "floor teach finding a wall (default 0: none, the paper's rule)",
    )
    kept = "; a resumed run keeps its own" if resumable else ""
    parser.add_argument(
        "--actions",
        default=None,
        metavar="LIST",
        help="turn rates, a comma list of deg/s within +-60 such as --actions=-40,0,40 "
        f"(default: nine from -60 to 60 for wall following, from -40 to 40 with --paper; "
        "door traversal three, "
        f"{', '.join(f'{a:g}' for a in DOOR_ACTIONS_DEG_S)}{kept})",
    )


def actions_from_flags(args: argparse.Namespace) -> tuple[float, ...] | None:
    """The turn rates ``--actions`` asks, checked; None when the flag is not given.

    Raises:
        ActionsError: naming ``--actions`` and what a list must be.
    """
    if args.actions is None:
        return None
    if not args.actions.strip():
        # An empty value is a slip (a shell variable that was not set, say), not a
        # request for the defaults: running on with them would hide it.
        raise ActionsError(
            "--actions= is empty: give a comma list of turn rates in deg/s such as "
            "--actions=-40,0,40, or leave the flag out for the default nine"
        )
    return check_actions(args.actions.split(","), f"--actions={args.actions}")


def add_perception_flags(parser: argparse.ArgumentParser, *, resumable: bool = False) -> None:
    """Add ``--perception``, ``--close-ahead`` and ``--min2`` to ``parser``."""
    kept = "; a resumed run keeps its own" if resumable else ""
    parser.add_argument(
        "--perception",
        default=None,
        metavar="FILE",
        help=f"perception model (default: the shipped one{kept})",
    )
    parser.add_argument(
        "--close-ahead",
        action="store_true",
        help="split every state of the perception in two by the hand-written follower's "
        "test for something close ahead (twice the states; wall following's shipped model "
        "has it already; docs/experiments/front-bit.md)",
    )
    parser.add_argument(
        "--min2",
        action="store_true",
        help="read the states from each sonar's lesser of its last two readings, while "
        "learning and in every drive of the policy (wall following's shipped model does "
        "already; docs/experiments/steadier-states.md)",
    )


def perception_from_flags(args: argparse.Namespace) -> Perception | None:
    """The model ``--perception``, ``--close-ahead``, ``--min2`` and ``--paper`` ask for
    (None: the shipped one)."""
    model = Perception.load(args.perception) if args.perception else None
    if model is None and args.paper:
        model = paper_perception(args.task)
    if args.close_ahead:
        model = (model or default_perception(args.task)).with_close_ahead()
    if args.min2:
        model = (model or default_perception(args.task)).with_min2()
    return model


def learner_settings_from_flags(
    args: argparse.Namespace,
    actions: tuple[float, ...] | None,
    base: LearnerSettings | None = None,
) -> LearnerSettings:
    """``base`` (default: the task's default settings) with what the flags ``train`` and
    ``bench learning`` share (:func:`add_learner_flags`) ask; ``actions`` are the turn
    rates already parsed (or a checkpoint's)."""
    if base is None:
        base = paper_settings(args.task) if args.paper else default_settings(args.task)
    cycle: dict[str, Any] = {}
    if args.extend_pins is not None:
        cycle["extend_pins"] = bool(args.extend_pins)
    if args.adopt_at_progress is not None:
        cycle["adopt_at_progress"] = bool(args.adopt_at_progress)
    if args.reuse_greedy_drive is not None:
        cycle["reuse_greedy_drive"] = bool(args.reuse_greedy_drive)
    if args.progress is not None:
        cycle["progress_m"] = check_progress(args.progress, "--progress")
    if args.contact_margin is not None:
        cycle["contact_margin_m"] = check_contact_margin(args.contact_margin, "--contact-margin")
    if args.all_genes:
        cycle["local_genes"] = False
    if args.window_segment:
        if args.window_segment < 0:
            raise SettingsError("--window-segment must be 0 (off) or a number of ticks")
        cycle["window_segment_ticks"] = int(args.window_segment)
    corners = args.window_corners
    if corners is not None:
        if not (math.isfinite(corners) and 0.0 <= corners < 360.0):
            raise SettingsError("--window-corners must be 0 (off) or a turn in degrees, < 360")
        cycle["window_corners_deg"] = float(corners)
    if cycle:
        base = dataclasses.replace(base, cycle=dataclasses.replace(base.cycle, **cycle))
    task: dict[str, Any] = {}
    search = args.search_ticks
    if search is not None:
        if search < 0:
            raise SettingsError("--search-ticks must be 0 (off) or a number of ticks")
        task["search_ticks"] = int(search)
    if args.near_miss is not None:
        task["near_miss_m"] = near_miss_or_off(args.near_miss, "--near-miss")
    if task:
        base = dataclasses.replace(base, task=dataclasses.replace(base.task, **task))
    if args.reflex_visits is not None:
        visits = check_reflex_visits(int(args.reflex_visits), "--reflex-visits")
        base = dataclasses.replace(base, reflex_visits=visits)
    if actions is not None:
        base = dataclasses.replace(base, actions_deg_s=actions)
    return base
