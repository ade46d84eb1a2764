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
from collections.abc import Collection, Sequence
from importlib import metadata

from controller.cli.arguments import OneLineParser
from controller.cli.commands import SUMMARIES
from drivers.errors import NomadLearnError


def _version() -> str:
    try:
        return metadata.version("nomad-learn")
    except metadata.PackageNotFoundError:
        # Run from a source tree that was never installed: no metadata to read.
        return "unknown (not installed)"


def build_parser(commands: Collection[str] | None = None) -> argparse.ArgumentParser:
    """Build the argument parser: every subcommand registered in full, or only those in
    ``commands``, the others listed by name and help alone (a command's module brings
    its dependencies: ``nomad-learn --version`` need not load numba or MQTT)."""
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
    for name, summary in SUMMARIES.items():
        if commands is None or name in commands:
            importlib.import_module(f"controller.cli.commands.{name}").register(subparsers)
        else:
            subparsers.add_parser(name, help=summary)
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


def _named_command(argv: Sequence[str]) -> set[str]:
    """The command ``argv`` names: its first word that is not an option (the top level's
    options take no value); none for ``--help`` or ``--version`` alone."""
    words = [a for a in argv if not a.startswith("-")]
    return {words[0]} if words else set()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_named_command(argv))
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
