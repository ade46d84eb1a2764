"""Clocks for the control loop: real time for a robot, fast for the twin, fake for tests.

The loop never sleeps for a fixed interval. It asks a :class:`Ticker` for the next tick,
and the ticker waits until a deadline on a fixed grid, ``t0 + k * period``: the next
deadline is the previous one plus one period, computed from the tick index so that
rounding cannot accumulate either. Work done inside a tick therefore shifts nothing:
a tick that starts 2 ms late is followed by one that starts on time.

A clock only says what time it is and how to wait until a time:

- :class:`RealClock`: the event loop's monotonic clock and ``asyncio`` timers.
- :class:`FastClock`: virtual time that jumps to each deadline without sleeping (training
  and tests in the twin, as fast as the CPU allows).
- :class:`FakeClock`: a fast clock that tests can push forward to fake a slow tick.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import math
from collections.abc import AsyncIterator
from typing import NamedTuple

from drivers.base import TICK_S


class Clock(abc.ABC):
    """A time source the loop schedules its ticks on."""

    #: True when waiting takes wall-clock time (a robot or a live demo).
    realtime: bool = False

    @abc.abstractmethod
    def now(self) -> float:
        """Seconds on this clock's monotonic time line."""

    @abc.abstractmethod
    async def sleep_until(self, t: float) -> None:
        """Return once :meth:`now` has reached ``t`` (at once when it already has)."""

    def watchdog(self, t: float) -> contextlib.AbstractAsyncContextManager[object]:
        """A context that cancels what it guards if it is still running at time ``t``.

        Only a real clock can do this: in virtual time nothing runs "too long" while
        awaiting. The loop checks overruns after each tick as well, so a fake or fast
        clock still sees a slow tick, just once it has ended.
        """
        return contextlib.nullcontext()


class RealClock(Clock):
    """Wall-clock time of the running event loop (``loop.time()``, monotonic).

    Args:
        spin_s: wake this long before a deadline and spin for the rest. The event loop's
            ``epoll`` timeout has a resolution of 1 ms and rounds up, so a plain timer
            wakes up to a millisecond late; spinning the last stretch costs at most
            ``spin_s`` of CPU per tick (0.5 % at the default) and takes that away.
            0 disables it.
    """

    realtime = True

    def __init__(self, spin_s: float = 0.0015) -> None:
        if spin_s < 0:
            raise ValueError("spin_s must be >= 0")
        self.spin_s = float(spin_s)

    def now(self) -> float:
        """Seconds of the event loop's monotonic clock."""
        return asyncio.get_running_loop().time()

    async def sleep_until(self, t: float) -> None:
        """Sleep on an ``asyncio`` timer set for ``t`` itself, not for a duration."""
        loop = asyncio.get_running_loop()
        wake = t - self.spin_s
        if wake > loop.time():
            done: asyncio.Future[None] = loop.create_future()
            # call_at on the absolute time: the time spent getting here is not added on.
            handle = loop.call_at(wake, _resolve, done)
            try:
                await done
            finally:
                handle.cancel()
        while loop.time() < t:
            pass

    def watchdog(self, t: float) -> contextlib.AbstractAsyncContextManager[object]:
        """Cancel the guarded block if it is still running at ``t`` (loop time)."""
        return asyncio.timeout_at(t)


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


class FastClock(Clock):
    """Virtual time that jumps straight to each deadline: no sleeping at all.

    Every ``yield_every`` waits it yields to the event loop once, so that other tasks (a
    checkpoint being written, a network link, a cancellation) make progress while the
    twin runs flat out. Not at every wait: one pass of the event loop costs about 15 us,
    a third of a whole twin tick; every 64 ticks is every 3 or 4 ms.
    """

    realtime = False

    def __init__(self, start_s: float = 0.0, *, yield_every: int = 64) -> None:
        if yield_every < 1:
            raise ValueError("yield_every must be >= 1")
        self._now = float(start_s)
        self.yield_every = int(yield_every)
        self._waits = 0

    def now(self) -> float:
        """The virtual time."""
        return self._now

    async def sleep_until(self, t: float) -> None:
        """Jump to ``t`` (never backwards); now and then, yield to the event loop."""
        if self.jump_to(t):
            await asyncio.sleep(0)

    def jump_to(self, t: float) -> bool:
        """Jump to ``t`` without awaiting; True when it is time to yield to the loop."""
        if t > self._now:
            self._now = t
        self._waits += 1
        return self._waits % self.yield_every == 0


