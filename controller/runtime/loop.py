"""The control loop: one 300 ms tick at a time, the same code on the twin and the robot.

Each tick: wait for its deadline, run the tick-start hooks (where a deployment swaps the
brain), observe, let :class:`~controller.runtime.step.TickStep` decide (the safety
rules: back-off, retrace, bumper stop, guard, around the brain's proposal), apply its
commands to the body, publish a :class:`TickRecord` to the sinks. What the loop itself
adds is what needs a clock or the body's link:

- a body that reports its link down (``link_up`` False) is not acted on: stop once, wait,
  and end the run with a :class:`~drivers.base.DriverError` after ``link_timeout_s``;
- a tick whose work is not done by the next tick's deadline (an overrun of more than one
  period) commands stop and is counted; on a real clock a watchdog cancels such a tick
  while it is still stuck in an await;
- every way out of :meth:`ControlLoop.run` (the tick budget, :meth:`ControlLoop.request_stop`,
  an exception, cancellation, which is how SIGINT and SIGTERM arrive) commands stop. The
  loop does not close the driver: its owner does, after the loop has returned.

``train``, ``evaluate``, ``run`` and every bench drive through this loop (the fast clock
on the twin), so every figure is measured on the code a robot runs. Nothing here blocks:
sinks only enqueue, and checkpoints are written by :class:`CheckpointWriter` in a worker
thread.
"""

from __future__ import annotations

import asyncio
import gc
import inspect
import logging
import sys
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from controller.learning.api import OnlineLearner
from controller.runtime.backoff import BackOffSettings
from controller.runtime.brain import Brain, Policy, as_brain
from controller.runtime.clock import Clock, FastClock, Ticker
from controller.runtime.guard import CollisionGuard
from controller.runtime.retrace import RetraceSettings
from controller.runtime.score import TaskScore
from controller.runtime.step import (
    DEFAULT_BACKOFF,
    Command,
    Event,
    LoopStats,
    Move,
    Place,
    TickStep,
)
from drivers.base import TICK_S, Driver, DriverError, Pose, SyncBody

log = logging.getLogger(__name__)


Sink = Callable[["TickRecord"], None]
TickHook = Callable[["ControlLoop"], Awaitable[None] | None]
#: Makes a sink for the loop it is given (a view that also reads the loop's brain, its
#: step's score and its counters); the drives that build their own loop take these.
Watcher = Callable[["ControlLoop"], Sink]


class TickRecord(NamedTuple):
    """What happened in one tick (sent to every sink).

    A named tuple: immutable, and built every tick at a fraction of a frozen
    dataclass's cost (the fast twin ticks in about 60 us).

    Attributes:
        tick: ticks run by this loop before this one.
        robot_time_s: robot time at the start of the tick (ticks x 300 ms).
        state: the brain's perceptual state, if it has one.
        action_deg_s: the turn commanded; None when the robot was stopped.
        reward: this tick's reinforcement, if known.
        stage: what the brain was doing ("run", a learner stage, "retrace", ...).
        sonar_m: the 16 sonar ranges observed.
        bumped: a bumper switch was closed.
        policy_id: the running policy's id ("" while learning).
        lateness_s: how late the tick began against its deadline.
        events: safety events of this tick ("bumper_stop", "overrun_stop", ...).
        pose: the odometry pose observed (on the twin, the true pose).
        bumpers: the 20 bumper switches observed (True: closed).
    """

    tick: int
    robot_time_s: float
    state: int | None
    action_deg_s: float | None
    reward: float | None
    stage: str
    sonar_m: npt.NDArray[np.float64]
    bumped: bool
    policy_id: str
    lateness_s: float
    events: tuple[str, ...] = ()
    pose: Pose | None = None
    bumpers: npt.NDArray[np.bool_] | None = None


