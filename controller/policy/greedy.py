"""Running a learnt policy: a policy file's greedy table over its own perception."""

from __future__ import annotations

from controller.perception.model import Perception
from controller.policy.file import PolicyFile
from drivers.base import Observation


class GreedyPolicy:
    """Decide turn rates from a policy file's greedy table.

    The perception model comes from the file itself, so the state numbers are the
    ones the table was learnt with.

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

    def state_of(self, obs: Observation) -> int:
        """The perception state of an observation."""
        return self.perception.state(obs.sonar_m)

    def decide(self, obs: Observation) -> float:
        """The turn rate (deg/s) for this tick."""
        state = self.state_of(obs)
        self.last_state = state
        return float(self.actions[int(self.table[state])])
