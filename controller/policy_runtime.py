"""Running a learnt policy: a policy file's greedy table over its own perception."""

from __future__ import annotations

from controller.perception import Perception
from controller.policy_file import PolicyFile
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

    def state_of(self, obs: Observation) -> int:
        """The perception state of an observation."""
        return self.perception.state(obs.sonar_m)

    def decide(self, obs: Observation) -> float:
        """The turn rate (deg/s) for this tick."""
        return float(self.actions[int(self.table[self.state_of(obs)])])