class ControlLoop:
    """Drive ``driver`` with ``brain`` on ``clock``, one tick per period.

    Args:
        driver: the body (connected by the caller, and closed by it afterwards).
        clock: :class:`~controller.runtime.clock.RealClock` on a robot, a fast clock in
            the twin.
        brain: a policy (``decide(obs) -> float``), an on-line learner, or either
            already wrapped (:mod:`controller.runtime.brain`). :attr:`brain` may be
            replaced between ticks, for instance by a tick-start hook.
        sinks: sync callables given each :class:`TickRecord`; they must not block.
        on_tick_start: callables run at each tick boundary with the loop as argument
            (a coroutine result is awaited).
        max_ticks: end after this many ticks (None: run until stopped).
        period_s: the tick period.
        stop_when: end the run after a tick for which this returns True (for example,
            the learner has converged).
        link_timeout_s: a body whose ``link_up`` stays False this long ends the run
            with a :class:`~drivers.base.DriverError` (None: wait for ever). While the
            link is down the brain is not called.
        step: the tick's safety rules (default: a :class:`TickStep` for this body with
            ``retrace``, ``stuck_after_ticks``, ``backoff``, ``guard`` and ``score``).
        retrace, stuck_after_ticks, backoff, guard, score: see :class:`TickStep`.
        stats: the counters to go on from (a resumed run's; default: all zero), which
            the step keeps too.
    """

    def __init__(
        self,
        driver: Driver,
        clock: Clock,
        brain: Brain | Policy | OnlineLearner,
        *,
        sinks: Sequence[Sink] = (),
        on_tick_start: Sequence[TickHook] = (),
        max_ticks: int | None = None,
        period_s: float = TICK_S,
        stop_when: Callable[[ControlLoop], bool] | None = None,
        link_timeout_s: float | None = 30.0,
        step: TickStep | None = None,
        retrace: RetraceSettings | None = None,
        stuck_after_ticks: int | None = 20,
        backoff: BackOffSettings | None = DEFAULT_BACKOFF,
        guard: CollisionGuard | None = None,
        score: TaskScore | None = None,
        stats: LoopStats | None = None,
    ) -> None:
        if max_ticks is not None and max_ticks < 0:
            raise ValueError("max_ticks must be >= 0")
        self.driver = driver
        self.clock = clock
        self.brain = brain  # the setter wraps it
        self.sinks: list[Sink] = list(sinks)
        self.on_tick_start: list[TickHook] = list(on_tick_start)
        self.max_ticks = max_ticks
        self.period_s = float(period_s)
        self.stop_when = stop_when
        self.link_timeout_s = link_timeout_s
        self.stats = stats if stats is not None else LoopStats()
        if step is None:
            step = TickStep(
                can_place=driver.capabilities.place,
                guard=guard,
                backoff=backoff,
                retrace=retrace,
                stuck_after_ticks=stuck_after_ticks,
                score=score,
            )
        step.stats = self.stats
        self.step = step
        self._link_down_since: float | None = None
        self._ticker = Ticker(clock, self.period_s)
        self._stop_requested: str | None = None
        self._overrun_latched = False
        self._realtime = bool(clock.realtime)
        # On the fast clock, a body with synchronous twins of observe and command (the
        # twin's driver: its async methods only call them) is called directly, without
        # two coroutines a tick. In real time every call goes through the async API.
        self._sync: SyncBody | None = (
            driver if not self._realtime and isinstance(driver, SyncBody) else None
        )

    # ------------------------------------------------------------------ public

    @property
    def brain(self) -> Brain:
        """What drives the robot (a deployment may replace it between ticks)."""
        return self._brain

    @brain.setter
    def brain(self, brain: Brain | Policy | OnlineLearner) -> None:
        self._brain = as_brain(brain)

    def request_stop(self, reason: str = "stop requested") -> None:
        """End the run after the current tick (the robot is stopped on the way out)."""
        if self._stop_requested is None:
            self._stop_requested = reason

    @property
    def retracing(self) -> bool:
        """True while the robot is driving back to a learner's start pose."""
        return self.step.retracing

    async def run(self) -> LoopStats:
        """Tick until the budget, a stop request or ``stop_when``; always stop the robot."""
        reason = "error"
        # On the fast clock a process drives many short runs (training, evaluation,
        # benches): their start and end are detail, a robot's are news.
        level = logging.INFO if self._realtime else logging.DEBUG
        log.log(
            level,
            "control loop running: %.0f ms ticks on the %s clock, %s",
            self.period_s * 1000,
            "real" if self._realtime else "fast",
            "running a policy" if self._brain.guarded else "learning",
            extra={"event": "loop_start"},
        )
        try:
            await self._ticks()
            reason = self.stats.end_reason
        except asyncio.CancelledError:
            reason = "cancelled"
            raise
        except BaseException as exc:
            reason = f"error: {type(exc).__name__}: {exc}"
            raise
        finally:
            self.stats.end_reason = reason
            await self._final_stop(reason)
        return self.stats

    # ------------------------------------------------------------------ the tick

    async def _ticks(self) -> None:
        """The ticks themselves, one pass of the body per tick.

        One coroutine for the whole tick (with the observe-decide-command body in
        :meth:`_work`): on the fast clock each extra layer is a measurable share of a
        twin tick.
        """
        stats = self.stats
        ticker = self._ticker
        period = self.period_s
        virtual = isinstance(self.clock, FastClock)
        while True:
            if self.max_ticks is not None and stats.ticks >= self.max_ticks:
                stats.end_reason = f"tick budget reached ({self.max_ticks} ticks)"
                return
            if self._stop_requested is not None:
                stats.end_reason = self._stop_requested
                return
            if virtual:
                # The fast clock: the tick starts at once, the event loop runs now and then.
                start = ticker.next_virtual()
                if ticker.yield_due:
                    await asyncio.sleep(0)
            else:
                start = await ticker.next()
            lateness = start.lateness_s
            if lateness > stats.max_lateness_s:
                stats.max_lateness_s = lateness
            # The loop's own safety event: a stop for an overrun (the tick's others are
            # the step's).
            overrun_stop = False
            if start.missed:
                stats.missed_ticks += start.missed
                if not self._overrun_latched:
                    # Whole ticks were lost without one of them noticing (the event loop
                    # was blocked between ticks): the last command is stale, stop first.
                    await self._stop_for_overrun(late_by_s=lateness + start.missed * period)
                    overrun_stop = True
            self._overrun_latched = False

            for hook in self.on_tick_start:
                result = hook(self)
                if result is not None and inspect.isawaitable(result):
                    await result

            record: TickRecord | None = None
            try:
                if self._realtime:
                    async with self.clock.watchdog(start.deadline + period):
                        work = await self._work(lateness)
                else:
                    work = await self._work(lateness)
            except TimeoutError:
                # The watchdog cut a tick stuck in an await (a serial reply that never
                # came): stop, and let the next tick start afresh.
                await self._stop_for_overrun(late_by_s=self.clock.now() - start.deadline)
                self._overrun_latched = True
            else:
                overran = self.clock.now() > start.deadline + period
                if overran:
                    await self._stop_for_overrun(late_by_s=self.clock.now() - start.deadline)
                    self._overrun_latched = True
                # The record says what the robot was left doing: stopped after an overrun.
                record = (
                    _overrun(work, stopped=overran)
                    if work is not None and (overran or overrun_stop)
                    else work
                )

            stats.ticks += 1
            if record is not None and self.sinks:
                self._publish(record)
            if self.stop_when is not None and self.stop_when(self):
                stats.end_reason = "the run's goal was reached"
                return

    async def _work(self, lateness: float) -> TickRecord | None:
        """Observe, decide, command: the body of a tick; its record, if a sink wants it."""
        tick = self.stats.ticks
        sync = self._sync
        obs = sync.observe_sync() if sync is not None else await self.driver.observe()
        brain = self._brain
        if not self.driver.link_up:
            # A body that lost its link hands back its last observation: acting or
            # learning on it would be acting blind.
            await self._link_down(tick)
            return TickRecord(
                tick=tick,
                robot_time_s=tick * self.period_s,
                state=None,
                action_deg_s=None,
                reward=None,
                stage="link_down",
                sonar_m=obs.sonar_m,
                bumped=obs.bumped,
                policy_id=brain.policy_id,
                lateness_s=lateness,
                events=(Event.LINK_DOWN,),
                pose=obs.pose,
                bumpers=obs.bumpers,
            )
        if self._link_down_since is not None:
            log.info(
                "tick %d: the link to the robot is back after %.1f s; carrying on",
                tick,
                self.clock.now() - self._link_down_since,
                extra={"event": "link_up", "tick": tick},
            )
            self._link_down_since = None
        result = self.step.tick(obs, brain, tick)
        commands = result.commands
        if sync is not None and len(commands) == 1 and type(commands[0]) is Move:
            # The common case on the fast clock, inline: a coroutine call is a
            # measurable share of a twin tick.
            turn, speed = commands[0]
            sync.command_sync(turn, speed_m_s=speed)
        else:
            for command in commands:
                await self._apply(command)
        if result.fault is not None:
            raise result.fault
        if not self.sinks:
            return None  # nobody reads it: a fast run without sinks builds no record
        # In field order, not by keyword: a named tuple builds several times faster so.
        return TickRecord(
            tick,
            tick * self.period_s,
            result.state,
            result.action_deg_s,
            result.reward,
            result.stage,
            obs.sonar_m,
            result.bumped,
            brain.policy_id,
            lateness,
            result.events,
            obs.pose,
            obs.bumpers,
        )

    async def _apply(self, command: Command) -> None:
        """Tell the body one of the tick's commands."""
        if type(command) is Move:
            await self.driver.command(command.turn_deg_s, speed_m_s=command.speed_m_s)
        elif type(command) is Place:
            await self.driver.place(command.pose)
        else:
            await self.driver.stop()

    # ------------------------------------------------------------------ helpers

    async def _link_down(self, tick: int) -> None:
        now = self.clock.now()
        if self._link_down_since is None:
            self._link_down_since = now
            await self.driver.stop()
            log.warning(
                "tick %d: the link to the robot is down; not acting on stale readings "
                "(the robot's own watchdog stops it); giving up after %s",
                tick,
                "never" if self.link_timeout_s is None else f"{self.link_timeout_s:.0f} s",
                extra={"event": "link_down", "tick": tick},
            )
        elif self.link_timeout_s is not None and now - self._link_down_since > self.link_timeout_s:
            raise DriverError(
                f"the link to the robot has been down for {now - self._link_down_since:.0f} s "
                "(more than link_timeout_s); check the cable and the robot's power"
            )

    async def _stop_for_overrun(self, *, late_by_s: float) -> None:
        self.stats.overruns += 1
        await self.driver.stop()
        log.warning(
            "tick %d overran: its work ended %.0f ms after its deadline, more than one "
            "%.0f ms period; stopped the robot (%d overruns so far)",
            self.stats.ticks,
            late_by_s * 1000,
            self.period_s * 1000,
            self.stats.overruns,
            extra={"event": "overrun_stop", "tick": self.stats.ticks},
        )

    async def _final_stop(self, reason: str) -> None:
        try:
            # Shielded: a second cancellation must not cut the stop short.
            await asyncio.shield(self.driver.stop())
        except asyncio.CancelledError:
            log.error("cancelled again while stopping the robot", extra={"event": "stop"})
            raise
        except Exception:
            log.exception(
                "could not command stop on the way out (%s); the robot's own watchdog must stop it",
                reason,
                extra={"event": "stop_failed"},
            )
            raise
        log.log(
            logging.INFO if self._realtime else logging.DEBUG,
            "loop ended after %d ticks (%s): stop commanded; %d overruns, %d missed ticks, "
            "%d bumper stops, max lateness %.1f ms",
            self.stats.ticks,
            reason,
            self.stats.overruns,
            self.stats.missed_ticks,
            self.stats.bumper_stops,
            self.stats.max_lateness_s * 1000,
            extra={"event": "loop_end", "ticks": self.stats.ticks},
        )

    def _publish(self, record: TickRecord) -> None:
        for sink in self.sinks:
            try:
                sink(record)
            except Exception:
                # A broken sink must not take the robot's loop down with it.
                self.stats.sink_errors += 1
                if self.stats.sink_errors <= 3:
                    log.exception(
                        "a tick sink failed at tick %d (the loop carries on)",
                        record.tick,
                        extra={"event": "sink_error", "tick": record.tick},
                    )


