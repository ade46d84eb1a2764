"""The per-tick state lookup gives exactly the batch search's states."""

import numpy as np
import pytest

from controller.perception.model import default_perception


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
