"""``nomad-learn bench sim``: ticks per second of the whole twin tick on one core.

One tick is what a fast training run does each 300 ms of robot time: observe (16 sonar
cones with noise, 20 bumpers, the pose), look the state up in the perception model and
the action in a policy table, then command the twin, which runs the physics of the tick.
A bumper contact relocates the robot to a map start, as a learner does after a failure.

The timed passes run the ticks bare, in several rounds: the machine is shared, so the
figure is the best round (as ``timeit`` does), with the mean over all rounds, the load
average and the rate per second of this process's CPU time beside it. A last,
instrumented pass times each part (microseconds per tick). Progress goes to stderr,
``--json`` prints one object.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.cli import arguments
from controller.perception.model import default_perception
from drivers.base import Pose
from drivers.errors import NomadLearnError
from sim._kernels import COMPILED
from sim.driver import SimDriver
from sim.maps import load_map
from sim.sonar import RAYS_PER_CONE
from sim.twin import SUBSTEPS

log = logging.getLogger("controller.bench_sim")

N_ACTIONS = 9


def register(subparsers: Any) -> None:
    """Add ``bench sim`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "sim", help="ticks per second of the twin: physics, sonar cones, observation, policy"
    )
    parser.add_argument(
        "--ticks", type=int, default=10000, metavar="N", help="ticks per round (default 10000)"
    )
    parser.add_argument("--rounds", type=int, default=5, metavar="R", help="timed rounds")
    parser.add_argument("--map", default="training", metavar="M", help="map name or file")
    parser.add_argument("--seed", type=arguments.seed, default=0, metavar="N", help="seed")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=handler)


def _lookup() -> tuple[Callable[[npt.NDArray[np.float64]], int], int, str]:
    """The state lookup to time: the shipped perception model, as every run uses it."""

    perception = default_perception()
    return perception.state, perception.n_states, "controller.perception.model.default_perception"


def handler(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    if args.ticks < 100:
        raise NomadLearnError(f"--ticks {args.ticks}: give at least 100 ticks")
    if args.rounds < 1:
        raise NomadLearnError(f"--rounds {args.rounds}: give at least 1")
    # Imported here, not at the top: the twin pulls in numba, and every CLI call would
    # pay for it at start-up.

    spec = load_map(args.map)
    rng = np.random.default_rng(args.seed)
    state_of, n_states, perception_name = _lookup()
    # A random greedy policy: one action per state.
    table = np.linspace(-40.0, 40.0, N_ACTIONS)[rng.integers(0, N_ACTIONS, size=n_states)]
    starts = [Pose.from_deg(*s) for s in spec.starts]

    def fresh() -> SimDriver:
        return SimDriver(spec, seed=args.seed)

    # Warm up: compiled kernels load, caches fill.
    drv = fresh()
    for _ in range(200):
        obs = drv.observe_sync()
        drv.command_sync(float(table[state_of(obs.sonar_m)]))

    log.info("timing %d rounds of %d ticks in map %r", args.rounds, args.ticks, spec.name)
    round_s: list[float] = []
    round_cpu_s: list[float] = []
    relocations = 0
    for _ in range(args.rounds):
        drv = fresh()
        relocations = 0
        c0 = time.process_time()
        t0 = time.perf_counter()
        for _ in range(args.ticks):
            obs = drv.observe_sync()
            action = float(table[state_of(obs.sonar_m)])
            if obs.bumped:
                drv.place_sync(starts[relocations % len(starts)])
                relocations += 1
            else:
                drv.command_sync(action)
        round_s.append(time.perf_counter() - t0)
        round_cpu_s.append(time.process_time() - c0)
    wall_s = min(round_s)

    parts = _parts(fresh(), state_of, table, starts, args.ticks)
    out = {
        "ticks_per_s": round(args.ticks / wall_s, 1),
        "us_per_tick": round(wall_s / args.ticks * 1e6, 2),
        "ticks_per_s_mean": round(args.ticks * len(round_s) / sum(round_s), 1),
        # CPU time of this process: what the tick costs on one core, even while other
        # processes share the machine (wall time then also counts their turns).
        "ticks_per_cpu_s": round(args.ticks / max(min(round_cpu_s), 1e-9), 1),
        "ticks": args.ticks,
        "rounds": args.rounds,
        "wall_s": round(sum(round_s), 4),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "map": spec.name,
        "walls": int(spec.walls.shape[0]),
        "substeps": SUBSTEPS,
        "rays_per_cone": RAYS_PER_CONE,
        "compiled_kernels": COMPILED,
        "policy_lookup": perception_name,
        "relocations": relocations,
        "detail_us": parts,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{out['ticks_per_s']:.0f} ticks/s ({out['us_per_tick']:.1f} us a tick) in map "
            f"{spec.name!r}; per part (us): " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items())
        )
    return 0


def _parts(
    drv: SimDriver,
    state_of: Callable[[npt.NDArray[np.float64]], int],
    table: npt.NDArray[np.float64],
    starts: list[Pose],
    ticks: int,
) -> dict[str, float]:
    """Microseconds per tick of each part, from an instrumented run of the same loop."""
    twin = drv.twin
    clock = time.perf_counter_ns
    acc = dict.fromkeys(
        ("observation", "policy_lookup", "physics", "sonar_cones", "sensors", "relocate"), 0
    )
    n_reloc = 0
    scratch = np.empty(16)
    for _ in range(ticks):
        a = clock()
        obs = drv.observe_sync()
        b = clock()
        action = float(table[state_of(obs.sonar_m)])
        c = clock()
        acc["observation"] += b - a
        acc["policy_lookup"] += c - b
        if obs.bumped:
            drv.place_sync(starts[n_reloc % len(starts)])
            n_reloc += 1
            acc["relocate"] += clock() - c
            continue
        twin.advance(action)
        d = clock()
        twin.cast_ranges(scratch)
        e = clock()
        twin.sense()
        f = clock()
        acc["physics"] += d - c
        acc["sonar_cones"] += e - d
        acc["sensors"] += f - e
    # "sensors" is the whole reading (cones, noise, quantisation, bumpers); the cones
    # alone are cast once more at the same pose to show their share.
    return {k: round(v / ticks / 1e3, 2) for k, v in acc.items()}
