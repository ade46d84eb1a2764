"""``nomad-learn sim serve-serial``: a virtual Nomad 200 on a pseudo-terminal.

The virtual robot answers the Nomad 200 serial protocol from the twin, so that
``nomad-learn run --driver nomad200 --port <path>`` exercises the whole serial path,
byte for byte as on the robot. The pty's path is the only line on stdout.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Any

from sim.errors import NomadLearnError

log = logging.getLogger(__name__)


class SimCommandError(NomadLearnError):
    """Bad arguments to ``nomad-learn sim``."""


def register(subparsers: Any) -> None:
    """Add ``sim`` and its subcommands to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "sim", help="the twin as a device: a virtual Nomad 200 on a serial line"
    )
    sim_sub = parser.add_subparsers(dest="sim", required=True, metavar="SIM")
    serve = sim_sub.add_parser(
        "serve-serial",
        help="open a pty, print its path, answer the Nomad 200 protocol from the twin",
        description=(
            "Open a pseudo-terminal and serve a virtual Nomad 200 on it until killed. "
            "The slave path is printed on stdout (one line); connect with "
            "`nomad-learn run --driver nomad200 --port PATH`."
        ),
    )
    serve.add_argument(
        "--map", default="training", metavar="M", help="twin map: a built-in name or a JSON path"
    )
    serve.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the twin's noise")
    serve.add_argument(
        "--start", type=int, default=0, metavar="K", help="index of the map's start pose"
    )
    serve.add_argument(
        "--scout",
        action="store_true",
        help="behave as a Scout/N150: refuse ct, fixed mask, bumper bytes LSB first",
    )
    serve.add_argument(
        "--no-noise", action="store_true", help="noise-free sonars (deterministic replies)"
    )
    serve.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; returns the exit code."""
    import numpy as np
    from drivers.nomad200.virtual_robot import VirtualNomad200, open_pty
    from sim.twin import Twin

    from sim.maps import load_map

    map_spec = load_map(args.map)
    if not 0 <= args.start < len(map_spec.starts):
        raise SimCommandError(
            f"--start {args.start}: map {map_spec.name!r} has {len(map_spec.starts)} start poses"
        )
    twin = Twin(map_spec, np.random.default_rng(args.seed), noise=not args.no_noise)
    x, y, heading_deg = map_spec.starts[args.start]
    twin.place(x, y, np.radians(heading_deg))
    master_fd, slave_path = open_pty()
    robot = VirtualNomad200(twin, scout=args.scout)
    print(slave_path, flush=True)
    log.info("virtual Nomad 200 on %s (map %s, seed %d)", slave_path, map_spec.name, args.seed)

    def _terminate(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    try:
        robot.serve_fd(master_fd)
    except KeyboardInterrupt:
        pass
    finally:
        robot.close()
    print(
        f"virtual Nomad 200 served {robot.requests} requests, {robot.bad_packets} bad packets",
        file=sys.stderr,
    )
    return 0
