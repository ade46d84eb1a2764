"""``nomad-learn bench learning``: the paper's table, measured over seeds."""

from __future__ import annotations

import argparse
from typing import Any

from controller.cli.bench_flags import add_bench_flags
from controller.cli.learning_bench import bench_learning_command


def register(subparsers: Any) -> None:
    """Add ``bench learning`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "learning", help="learning time over seeds per method, and test-map scores"
    )
    add_bench_flags(parser, default_methods="rlga,ttd")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""

    return bench_learning_command(args)
