"""``nomad-learn train``: learn a behaviour on the twin and write its policy file."""

from __future__ import annotations

import argparse
from typing import Any

from controller.cli.commands.learner_flags import add_learner_flags
from controller.names import METHODS, TASKS
from controller.runtime.training import train_command


def register(subparsers: Any) -> None:
    """Add ``train`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "train", help="learn wall following or door traversal on the twin"
    )
    parser.add_argument("--task", choices=TASKS, default="wall-following", help="behaviour")
    parser.add_argument("--method", choices=METHODS, default="rlga", help="learner")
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
    add_learner_flags(parser, resumable=True)
    parser.add_argument("--json", action="store_true", help="print one JSON summary")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Train and print the summary."""

    return train_command(args)
