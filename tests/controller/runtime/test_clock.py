"""Deadline scheduling: ticks stay on the grid whatever the work inside them costs."""

import asyncio

import pytest

from controller.runtime.clock import FakeClock, RealClock, Ticker


async def test_deadlines_do_not_drift_over_10000_ticks() -> None:
    clock = FakeClock(start_s=1000.0)
    ticker = Ticker(clock, 0.3)
    starts = []
    for k in range(10_000):
        start = await ticker.next()
        starts.append(start)
        # Work of varying length inside each tick, always shorter than a period.
        clock.advance(0.001 * (k % 250))
    last = starts[-1]
    assert last.slot == 9_999
    # Deadline k is t0 + k * period exactly: no accumulated sleep error.
    assert last.deadline == pytest.approx(1000.0 + 9_999 * 0.3, abs=1e-9)
    assert all(s.missed == 0 for s in starts)
    assert max(s.lateness_s for s in starts) == 0.0
    # A "sleep 0.3 after the work" loop would have drifted by the sum of the work.
    assert clock.now() < 1000.0 + 10_000 * 0.3


async def test_a_tick_later_than_one_period_skips_its_slot() -> None:
    clock = FakeClock()
    ticker = Ticker(clock, 0.3)
    await ticker.next()  # tick 0 at t = 0
    clock.advance(0.75)  # the work of tick 0 ran past the deadlines at 0.3 and 0.6
    late = await ticker.next()
    assert late.missed == 1
    assert late.slot == 2
    assert late.lateness_s == pytest.approx(0.15)
    following = await ticker.next()
    assert following.slot == 3 and following.deadline == pytest.approx(0.9)
    assert ticker.missed_total == 1


@pytest.mark.usefixtures("realtime_process")  # no full collection of the session's heap
async def test_real_clock_waits_for_absolute_deadlines() -> None:
    clock = RealClock()
    ticker = Ticker(clock, 0.02)
    starts = [await ticker.next() for _ in range(10)]
    t0 = starts[0].deadline
    assert starts[-1].deadline == pytest.approx(t0 + 9 * 0.02)
    assert all(s.started >= s.deadline for s in starts)
    assert max(s.lateness_s for s in starts) < 0.02


async def test_real_clock_watchdog_cancels_a_stuck_await() -> None:
    clock = RealClock()
    with pytest.raises(TimeoutError):
        async with clock.watchdog(clock.now() + 0.01):
            await asyncio.sleep(1.0)
