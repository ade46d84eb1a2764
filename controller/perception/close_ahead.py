"""Something close ahead: the hand-written follower's test for its hardest left turn.

The follower turns left as hard as it can when the nearest of sonars 15, 0 and 1 puts
something within ``FRONT_TURN_M`` of the robot's centre, or sonar 14 within
``FRONT_RIGHT_TURN_M`` (a corner closing on the front right). A perception model with
``close_ahead`` splits every state by the same test, so that a state no longer stands for
a scan with a wall just ahead and one without (docs/experiments/front-bit.md).

The same test gives a policy file its turn in the close-ahead states its learner never
taught (:func:`reflex_action`; ``LearnerSettings.reflex_visits``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from drivers.base import SONAR_RING_RADIUS_M

FRONT_TURN_M = 0.9  # turn left hard when something is this close in front ...
FRONT_RIGHT_TURN_M = 0.55  # ... or this close on sonar 14
_FRONT = (15, 0, 1)


def close_ahead(sonar_m: npt.ArrayLike) -> bool:
    """True when something is close ahead of one scan of 16 ranges (metres)."""
    s = np.asarray(sonar_m, dtype=np.float64).reshape(-1)
    front = min(float(s[i]) for i in _FRONT) + SONAR_RING_RADIUS_M
    return front < FRONT_TURN_M or float(s[14]) + SONAR_RING_RADIUS_M < FRONT_RIGHT_TURN_M


def reflex_action(actions_deg_s: npt.ArrayLike) -> int:
    """The follower's turn when something is close ahead: the index of the hardest left
    turn (the largest rate, positive counter-clockwise) among ``actions_deg_s``."""
    return int(np.argmax(np.asarray(actions_deg_s, dtype=np.float64)))


def close_ahead_rows(sonar_m: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """:func:`close_ahead` of each scan in a batch ``(n, 16)``."""
    s = np.atleast_2d(np.asarray(sonar_m, dtype=np.float64))
    front = s[:, list(_FRONT)].min(axis=1) + SONAR_RING_RADIUS_M
    return (front < FRONT_TURN_M) | (s[:, 14] + SONAR_RING_RADIUS_M < FRONT_RIGHT_TURN_M)
