"""``nomad-learn sim serve-serial``: a virtual Nomad 200 on a pseudo-terminal.

The virtual robot answers the Nomad 200 serial protocol from the twin, so that
``nomad-learn run --driver nomad200 --port <path>`` exercises the whole serial path,
byte for byte as on the robot. The pty's path (or ``--link``) is the only line on stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import statistics
import sys
from pathlib import Path
from typing import Any

from controller.cli import arguments
from controller.cli.commands import SUMMARIES
from drivers.errors import NomadLearnError
from sim.maps import load_map
from sim.twin import Twin
from sim.virtual_nomad200 import VirtualNomad200, open_pty

log = logging.getLogger(__name__)


class SimCommandError(NomadLearnError):
    """Bad arguments to ``nomad-learn sim``."""


def register(subparsers: Any) -> None:
    """Add ``sim`` and its subcommands to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser("sim", help=SUMMARIES["sim"])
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
    serve.add_argument(
        "--seed", type=arguments.seed, default=0, metavar="N", help="seed of the twin's noise"
    )
    serve.add_argument(
        "--start", type=int, default=0, metavar="K", help="index of the map's start pose"
    )
    serve.add_argument(
        "--scout",
        action="store_true",
        help="behave as a Scout/N150: refuse ct, fixed mask, bumper bytes LSB first",
    )
    serve.add_argument(
        "--link",
        metavar="PATH",
        help="also make PATH a symbolic link to the pty (a stable name, as /dev/serial/by-id/)",
    )
    serve.add_argument(
        "--record",
        metavar="FILE",
        help=(
            "on exit, write every motion command received (turn deg/s, null = stop) as "
            "JSON, in the format of `run --record`; the first null is the host's st at connect"
        ),
    )
    serve.add_argument(
        "--no-noise", action="store_true", help="noise-free sonars (deterministic replies)"
    )
    serve.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; returns the exit code."""
    import numpy as np

    map_spec = load_map(args.map)
    if not 0 <= args.start < len(map_spec.starts):
        raise SimCommandError(
            f"--start {args.start}: map {map_spec.name!r} has {len(map_spec.starts)} start poses"
        )
    twin = Twin(map_spec, np.random.default_rng(args.seed), noise=not args.no_noise)
    x, y, heading_deg = map_spec.starts[args.start]
    twin.place(x, y, math.radians(heading_deg))
    robot = VirtualNomad200(twin, scout=args.scout)
    robot.track_wall = args.record is not None
    master_fd, slave_fd, slave_path = open_pty()
    link = Path(args.link) if args.link else None
    if link is not None:
        if link.is_symlink():
            link.unlink()
        elif link.exists():
            raise SimCommandError(f"--link {link}: exists and is not a symbolic link")
        link.symlink_to(slave_path)
    print(link if link is not None else slave_path, flush=True)
    log.info(
        "virtual Nomad 200 on %s (map %s, start %d, seed %d)%s",
        slave_path,
        map_spec.name,
        args.start,
        args.seed,
        f", linked from {link}" if link else "",
    )

    def _terminate(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    try:
        robot.serve_fd(master_fd)
    except KeyboardInterrupt:
        pass
    finally:
        robot.close()
        os.close(master_fd)
        os.close(slave_fd)
        if link is not None and link.is_symlink():
            link.unlink()
    steps = sum(c is not None for c in robot.commands)
    summary = (
        f"virtual Nomad 200 served {robot.requests} requests, "
        f"ignored {robot.bad_packets} bad packets; drove {steps} ticks, "
        f"{twin.collisions} collisions, {robot.watchdog_stops} conf_tm stops"
    )
    walls = [d for d in robot.true_wall_m if math.isfinite(d)]
    if walls:
        summary += (
            f"; true right-wall distance min {min(walls):.3f} m, "
            f"median {statistics.median(walls):.3f} m, max {max(walls):.3f} m"
        )
    print(summary, file=sys.stderr)
    if args.record:
        Path(args.record).write_text(json.dumps(robot.commands))
    return 0
