"""``nomad-learn train``: learn a behaviour on the twin and write its policy file."""

from __future__ import annotations

import argparse
from typing import Any

TASKS = ("wall-following", "door-traversal")
TRAIN_METHODS = ("rlga", "ttd", "rlga-no-markov", "rlga-no-qbias", "rlga-no-ga")


def register(subparsers: Any) -> None:
    """Add ``train`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "train", help="learn wall following or door traversal on the twin"
    )
    parser.add_argument("--task", choices=TASKS, default="wall-following", help="behaviour")
    parser.add_argument("--method", choices=TRAIN_METHODS, default="rlga", help="learner")
    parser.add_argument(
        "--map", default=None, metavar="M", help="training map (default: the task's own)"
    )
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the run")
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="run directory (policy.msgpack, checkpoint)"
    )
    parser.add_argument(
        "--max-minutes",
        type=float,
        default=300.0,
        metavar="M",
        help="robot-time cap; a capped run is reported as not converged",
    )
    parser.add_argument(
        "--resume", default=None, metavar="DIR", help="continue a killed run from DIR"
    )
    parser.add_argument(
        "--perception",
        default=None,
        metavar="FILE",
        help="perception model (default: the shipped one; a resumed run keeps its own)",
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
        "--window-segment",
        type=int,
        default=0,
        metavar="N",
        help="put the robot at a random start every N clean ticks of a greedy window, so "
        "that the 2000-tick window must hold in several places (twin; default 0: one "
        "stretch, the paper's)",
    )
    parser.add_argument(
        "--actions",
        default=None,
        metavar="LIST",
        help="turn rates to choose from, a comma list of deg/s within +-60 such as "
        "--actions=-40,0,40 "
        "(default: nine from -40 to 40; a resumed run keeps its own)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON summary")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Train and print the summary."""
    from controller.training import train_command

    return train_command(args)
