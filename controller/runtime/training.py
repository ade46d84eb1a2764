"""Learning on the twin as fast as it computes, through the loop a robot runs.

``train`` and ``bench learning`` go through :func:`run_learning`, which drives the twin
with the learner through :class:`~controller.runtime.loop.ControlLoop` on the fast clock
(:func:`drive`): the same tick as on a robot, so every learning figure comes from it.
Checkpoints and progress lines are callbacks after each tick, not code in the loop.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.learning.api import (
    LearnerSettings,
    OnlineLearner,
    default_settings,
)
from controller.learning.base import LearnerBase
from controller.learning.methods import make_learner
from controller.perception.model import Perception
from controller.policy.file import CHECKPOINT, POLICY, PolicyFile, save_policy
from controller.runtime.brain import Brain, Policy
from controller.runtime.clock import FastClock
from controller.runtime.loop import ControlLoop, Sink, TickHook, TickRecord, Watcher
from controller.runtime.step import LoopStats, TickStep
from controller.tasks import default_map
from drivers.base import TICK_S, Pose
from sim.driver import SimDriver
from sim.maps import load_map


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
    failures: list[tuple[float, int]] = field(default_factory=list)
    policy_file: PolicyFile | None = None
    window_start: tuple[float, float, float] | None = None


def twin_noise(seed: int) -> np.random.Generator:
    """The twin's sensor-noise generator for ``seed``.

    A stream of its own, so that learner and world do not interact through one generator.
    """
    return np.random.default_rng([seed, 0x7E1])


def drive(
    driver: SimDriver,
    brain: Brain | Policy | OnlineLearner,
    *,
    max_ticks: int | None = None,
    sinks: Sequence[Sink] = (),
    stop_when: Callable[[ControlLoop], bool] | None = None,
    step: TickStep | None = None,
    on_tick_start: Sequence[TickHook] = (),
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
    )
    loop.sinks.extend(watch(loop) for watch in watchers)
    return asyncio.run(loop.run())


class _LearningCallbacks:
    """Checkpoints and progress lines of a learning run, called after every tick."""

    def __init__(
        self,
        learner: LearnerBase,
        out: Path | None,
        progress: Callable[[LearnerBase], None] | None,
        progress_every_s: float,
        checkpoint_every_s: float,
        stop_after_ticks: int | None,
    ) -> None:
        self.learner = learner
        self.out = out
        self.progress = progress
        self.progress_every_s = progress_every_s
        self.checkpoint_every_s = checkpoint_every_s
        self.stop_at = None if stop_after_ticks is None else learner.ticks + stop_after_ticks
        self.last_checkpoint_s = learner.robot_time_s
        self.last_progress_s = learner.robot_time_s
        self.stage = (learner.stage, learner.generation)

    def __call__(self, _record: TickRecord) -> None:
        """After a tick: a checkpoint at each stage boundary and every period, progress."""
        learner = self.learner
        key = (learner.stage, learner.generation)
        if self.out is not None and (
            key != self.stage
            or learner.robot_time_s - self.last_checkpoint_s >= self.checkpoint_every_s
        ):
            save_policy(self.out / CHECKPOINT, learner.checkpoint())
            self.last_checkpoint_s = learner.robot_time_s
        self.stage = key
        if (
            self.progress is not None
            and learner.robot_time_s - self.last_progress_s >= self.progress_every_s
        ):
            self.progress(learner)
            self.last_progress_s = learner.robot_time_s

    def done(self, _loop: ControlLoop) -> bool:
        """Converged, out of robot time, or (tests of resume) stopped early."""
        learner = self.learner
        if self.stop_at is not None and learner.ticks >= self.stop_at:
            return True
        return learner.converged or learner.capped


def run_learning(
    task: str,
    method: str,
    seed: int,
    *,
    map_name: str | None = None,
    max_minutes: float = 300.0,
    settings: LearnerSettings | None = None,
    perception: Perception | None = None,
    out_dir: str | Path | None = None,
    resume: PolicyFile | None = None,
    progress: Callable[[LearnerBase], None] | None = None,
    progress_every_s: float = 60.0,
    checkpoint_every_s: float = 60.0,
    stop_after_ticks: int | None = None,
    keep_policy: bool = False,
    watchers: Sequence[Watcher] = (),
) -> RunResult:
    """Learn ``task`` with ``method`` on the twin until convergence or the cap.

    Args:
        task: task name.
        method: method name.
        seed: seed of the run (learner and twin).
        map_name: training map (default: the task's).
        max_minutes: robot-time cap.
        settings: named settings (defaults: docs/method.md).
        perception: state model (default: the shipped one).
        out_dir: where checkpoints and the final policy go (None: nowhere).
        resume: a checkpoint to continue from.
        progress: called with the learner every ``progress_every_s`` of robot time.
        progress_every_s: progress period in robot time.
        checkpoint_every_s: checkpoint period in robot time (and at stage boundaries).
        stop_after_ticks: stop early (tests of resume).
        keep_policy: put the final policy in ``RunResult.policy_file``.
        watchers: sinks made for the run's loop (the live view, a recording).
    """

    spec = load_map(map_name or default_map(task))
    base = settings or default_settings(task)
    base = dataclasses.replace(
        base, cycle=dataclasses.replace(base.cycle, max_robot_s=max_minutes * 60.0)
    )
    learner = make_learner(task, method, seed, spec, base, perception=perception, resume=resume)
    assert isinstance(learner, LearnerBase)
    drv = SimDriver(spec, rng=twin_noise(seed + (learner.ticks if resume else 0)))
    drv.place_sync(learner.random_start())
    out = Path(out_dir) if out_dir is not None else None
    t0 = time.perf_counter()
    callbacks = _LearningCallbacks(
        learner, out, progress, progress_every_s, checkpoint_every_s, stop_after_ticks
    )
    if not (learner.converged or learner.capped):
        drive(drv, learner, sinks=[callbacks], stop_when=callbacks.done, watchers=watchers)
    wall = time.perf_counter() - t0
    policy_path = None
    if out is not None:
        pf = learner.checkpoint()
        save_policy(out / CHECKPOINT, pf)
        if learner.converged or stop_after_ticks is None:
            save_policy(out / POLICY, pf)
            policy_path = str(out / POLICY)
    lt = learner.learning_time_s if learner.converged else None
    return RunResult(
        task=task,
        method=method,
        seed=seed,
        converged=learner.converged,
        learning_time_s=lt,
        detected_time_s=None if lt is None else lt + base.cycle.converge_ticks * TICK_S,
        ticks=learner.ticks,
        robot_time_s=learner.robot_time_s,
        generations=learner.generation,
        wall_s=wall,
        policy=policy_path,
        local_problems=int(getattr(learner, "local_problems", 0)),
        solved_problems=int(getattr(learner, "solved_problems", 0)),
        failures=[(f.robot_time_s, f.run_ticks) for f in learner.failures if f.greedy],
        policy_file=learner.checkpoint() if keep_policy else None,
        window_start=_pose_tuple(learner.converged_from) if learner.converged else None,
    )


def _pose_tuple(pose: Pose | None) -> tuple[float, float, float] | None:
    if pose is None:
        return None
    return (pose.x, pose.y, float(np.degrees(pose.heading)))
