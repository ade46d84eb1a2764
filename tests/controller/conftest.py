"""Fixtures of the controller tests: a small perception fitted on real twin scans, and a
process prepared for a real-time loop the way ``nomad-learn run`` prepares it."""

import gc
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from controller.perception.check import gather_scans
from controller.perception.model import Perception, fit_perception
from controller.runtime.loop import freeze_startup_objects, prefer_the_loop_thread


@pytest.fixture(scope="session")
def small_perception() -> Perception:
    """A 220-state model fitted quickly on 3,000 scans of the training map."""
    scans, _ = gather_scans("training", 3000, seed=5)
    return fit_perception(scans, np.random.default_rng(5), layers=2, epochs=8)


@pytest.fixture
def realtime_process() -> Iterator[None]:
    """The process as ``nomad-learn run`` sets it up before a real-clock loop, undone after.

    Without the freeze, a full collection walks everything the test session has built so
    far: gen-2 pauses of 115 and 124 ms were measured in full runs, longer than a 100 ms
    test tick, which cost a tick its deadline now and then.
    """
    interval = sys.getswitchinterval()
    prefer_the_loop_thread()
    freeze_startup_objects()
    try:
        yield
    finally:
        gc.unfreeze()
        sys.setswitchinterval(interval)
