"""``nomad-learn bench loop``: how well the control loop keeps its 300 ms deadlines."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    """Add ``bench loop`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "loop",
        help="tick-start lateness of the real-time loop on the twin, with a learner training",
    )
    parser.add_argument("--ticks", type=int, default=200, metavar="N", help="ticks to run")
    parser.add_argument(
        "--fast", action="store_true", help="fast clock: report ticks per second instead"
    )
    parser.add_argument("--map", default="training", metavar="M", help="twin map")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    from controller.commands._bench_loop_impl import bench_loop_command

    return bench_loop_command(args)
