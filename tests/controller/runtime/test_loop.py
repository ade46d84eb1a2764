"""The control loop's own behaviour: timing, safety stops, and every way out."""

import asyncio

import pytest

from controller.learning.api import Relocate
from controller.runtime.brain import LearnerBrain
from controller.runtime.clock import FakeClock, RealClock
from controller.runtime.loop import ControlLoop, TickRecord
from drivers.base import Observation, Pose

from ..fakes import ConstantPolicy, RecordingDriver


async def test_runs_the_tick_budget_and_stops_at_the_end() -> None:
    driver = RecordingDriver()
    records: list[TickRecord] = []
    loop = ControlLoop(
        driver, FakeClock(), ConstantPolicy(12.0), sinks=[records.append], max_ticks=5
    )
    stats = await loop.run()
    assert stats.ticks == 5
    assert driver.commands == [12.0] * 5 + [None]
    assert [r.tick for r in records] == [0, 1, 2, 3, 4]
    assert records[2].robot_time_s == pytest.approx(0.6)
    assert records[0].policy_id == "const" and records[0].stage == "run"


async def test_turns_beyond_the_robot_limit_are_clipped() -> None:
    driver = RecordingDriver()
    await ControlLoop(driver, FakeClock(), ConstantPolicy(500.0), max_ticks=1).run()
    assert driver.commands == [60.0, None]


async def test_a_bumper_commands_stop_in_the_same_tick() -> None:
    driver = RecordingDriver(bumped_at={3})
    records: list[TickRecord] = []
    loop = ControlLoop(
        driver, FakeClock(), ConstantPolicy(5.0), sinks=[records.append], max_ticks=6
    )
    stats = await loop.run()
    # Tick 3 observed the contact: its command is a stop, not the policy's 5 deg/s.
    assert driver.commands == [5.0, 5.0, 5.0, None, 5.0, 5.0, None]
    assert records[3].bumped and records[3].action_deg_s is None
    assert "bumper_stop" in records[3].events
    assert stats.bumper_stops == 1


async def test_an_overrun_tick_commands_stop() -> None:
    clock = FakeClock()

    def slow_tick(tick: int) -> None:
        if tick == 2:
            clock.advance(0.7)  # this tick's work runs past the next deadline

    driver = RecordingDriver(on_observe=slow_tick)
    records: list[TickRecord] = []
    loop = ControlLoop(driver, clock, ConstantPolicy(7.0), sinks=[records.append], max_ticks=5)
    stats = await loop.run()
    # The overrun tick's late command is followed at once by a stop, in that tick.
    assert driver.commands[:4] == [7.0, 7.0, 7.0, None]
    assert driver.commands[4:] == [7.0, 7.0, None]
    assert stats.overruns == 1
    assert stats.missed_ticks == 1
    assert "overrun_stop" in records[2].events and records[2].action_deg_s is None


async def test_the_real_clock_watchdog_stops_a_tick_stuck_in_an_await() -> None:
    class HangingDriver(RecordingDriver):
        async def observe(self) -> Observation:
            if self.observed == 1:
                self.observed += 1
                await asyncio.sleep(10)  # a serial reply that never comes
            return await super().observe()

    driver = HangingDriver()
    loop = ControlLoop(driver, RealClock(), ConstantPolicy(3.0), max_ticks=3, period_s=0.05)
    stats = await asyncio.wait_for(loop.run(), timeout=5)
    assert stats.overruns == 1
    assert driver.commands[:2] == [3.0, None]
    assert driver.commands[-1] is None


async def test_cancellation_commands_stop() -> None:
    driver = RecordingDriver()
    loop = ControlLoop(driver, RealClock(), ConstantPolicy(4.0), period_s=0.01)
    task = asyncio.create_task(loop.run())
    while driver.observed < 3:
        await asyncio.sleep(0.005)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert driver.commands[-1] is None
    assert loop.stats.end_reason == "cancelled"


async def test_an_exception_in_the_brain_commands_stop() -> None:
    class Broken(ConstantPolicy):
        def decide(self, obs: Observation) -> float:
            if self.seen == 2:
                raise RuntimeError("perception model missing")
            return super().decide(obs)

    driver = RecordingDriver()
    with pytest.raises(RuntimeError):
        await ControlLoop(driver, FakeClock(), Broken(2.0), max_ticks=10).run()
    assert driver.commands == [2.0, 2.0, None]


