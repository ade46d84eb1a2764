"""One learning run stopped at a tick and resumed from its checkpoint (shared by tests)."""

import functools
from pathlib import Path

from controller.learning.api import LearnerSettings
from controller.policy.file import CHECKPOINT, PolicyFile, load_policy
from controller.runtime.training import RunResult, run_learning


def stop_and_resume(
    task: str,
    seed: int,
    settings: LearnerSettings,
    folder: Path,
    *,
    stop_after_ticks: int,
    max_minutes: float,
) -> tuple[PolicyFile, RunResult]:
    """RL+GA from ``seed`` stopped after ``stop_after_ticks`` ticks, then resumed from the
    checkpoint it left in ``folder``: that checkpoint, and the resumed run's result."""
    learn = functools.partial(
        run_learning, task, "rlga", seed, max_minutes=max_minutes, settings=settings, out_dir=folder
    )
    learn(stop_after_ticks=stop_after_ticks)
    checkpoint = load_policy(folder / CHECKPOINT)
    return checkpoint, learn(resume=checkpoint)
