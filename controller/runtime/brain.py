"""What drives the robot in a tick: a policy or an on-line learner, behind one interface.

The tick (:mod:`controller.runtime.step`) asks a :class:`Brain` for its proposal only
when no safety rule has taken the body over, and passes a policy's turns (never a
learner's: learning stays the paper's) through the collision guard. The two kinds of
brain say which they are by their class, not by the attributes they happen to have:
:class:`PolicyBrain` wraps anything with ``decide`` and a ``policy_id``
(:class:`~controller.policy.greedy.GreedyPolicy`), :class:`LearnerBrain` an
:class:`~controller.learning.api.OnlineLearner`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from controller.learning.api import Decision, LearnerStatus, OnlineLearner
from drivers.base import Observation


class Policy(Protocol):
    """A fixed policy: one turn rate per observation."""

    @property
    def policy_id(self) -> str:
        """The id of the policy file it runs (telemetry and deployments name it)."""
        ...

    @property
    def last_state(self) -> int | None:
        """The perceptual state of the last observation ``decide`` saw, if it has states."""
        ...

    def decide(self, obs: Observation) -> float:
        """The turn rate (deg/s) for this tick."""
        ...


class Learner(Protocol):
    """What the tick needs of an on-line learner
    (:class:`~controller.learning.api.OnlineLearner` is one)."""

    def act(self, obs: Observation) -> Decision:
        """Learn from ``obs`` (the result of the last decision) and decide this tick."""
        ...

    @property
    def status(self) -> LearnerStatus | None:
        """Progress so far (None: a learner that reports none)."""
        ...

    def note_retrace_ticks(self, n: int) -> None:
        """Count ``n`` ticks it did not drive as robot time."""
        ...


class Brain(Protocol):
    """The interface the tick drives.

    Attributes:
        guarded: its turns pass the collision guard (a policy's do, a learner's not).
        policy_id: the running policy's id ("" while learning).
    """

    guarded: bool
    policy_id: str

    def propose(self, obs: Observation) -> Decision:
        """This tick's turn rate (deg/s), or a relocation (a learner's new episode)."""
        ...

    def report(self) -> tuple[int | None, float | None, str]:
        """After :meth:`propose`: the state seen, its reinforcement (None: the brain
        does not score) and the brain's stage, for the tick's record."""
        ...

    def note_unseen_ticks(self, n: int) -> None:
        """``n`` ticks went by that the brain did not drive (a back-off, a retrace)."""
        ...


class PolicyBrain:
    """A fixed policy in the tick: its turns are guarded; the tick scores them.

    Args:
        policy: the policy (usually a :class:`~controller.policy.greedy.GreedyPolicy`).
    """

    guarded = True
    __slots__ = ("policy", "policy_id", "propose")

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.policy_id = str(policy.policy_id)
        #: The policy's turn for an observation: its own ``decide``, bound once (the
        #: fast twin ticks in tens of microseconds).
        self.propose: Callable[[Observation], Decision] = policy.decide

    def report(self) -> tuple[int | None, float | None, str]:
        """The state the policy saw; the reinforcement comes from the tick's scorer."""
        return self.policy.last_state, None, "run"

    def note_unseen_ticks(self, n: int) -> None:
        """A policy keeps no clock."""


class LearnerBrain:
    """An on-line learner in the tick: it scores, learns and decides on its own.

    Args:
        learner: the learner (RL+GA or the TTD baseline).
    """

    guarded = False
    policy_id = ""
    __slots__ = ("learner", "propose")

    def __init__(self, learner: Learner) -> None:
        self.learner = learner
        #: Learn from an observation (the result of the last decision) and decide: the
        #: learner's own ``act``, bound once.
        self.propose: Callable[[Observation], Decision] = learner.act

    def report(self) -> tuple[int | None, float | None, str]:
        """The learner's own state, reinforcement and stage."""
        status = self.learner.status
        if status is None:
            return None, None, "learn"
        return int(status.state), float(status.reward), str(status.stage)

    def note_unseen_ticks(self, n: int) -> None:
        """Robot time the learner did not see go by still counts as robot time."""
        self.learner.note_retrace_ticks(n)


def as_brain(brain: Brain | Policy | OnlineLearner) -> Brain:
    """``brain`` as the tick drives it: a learner or a policy wrapped, a brain as it is."""
    if isinstance(brain, (PolicyBrain, LearnerBrain)):
        return brain
    if isinstance(brain, OnlineLearner):
        return LearnerBrain(brain)
    return PolicyBrain(brain)  # type: ignore[arg-type]