def _overrun(record: TickRecord, *, stopped: bool) -> TickRecord:
    """``record`` with the loop's overrun stop among its events."""
    return record._replace(
        events=tuple(dict.fromkeys((*record.events, Event.OVERRUN_STOP))),
        action_deg_s=None if stopped else record.action_deg_s,
    )


#: How long a busy worker thread may keep the interpreter when the loop needs it.
LOOP_SWITCH_INTERVAL_S = 0.0005


def prefer_the_loop_thread(interval_s: float = LOOP_SWITCH_INTERVAL_S) -> None:
    """Make worker threads hand the interpreter back to the loop's thread promptly.

    A thread running Python code (a checkpoint being encoded, a learner training in the
    background) keeps the GIL for the switch interval, 5 ms by default, before a waiting
    thread gets it: a tick's start could be that late for every hand-over. Real-time
    runs shorten it; it costs nothing while no other thread wants the interpreter.
    """
    sys.setswitchinterval(interval_s)


def freeze_startup_objects() -> None:
    """Move every object alive now out of the garbage collector's sight.

    Call once, after start-up and before the loop runs. The maps, the perception model,
    the physics world and the compiled kernels live for the whole run; left in the
    collector's generations, each full collection walks them all again, a pause of
    milliseconds every few thousand ticks (and a tenth of the fast twin's throughput).
    """
    gc.collect()
    gc.freeze()


