"""``nomad-learn evaluate``: run a policy file greedily in a map and score it."""

from __future__ import annotations

import argparse
from typing import Any

from controller.runtime.training import evaluate_command


def register(subparsers: Any) -> None:
    """Add ``evaluate`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "evaluate", help="score a policy file in a map (clean ticks, failures, collisions)"
    )
    parser.add_argument("--policy", required=True, metavar="FILE", help="policy file")
    parser.add_argument("--map", default=None, metavar="M", help="map (default: test map)")
    parser.add_argument("--minutes", type=float, default=10.0, metavar="M", help="robot time")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed")
    parser.add_argument("--plot", default=None, metavar="PNG", help="draw the trajectory")
    parser.add_argument(
        "--guard",
        action="store_true",
        help="pass every turn through the sonar collision guard, as a robot running a "
        "policy does (default: the policy alone)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Evaluate and print the figures."""

    return evaluate_command(args)
