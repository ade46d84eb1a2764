"""``nomad-learn bench sim|learning|sweep|loop|deploy``: every performance figure is from here."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from controller.cli.commands import SUMMARIES

BENCH_MODULES = ("bench_sim", "bench_learning", "bench_sweep", "bench_loop", "bench_deploy")


def register(subparsers: Any) -> None:
    """Add ``bench`` and its subcommands."""
    parser: argparse.ArgumentParser = subparsers.add_parser("bench", help=SUMMARIES["bench"])
    bench_sub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name in BENCH_MODULES:
        importlib.import_module(f"controller.cli.commands.{name}").register(bench_sub)
