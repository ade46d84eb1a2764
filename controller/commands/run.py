"""``nomad-learn run``: drive a body (twin or Nomad 200) with a policy, or learn online."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    """Add ``run`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "run",
        help="run a policy or learn online on the twin or a Nomad 200",
        description=(
            "Run the 300 ms control loop on a body. Settings come from --config (TOML), "
            "flags override them; MQTT_USERNAME / MQTT_PASSWORD override the broker login."
        ),
    )
    parser.add_argument("--config", metavar="FILE", help="robot config (TOML)")
    parser.add_argument("--driver", choices=("sim", "nomad200"), help="which body to drive")
    parser.add_argument("--port", metavar="DEV", help="serial device of the Nomad 200")
    parser.add_argument("--baud", type=int, metavar="B", help="serial baud rate")
    parser.add_argument("--map", metavar="M", help="twin map: a built-in name or a JSON path")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--policy", metavar="FILE", help="run this policy file")
    what.add_argument("--learn", action="store_true", help="learn online (needs --task)")
    parser.add_argument("--task", choices=("wall-following", "door-traversal"))
    parser.add_argument("--method", choices=("rlga", "ttd"), help="learning method")
    parser.add_argument("--out", metavar="DIR", help="where --learn writes checkpoints")
    parser.add_argument("--ticks", type=int, metavar="N", help="end after N ticks")
    parser.add_argument(
        "--fast", action="store_true", help="no sleeping between ticks (twin only)"
    )
    parser.add_argument("--mqtt", metavar="URL", help="broker, e.g. mqtts://host:8883")
    parser.add_argument("--robot-id", metavar="ID", help="robot id used in MQTT topics")
    parser.add_argument(
        "--trust", metavar="FILE", nargs="+", help="public keys trusted to sign deployments"
    )
    parser.add_argument("--seed", type=int, metavar="N", help="seed of every random choice")
    parser.add_argument("--json", action="store_true", help="print a summary as JSON")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the loop as configured; returns the exit code."""
    from controller.commands._run_impl import run_command

    return run_command(args)
