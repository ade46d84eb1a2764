"""Learning on the twin as fast as it computes, through the loop a robot runs.

``train`` and ``bench learning`` go through :func:`run_learning`, which drives the twin
with the learner through :class:`~controller.runtime.loop.ControlLoop` on the fast clock
(:func:`drive`): the same tick as on a robot, so every learning figure comes from it.
Checkpoints and progress lines are callbacks after each tick, not code in the loop.

A checkpoint is the whole run at a tick boundary: what was learnt, the learner's run state
(its episode, the GA's place, the TTD buffer), the twin (bodies, readings, the noise
stream's position) and the tick's own (bumper flags, the loop's counters). Resumed from
it, a run goes on exactly as the killed one would have: same ticks, same learning time,
same policy.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.learning.api import (
    LearnerSettings,
    OnlineLearner,
    default_settings,
)
from controller.learning.base import LearnerBase
from controller.learning.methods import make_learner
from controller.perception.model import Perception
from controller.policy.file import (
    CHECKPOINT,
    POLICY,
    RUN_STATE_VERSION,
    PolicyFile,
    PolicyFileError,
    require_run_state,
    save_policy,
)
from controller.runtime.brain import Brain, Policy
from controller.runtime.clock import FastClock
from controller.runtime.loop import ControlLoop, Sink, TickHook, TickRecord, Watcher
from controller.runtime.step import LoopStats, TickStep
from controller.tasks import default_map
from drivers.base import TICK_S, Pose
from sim.driver import SimDriver
from sim.maps import MapSpec, load_map


@dataclass
class RunResult:
    """One learning run.

    Attributes:
        task: task name.
        method: method name.
        seed: seed.
        converged: the convergence criterion was met before the cap.
        learning_time_s: robot time before the convergence window began (None if not).
        detected_time_s: ``learning_time_s`` plus the window (600 s).
        ticks: control ticks run.
        robot_time_s: robot time used.
        generations: GA generations.
        wall_s: wall-clock seconds.
        policy: path of the written policy file, if any.
        failures: (robot time, ticks of the episode) of each greedy-policy failure.
        window_start: pose (x m, y m, heading deg) where the convergence window began.
    """

    task: str
    method: str
    seed: int
    converged: bool
    learning_time_s: float | None
    detected_time_s: float | None
    ticks: int
    robot_time_s: float
    generations: int
    wall_s: float
    policy: str | None = None
    local_problems: int = 0
    solved_problems: int = 0
    #: RL+GA: the genes a generation's chromosomes could mutate before and after the
    #: steady vector, summed over generations, and how many generations.
    gene_masks: int = 0
    candidate_genes: int = 0
    kept_genes: int = 0
    #: RL+GA: times a solution gave a state another action than its previous pin.
    repins: int = 0
    #: RL+GA: robot ticks spent driving chromosomes, and of those the greedy chromosome's.
    explore_ticks: int = 0
    greedy_explore_ticks: int = 0
    failures: list[tuple[float, int]] = field(default_factory=list)
    policy_file: PolicyFile | None = None
    window_start: tuple[float, float, float] | None = None


def twin_noise(seed: int) -> np.random.Generator:
    """The twin's sensor-noise generator for ``seed``.

    A stream of its own, so that learner and world do not interact through one generator.
    """
    return np.random.default_rng([seed, 0x7E1])


#: Wall-clock seconds between two periodic checkpoints at least. On the twin a
#: robot-minute goes by in tens of milliseconds, about what writing a checkpoint takes
#: (encoded, fsynced): the robot-time period alone would spend much of a run writing
#: (docs/results.md). A kill loses at most this much work, and the resumed run is exact.
CHECKPOINT_WALL_S = 0.5


class _Run:
    """The parts of a learning run a checkpoint holds: the learner, the body, the tick."""

    def __init__(self, learner: LearnerBase, driver: SimDriver, step: TickStep) -> None:
        self.learner = learner
        self.driver = driver
        self.step = step

    def state(self) -> dict[str, Any] | None:
        """The run at this tick boundary; None while the twin or the tick cannot give it
        (a tick or two after a contact)."""
        body = self.driver.snapshot()
        tick = self.step.snapshot()
        if body is None or tick is None:
            return None
        return {
            "version": RUN_STATE_VERSION,
            "learner": self.learner.run_state(),
            "body": body,
            "tick": tick,
        }

    def checkpoint(self) -> PolicyFile | None:
        """A checkpoint of the run here (None: not at this tick, see :meth:`state`)."""
        state = self.state()
        if state is None:
            return None
        return dataclasses.replace(self.learner.checkpoint(), run_state=state)

    def restore(self, pf: PolicyFile) -> None:
        """Put the learner (already built from ``pf``), the body and the tick where ``pf``
        holds them.

        Raises:
            PolicyFileError: ``pf`` holds no run state of this version, or a malformed one.
        """
        state = require_run_state(pf)
        self.learner.restore_run_state(state.get("learner"))
        for name, part in (("body", self.driver), ("tick", self.step)):
            try:
                part.restore(state.get(name))
            except ValueError as exc:
                raise PolicyFileError(f"run_state.{name}: {exc}") from None


def drive(
    driver: SimDriver,
    brain: Brain | Policy | OnlineLearner,
    *,
    max_ticks: int | None = None,
    sinks: Sequence[Sink] = (),
    stop_when: Callable[[ControlLoop], bool] | None = None,
    step: TickStep | None = None,
    on_tick_start: Sequence[TickHook] = (),
    stats: LoopStats | None = None,
    watchers: Sequence[Watcher] = (),
) -> LoopStats:
    """Drive the twin with ``brain`` through the control loop on the fast clock.

    The loop a robot runs, with no sleeping between ticks: training, evaluation, the
    re-drives and the benches all drive the twin this way. Each of ``watchers`` makes
    one more sink for the loop (a live view or a recording).
    """
    loop = ControlLoop(
        driver,
        FastClock(),
        brain,
        sinks=sinks,
        on_tick_start=on_tick_start,
        max_ticks=max_ticks,
        stop_when=stop_when,
        step=step,
        stats=stats,
    )
    loop.sinks.extend(watch(loop) for watch in watchers)
    return asyncio.run(loop.run())


class _LearningCallbacks:
    """Checkpoints and progress lines of a learning run, called after every tick."""

    def __init__(
        self,
        run: _Run,
        out: Path | None,
        progress: Callable[[LearnerBase], None] | None,
        progress_every_s: float,
        checkpoint_every_s: float,
        checkpoint_wall_s: float,
        stop_after_ticks: int | None,
    ) -> None:
        learner = run.learner
        self.run = run
        self.learner = learner
        self.out = out
        self.progress = progress
        self.progress_every_s = progress_every_s
        self.checkpoint_every_s = checkpoint_every_s
        self.checkpoint_wall_s = checkpoint_wall_s
        ticks = run.step.stats.ticks  # a resumed run's loop goes on counting
        self.stop_at = None if stop_after_ticks is None else ticks + stop_after_ticks
        self.last_checkpoint_s = learner.robot_time_s
        self.last_checkpoint_wall = time.perf_counter()
        self.last_progress_s = learner.robot_time_s
        #: The checkpoint of the run's last tick, if one could be taken there.
        self.last: PolicyFile | None = None

    def __call__(self, _record: TickRecord) -> None:
        """After a tick: a checkpoint once the robot-time and the wall-clock periods have
        passed (at the first tick after them the run can be snapshotted), progress."""
        learner = self.learner
        if (
            self.out is not None
            and learner.robot_time_s - self.last_checkpoint_s >= self.checkpoint_every_s
            and time.perf_counter() - self.last_checkpoint_wall >= self.checkpoint_wall_s
        ):
            pf = self.run.checkpoint()
            if pf is not None:
                save_policy(self.out / CHECKPOINT, pf)
                self.last_checkpoint_s = learner.robot_time_s
                self.last_checkpoint_wall = time.perf_counter()
        if (
            self.progress is not None
            and learner.robot_time_s - self.last_progress_s >= self.progress_every_s
        ):
            self.progress(learner)
            self.last_progress_s = learner.robot_time_s

    def done(self, loop: ControlLoop) -> bool:
        """Converged, out of robot time, or (tests of resume) stopped early, at the first
        loop tick from ``stop_after_ticks`` on that a checkpoint can hold."""
        learner = self.learner
        stopping = self.stop_at is not None and loop.stats.ticks >= self.stop_at
        finished = learner.converged or learner.capped
        if not (stopping or finished):
            return False
        # Taken here, before the loop's stop on the way out: the run it resumes had not
        # stopped the robot.
        last = self.run.checkpoint() if self.out is not None or stopping else None
        if not finished and last is None:
            return False  # stopping early: at the next tick a checkpoint can hold
        self.last = last
        return True


def run_learning(
    task: str,
    method: str,
    seed: int,
    *,
    map_name: str | MapSpec | None = None,
    max_minutes: float = 300.0,
    settings: LearnerSettings | None = None,
    perception: Perception | None = None,
    out_dir: str | Path | None = None,
    resume: PolicyFile | None = None,
    progress: Callable[[LearnerBase], None] | None = None,
    progress_every_s: float = 60.0,
    checkpoint_every_s: float = 60.0,
    checkpoint_wall_s: float = CHECKPOINT_WALL_S,
    stop_after_ticks: int | None = None,
    keep_policy: bool = False,
    watchers: Sequence[Watcher] = (),
) -> RunResult:
    """Learn ``task`` with ``method`` on the twin until convergence or the cap.

    Args:
        task: task name.
        method: method name.
        seed: seed of the run (learner and twin).
        map_name: training map, a name or file, or a map already loaded (default: the
            task's).
        max_minutes: robot-time cap.
        settings: named settings (defaults: docs/method.md).
        perception: state model (default: the shipped one).
        out_dir: where checkpoints and the final policy go (None: nowhere).
        resume: a checkpoint to continue from exactly (one with a run state).
        progress: called with the learner every ``progress_every_s`` of robot time.
        progress_every_s: progress period in robot time.
        checkpoint_every_s: checkpoint period in robot time; checkpoints are also at
            least ``checkpoint_wall_s`` of wall-clock time apart (one is written at the
            start of a new run, and one at its end).
        checkpoint_wall_s: see ``checkpoint_every_s``.
        stop_after_ticks: stop early (tests of resume), at the first of the loop's ticks
            from this many on (relocations count) that a checkpoint can hold.
        keep_policy: put the final policy in ``RunResult.policy_file``.
        watchers: sinks made for the run's loop (the live view, a recording).

    Raises:
        PolicyFileError: ``resume`` holds no run state, or a malformed one.
    """

    spec = map_name if isinstance(map_name, MapSpec) else load_map(map_name or default_map(task))
    base = settings or default_settings(task)
    base = dataclasses.replace(
        base, cycle=dataclasses.replace(base.cycle, max_robot_s=max_minutes * 60.0)
    )
    learner = make_learner(task, method, seed, spec, base, perception=perception, resume=resume)
    assert isinstance(learner, LearnerBase)
    drv = SimDriver(spec, rng=twin_noise(seed), bumper_margin_m=base.cycle.contact_margin_m)
    run = _Run(learner, drv, TickStep(can_place=drv.capabilities.place))
    out = Path(out_dir) if out_dir is not None else None
    if resume is not None:
        run.restore(resume)
    else:
        drv.place_sync(learner.random_start())
        if out is not None:
            # A run killed before its first period still leaves a checkpoint to resume
            # (a start is clear of every wall, so the twin gives its state there).
            first = run.checkpoint()
            if first is not None:
                save_policy(out / CHECKPOINT, first)
    t0 = time.perf_counter()
    callbacks = _LearningCallbacks(
        run,
        out,
        progress,
        progress_every_s,
        checkpoint_every_s,
        checkpoint_wall_s,
        stop_after_ticks,
    )
    if not (learner.converged or learner.capped):
        drive(
            drv,
            learner,
            sinks=[callbacks],
            stop_when=callbacks.done,
            step=run.step,
            stats=run.step.stats,
            watchers=watchers,
        )
    wall = time.perf_counter() - t0
    policy_path = None
    if out is not None:
        if callbacks.last is not None:
            # Else (a cap reached in contact, or nothing left to drive) the last
            # checkpoint stays: earlier, and just as exact.
            save_policy(out / CHECKPOINT, callbacks.last)
        if learner.converged or stop_after_ticks is None:
            save_policy(out / POLICY, learner.checkpoint())
            policy_path = str(out / POLICY)
    lt = learner.learning_time_s if learner.converged else None
    return RunResult(
        task=task,
        method=method,
        seed=seed,
        converged=learner.converged,
        learning_time_s=lt,
        detected_time_s=None if lt is None else lt + learner.window_ticks(lt) * TICK_S,
        ticks=learner.ticks,
        robot_time_s=learner.robot_time_s,
        generations=learner.generation,
        wall_s=wall,
        policy=policy_path,
        local_problems=learner.local_problems,
        solved_problems=learner.solved_problems,
        gene_masks=learner.gene_masks,
        candidate_genes=learner.candidate_genes,
        kept_genes=learner.kept_genes,
        repins=learner.repins,
        explore_ticks=learner.explore_ticks,
        greedy_explore_ticks=learner.greedy_explore_ticks,
        failures=[(f.robot_time_s, f.run_ticks) for f in learner.failures if f.greedy],
        policy_file=learner.checkpoint() if keep_policy else None,
        window_start=_pose_tuple(learner.converged_from) if learner.converged else None,
    )


def _pose_tuple(pose: Pose | None) -> tuple[float, float, float] | None:
    if pose is None:
        return None
    return (pose.x, pose.y, float(np.degrees(pose.heading)))
