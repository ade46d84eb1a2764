"""``nomad-learn perception check|fit``: can the states hold a wall follower?"""

from __future__ import annotations

import argparse
from typing import Any

from controller.cli import arguments
from controller.cli.commands import SUMMARIES
from controller.names import TASKS, Task
from controller.perception.check import check_command, fit_command
from controller.perception.model import SONAR_GROUPS


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not a probability in [0, 1]")
    return value


def _map_side(text: str) -> int:
    value = int(text)
    if not 2 <= value <= 32:
        raise argparse.ArgumentTypeError(f"{text} units a side: expected 2 to 32")
    return value


def _state_grid(text: str) -> tuple[int, int]:
    rows, sep, cols = text.partition("x")
    if not sep or not rows.isdigit() or not cols.isdigit() or int(rows) < 2 or int(cols) < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: expected ROWSxCOLS such as 20x11")
    return int(rows), int(cols)


def register(subparsers: Any) -> None:
    """Add ``perception`` and its subcommands."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "perception", help=SUMMARIES["perception"]
    )
    sub = parser.add_subparsers(dest="perception", required=True, metavar="ACTION")
    check = sub.add_parser(
        "check",
        help="project a hand-written wall follower onto the states and run that table",
    )
    check.add_argument("--model", default=None, metavar="FILE", help="perception model file")
    check.add_argument("--ticks", type=int, default=6000, metavar="N", help="ticks per map")
    check.add_argument("--seed", type=arguments.seed, default=0, metavar="N", help="seed")
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.set_defaults(func=check_handler)
    fit = sub.add_parser("fit", help="gather scans in the training map (or --map) and fit the maps")
    fit.add_argument("--out", required=True, metavar="FILE", help="model file to write")
    fit.add_argument("--seed", type=arguments.seed, default=0, metavar="N", help="seed")
    fit.add_argument("--ticks", type=int, default=30000, metavar="N", help="scans to gather")
    fit.add_argument("--layers", type=int, choices=(1, 2), default=2, help="Kohonen layers")
    fit.add_argument(
        "--disturb",
        type=_probability,
        default=0.25,
        metavar="P",
        help="chance a tick that the gathering driver holds a random turn for a while",
    )
    fit.add_argument(
        "--l1-units",
        type=_map_side,
        default=8,
        metavar="N",
        help="each layer-1 map is N x N units",
    )
    fit.add_argument(
        "--task",
        choices=TASKS,
        default=Task.WALL_FOLLOWING,
        help="whose training map the scans come from",
    )
    fit.add_argument(
        "--map",
        default=None,
        metavar="M",
        help="wall following: gather the scans in this map (built-in name or file) "
        "instead of the task's training map",
    )
    fit.add_argument(
        "--groups",
        choices=tuple(SONAR_GROUPS),
        default="front-right",
        help="layer 1's sonar groups: the front and the right (the paper's), or the left as well",
    )
    fit.add_argument(
        "--state-grid",
        type=_state_grid,
        default=(20, 11),
        metavar="RxC",
        help="the state map's grid: R x C states (default 20x11, the paper's 220)",
    )
    fit.add_argument("--json", action="store_true", help="print one JSON object")
    fit.set_defaults(func=fit_handler)


def check_handler(args: argparse.Namespace) -> int:
    """Run the perception gate."""

    return check_command(args)


def fit_handler(args: argparse.Namespace) -> int:
    """Fit a perception model."""
    # Before the fit: minutes of scans must not end in a file that cannot be written.
    arguments.check_output_file(args.out, "--out")
    return fit_command(args)
