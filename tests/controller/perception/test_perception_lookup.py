"""The per-tick state lookup gives exactly the batch search's states."""

import numpy as np
import pytest

from controller.perception.model import (
    FRONT_SONARS,
    LEFT_SONARS,
    RIGHT_SONARS,
    SONAR_GROUPS,
    default_perception,
    fit_perception,
)


@pytest.mark.parametrize("task", ["wall-following", "door-traversal"])
def test_one_scan_lookup_equals_the_batch_search(task: str) -> None:
    perception = default_perception(task)
    rng = np.random.default_rng(7)
    # Uniform scans, and near scans quantised to inches as the robot reports them.
    scans = np.concatenate(
        [
            rng.uniform(0.1, 7.0, size=(2000, 16)),
            np.round(rng.uniform(0.15, 1.5, size=(2000, 16)) / 0.0254) * 0.0254,
        ]
    )
    batch = perception.states(scans)
    one_by_one = np.array([perception.state(scan) for scan in scans])
    np.testing.assert_array_equal(one_by_one, batch)
    assert len(set(batch.tolist())) > 50  # the scans reach many states, not a corner


def test_three_groups_tabulate_in_blocks_and_see_the_left() -> None:
    rng = np.random.default_rng(3)
    scans = rng.uniform(0.2, 3.5, size=(3000, 16))
    model = fit_perception(
        scans, np.random.default_rng(4), groups=SONAR_GROUPS["all-round"], epochs=4
    )
    assert [g["sonars"] for g in model.params["groups"]] == [
        list(LEFT_SONARS),
        list(FRONT_SONARS),
        list(RIGHT_SONARS),
    ]
    # 64 x 64 x 64 combinations: more than one block of the table.
    probe = rng.uniform(0.15, 3.5, size=(1500, 16))
    np.testing.assert_array_equal(
        np.array([model.state(scan) for scan in probe]), model.states(probe)
    )
    # A post close on the left, seen only by sonars 3 to 6, changes the state where the
    # paper's front and right groups cannot tell.
    clear = np.full(16, 2.5)
    left_post = clear.copy()
    left_post[[3, 4, 5]] = 0.3
    front_right = fit_perception(scans, np.random.default_rng(4), epochs=4)
    assert front_right.state(clear) == front_right.state(left_post)
    assert model.features(clear).tolist() != model.features(left_post).tolist()
