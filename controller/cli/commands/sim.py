"""``nomad-learn sim``: the twin as a device, and rooms for it.

``sim serve-serial``: a virtual Nomad 200 on a pseudo-terminal. The virtual robot answers
the Nomad 200 serial protocol from the twin, so that ``nomad-learn run --driver nomad200
--port <path>`` exercises the whole serial path, byte for byte as on the robot. The pty's
path (or ``--link``) is the only line on stdout.

``sim rooms``: a world file of rooms drawn at random (:mod:`sim.random_rooms`), each kept
only where the hand-written wall follower meets the competence bar in it: rooms to learn
in, or to test a policy in, that no one chose.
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

import numpy as np

from controller.atomic_file import save_bytes_atomic
from controller.cli import arguments
from controller.cli.commands import SUMMARIES
from controller.runtime.evaluation import follower_drives
from drivers.errors import NomadLearnError
from sim.maps import MAX_ROOMS, MapError, load_map, parse_map
from sim.random_rooms import random_room, random_world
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
    rooms = sim_sub.add_parser(
        "rooms",
        help="write a world of random rooms the hand-written follower can follow",
        description=(
            "Draw rooms at random (a rectangle with recesses, bumps, fins, cut corners and "
            "boxes), drive the hand-written wall follower in each, and write a world file of "
            "those where it meets the competence bar (no contact, 95 % clean ticks in 10 "
            "minutes) in enough drives. Use it as --map to learn in, or its rooms as "
            "--test-maps."
        ),
    )
    rooms.add_argument("--out", required=True, metavar="FILE", help="world file to write")
    rooms.add_argument(
        "--seed", type=arguments.seed, default=0, metavar="N", help="seed of the draw"
    )
    rooms.add_argument(
        "--rooms",
        type=arguments.positive_int,
        default=12,
        metavar="N",
        help=f"rooms to keep, 1 to {MAX_ROOMS} (default: 12)",
    )
    rooms.add_argument(
        "--drives",
        type=arguments.non_negative_int,
        default=5,
        metavar="D",
        help="follower drives per room (0: keep every room drawn) (default: 5)",
    )
    rooms.add_argument(
        "--meet",
        type=arguments.non_negative_int,
        default=4,
        metavar="K",
        help="keep a room where the follower meets the bar in K of its D drives (default: 4)",
    )
    rooms.add_argument(
        "--draws",
        type=arguments.positive_int,
        default=200,
        metavar="M",
        help="give up after drawing this many rooms (default: 200)",
    )
    rooms.set_defaults(func=rooms_handler)


def handler(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; returns the exit code."""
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


def rooms_handler(args: argparse.Namespace) -> int:
    """Draw, check and write the rooms; 2 when the draws run out first."""
    out = arguments.check_output_file(args.out, "--out")
    if args.rooms > MAX_ROOMS:
        raise SimCommandError(f"--rooms {args.rooms}: a world holds 1 to {MAX_ROOMS} rooms")
    if args.meet > args.drives:
        raise SimCommandError(f"--meet {args.meet}: must lie within 0..--drives ({args.drives})")
    if args.draws < args.rooms:
        raise SimCommandError(f"--draws {args.draws}: fewer than the {args.rooms} rooms wanted")
    name = f"random-rooms-{args.seed}"
    rng = np.random.default_rng(args.seed)
    kept: list[dict[str, Any]] = []
    # Each contact of a drive is the loop's warning; here only the counts are wanted.
    runtime_log = logging.getLogger("controller.runtime")
    level = runtime_log.level
    runtime_log.setLevel(logging.ERROR)
    try:
        for i in range(args.draws):
            if len(kept) == args.rooms:
                break
            room = random_room(rng, f"{name}-{i}")
            try:
                spec = parse_map(room, room["name"])
            except MapError as exc:
                # Not expected of the drawing rules; a room that breaks them is not kept.
                log.warning("%s: left out: %s", room["name"], exc)
                continue
            met = follower_drives(spec, args.drives)["meeting_bar"] if args.drives else 0
            keep = met >= args.meet
            print(
                f"{room['name']}: {len(room['walls'])} walls, {len(room['starts'])} starts; "
                f"the follower meets the bar in {met} of {args.drives} drives"
                + (": kept" if keep else ""),
                flush=True,
            )
            if keep:
                kept.append(room)
    finally:
        runtime_log.setLevel(level)
    if len(kept) < args.rooms:
        print(
            f"nomad-learn: {len(kept)} of {args.rooms} rooms kept in {args.draws} draws; "
            "nothing written (give more --draws, or a lower --meet)",
            file=sys.stderr,
        )
        return 2
    data, world = random_world(name, kept)
    save_bytes_atomic(out, (json.dumps(data) + "\n").encode())
    print(
        f"wrote {out}: world {world.name!r}, {len(kept)} rooms, {len(world.walls)} walls, "
        f"{len(world.starts)} starts"
    )
    return 0
