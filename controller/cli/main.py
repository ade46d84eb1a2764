"""The ``nomad-learn`` entry point: one argparse tree, one module per subcommand.

Each module in :mod:`controller.cli.commands` exposes ``register(subparsers)`` which adds
its parser and sets ``func`` to a callable taking the parsed namespace and returning
an exit code. Typed errors become one line on stderr and exit code 2; nothing a user
can cause by bad input ends in a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from importlib import metadata

from controller.cli.arguments import OneLineParser
from drivers.errors import NomadLearnError

# Order is the order of `nomad-learn --help`.
COMMAND_MODULES = (
    "train",
    "evaluate",
    "bench",
    "perception",
    "run",
    "sim",
    "deploy",
    "monitor",
    "keygen",
)


def _version() -> str:
    try:
        return metadata.version("nomad-learn")
    except metadata.PackageNotFoundError:
        # Run from a source tree that was never installed: no metadata to read.
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser (every subcommand registered)."""
    # Every subparser takes its parent's class, so every usage error is one line.
    parser = OneLineParser(
        prog="nomad-learn",
        description="Learn and run Nomad 200 behaviours (wall following, door traversal).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--version", action="version", version=f"nomad-learn {_version()}", help="the version"
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"controller.cli.commands.{name}").register(subparsers)
    _describe(parser)
    return parser


def _describe(parser: argparse.ArgumentParser) -> None:
    """Give every subcommand without a description its one-line help as one, so that
    ``nomad-learn CMD --help`` starts by saying what CMD does."""
    for action in parser._subparsers._group_actions if parser._subparsers else ():
        if not isinstance(action, argparse._SubParsersAction):
            continue
        helps = {a.dest: a.help for a in action._choices_actions}
        for name, sub in action.choices.items():
            if sub.description is None and helps.get(name):
                sub.description = str(helps[name])[0].upper() + str(helps[name])[1:] + "."
            _describe(sub)


def _command_name(args: argparse.Namespace) -> str:
    """``bench learning`` for a nested command (its subparsers' dest is the command's
    name), ``train`` otherwise: the name a message starts with, as argparse's do."""
    sub = getattr(args, args.command, None)
    return f"{args.command} {sub}" if isinstance(sub, str) else str(args.command)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    command = _command_name(args)
    try:
        return int(args.func(args))
    except NomadLearnError as exc:
        print(f"nomad-learn {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"nomad-learn {command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
