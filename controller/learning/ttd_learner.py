"""The baseline: TTD(lambda, m) alone, with Boltzmann exploration and greedy trials.

The robot explores with actions drawn from ``exp(Q / T)``; every ``trial_every``
learning ticks it runs a greedy trial (TTD keeps learning, its ticks are robot time)
from a start pose of the map. A trial of ``converge_ticks`` ticks without a failure is
convergence (of ``early_converge_ticks`` for a trial begun in the run's first
``early_until_ticks``); ``learning_time_s`` is the robot time when that trial began. After a
failure the robot is put back at a start pose.
"""

from __future__ import annotations

from typing import Any

from controller.learning.api import Decision
from controller.learning.base import LearnerBase
from controller.learning.snapshot import StateReader
from drivers.base import Observation


class TTDLearner(LearnerBase):
    """TTD(lambda, m) with Boltzmann exploration (the paper's comparison)."""

    _learn_ticks = 0
    _trial_start_s = 0.0
    _started = False

    def act(self, obs: Observation) -> Decision:
        """Learn from ``obs`` and decide this tick (a turn rate or a relocation)."""
        if not self._started:
            self._started = True
            self.stage = "ttd"
            self.pending_pose = obs.pose
        s, out = self.perceive(obs)
        trial = self.stage == "trial"
        if out.failed:
            self.end_failure(greedy=trial)
            return self._restart()
        if out.succeeded:
            self.end_success()
            return self.relocate(self.random_start())
        if trial:
            self.corners.step(self._trial_start_s, obs.pose.heading)
            if not self.converged and self.window_holds(self._trial_start_s):
                self.mark_converged(self._trial_start_s)
            moved = self.window_moves_now(s, self._trial_start_s)
            if moved is not None:
                return moved
            self.clean_run += 1
            self.note_window_state(s, self._trial_start_s)
            return self.command(s, self.ttd.greedy(s))
        if self._learn_ticks >= self.settings.cycle.trial_every:
            self._learn_ticks = 0
            self.end_cut(s)
            self.stage = "trial"
            self.clean_run = 0
            self._trial_start_s = self.robot_time_s
            self.window_pose = self.random_start()
            return self.relocate(self.window_pose)
        self._learn_ticks += 1
        return self.command(s, self.ttd.boltzmann(s, self.rng))

    def _restart(self) -> Decision:
        self.stage = "ttd"
        self.clean_run = 0
        return self.relocate(self.random_start())

    def run_state(self) -> dict[str, Any]:
        """The base run state and the baseline's: learning ticks since the last trial,
        when the trial under way began."""
        state = super().run_state()
        state["ttd_learner"] = {
            "learn_ticks": self._learn_ticks,
            "trial_start_s": self._trial_start_s,
            "started": self._started,
        }
        return state

    def restore_run_state(self, raw: object) -> None:
        """Put back what :meth:`run_state` gave.

        Raises:
            PolicyFileError: ``raw`` is not a run state of this learner.
        """
        super().restore_run_state(raw)
        r = StateReader(raw, "run_state.learner").map("ttd_learner")
        self._learn_ticks = r.integer("learn_ticks")
        self._trial_start_s = r.number("trial_start_s")
        self._started = r.flag("started")
