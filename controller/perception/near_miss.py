"""The states a wall follower reads a near miss in, and the hand-written follower's turn there.

While wall following is learnt, an echo nearer the robot's centre than the near miss
(``TaskSettings.near_miss_m``) is a contact: the episode ends at the first such reading, so
no learner ever chooses a turn in a state that stands for such scans, and the turn a policy
file gives it is a guess. A policy meets those states after a turn gone wrong, with a wall
brushing its side. The follower's scans in its room, ``training`` (the perception gate's,
:func:`controller.perception.check.gather_scans`, whatever room the task is learnt in), say
which states those are (most of the follower's scans in them read a near miss) and the turn
it takes there (its most frequent, at the nearest of the learner's rates). The states with
something close ahead are the close-ahead reflex's
(:func:`controller.perception.close_ahead.reflex_action`) and are left out.
:meth:`controller.learning.base.LearnerBase.policy_table` gives the follower's turn to those
of the states that learning left untaught (docs/experiments/competence.md, "The near-miss
reflex").
"""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt

from controller.perception.check import FOLLOWER_MAP, gather_scans, label_counts
from controller.perception.model import Perception
from controller.tasks import ACTIONS_DEG_S
from drivers.base import SONAR_RING_RADIUS_M

#: The follower's scans the near-miss states are read from: as many as `perception fit`
#: gathers by default, from one seed, so that every learner gets the same turns.
FOLLOWER_SCANS = 30_000
FOLLOWER_SCANS_SEED = 0

# The turns by model, rate and near miss: each learner of a bench or a test session asks
# again for the same model's.
_TURNS: dict[tuple[str, float, tuple[float, ...]], npt.NDArray[np.int64]] = {}


@functools.cache
def _follower_scans() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """The follower's scans in its room (``training``) and its turn for each (one drive of
    about 2 s on the twin, once a process)."""
    return gather_scans(FOLLOWER_MAP, FOLLOWER_SCANS, FOLLOWER_SCANS_SEED)


def near_miss_turns(
    perception: Perception, near_miss_m: float | None, actions_deg_s: tuple[float, ...]
) -> npt.NDArray[np.int64]:
    """For each of ``perception``'s states without something close ahead in which most of
    the follower's scans read an echo within ``near_miss_m`` of the robot's centre, the
    index in ``actions_deg_s`` of the follower's most frequent turn there; -1 for every
    other state (all of them without a near miss)."""
    if near_miss_m is None or near_miss_m <= 0:
        return np.full(perception.n_states, -1, dtype=np.int64)
    key = (perception.content_hash, float(near_miss_m), tuple(actions_deg_s))
    if key not in _TURNS:
        _TURNS[key] = _turns(perception, near_miss_m, actions_deg_s)
    return _TURNS[key].copy()


def _turns(
    perception: Perception, near_miss_m: float, actions_deg_s: tuple[float, ...]
) -> npt.NDArray[np.int64]:
    """:func:`near_miss_turns`, worked out."""
    scans, labels = _follower_scans()
    counts = label_counts(perception, scans, labels)
    seen = counts.sum(axis=1)
    near = np.zeros(perception.n_states)
    read = scans.min(axis=1) + SONAR_RING_RADIUS_M < near_miss_m
    np.add.at(near, perception.states(scans), read.astype(np.float64))
    chosen = (seen > 0) & (near >= 0.5 * seen) & ~perception.close_ahead_states()
    rates = np.asarray(ACTIONS_DEG_S)[np.argmax(counts, axis=1)]
    nearest = np.abs(rates[:, None] - np.asarray(actions_deg_s)[None, :]).argmin(axis=1)
    turns = np.full(perception.n_states, -1, dtype=np.int64)
    turns[chosen] = nearest[chosen]
    return turns
