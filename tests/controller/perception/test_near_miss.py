"""The states a near miss ends learning in, and the follower's turn there."""

import numpy as np

from controller.learning.api import WALL_NEAR_MISS_M
from controller.perception.model import default_perception
from controller.perception.near_miss import near_miss_turns
from controller.tasks import WALL_ACTIONS_DEG_S
from drivers.base import SONAR_RING_RADIUS_M

#: The sonars' shortest range, 6 inches: what they read with a wall brushing that side.
FLOOR_M = 0.1524


def test_a_wall_brushing_the_right_side_turns_the_robot_away_from_it() -> None:
    model = default_perception("wall-following")
    turns = near_miss_turns(model, WALL_NEAR_MISS_M, WALL_ACTIONS_DEG_S)
    assert turns.shape == (model.n_states,)
    chosen = turns >= 0
    # A few states, none of the close-ahead half (that half is the close-ahead reflex's).
    assert 0 < chosen.sum() < 40
    assert not (chosen & model.close_ahead_states()).any()
    assert set(turns[chosen].tolist()) <= set(range(len(WALL_ACTIONS_DEG_S)))
    # The three sonars facing a wall on the right at their floor (the two beside them meet
    # it too obliquely to echo), open floor elsewhere: a state the robot reads a near miss
    # in (the ring plus 6 inches is within the near miss), whose turn is a left one, away
    # from it.
    scan = np.full(16, 6.48)
    scan[11:14] = FLOOR_M
    assert SONAR_RING_RADIUS_M + FLOOR_M < WALL_NEAR_MISS_M
    state = model.state(scan)
    assert turns[state] >= 0 and WALL_ACTIONS_DEG_S[turns[state]] > 0


def test_without_a_near_miss_no_state_is_one() -> None:
    model = default_perception("wall-following")
    assert (near_miss_turns(model, None, WALL_ACTIONS_DEG_S) == -1).all()
    assert (near_miss_turns(model, 0.0, WALL_ACTIONS_DEG_S) == -1).all()
