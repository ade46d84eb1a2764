"""The learning methods by name: which learner, with which settings, for each.

``rlga`` is the paper's method (TTD(lambda, m) + the Q-biased GA + steady-vector
states); ``ttd`` is TTD(lambda, m) alone; the ``rlga-no-*`` ablations each remove one
element of the method.
"""

from __future__ import annotations

import dataclasses

from controller.learning.api import LearnerSettings, OnlineLearner, default_settings
from controller.learning.rlga import RLGALearner
from controller.learning.ttd_learner import TTDLearner
from controller.names import METHODS
from controller.perception.model import Perception
from controller.policy.file import PolicyFile
from sim.maps import MapSpec


def settings_for_method(method: str, base: LearnerSettings | None = None) -> LearnerSettings:
    """The settings of a named method or ablation."""
    s = base or LearnerSettings()
    if method in ("rlga", "ttd"):
        return s
    if method == "rlga-no-markov":
        return dataclasses.replace(s, use_markov=False)
    if method == "rlga-no-qbias":
        return dataclasses.replace(s, ga=dataclasses.replace(s.ga, q_bias=False))
    if method == "rlga-no-ga":
        return dataclasses.replace(s, use_ga=False)
    raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")


def make_learner(
    task: str,
    method: str,
    seed: int,
    map_spec: MapSpec,
    settings: LearnerSettings | None = None,
    *,
    perception: Perception | None = None,
    resume: PolicyFile | None = None,
) -> OnlineLearner:
    """Build the learner of a method for a task in a map.

    Args:
        task: ``"wall-following"`` or ``"door-traversal"``.
        method: one of :data:`METHODS`.
        seed: seeds the learner's generator (Q initial values, GA, exploration).
        map_spec: the training map (start poses, the door).
        settings: named settings (default: :func:`default_settings` of the task).
        perception: the state model (default: the shipped one).
        resume: a checkpoint to continue from.
    """

    cls: type[RLGALearner] | type[TTDLearner] = TTDLearner if method == "ttd" else RLGALearner
    return cls(
        task,
        method,
        seed,
        map_spec,
        settings_for_method(method, settings or default_settings(task)),
        perception=perception,
        resume=resume,
    )
