"""A twin restored from a snapshot goes on exactly as the original; none is given in contact."""

import math

import numpy as np
import pytest

from sim.driver import SimDriver
from sim.maps import load_map
from sim.twin import Twin

SPEC = load_map("training")


def _drive(twin: Twin, rng: np.random.Generator, ticks: int) -> list[tuple[float, ...]]:
    """Random turns; after a contact the robot is put at a start, as a learner's is."""
    seen = []
    for _ in range(ticks):
        if twin.bumped:
            twin.halt()
            x, y, h = SPEC.starts[int(rng.integers(len(SPEC.starts)))]
            twin.place(x, y, math.radians(h))
        else:
            twin.step(float(rng.choice([-40.0, -20.0, 0.0, 20.0, 40.0])))
        seen.append((*twin.pose, *twin.sonar_m(), float(twin.bumped)))
    return seen


@pytest.mark.parametrize("ticks", [40, 333, 1200])
def test_a_restored_twin_goes_on_as_the_original(ticks: int) -> None:
    original = Twin(SPEC, np.random.default_rng(5))
    commands = np.random.default_rng(9)
    _drive(original, commands, ticks)
    while (state := original.snapshot()) is None:
        _drive(original, commands, 1)
    # Another twin, with a history of its own, put where the original is.
    other = Twin(SPEC, np.random.default_rng(123))
    _drive(other, np.random.default_rng(3), 500)
    other.restore(state)
    assert other.snapshot() == state
    same_commands = np.random.default_rng()
    same_commands.bit_generator.state = commands.bit_generator.state
    before = original.collisions
    assert _drive(other, same_commands, 2000) == _drive(original, commands, 2000)
    assert original.collisions > before + 10  # the stretch compared has its contacts


def test_no_snapshot_while_a_contact_is_cached() -> None:
    twin = Twin(SPEC, np.random.default_rng(1))
    ticks = 0
    while not twin.bumped:
        twin.step(-40.0)  # circles into the wall on the right sooner or later
        ticks += 1
        assert ticks < 2000
    assert twin.snapshot() is None
    x, y, h = SPEC.starts[0]
    twin.halt()
    twin.place(x, y, math.radians(h))
    # Placed clear of it, the contact stays in Chipmunk's cache until the next steps.
    assert twin.snapshot() is None
    twin.step(0.0)
    assert twin.snapshot() is not None


def test_a_snapshot_of_another_kind_is_refused() -> None:
    driver = SimDriver(SPEC, seed=0)
    state = driver.snapshot()
    assert state is not None
    quiet = SimDriver(SPEC, seed=0, noise=False)
    with pytest.raises(ValueError, match="noise"):
        quiet.restore(state)
    for key, value in (("pose", [0.0, 1.0]), ("collisions", -1), ("bumpers", [True])):
        with pytest.raises(ValueError, match=key):
            driver.restore({**state, "twin": {**state["twin"], key: value}})
    with pytest.raises(ValueError, match="generator"):
        driver.restore({**state, "twin": {**state["twin"], "noise": {"rng": {}, "row": 0}}})
