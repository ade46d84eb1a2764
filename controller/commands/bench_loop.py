"""``nomad-learn bench loop``: how well the control loop keeps its 300 ms deadlines.

Real time (the default): the twin, driven through the same :class:`ControlLoop`,
:class:`RealClock` and sinks as ``nomad-learn run``, with an online learner (RL + GA on
wall following) choosing every turn and learning in the same process. Each tick's start
is compared with its deadline: p50, p99 and max lateness, missed ticks (deadlines skipped
because the loop was more than one period late), overruns, and the time the tick's own
work took.

``--fast``: the same loop on the fast clock (no sleeping), reported as ticks per second,
the figure to hold against ``nomad-learn bench sim``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
import time
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from controller.loop import ControlLoop, TickRecord

log = logging.getLogger("controller.bench_loop")


def register(subparsers: Any) -> None:
    """Add ``bench loop`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "loop",
        help="tick-start lateness of the real-time loop on the twin, with a learner training",
    )
    parser.add_argument(
        "--ticks",
        type=int,
        default=None,
        metavar="N",
        help="ticks to run (default 200 real time, 5000 with --fast)",
    )
    parser.add_argument(
        "--fast", action="store_true", help="fast clock: report ticks per second instead"
    )
    parser.add_argument("--map", default="training", metavar="M", help="twin map")
    parser.add_argument(
        "--task",
        default="wall-following",
        choices=("wall-following", "door-traversal"),
        help="learning task",
    )
    parser.add_argument("--method", default="rlga", choices=("rlga", "ttd"), help="learning method")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    from sim.errors import NomadLearnError

    ticks = args.ticks if args.ticks is not None else (5000 if args.fast else 200)
    if ticks < 1:
        raise NomadLearnError("--ticks must be at least 1")
    result = asyncio.run(
        bench_loop(
            ticks,
            fast=args.fast,
            map_name=args.map,
            task=args.task,
            method=args.method,
            seed=args.seed,
        )
    )
    if args.json:
        print(json.dumps(result))
    else:
        _print_text(result)
    return 0


class _Timing:
    """Tick-start hook and sink: when each tick began, and how long its work took."""

    def __init__(self) -> None:
        self.lateness_s: list[float] = []
        self.work_s: list[float] = []
        self._start = 0.0

    def on_tick_start(self, _loop: ControlLoop) -> None:
        self._start = time.perf_counter()

    def sink(self, record: TickRecord) -> None:
        self.work_s.append(time.perf_counter() - self._start)
        self.lateness_s.append(record.lateness_s)


async def bench_loop(
    ticks: int,
    *,
    fast: bool = False,
    map_name: str = "training",
    task: str = "wall-following",
    method: str = "rlga",
    seed: int = 0,
) -> dict[str, Any]:
    """Run the loop on the twin with an online learner; return the figures."""
    from controller.clock import Clock, FastClock, RealClock
    from controller.learner_api import make_learner
    from controller.loop import ControlLoop
    from drivers.sim import SimDriver
    from sim.maps import load_map

    map_spec = load_map(map_name)
    learner = make_learner(task, method, seed, map_spec)
    driver = SimDriver(map_spec, seed=seed)
    clock: Clock = FastClock() if fast else RealClock()
    timing = _Timing()
    load_before = os.getloadavg()
    loop = ControlLoop(
        driver,
        clock,
        learner,
        sinks=[timing.sink],
        on_tick_start=[timing.on_tick_start],
        max_ticks=ticks,
    )
    async with driver:
        t0 = time.perf_counter()
        stats = await loop.run()
        wall_s = time.perf_counter() - t0
    load_after = os.getloadavg()
    lateness_ms = np.asarray(timing.lateness_s) * 1000.0
    work_ms = np.asarray(timing.work_s) * 1000.0
    status = learner.status
    result: dict[str, Any] = {
        "clock": "fast" if fast else "real",
        "ticks": stats.ticks,
        "wall_s": round(wall_s, 3),
        "ticks_per_s": round(stats.ticks / wall_s, 1),
        "missed_ticks": stats.missed_ticks,
        "overruns": stats.overruns,
        "work_p50_ms": _pct(work_ms, 50),
        "work_p99_ms": _pct(work_ms, 99),
        "work_max_ms": round(float(work_ms.max()), 3),
        "learner": {
            "task": task,
            "method": method,
            "stage": status.stage,
            "ticks": status.ticks,
            "generation": status.generation,
            "relocations": stats.relocations,
        },
        "map": map_name,
        "seed": seed,
        "load_avg_1m": [round(load_before[0], 2), round(load_after[0], 2)],
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
    }
    if not fast:
        result.update(
            lateness_p50_ms=_pct(lateness_ms, 50),
            lateness_p99_ms=_pct(lateness_ms, 99),
            lateness_max_ms=round(float(lateness_ms.max()), 3),
        )
    return result


def _pct(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 3)


def _print_text(r: dict[str, Any]) -> None:
    if r["clock"] == "real":
        print(
            f"{r['ticks']} real-time ticks: lateness p50 {r['lateness_p50_ms']} ms, "
            f"p99 {r['lateness_p99_ms']} ms, max {r['lateness_max_ms']} ms; "
            f"{r['missed_ticks']} missed, {r['overruns']} overruns; "
            f"tick work p99 {r['work_p99_ms']} ms (load {r['load_avg_1m']})"
        )
    else:
        print(
            f"{r['ticks']} fast ticks in {r['wall_s']} s: {r['ticks_per_s']} ticks/s "
            f"(tick work p50 {r['work_p50_ms']} ms)"
        )
