"""The rules for the CLI's numbers and output paths: one implementation each.

The number rules are argparse ``type=`` functions, so a bad value stops the command
while it is parsed, before any work, with one line naming the flag. The path rules are
checked by each command before its first piece of work, so that a long training run or
drive never ends in a file that cannot be written.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any, NoReturn

from drivers.base import TICK_S
from drivers.errors import NomadLearnError
from sim.plot import check_plot_path

# The largest seed, the bound a config file's [sim] seed has too.
MAX_SEED = 2**63 - 1
# One tick is the least robot time a drive or a cap can mean.
MIN_MINUTES = TICK_S / 60.0
# About two years of robot time: far beyond any run, and small enough that the tick
# count it implies stays an exact integer.
MAX_MINUTES = 1_000_000.0


class OutputPathError(NomadLearnError):
    """An output path the command could not write."""


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends an option's line with its default, where it has one worth saying.

    argparse's own ``ArgumentDefaultsHelpFormatter`` also says ``(default: None)`` of every
    option that has none, and repeats defaults a help text already gives.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or action.option_strings == []
        ):
            return text
        return f"{text} (default: %(default)s)"


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr, as typed errors are, and
    whose ``--help`` shows every option's default."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        """Print ``<prog>: error: <message>`` and exit with code 2."""
        # The usage block argparse prints by default buries the one line that says what
        # is wrong; `--help` still shows it.
        self.exit(2, f"{self.prog}: error: {message}\n")


def _whole(text: str, low: int, high: int | None, what: str) -> int:
    """``text`` as a whole number in ``low..high``; otherwise one message: expected ``what``."""
    try:
        value = int(text)
    except ValueError:
        value = low - 1  # not a whole number: the one message below says what is
    if value < low or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def robot_minutes(text: str) -> float:
    """Robot minutes: finite, at least one tick (0.005) and at most 1,000,000."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan  # not a number: the one message below says what is
    if not (math.isfinite(value) and MIN_MINUTES <= value <= MAX_MINUTES):
        raise argparse.ArgumentTypeError(
            f"expected robot minutes from {MIN_MINUTES:g} (one tick) to {MAX_MINUTES:.0f}, "
            f"got {text!r}"
        )
    return value


def seed(text: str) -> int:
    """A seed: a whole number from 0 to 2**63 - 1."""
    return _whole(text, 0, MAX_SEED, "a seed, a whole number from 0 to 2**63-1")


def positive_int(text: str) -> int:
    """A count of at least 1."""
    return _whole(text, 1, None, "a whole number of at least 1")


def non_negative_int(text: str) -> int:
    """A count of 0 or more."""
    return _whole(text, 0, None, "a whole number of 0 or more")


def _creatable(path: Path, flag: str) -> None:
    """Raise unless the folders above ``path`` exist or can be made."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputPathError(f"{flag} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{flag} {path}: cannot write in {parent} (permission denied)")


def check_output_file(path: str | Path, flag: str) -> Path:
    """``path`` as a file the command can write: not a folder, its folder creatable.

    Raises:
        OutputPathError: naming ``flag`` and what is in the way.
    """
    out = Path(path)
    if out.is_dir():
        raise OutputPathError(f"{flag} {out} is a folder; give a file name")
    _creatable(out, flag)
    if out.exists() and not os.access(out, os.W_OK):
        raise OutputPathError(f"{flag} {out}: cannot overwrite it (permission denied)")
    return out


def check_output_dir(path: str | Path, flag: str) -> Path:
    """``path`` as a folder the command can write in: a folder or creatable as one.

    Raises:
        OutputPathError: naming ``flag`` and what is in the way.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OutputPathError(f"{flag} {out} is a file; give a folder for the run")
    if out.is_dir():
        if not os.access(out, os.W_OK | os.X_OK):
            raise OutputPathError(f"{flag} {out}: cannot write in it (permission denied)")
        return out
    _creatable(out, flag)
    return out


def check_plot_file(path: str | Path, flag: str) -> Path:
    """``path`` as a figure the command can write: a file path
    :func:`check_output_file` accepts, of a file type matplotlib writes.

    Raises:
        OutputPathError: naming ``flag`` and what is in the way.
        sim.plot.PlotError: naming ``flag`` and the extensions allowed.
    """
    return check_plot_path(check_output_file(path, flag), flag)


__all__ = [
    "MAX_MINUTES",
    "MAX_SEED",
    "MIN_MINUTES",
    "OneLineParser",
    "OutputPathError",
    "check_output_dir",
    "check_output_file",
    "check_plot_file",
    "non_negative_int",
    "positive_int",
    "robot_minutes",
    "seed",
]
