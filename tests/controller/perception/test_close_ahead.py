"""States split by the follower's test for something close ahead (``close_ahead``)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from controller.perception.check import hand_follower_deg_s
from controller.perception.close_ahead import (
    FRONT_RIGHT_TURN_M,
    FRONT_TURN_M,
    close_ahead,
    close_ahead_rows,
    reflex_action,
)
from controller.perception.model import Perception, PerceptionError, paper_perception
from controller.tasks import ACTIONS_DEG_S, WALL_ACTIONS_DEG_S
from drivers.base import SONAR_RING_RADIUS_M

SCAN = arrays(np.float64, 16, elements=st.floats(0.15, 6.48))


@given(SCAN)
def test_the_test_is_the_followers_hard_left_turn(scan: np.ndarray) -> None:
    near = close_ahead(scan)
    assert near == bool(close_ahead_rows(scan[None, :])[0])
    front = min(scan[15], scan[0], scan[1]) + SONAR_RING_RADIUS_M
    assert near == (front < FRONT_TURN_M or scan[14] + SONAR_RING_RADIUS_M < FRONT_RIGHT_TURN_M)
    if near:
        assert hand_follower_deg_s(scan) == max(ACTIONS_DEG_S)


def _scans(n: int) -> np.ndarray:
    rng = np.random.default_rng(3)
    scans = rng.uniform(0.3, 3.0, size=(n, 16))
    scans[: n // 2, 0] = 0.4  # something close ahead in half of them
    return scans


def test_each_state_is_split_in_two_and_read_alike_on_both_paths() -> None:
    plain = paper_perception()
    split = plain.with_close_ahead()
    assert (plain.n_states, split.n_states, split.units) == (220, 440, 220)
    assert split.close_ahead and not plain.close_ahead
    assert split.content_hash != plain.content_hash
    scans = _scans(400)
    states = split.states(scans)
    near = close_ahead_rows(scans)
    assert near[:200].all()
    assert np.array_equal(states, plain.states(scans) + 220 * near)
    assert [split.state(s) for s in scans] == states.tolist()
    back = Perception.from_bytes(split.to_bytes())
    assert back.close_ahead and back.content_hash == split.content_hash
    assert np.array_equal(back.states(scans), states)


def test_an_unpinned_state_takes_a_state_on_its_own_side_while_there_is_one() -> None:
    split = paper_perception().with_close_ahead()
    allowed = np.zeros(440, dtype=bool)
    allowed[[5, 300]] = True
    near = split.nearest_within(allowed)
    assert set(near[:220].tolist()) == {5} and set(near[220:].tolist()) == {300}
    allowed[300] = False
    assert set(split.nearest_within(allowed).tolist()) == {5}
    # Within a side it is the plain model's nearest unit.
    allowed = np.zeros(440, dtype=bool)
    allowed[[5, 17, 225, 237]] = True
    plain_near = paper_perception().nearest_within(allowed[:220])
    got = split.nearest_within(allowed)
    assert np.array_equal(got[:220], plain_near)
    assert np.array_equal(got[220:], plain_near + 220)


def test_the_reflex_is_the_followers_turn_and_the_close_half_its_states() -> None:
    assert ACTIONS_DEG_S[reflex_action(ACTIONS_DEG_S)] == max(ACTIONS_DEG_S) == 40.0
    assert WALL_ACTIONS_DEG_S[reflex_action(WALL_ACTIONS_DEG_S)] == 60.0
    assert reflex_action([20.0, 0.0, -20.0]) == 0  # the order of the rates is the table's
    plain = paper_perception()
    assert not plain.close_ahead_states().any()
    mask = plain.with_close_ahead().close_ahead_states()
    assert mask.shape == (440,) and not mask[:220].any() and mask[220:].all()
    near = np.full(16, 3.0)
    near[0] = 0.4
    split = plain.with_close_ahead()
    assert mask[split.state(near)] and not mask[split.state(np.full(16, 3.0))]


@pytest.mark.parametrize("bad", ["yes", 1, None])
def test_a_malformed_option_is_refused(bad: object) -> None:
    params = paper_perception().params | {"close_ahead": bad}
    with pytest.raises(PerceptionError, match="close_ahead"):
        Perception.from_params(params)
