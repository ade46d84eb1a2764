"""What the robot can tell from its own sonars, shared by the twin's rewards and tests.

The learner's reinforcement must come from the sonars, not from the twin's ground truth
(METHOD.md); this is that estimate, kept here, at the bottom of the import graph, so the
gym environment, the controller and the tests all use one rule.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from sim.sonar import SONAR_MOUNT_M

# The sonars that look right: -135 to -45 deg from the heading (sonar 12 points at -90).
RIGHT_SONARS = (10, 11, 12, 13, 14)


def right_wall_distance_from_sonar(sonar_m: npt.NDArray[np.float64]) -> float:
    """Distance from the robot's centre to the wall on its right, from the sonars alone.

    The nearest right-hand reading plus the ring radius: a reading is the range along the
    nearest echoing ray, so for a wall whose normal falls inside the right cones this is
    within about 2 % of the perpendicular distance (rays 6.25 deg apart), plus the
    half-inch quantisation.

    Args:
        sonar_m: the 16 readings, metres.
    """
    s = sonar_m
    return SONAR_MOUNT_M + float(min(s[10], s[11], s[12], s[13], s[14]))