class FakeClock(FastClock):
    """A fast clock for tests: :meth:`advance` fakes time spent working in a tick."""

    def __init__(self, start_s: float = 0.0) -> None:
        super().__init__(start_s, yield_every=1)
        self.waits: list[float] = []

    def advance(self, dt_s: float) -> None:
        """Move time forward by ``dt_s`` seconds, as if a tick's work took that long."""
        if dt_s < 0:
            raise ValueError("time does not go backwards")
        self._now += dt_s

    def jump_to(self, t: float) -> bool:
        """Record the deadline waited for, then jump to it."""
        self.waits.append(float(t))
        return super().jump_to(t)


class TickStart(NamedTuple):
    """When a tick began, against when it should have.

    Attributes:
        slot: the tick's slot on the deadline grid (0 for the first tick).
        deadline: when the tick was due, on the clock's time line.
        started: when it actually began.
        missed: grid slots skipped just before this tick because the loop was more
            than one period late (0 in a healthy loop).
        lateness_s: how late the tick began (never negative).
    """

    slot: int
    deadline: float
    started: float
    missed: int
    lateness_s: float


class Ticker:
    """Deadline-scheduled ticks on a clock: deadline k is ``t0 + k * period_s``.

    A tick later than its deadline starts at once; a tick later than one whole period
    has missed its slot: the ticker moves on to the latest slot already due, counts the
    slots skipped, and reports them in :attr:`TickStart.missed` so the loop can stop the
    robot and say so.
    """

    def __init__(self, clock: Clock, period_s: float = TICK_S) -> None:
        if not period_s > 0:
            raise ValueError("the tick period must be positive")
        self.clock = clock
        self.period_s = float(period_s)
        self._t0: float | None = None
        self._k = -1
        self.missed_total = 0
        self._fast = clock if isinstance(clock, FastClock) else None
        self.yield_due = False

    def deadline(self, index: int) -> float:
        """The deadline of grid slot ``index``."""
        if self._t0 is None:
            raise RuntimeError("the ticker has not started")
        return self._t0 + index * self.period_s

    async def next(self) -> TickStart:
        """Wait for the next tick's deadline and say how late it began."""
        if self._fast is not None:
            start = self.next_virtual()
            if self.yield_due:
                await asyncio.sleep(0)
            return start
        due = self._due()
        await self.clock.sleep_until(due)
        return self._began(due, self.clock.now())

    def next_virtual(self) -> TickStart:
        """The next tick on a :class:`FastClock`, at once (no coroutine to await).

        Afterwards :attr:`yield_due` says whether the caller should now let the event
        loop run once (the fast clock's ``yield_every``).
        """
        fast = self._fast
        if fast is None:
            raise RuntimeError("next_virtual needs a FastClock")
        t0 = self._t0
        if t0 is None:
            t0 = self._t0 = fast.now()
        k = self._k + 1
        due = t0 + k * self.period_s
        self.yield_due = fast.jump_to(due)
        now = fast.now()
        if now - due > self.period_s:  # a fake clock pushed past a whole period
            return self._began(due, now)
        # The common case inline: on time, nothing missed (this runs every fast tick).
        self._k = k
        late = now - due
        return TickStart(k, due, now, 0, late if late > 0.0 else 0.0)

    def _due(self) -> float:
        if self._t0 is None:
            self._t0 = self.clock.now()
        return self._t0 + (self._k + 1) * self.period_s

    def _began(self, due: float, now: float) -> TickStart:
        t0 = self._t0
        assert t0 is not None
        k = self._k + 1
        missed = 0
        if now - due > self.period_s:
            # Skip to the latest slot already due; the ones in between never happened.
            latest = math.floor((now - t0) / self.period_s)
            missed = latest - k
            k = latest
            due = t0 + k * self.period_s
        self._k = k
        self.missed_total += missed
        late = now - due
        return TickStart(k, due, now, missed, late if late > 0.0 else 0.0)

    async def ticks(self) -> AsyncIterator[TickStart]:
        """Tick forever (the caller decides when to stop)."""
        while True:
            yield await self.next()
