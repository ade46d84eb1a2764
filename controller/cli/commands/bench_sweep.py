"""``nomad-learn bench sweep``: a grid of learner settings x seeds in one command."""

from __future__ import annotations

import argparse
from typing import Any

from controller.cli.bench_flags import add_bench_flags
from controller.cli.sweep_bench import bench_sweep_command


def register(subparsers: Any) -> None:
    """Add ``bench sweep`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "sweep", help="learning time and test-map scores over a grid of learner settings"
    )
    parser.add_argument(
        "--grid",
        action="append",
        required=True,
        metavar="NAME=V1,V2,...",
        help="a learner setting and its values, such as k_back=5,10,20 (repeat for more "
        "settings: every combination is a cell); names are LearnerSettings fields, bare "
        "(mutation_temperature) or with their group (ga.mutation_temperature); a tuple's "
        "numbers are joined by / (actions_deg_s=-40/0/40)",
    )
    add_bench_flags(parser, default_methods="rlga")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the sweep and print its table."""
    return bench_sweep_command(args)
