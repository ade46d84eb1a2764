"""The steady vector of known chains."""

import numpy as np
import pytest

from controller.learning.markov import MarkovSettings, TransitionCounts, steady_vector


def test_two_state_chain() -> None:
    counts = np.array([[1.0, 3.0], [2.0, 2.0]])  # P = [[.25, .75], [.5, .5]]
    pi = steady_vector(counts, MarkovSettings(restart=0.0, tol=1e-13))
    assert pi == pytest.approx([0.4, 0.6], abs=1e-9)


def test_three_state_cycle_is_uniform_and_unmet_states_are_zero() -> None:
    tc = TransitionCounts(5)
    for _ in range(10):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            tc.add(a, b)
    pi = steady_vector(tc.counts)
    assert pi[:3] == pytest.approx([1 / 3] * 3, abs=1e-6)
    assert pi[3] == 0.0 and pi[4] == 0.0
    assert tc.active().tolist() == [True, True, True, False, False]


def test_transient_state_fades() -> None:
    # State 3 is only ever left (an episode start), the rest is a closed cycle.
    tc = TransitionCounts(4)
    tc.add(3, 0)
    for _ in range(50):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            tc.add(a, b)
    pi = steady_vector(tc.counts, MarkovSettings(restart=0.001))
    assert pi[3] < 1e-3 < pi[0]
    assert pi.sum() == pytest.approx(1.0)
