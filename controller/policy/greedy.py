"""Running a learnt policy: a policy file's greedy table over its own perception."""

from __future__ import annotations

import numpy as np

from controller.perception.model import FloatArray, Perception
from controller.policy.file import PolicyFile
from drivers.base import Observation


class GreedyPolicy:
    """Decide turn rates from a policy file's greedy table.

    The perception model comes from the file itself, so the state numbers are the
    ones the table was learnt with; a model with ``min2`` reads them from each sonar's
    lesser of this tick's reading and the last one this policy saw, as its learner did.

    Args:
        pf: a loaded (and so already checked) policy file.
    """

    def __init__(self, pf: PolicyFile) -> None:
        self.policy_file = pf
        self.perception = Perception.from_params(pf.perception)
        self.actions = pf.actions_deg_s
        self.table = pf.greedy.copy()
        self.policy_id = pf.policy_id
        #: The state of the last observation ``decide`` saw (telemetry reads it rather
        #: than looking the state up a second time).
        self.last_state: int | None = None
        # The scan of the tick before, for a model that steadies its ranges over two.
        self._previous: FloatArray | None = None

    def state_of(self, obs: Observation) -> int:
        """The perception state of an observation."""
        perception = self.perception
        if not perception.min2:
            return perception.state(obs.sonar_m)
        scan = np.asarray(obs.sonar_m, dtype=np.float64)
        state = perception.state(perception.steadied(scan, self._previous))
        self._previous = scan.copy()
        return state

    def decide(self, obs: Observation) -> float:
        """The turn rate (deg/s) for this tick."""
        state = self.state_of(obs)
        self.last_state = state
        return float(self.actions[int(self.table[state])])
