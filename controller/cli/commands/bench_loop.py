"""``nomad-learn bench loop``: how well the control loop keeps its 300 ms deadlines.

Real time (the default): the twin, driven through the same :class:`ControlLoop`,
:class:`RealClock` and sinks as ``nomad-learn run``, with an online learner (RL + GA on
wall following) choosing every turn and learning in the same process. Each tick's start
is compared with its deadline: p50, p99 and max lateness, missed ticks (deadlines skipped
because the loop was more than one period late), overruns, and the time the tick's own
work took.

``--fast``: the same loop on the fast clock (no sleeping), reported as ticks per second,
the figure to hold against ``nomad-learn bench sim``.

``--view``: the real-time loop in rounds that alternate without and with the live view
(the Foxglove server on a free loopback port, and a recording to a temporary MCAP file,
so that every channel has a taker and every message is built each tick): the lateness
of both, side by side, from one run on one machine load.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.cli import arguments
from controller.learning.api import Decision, Relocate
from controller.learning.methods import make_learner
from controller.names import ONLINE_METHODS, TASKS, Method, Task
from controller.observe.session import Address, ObserveSession
from controller.perception.model import default_perception
from controller.runtime.brain import Brain, LearnerBrain, PolicyBrain
from controller.runtime.clock import Clock, FastClock, RealClock
from controller.runtime.guard import CollisionGuard
from controller.runtime.loop import (
    ControlLoop,
    TickRecord,
    freeze_startup_objects,
    prefer_the_loop_thread,
)
from controller.runtime.step import TickStep
from controller.runtime.training import drive
from controller.runtime.wall_search import WallSearch
from controller.tasks import ACTIONS_DEG_S
from drivers.base import Pose
from drivers.errors import NomadLearnError
from sim.driver import SimDriver
from sim.maps import load_map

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
        default=Task.WALL_FOLLOWING,
        choices=TASKS,
        help="learning task",
    )
    parser.add_argument(
        "--method", default=Method.RLGA, choices=ONLINE_METHODS, help="learning method"
    )
    parser.add_argument(
        "--brain",
        choices=("learner", "policy", "table"),
        help="learner: an online learner acting and learning (default in real time); "
        "policy: a state-lookup policy with the lost-wall search and the collision guard, "
        "the tick of a robot running a policy (default with --fast); table: bench sim's "
        "tick to the letter (a contact relocates, no guard)",
    )
    parser.add_argument(
        "--background",
        action="store_true",
        help="also train a second learner flat out in a worker thread of the same process",
    )
    parser.add_argument(
        "--view",
        action="store_true",
        help="real time: alternate rounds without and with the live view and recording, "
        "and report the lateness of both",
    )
    parser.add_argument(
        "--rounds",
        type=arguments.positive_int,
        default=4,
        metavar="N",
        help="--view: rounds of each kind, alternating",
    )
    parser.add_argument("--seed", type=arguments.seed, default=0, metavar="N", help="seed")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""

    ticks = args.ticks if args.ticks is not None else (5000 if args.fast else 200)
    if ticks < 1:
        raise NomadLearnError("--ticks must be at least 1")
    brain = args.brain or ("policy" if args.fast else "learner")
    if args.view:
        if args.fast:
            raise NomadLearnError("--view measures the real-time loop: leave out --fast")
        ticks = args.ticks if args.ticks is not None else 400
        view = asyncio.run(
            view_comparison(
                ticks,
                rounds=args.rounds,
                map_name=args.map,
                task=args.task,
                method=args.method,
                seed=args.seed,
            )
        )
        if args.json:
            print(json.dumps(view))
        else:
            for kind in ("view_off", "view_on"):
                r = view[kind]
                print(
                    f"{kind.replace('_', ' ')}: {r['ticks']} real-time ticks, lateness p50 "
                    f"{r['lateness_p50_ms']} ms, p99 {r['lateness_p99_ms']} ms, max "
                    f"{r['lateness_max_ms']} ms (median of the rounds' p99s "
                    f"{r['round_lateness_p99_median_ms']} ms); "
                    f"tick work p99 {r['work_p99_ms']} ms; "
                    f"{r['overruns']} overruns"
                )
        return 0
    result = asyncio.run(
        bench_loop(
            ticks,
            fast=args.fast,
            map_name=args.map,
            task=args.task,
            method=args.method,
            seed=args.seed,
            brain=brain,
            background=args.background,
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


async def interleaved_comparison(
    map_spec: Any, seed: int, ticks_per_round: int, rounds: int = 10, brain: str = "table"
) -> dict[str, Any]:
    """The loop against ``bench sim``'s bare tick, in alternating rounds.

    On a shared machine the load changes from one second to the next, so two commands
    run one after the other measure the neighbours as much as the code. Here each round
    runs ``bench sim``'s timed loop (observe, look up, command or place, synchronously)
    and then the same work through :class:`ControlLoop` on the fast clock; the best
    round of each is the figure, and their ratio is the loop's share.
    """

    def bare() -> float:
        drv = SimDriver(map_spec, seed=seed)
        policy = TablePolicy(map_spec, np.random.default_rng(seed))
        relocations = 0
        t0 = time.perf_counter()
        for _ in range(ticks_per_round):
            obs = drv.observe_sync()
            if obs.bumped:
                relocations += 1
                drv.place_sync(policy.starts[relocations % len(policy.starts)])
            else:
                drv.command_sync(policy.decide(obs))
        return time.perf_counter() - t0

    async def looped() -> float:
        drv = SimDriver(map_spec, seed=seed)
        chosen, step = _brain(brain, map_spec, seed)
        loop = ControlLoop(drv, FastClock(), chosen, max_ticks=ticks_per_round, step=step)
        t0 = time.perf_counter()
        await loop.run()
        return time.perf_counter() - t0

    bare_s, loop_s = [], []
    for r in range(rounds):
        # Alternate which goes first, so a load that rises or falls favours neither.
        if r % 2:
            loop_s.append(await looped())
            bare_s.append(bare())
        else:
            bare_s.append(bare())
            loop_s.append(await looped())
    ratios = [b / lp for b, lp in zip(bare_s, loop_s, strict=True)]
    return {
        "rounds": rounds,
        "ticks_per_round": ticks_per_round,
        "bench_sim_ticks_per_s": round(ticks_per_round / min(bare_s), 1),
        "loop_ticks_per_s": round(ticks_per_round / min(loop_s), 1),
        # Per round, the loop's ticks/s over bench sim's; the median of the rounds.
        "loop_vs_bench_sim": round(float(np.median(ratios)), 3),
    }


class _BackgroundTrainer:
    """A second learner training on its own twin, flat out, in a worker thread."""

    def __init__(self, task: str, method: str, seed: int, map_spec: Any) -> None:
        self.learner = make_learner(task, method, seed, map_spec)
        self.driver = SimDriver(map_spec, seed=seed)
        self.ticks = 0
        self._stop = threading.Event()
        self._task: asyncio.Future[None] | None = None

    def start(self) -> None:
        self._task = asyncio.ensure_future(asyncio.to_thread(self._train))

    async def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            await self._task

    def _train(self) -> None:
        # The loop learning runs through, on the fast clock, in this thread's own event loop.
        drive(
            self.driver,
            self.learner,
            sinks=[self._count],
            stop_when=lambda _loop: self._stop.is_set(),
        )

    def _count(self, _record: TickRecord) -> None:
        self.ticks += 1


class TablePolicy:
    """``bench sim``'s brain as a policy: the shipped perception model's state and a
    random action per state (what a learnt policy's tick costs)."""

    policy_id = "bench-table"

    def __init__(self, map_spec: Any, rng: np.random.Generator) -> None:
        self._state_of = default_perception().state
        self._table = np.linspace(-40.0, 40.0, 9)[rng.integers(0, 9, size=1024)]
        self.starts = [Pose.from_deg(*s) for s in map_spec.starts]
        self.last_state: int | None = None

    def decide(self, obs: Any) -> float:
        """The table's turn."""
        state = self._state_of(obs.sonar_m)
        self.last_state = state
        return float(self._table[state])


class TableLearner(TablePolicy):
    """``bench sim``'s tick to the letter, as a learner-shaped brain: the table's turn,
    and a relocation to the next map start on a bumper contact (as a learner's episode
    ends), so the loop does what ``bench sim`` does and nothing else."""

    def __init__(self, map_spec: Any, rng: np.random.Generator) -> None:
        super().__init__(map_spec, rng)
        self._relocations = 0

    def act(self, obs: Any) -> Decision:
        """The table's turn, or a relocation after a contact."""
        if obs.bumped:
            self._relocations += 1
            return Relocate(self.starts[self._relocations % len(self.starts)])
        return self.decide(obs)

    @property
    def status(self) -> None:
        """No learner status."""
        return None

    def note_retrace_ticks(self, n: int) -> None:
        """No robot time to keep."""


def _brain(kind: str, map_spec: Any, seed: int) -> tuple[Brain, TickStep | None]:
    """A table brain of ``kind`` and its tick: ``table`` is ``bench sim``'s tick
    (a contact relocates, no guard), ``policy`` the tick of a robot running a
    wall-following policy (bumper stop, back-off, the lost-wall search, the collision
    guard); None: the loop's default tick."""
    rng = np.random.default_rng(seed)
    if kind == "table":
        return LearnerBrain(TableLearner(map_spec, rng)), None
    step = TickStep(
        can_place=True,
        guard=CollisionGuard(ACTIONS_DEG_S, wall_side="right"),
        search=WallSearch(),
    )
    return PolicyBrain(TablePolicy(map_spec, rng)), step


async def bench_loop(
    ticks: int,
    *,
    fast: bool = False,
    map_name: str = "training",
    task: str = Task.WALL_FOLLOWING,
    method: str = Method.RLGA,
    seed: int = 0,
    brain: str = "learner",
    background: bool = False,
) -> dict[str, Any]:
    """Run the loop on the twin; return the figures.

    ``brain`` is ``"learner"`` (an online learner, acting and learning each tick) or
    ``"table"`` (:class:`TablePolicy`, the per-tick work ``bench sim`` times, run as a
    robot runs a policy: its turns pass the collision guard).
    ``background`` trains a second learner on its own twin in a worker thread meanwhile,
    so the loop also competes with it for the interpreter.
    """

    map_spec = load_map(map_name)
    learner: Any = None
    step: TickStep | None = None
    if brain == "learner":
        learner = make_learner(task, method, seed, map_spec)
        chosen: Any = learner
    else:
        chosen, step = _brain(brain, map_spec, seed)
    driver = SimDriver(map_spec, seed=seed)
    clock: Clock = FastClock() if fast else RealClock()
    timing = _Timing()
    load_before = os.getloadavg()
    # The fast figure is throughput alone: no per-tick timing to weigh it down.
    loop = ControlLoop(
        driver,
        clock,
        chosen,
        sinks=[] if fast else [timing.sink],
        on_tick_start=[] if fast else [timing.on_tick_start],
        max_ticks=ticks,
        step=step,
    )
    # Warm up on a throwaway twin first, as bench sim does: the compiled sonar kernels
    # load on first use, and that is not the loop's cost.
    warm = SimDriver(map_spec, seed=seed)
    async with warm:
        warm_brain, warm_step = _brain("policy", map_spec, seed)
        await ControlLoop(warm, FastClock(), warm_brain, max_ticks=200, step=warm_step).run()
    if not fast:
        prefer_the_loop_thread()
    freeze_startup_objects()
    trainer = _BackgroundTrainer(task, method, seed + 1, map_spec) if background else None
    async with driver:
        if trainer is not None:
            trainer.start()
        t0 = time.perf_counter()
        try:
            stats = await loop.run()
        finally:
            wall_s = time.perf_counter() - t0
            if trainer is not None:
                await trainer.stop()
    load_after = os.getloadavg()
    lateness_ms = np.asarray(timing.lateness_s or [0.0]) * 1000.0
    work_ms = np.asarray(timing.work_s or [0.0]) * 1000.0
    result: dict[str, Any] = {
        "clock": "fast" if fast else "real",
        "ticks": stats.ticks,
        "wall_s": round(wall_s, 3),
        "ticks_per_s": round(stats.ticks / wall_s, 1),
        "missed_ticks": stats.missed_ticks,
        "overruns": stats.overruns,
        "relocations": stats.relocations,
        "map": map_name,
        "seed": seed,
        "brain": brain,
        "guarded": step is not None and step.guard is not None,
        "load_avg_1m": [round(load_before[0], 2), round(load_after[0], 2)],
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
    }
    if fast and brain != "learner":
        result["interleaved"] = await interleaved_comparison(
            map_spec, seed, max(ticks // 10, 200), rounds=10, brain=brain
        )
    if trainer is not None:
        result["background_ticks"] = trainer.ticks
        result["background_ticks_per_s"] = round(trainer.ticks / wall_s, 1)
    if learner is not None:
        status = learner.status
        result["learner"] = {
            "task": task,
            "method": method,
            "stage": status.stage,
            "ticks": status.ticks,
            "generation": status.generation,
        }
    if not fast:
        result.update(
            work_p50_ms=_pct(work_ms, 50),
            work_p99_ms=_pct(work_ms, 99),
            work_max_ms=round(float(work_ms.max()), 3),
            lateness_p50_ms=_pct(lateness_ms, 50),
            lateness_p99_ms=_pct(lateness_ms, 99),
            lateness_max_ms=round(float(lateness_ms.max()), 3),
        )
    return result


async def view_comparison(
    ticks: int,
    *,
    rounds: int = 4,
    map_name: str = "training",
    task: str = Task.WALL_FOLLOWING,
    method: str = Method.RLGA,
    seed: int = 0,
) -> dict[str, Any]:
    """The real-time loop with a learner, in ``rounds`` pairs of rounds without and with
    the live view and a recording; ``ticks`` in all. Returns each kind's figures."""
    map_spec = load_map(map_name)
    learner = make_learner(task, method, seed, map_spec)
    driver = SimDriver(map_spec, seed=seed)
    per_round = max(1, ticks // (2 * rounds))
    timings = {"view_off": _Timing(), "view_on": _Timing()}
    overruns = {"view_off": 0, "view_on": 0}
    # Each round's p99 too: on a shared machine the load drifts, and the median of the
    # rounds' p99s is the figure least moved by one bad stretch.
    round_p99: dict[str, list[float]] = {"view_off": [], "view_on": []}
    warm = SimDriver(map_spec, seed=seed)
    async with warm:
        # The compiled sonar kernels load on first use: not the loop's cost, nor the view's.
        warm_brain, warm_step = _brain("policy", map_spec, seed)
        await ControlLoop(warm, FastClock(), warm_brain, max_ticks=200, step=warm_step).run()
    prefer_the_loop_thread()
    with tempfile.TemporaryDirectory() as tmp:
        session = ObserveSession(
            map_spec,
            task,
            server=Address("127.0.0.1", 0),
            mcap=Path(tmp) / "bench.mcap",
            robot_time=True,
            ground_truth=True,
            exit_on_sigterm=False,
        )
        with session:
            freeze_startup_objects()
            async with driver:
                for k in range(2 * rounds):
                    kind = "view_on" if k % 2 else "view_off"
                    timing = timings[kind]
                    loop = ControlLoop(
                        driver,
                        RealClock(),
                        learner,
                        sinks=[timing.sink],
                        on_tick_start=[timing.on_tick_start],
                        max_ticks=per_round,
                    )
                    if kind == "view_on":
                        # Before the timing sink: the tick's work includes the view's.
                        loop.sinks.insert(0, session.watch(loop))
                    seen = len(timing.lateness_s)
                    stats = await loop.run()
                    overruns[kind] += stats.overruns
                    this_round = np.asarray(timing.lateness_s[seen:] or [0.0]) * 1000.0
                    round_p99[kind].append(_pct(this_round, 99))
    out: dict[str, Any] = {
        "ticks_per_round": per_round,
        "rounds": rounds,
        "map": map_name,
        "seed": seed,
        "cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "python": sys.version.split()[0],
    }
    for kind, timing in timings.items():
        lateness_ms = np.asarray(timing.lateness_s or [0.0]) * 1000.0
        work_ms = np.asarray(timing.work_s or [0.0]) * 1000.0
        out[kind] = {
            "ticks": len(timing.lateness_s),
            "overruns": overruns[kind],
            "work_p50_ms": _pct(work_ms, 50),
            "work_p99_ms": _pct(work_ms, 99),
            "lateness_p50_ms": _pct(lateness_ms, 50),
            "lateness_p99_ms": _pct(lateness_ms, 99),
            "lateness_max_ms": round(float(lateness_ms.max()), 3),
            "round_lateness_p99_median_ms": round(float(np.median(round_p99[kind])), 3),
            "round_lateness_p99_ms": round_p99[kind],
        }
    return out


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
        line = f"{r['ticks']} fast ticks in {r['wall_s']} s: {r['ticks_per_s']} ticks/s"
        if "interleaved" in r:
            i = r["interleaved"]
            line += (
                f"; interleaved rounds: loop {i['loop_ticks_per_s']} vs bench sim's tick "
                f"{i['bench_sim_ticks_per_s']} ticks/s at best, median ratio "
                f"{i['loop_vs_bench_sim']:.0%}"
            )
        print(line)