async def test_the_driver_context_stops_after_the_loop_and_before_close() -> None:
    driver = RecordingDriver()
    async with driver:
        await ControlLoop(driver, FakeClock(), ConstantPolicy(1.0), max_ticks=2).run()
    assert driver.events == ["connect", "stop", "stop", "close"]


async def test_tick_start_hooks_can_swap_the_brain_at_a_tick_boundary() -> None:
    driver = RecordingDriver()
    new = ConstantPolicy(-9.0)

    def swap(loop: ControlLoop) -> None:
        if loop.stats.ticks == 2:
            loop.brain = new

    await ControlLoop(
        driver, FakeClock(), ConstantPolicy(9.0), on_tick_start=[swap], max_ticks=4
    ).run()
    assert driver.commands == [9.0, 9.0, -9.0, -9.0, None]


async def test_a_failing_sink_does_not_stop_the_loop() -> None:
    def broken(record: TickRecord) -> None:
        raise OSError("queue gone")

    driver = RecordingDriver()
    stats = await ControlLoop(
        driver, FakeClock(), ConstantPolicy(1.0), sinks=[broken], max_ticks=3
    ).run()
    assert stats.ticks == 3 and stats.sink_errors == 3


class _Relocating:
    """A learner-shaped brain that asks for a relocation on its third tick."""

    def __init__(self) -> None:
        self.n = 0
        self.seen: list[Pose] = []

    def act(self, obs: Observation) -> object:
        self.n += 1
        self.seen.append(obs.pose)
        if self.n == 3:
            return Relocate(Pose(1.0, 2.0, 0.5), ())
        return 0.0

    def note_retrace_ticks(self, n: int) -> None:
        pass

    @property
    def status(self) -> object:
        class S:
            stage = "explore"
            state = 4
            reward = -1.0
            converged = False

        return S()


async def test_a_relocation_places_a_body_that_can_be_placed() -> None:
    driver = RecordingDriver()
    brain = _Relocating()
    records: list[TickRecord] = []
    await ControlLoop(
        driver, FakeClock(), LearnerBrain(brain), sinks=[records.append], max_ticks=4
    ).run()
    assert driver.placed == [Pose(1.0, 2.0, 0.5)]
    assert brain.seen[3] == Pose(1.0, 2.0, 0.5)  # the next act sees the new pose
    assert driver.commands == [0.0, 0.0, None, 0.0, None]
    assert records[0].stage == "explore" and records[0].state == 4
    assert records[0].reward == -1.0


async def test_a_lost_link_stops_the_robot_and_ends_the_run_after_its_timeout() -> None:
    from drivers.base import DriverError

    clock = FakeClock()

    class Flaky(RecordingDriver):
        @property
        def link_up(self) -> bool:
            return not 2 <= self.observed - 1 <= 3 and self.observed - 1 < 6

    driver = Flaky()
    policy = ConstantPolicy(6.0)
    records: list[TickRecord] = []
    loop = ControlLoop(
        driver, clock, policy, sinks=[records.append], max_ticks=20, link_timeout_s=1.0
    )
    with pytest.raises(DriverError, match="down"):
        await loop.run()
    stages = [r.stage for r in records]
    # Ticks 2-3: link down, the brain is not asked and the robot is stopped once; back at
    # tick 4; down for good from tick 6, and the run ends once that lasts over 1 s.
    assert stages[:6] == ["run", "run", "link_down", "link_down", "run", "run"]
    assert driver.commands[:5] == [6.0, 6.0, None, 6.0, 6.0]
    assert policy.seen == 4
    assert driver.commands[-1] is None


async def test_without_backing_off_a_contact_that_lasts_ends_the_run_as_stuck() -> None:
    from controller.runtime.step import RobotStuckError

    driver = RecordingDriver(bumped_at=set(range(2, 100)))
    loop = ControlLoop(
        driver, FakeClock(), ConstantPolicy(5.0), max_ticks=50, stuck_after_ticks=4, backoff=None
    )
    with pytest.raises(RobotStuckError, match="cannot back away"):
        await loop.run()
    assert driver.commands == [5.0, 5.0, None, None, None, None, None]
    assert loop.stats.bumper_stops == 1


