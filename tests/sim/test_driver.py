"""The twin behind the driver interface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import MAX_TURN_DEG_S, N_BUMPERS, N_SONARS, TICK_S, Pose
from sim.driver import SimDriver
from sim.maps import MapError, load_map


async def test_observe_command_cycle_advances_one_tick() -> None:
    async with SimDriver("training", seed=1, record=True) as drv:
        obs = await drv.observe()
        assert obs.sonar_m.shape == (N_SONARS,) and obs.sonar_m.dtype == np.float64
        assert obs.bumpers.shape == (N_BUMPERS,) and obs.bumpers.dtype == np.bool_
        x0 = obs.pose.x
        await drv.command(0.0)
        obs = await drv.observe()
        assert obs.time_s == pytest.approx(TICK_S)
        assert obs.pose.x > x0
    # Leaving the block stops the robot.
    assert drv.commands == [0.0, None]


async def test_commands_are_clipped_and_nan_stops() -> None:
    drv = SimDriver("training", seed=1, record=True)
    await drv.command(500.0)
    await drv.command(-500.0)
    await drv.command(math.nan)
    assert drv.commands == [MAX_TURN_DEG_S, -MAX_TURN_DEG_S, None]
    assert drv.stopped


async def test_place_teleports_and_capabilities_say_so() -> None:
    drv = SimDriver(load_map("door"), seed=2)
    assert drv.capabilities.place and drv.capabilities.ground_truth
    await drv.place(Pose.from_deg(3.0, 1.0, 90.0))
    obs = drv.observe_sync()
    assert (obs.pose.x, obs.pose.y) == (3.0, 1.0)
    assert obs.pose.heading == pytest.approx(math.pi / 2)


def test_start_pose_and_unknown_map() -> None:
    drv = SimDriver("test", seed=0, start=Pose(2.0, 0.5, 0.0))
    assert drv.twin.pose == (2.0, 0.5, 0.0)
    assert drv.twin.right_wall_distance_m() == pytest.approx(0.5, abs=1e-3)
    with pytest.raises(MapError):
        SimDriver("atlantis")


def test_same_seed_same_readings() -> None:
    a, b = SimDriver("corridor", seed=9), SimDriver("corridor", seed=9)
    for k in range(100):
        a.command_sync(10.0 * math.sin(k))
        b.command_sync(10.0 * math.sin(k))
        oa, ob = a.observe_sync(), b.observe_sync()
        assert (oa.sonar_m == ob.sonar_m).all() and oa.pose == ob.pose


def test_twin_constants_agree_with_the_driver_interface() -> None:
    # sim cannot import drivers (imports flow one way), so the twin keeps its own copies.
    import drivers.base as base
    import sim.sonar as sonar
    import sim.twin as twin

    assert twin.TICK_S == base.TICK_S
    assert twin.LINEAR_SPEED_M_S == base.LINEAR_SPEED_M_S
    assert twin.MAX_TURN_DEG_S == base.MAX_TURN_DEG_S
    assert twin.N_BUMPERS == base.N_BUMPERS
    assert sonar.N_SONARS == base.N_SONARS
    assert sonar.SONAR_SPACING_DEG == base.SONAR_SPACING_DEG


def test_a_long_run_keeps_no_command_unless_recording() -> None:
    # A twin driven for hours must not grow a list a tick; --record and tests ask for it.
    quiet, recording = SimDriver("training", seed=1), SimDriver("training", seed=1, record=True)
    for drv in (quiet, recording):
        for _ in range(50):
            drv.command_sync(5.0)
        drv.stop_sync()
    assert quiet.commands == [] and quiet.speeds == []
    assert recording.commands == [5.0] * 50 + [None]
