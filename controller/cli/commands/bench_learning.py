"""``nomad-learn bench learning``: the paper's table, measured over seeds."""

from __future__ import annotations

import argparse
from typing import Any

from controller.cli import arguments
from controller.cli.learner_flags import add_learner_flags
from controller.cli.learning_bench import bench_learning_command
from controller.names import METHODS, TASKS, Task


def register(subparsers: Any) -> None:
    """Add ``bench learning`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "learning", help="learning time over seeds per method, and test-map scores"
    )
    parser.add_argument(
        "--task",
        choices=TASKS,
        default=Task.WALL_FOLLOWING,
        help="behaviour",
    )
    parser.add_argument(
        "--seeds", type=arguments.positive_int, default=19, metavar="N", help="runs per method"
    )
    parser.add_argument(
        "--first-seed",
        type=arguments.seed,
        default=0,
        metavar="N",
        help="seeds are first..first+N-1",
    )
    parser.add_argument(
        "--methods",
        default="rlga,ttd",
        metavar="LIST",
        help=f"comma list of {', '.join(METHODS)}",
    )
    parser.add_argument(
        "--workers", type=arguments.positive_int, default=1, metavar="W", help="processes"
    )
    parser.add_argument(
        "--max-minutes",
        type=arguments.robot_minutes,
        default=300.0,
        metavar="M",
        help="robot-time cap per run",
    )
    parser.add_argument(
        "--perception",
        default=None,
        metavar="FILE",
        help="perception model for every run (default: the shipped one)",
    )
    parser.add_argument(
        "--map",
        default=None,
        metavar="M",
        help="training map for every run, built-in name or file (default: the task's); "
        "policies are still scored in the task's test map",
    )
    parser.add_argument(
        "--test-maps",
        default=None,
        metavar="LIST",
        help="comma list of maps (built-in names or files) each converged policy is also "
        "driven in for 10 minutes, alone and with the guard: runs with no contact and at "
        "least 95 %% clean ticks, per room",
    )
    add_learner_flags(parser)
    parser.add_argument(
        "--redrives",
        type=arguments.non_negative_int,
        default=10,
        metavar="N",
        help="drive each converged policy N more times from its window's start, each with "
        "fresh sonar noise, and count the windows it passes again (0: skip)",
    )
    parser.add_argument("--json", default=None, metavar="FILE", help="write the JSON result")
    parser.add_argument("--markdown", default=None, metavar="FILE", help="write the table")
    parser.add_argument("--plot", default=None, metavar="PNG", help="learning-curve figure")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""

    return bench_learning_command(args)