async def test_a_held_contact_is_backed_away_from_then_the_policy_drives_again() -> None:
    from controller.runtime.backoff import BackOffSettings

    driver = RecordingDriver(bumped_at={2, 3, 4})  # front switch; clear from tick 5
    records: list[TickRecord] = []
    # The fake's odometry never moves: each turn in place runs its tick limit.
    settings = BackOffSettings(speed_m_s=0.1, move_ticks=3, turn_deg_s=60.0, max_turn_ticks=2)
    loop = ControlLoop(
        driver,
        FakeClock(),
        ConstantPolicy(5.0),
        sinks=[records.append],
        max_ticks=10,
        backoff=settings,
    )
    stats = await loop.run()
    # Tick 2: stop at once. A head-on contact needs no turn to face it: ticks 3-5 back
    # up straight, 6-7 turn in place (the sonars read alike on both sides: left), tick 8
    # stops the back-off and the policy drives on in the same tick.
    assert driver.commands == [5.0, 5.0, None, 0.0, 0.0, 0.0, 60.0, 60.0, None, 5.0, 5.0, None]
    assert driver.speeds[3:8] == [-0.1, -0.1, -0.1, 0.0, 0.0]
    assert [r.stage for r in records[3:8]] == ["back_off"] * 5
    assert "backoff_start" in records[3].events and "backoff_free" in records[8].events
    assert records[8].stage == "run" and records[8].action_deg_s == 5.0
    assert stats.backoffs == 1 and stats.backoff_ticks == 5 and stats.bumper_stops == 1


async def test_a_rear_contact_while_backing_up_stops_at_once() -> None:
    class Wall(RecordingDriver):
        async def observe(self) -> Observation:
            obs = await super().observe()
            if self.observed - 1 == 5:  # the second tick of backing up meets something
                obs.bumpers[10] = True
            return obs

    driver = Wall(bumped_at={2, 3})
    records: list[TickRecord] = []
    loop = ControlLoop(driver, FakeClock(), ConstantPolicy(5.0), sinks=[records.append])
    loop.max_ticks = 7
    await loop.run()
    assert driver.commands[:6] == [5.0, 5.0, None, 0.0, 0.0, None]
    assert driver.speeds[3:5] == [-0.1, -0.1]
    assert "bumper_stop" in records[5].events and records[5].action_deg_s is None
    # The rear contact is gone on tick 6: nothing holds the robot and the policy drives.
    assert driver.commands[6:] == [5.0, None]


async def test_back_offs_that_leave_the_robot_held_end_the_run_as_stuck() -> None:
    from controller.runtime.backoff import BackOffSettings
    from controller.runtime.step import RobotStuckError

    driver = RecordingDriver(bumped_at=set(range(2, 100)))
    loop = ControlLoop(
        driver,
        FakeClock(),
        ConstantPolicy(5.0),
        max_ticks=50,
        backoff=BackOffSettings(move_ticks=2, max_turn_ticks=1, max_attempts=2),
    )
    with pytest.raises(RobotStuckError, match="2 back-offs in a row"):
        await loop.run()
    # Stop; two back-offs of two ticks, each ended by a stop; the final stop on the way out.
    assert driver.commands == [5.0, 5.0, None, 0.0, 0.0, None, 0.0, 0.0, None, None]
    assert loop.stats.backoffs == 2


async def test_a_robot_boxed_in_front_and_behind_ends_the_run_as_stuck() -> None:
    from controller.runtime.step import RobotStuckError

    class Boxed(RecordingDriver):
        async def observe(self) -> Observation:
            obs = await super().observe()
            if self.observed - 1 >= 2:
                obs.bumpers[[0, 10]] = True
            return obs

    driver = Boxed()
    loop = ControlLoop(driver, FakeClock(), ConstantPolicy(5.0), max_ticks=50)
    with pytest.raises(RobotStuckError, match="boxed in"):
        await loop.run()
    assert driver.commands == [5.0, 5.0, None, None]


async def test_without_place_or_a_recorded_path_the_next_episode_starts_where_it_is() -> None:
    from drivers.base import Capabilities

    driver = RecordingDriver()
    driver.capabilities = Capabilities(place=False)
    brain = _Relocating()  # asks for (1, 2) with an empty path on its third tick
    records: list[TickRecord] = []
    loop = ControlLoop(
        driver, FakeClock(), LearnerBrain(brain), sinks=[records.append], max_ticks=5
    )
    stats = await loop.run()
    assert driver.placed == [] and stats.retrace_ticks == 0
    assert "start_here" in records[2].events
    assert brain.seen[3] == Pose(0.0, 0.0, 0.0)  # the learner goes on from here
    assert driver.commands == [0.0, 0.0, None, 0.0, 0.0, None]