class CheckpointWriter:
    """Save (and publish) a learner's checkpoints without blocking the loop.

    Call it as a sink: every ``every_ticks`` ticks, and when the learner reports
    convergence, it takes ``learner.checkpoint()`` (a cheap in-memory snapshot) and
    hands the encoding, the file write and the fsync to a worker thread. At most one
    write is in flight; a snapshot taken while one is still running replaces the waiting
    one. :meth:`flush` writes the final checkpoint and waits for everything.

    Args:
        learner: the object with ``checkpoint()`` and ``status``.
        path: the checkpoint file (written atomically by ``save``).
        save: ``save(path, policy_file)``, run in a thread.
        encode: ``encode(policy_file) -> bytes`` for ``publish`` (run in the same thread).
        publish: non-blocking callable given the encoded bytes (the MQTT link).
        every_ticks: how often to checkpoint.
    """

    def __init__(
        self,
        learner: Any,
        path: Path,
        *,
        save: Callable[[Path, Any], None],
        encode: Callable[[Any], bytes] | None = None,
        publish: Callable[[bytes], None] | None = None,
        every_ticks: int = 500,
    ) -> None:
        if every_ticks < 1:
            raise ValueError("every_ticks must be >= 1")
        self.learner = learner
        self.path = Path(path)
        self._save = save
        self._encode = encode
        self._publish = publish
        self.every_ticks = every_ticks
        self.written = 0
        self.errors = 0
        self._task: asyncio.Task[None] | None = None
        self._pending: Any = None
        self._was_converged = False

    def set_publisher(self, publish: Callable[[bytes], None] | None) -> None:
        """Where encoded checkpoints go after each write (the MQTT link)."""
        self._publish = publish

    def __call__(self, record: TickRecord) -> None:
        """Sink entry point: snapshot when due."""
        converged = bool(self.learner.status.converged)
        due = (record.tick + 1) % self.every_ticks == 0
        if converged and not self._was_converged:
            due = True
        self._was_converged = converged
        if due:
            self.snapshot()

    def snapshot(self) -> None:
        """Take a snapshot now and schedule its write."""
        self._pending = self.learner.checkpoint()
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._drain())

    async def _drain(self) -> None:
        while self._pending is not None:
            pf, self._pending = self._pending, None
            try:
                data = await asyncio.to_thread(self._write, pf)
            except Exception:
                self.errors += 1
                log.exception(
                    "could not write the checkpoint %s (learning carries on)",
                    self.path,
                    extra={"event": "checkpoint_error"},
                )
                continue
            self.written += 1
            if data is not None and self._publish is not None:
                self._publish(data)
            log.debug("checkpoint written to %s", self.path, extra={"event": "checkpoint"})

    def _write(self, pf: Any) -> bytes | None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._save(self.path, pf)
        return None if self._encode is None else self._encode(pf)

    async def flush(self) -> None:
        """Write a final snapshot and wait for every write to finish."""
        self.snapshot()
        while self._task is not None and not self._task.done():
            await asyncio.shield(self._task)
