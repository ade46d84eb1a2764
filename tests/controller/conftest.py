"""Fixtures of the learner tests: a small perception fitted on real twin scans."""

import numpy as np
import pytest

from controller.perception import Perception, fit_perception
from controller.perception_check import gather_scans


@pytest.fixture(scope="session")
def small_perception() -> Perception:
    """A 220-state model fitted quickly on 3,000 scans of the training map."""
    scans, _ = gather_scans("training", 3000, seed=5)
    return fit_perception(scans, np.random.default_rng(5), layers=2, epochs=8)
