"""TTD(lambda, m) follows Table 1's arithmetic step by step."""

import numpy as np
import pytest

from controller.learning.ttd import TTD, TTDSettings, truncated_return


def make(q: np.ndarray, **kw: float) -> TTD:
    settings = TTDSettings(beta=0.5, gamma=0.9, lambda_=0.5, m=3, **kw)
    return TTD(3, 2, settings, np.random.default_rng(0), q=q.copy())


Q0 = np.array([[-0.3, -0.6], [-0.2, -0.4], [-0.5, -0.1]])


def test_three_state_chain_matches_hand_computation() -> None:
    t = make(Q0, failure_value=-10.0)
    t.observe(0, 0, -1.0, 1)  # u = max Q[1] = -0.2
    t.observe(1, 1, 0.0, 2)  # u = max Q[2] = -0.1
    assert t.updates == 0 and np.array_equal(t.q, Q0)
    t.observe(2, 0, -1.0, 0)  # u = max Q[0] = -0.3; buffer full: update (0, 0)
    # z = -0.3; k=2: -1 + .9(.5*-.3 + .5*-.3) = -1.27; k=1: .9(.5*-1.27 + .5*-.1) = -.6165
    # k=0: -1 + .9(.5*-.6165 + .5*-.2) = -1.367425; Q += .5 (z - Q)
    assert t.q[0, 0] == pytest.approx(-0.8337125)
    assert t.updates == 1 and t.pending == 2
    t.end_episode("failure")
    # Newest u becomes the failure value -10; flush (1, 1) then (2, 0).
    # (1,1): z = -10 -> k=(2,0): -1 + .9*-10 = -10 -> k=(1,1): .9(.5*-10 + .5*-.1) = -4.545
    assert t.q[1, 1] == pytest.approx(-0.4 + 0.5 * (-4.545 + 0.4))
    # (2,0): z = -1 + .9 * -10 = -10
    assert t.q[2, 0] == pytest.approx(-0.5 + 0.5 * (-10.0 + 0.5))
    assert t.pending == 0
    # Untouched pairs keep their values.
    assert t.q[0, 1] == Q0[0, 1] and t.q[1, 0] == Q0[1, 0] and t.q[2, 1] == Q0[2, 1]


def test_vectorised_return_equals_table_loop() -> None:
    rng = np.random.default_rng(3)
    t = TTD(5, 3, TTDSettings(m=30), rng)
    for length in (1, 2, 7, 30):
        r = -rng.integers(0, 2, size=length).astype(float)
        u = rng.uniform(-1, 0, size=length)
        t._r[:length], t._u[:length] = r, u
        assert t._return_of_oldest(length) == pytest.approx(
            truncated_return(r, u, 0.95, 0.8), rel=1e-12
        )


def test_failure_value_default_is_negative_for_ever() -> None:
    assert TTDSettings().terminal_failure_value == pytest.approx(-20.0)
    assert TTDSettings(failure_value=0.0).terminal_failure_value == 0.0


def test_failure_successor_value_changes_what_is_learnt() -> None:
    # One step then a failure with no negative reinforcement: only the successor's
    # value can make the action look bad.
    for value, expected in ((0.0, -0.3 + 0.5 * (0.0 + 0.3)), (-20.0, -0.3 + 0.5 * (-18 + 0.3))):
        t = make(Q0, failure_value=value)
        t.observe(0, 0, 0.0, 1)
        t.end_episode("failure")
        assert t.q[0, 0] == pytest.approx(expected)


def test_cut_episode_bootstraps() -> None:
    t = make(Q0)
    t.observe(0, 0, 0.0, 1)
    t.end_episode("cut")
    # z = r + gamma * max Q[1] = 0.9 * -0.2
    assert t.q[0, 0] == pytest.approx(-0.3 + 0.5 * (0.9 * -0.2 + 0.3))


def test_boltzmann_prefers_high_q() -> None:
    t = make(Q0)
    rng = np.random.default_rng(1)
    picks = [t.boltzmann(2, rng) for _ in range(300)]
    assert sum(p == 1 for p in picks) > 250  # Q[2] = [-0.5, -0.1] at T = 0.05
