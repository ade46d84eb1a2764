"""The driver interface's own helpers: the contact test and the speed limit."""

import numpy as np

from drivers.base import (
    LINEAR_SPEED_M_S,
    MAX_LINEAR_SPEED_M_S,
    N_BUMPERS,
    REAR_BUMPERS,
    Observation,
    Pose,
    clip_speed,
)


def _obs(bumpers: np.ndarray) -> Observation:
    return Observation(np.full(16, 1.0), bumpers, Pose(0.0, 0.0, 0.0), 0.0)


def test_bumped_sees_every_single_switch_and_nothing_else() -> None:
    assert _obs(np.zeros(N_BUMPERS, dtype=bool)).bumped is False
    for k in range(N_BUMPERS):
        bumpers = np.zeros(N_BUMPERS, dtype=bool)
        bumpers[k] = True
        assert _obs(bumpers).bumped is True


def test_bumped_is_right_for_other_layouts_of_the_array() -> None:
    assert _obs(np.zeros(40, dtype=bool)[::2]).bumped is False  # a strided view
    assert _obs(np.zeros(N_BUMPERS, dtype=np.int64)).bumped is False  # wider elements
    wide = np.zeros(N_BUMPERS, dtype=np.int64)
    wide[7] = 1
    assert _obs(wide).bumped is True
    assert _obs(np.ones(5, dtype=bool)).bumped is True  # a short array, checked in full


def test_speeds_are_clipped_either_way_and_the_rear_is_behind_the_centre_line() -> None:
    assert MAX_LINEAR_SPEED_M_S == LINEAR_SPEED_M_S
    assert clip_speed(-1.0) == -MAX_LINEAR_SPEED_M_S and clip_speed(1.0) == MAX_LINEAR_SPEED_M_S
    assert clip_speed(-0.05) == -0.05
    bearings = np.arange(N_BUMPERS) * 360.0 / N_BUMPERS
    behind = {k for k in range(N_BUMPERS) if np.cos(np.radians(bearings[k])) < -1e-9}
    assert set(REAR_BUMPERS) == behind
