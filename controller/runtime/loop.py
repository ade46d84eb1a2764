"""The control loop: one 300 ms tick at a time, the same code on the twin and the robot.

Each tick: wait for its deadline, run the tick-start hooks (where a deployment swaps the
policy), observe, decide (a policy's ``decide`` or a learner's ``act``, which also
learns), command, publish a :class:`TickRecord` to the sinks. Safety lives here, not in
the brain:

- a bumper contact commands stop in the same tick, whatever the brain chose. A contact
  still there on the next tick holds the robot (the task drives forward only): the loop
  takes the body over and backs it away (:mod:`controller.runtime.backoff`: turn in place to
  face the contact, a short straight move away from it with the bumpers watched, a turn
  in place to the clearer side), after which the brain, or the retrace, drives again.
  Contacts all round, or a robot still held after a few back-offs in a row, end the
  run (:class:`RobotStuckError`). With backing
  off disabled the robot stays stopped and a contact that lasts ``stuck_after_ticks``
  ends the run;
- with a ``guard``, a policy's turn is checked against the sonars before it is commanded
  (:mod:`controller.runtime.guard`): bent to the nearest clear turn, or replaced by a stop and a
  turn in place, when its arc would come too close to an echo; a learner's never is;
- a body that reports its link down (``link_up`` False) is not acted on: stop once, wait,
  and end the run with a :class:`~drivers.base.DriverError` after ``link_timeout_s``;
- a tick whose work is not done by the next tick's deadline (an overrun of more than one
  period) commands stop and is counted; on a real clock a watchdog cancels such a tick
  while it is still stuck in an await;
- every way out of :meth:`ControlLoop.run` (the tick budget, :meth:`ControlLoop.request_stop`,
  an exception, cancellation, which is how SIGINT and SIGTERM arrive) commands stop. The
  loop does not close the driver: its owner does, after the loop has returned.

Nothing here blocks: sinks only enqueue, and checkpoints are written by
:class:`CheckpointWriter` in a worker thread.
"""

from __future__ import annotations

import asyncio
import gc
import inspect
import logging
import math
import sys
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from controller.runtime.backoff import BackOff, BackOffSettings, Outcome
from controller.runtime.clock import Clock, FastClock, Ticker
from controller.runtime.guard import CollisionGuard
from controller.runtime.retrace import Retracer, RetraceSettings
from drivers.base import (
    MAX_TURN_DEG_S,
    TICK_S,
    Driver,
    DriverError,
    Observation,
    Pose,
    clip_turn,
)

log = logging.getLogger(__name__)


class RobotStuckError(DriverError):
    """The robot is held by a bumper contact it cannot drive away from."""


#: The loop's back-off from a contact that holds the robot, unless told otherwise.
DEFAULT_BACKOFF = BackOffSettings()


@runtime_checkable
class PolicyBrain(Protocol):
    """A fixed policy: one turn rate per observation."""

    def decide(self, obs: Observation) -> float:
        """The turn rate (deg/s) for this tick."""
        ...


@runtime_checkable
class LearnerBrain(Protocol):
    """An online learner: acts, and learns from each observation it is given."""

    def act(self, obs: Observation) -> Any:
        """A turn rate (deg/s), or a relocation request (``pose``, ``path``)."""
        ...

    @property
    def status(self) -> Any:
        """The learner's stage, state, reward, convergence, ..."""
        ...


Brain = PolicyBrain | LearnerBrain
Sink = Callable[["TickRecord"], None]
TickHook = Callable[["ControlLoop"], Awaitable[None] | None]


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


@dataclass(slots=True)
class LoopStats:
    """Counters a run ends with (also readable while it runs)."""

    ticks: int = 0
    overruns: int = 0
    missed_ticks: int = 0
    bumper_stops: int = 0
    guard_turns: int = 0
    guard_stops: int = 0
    relocations: int = 0
    retrace_ticks: int = 0
    backoffs: int = 0
    backoff_ticks: int = 0
    sink_errors: int = 0
    max_lateness_s: float = 0.0
    end_reason: str = ""


class ControlLoop:
    """Drive ``driver`` with ``brain`` on ``clock``, one tick per period.

    Args:
        driver: the body (connected by the caller, and closed by it afterwards).
        clock: :class:`~controller.runtime.clock.RealClock` on a robot, a fast clock in the twin.
        brain: a policy (``decide(obs) -> float``) or an online learner
            (``act(obs) -> float | Relocate``). :attr:`brain` may be replaced between
            ticks, for instance by a tick-start hook.
        sinks: sync callables given each :class:`TickRecord`; they must not block.
        on_tick_start: callables run at each tick boundary with the loop as argument
            (a coroutine result is awaited).
        max_ticks: end after this many ticks (None: run until stopped).
        period_s: the tick period.
        reward_fn: for a policy brain, the reinforcement of an observation (telemetry
            only; a learner reports its own).
        stop_when: end the run after a tick for which this returns True (for example,
            the learner has converged).
        retrace: settings of the odometry retrace used on bodies that cannot place.
        link_timeout_s: a body whose ``link_up`` stays False this long ends the run
            with a :class:`~drivers.base.DriverError` (None: wait for ever). While the
            link is down the brain is not called.
        stuck_after_ticks: with ``backoff`` None, a bumper contact that lasts this many
            ticks while the brain wants to move ends the run with
            :class:`RobotStuckError` (None: wait for ever). Driving forward only, a
            robot pressed against something in front cannot free itself.
        backoff: how a robot held by a contact is backed away (None: it is not; it
            stays stopped while the contact lasts).
        guard: the sonar collision guard every turn a policy brain chooses passes
            (:mod:`controller.runtime.guard`; None: the policy's turn is commanded as chosen).
            A learner's own turns are never guarded: learning stays the paper's.
    """

    def __init__(
        self,
        driver: Driver,
        clock: Clock,
        brain: Brain,
        *,
        sinks: Sequence[Sink] = (),
        on_tick_start: Sequence[TickHook] = (),
        max_ticks: int | None = None,
        period_s: float = TICK_S,
        reward_fn: Callable[[Observation], float] | None = None,
        stop_when: Callable[[ControlLoop], bool] | None = None,
        retrace: RetraceSettings | None = None,
        link_timeout_s: float | None = 30.0,
        stuck_after_ticks: int | None = 20,
        backoff: BackOffSettings | None = DEFAULT_BACKOFF,
        guard: CollisionGuard | None = None,
    ) -> None:
        if max_ticks is not None and max_ticks < 0:
            raise ValueError("max_ticks must be >= 0")
        self.driver = driver
        self.clock = clock
        self.brain: Brain = brain
        self.sinks: list[Sink] = list(sinks)
        self.on_tick_start: list[TickHook] = list(on_tick_start)
        self.max_ticks = max_ticks
        self.period_s = float(period_s)
        self.reward_fn = reward_fn
        self.stop_when = stop_when
        self.retrace_settings = retrace or RetraceSettings()
        self.link_timeout_s = link_timeout_s
        self.stuck_after_ticks = stuck_after_ticks
        self.backoff_settings = backoff
        self.guard = guard
        self._backoff: BackOff | None = None
        self._backoff_attempts = 0
        self._prev_bumped = False
        self._link_down_since: float | None = None
        self.stats = LoopStats()
        self._ticker = Ticker(clock, self.period_s)
        self._stop_requested: str | None = None
        self._retracer: Retracer | None = None
        self._bumper_latched = False
        self._bumped_ticks = 0
        self._overrun_latched = False
        self._brain_id_cache: tuple[int, str] = (0, "")
        self._brain_kind: tuple[int, bool] = (0, False)
        self._realtime = bool(clock.realtime)
        self._has_link_state = hasattr(type(driver), "link_up")
        # On the fast clock, a body with synchronous twins of observe and command (the
        # twin's driver: its async methods only call them) is called directly, without
        # two coroutines a tick. In real time every call goes through the async API.
        sync_ok = not self._realtime and callable(getattr(driver, "observe_sync", None))
        self._observe_now: Callable[[], Observation] | None = (
            driver.observe_sync if sync_ok else None  # type: ignore[attr-defined]
        )
        self._command_now: Callable[[float], None] | None = (
            getattr(driver, "command_sync", None) if sync_ok else None
        )

    # ------------------------------------------------------------------ public

    def request_stop(self, reason: str = "stop requested") -> None:
        """End the run after the current tick (the robot is stopped on the way out)."""
        if self._stop_requested is None:
            self._stop_requested = reason

    @property
    def retracing(self) -> bool:
        """True while the robot is driving back to a learner's start pose."""
        return self._retracer is not None

    async def run(self) -> LoopStats:
        """Tick until the budget, a stop request or ``stop_when``; always stop the robot."""
        reason = "error"
        log.info(
            "control loop running: %.0f ms ticks on the %s clock, %s",
            self.period_s * 1000,
            "real" if self._realtime else "fast",
            "learning" if self._is_learner(self.brain) else "running a policy",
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
            events: list[str] = []
            if start.missed:
                stats.missed_ticks += start.missed
                if not self._overrun_latched:
                    # Whole ticks were lost without one of them noticing (the event loop
                    # was blocked between ticks): the last command is stale, stop first.
                    await self._stop_for_overrun(late_by_s=lateness + start.missed * period)
                    events.append("overrun_stop")
            self._overrun_latched = False

            for hook in self.on_tick_start:
                result = hook(self)
                if result is not None and inspect.isawaitable(result):
                    await result

            record: TickRecord | None = None
            try:
                if self._realtime:
                    async with self.clock.watchdog(start.deadline + period):
                        work = await self._work(lateness, events)
                else:
                    work = await self._work(lateness, events)
            except TimeoutError:
                # The watchdog cut a tick stuck in an await (a serial reply that never
                # came): stop, and let the next tick start afresh.
                await self._stop_for_overrun(late_by_s=self.clock.now() - start.deadline)
                events.append("overrun_stop")
                self._overrun_latched = True
            else:
                overran = self.clock.now() > start.deadline + period
                if overran:
                    await self._stop_for_overrun(late_by_s=self.clock.now() - start.deadline)
                    events.append("overrun_stop")
                    self._overrun_latched = True
                # The record says what the robot was left doing: stopped after an overrun.
                record = _with_events(work, events, stopped=overran) if events else work

            stats.ticks += 1
            if record is not None and self.sinks:
                self._publish(record)
            if self.stop_when is not None and self.stop_when(self):
                stats.end_reason = "the run's goal was reached"
                return

    async def _work(self, lateness: float, events: list[str]) -> TickRecord:
        """Observe, decide, command: the body of a tick."""
        tick = self.stats.ticks
        robot_time_s = tick * self.period_s
        obs = self._observe_now() if self._observe_now is not None else await self.driver.observe()
        bumped = obs.bumped
        if self._has_link_state and not self.driver.link_up:  # type: ignore[attr-defined]
            # A body that lost its link hands back its last observation: acting or
            # learning on it would be acting blind.
            await self._link_down(tick)
            return TickRecord(
                tick,
                robot_time_s,
                None,
                None,
                None,
                "link_down",
                obs.sonar_m,
                bumped,
                self._policy_id(),
                lateness,
                ("link_down",),
            )
        if self._link_down_since is not None:
            log.info(
                "tick %d: the link to the robot is back after %.1f s; carrying on",
                tick,
                self.clock.now() - self._link_down_since,
                extra={"event": "link_up", "tick": tick},
            )
            self._link_down_since = None

        # A contact seen on the last tick too holds the robot: back away before anything
        # else drives it (the brain's and the retrace's motions are forward only).
        held = bumped and self._prev_bumped
        self._prev_bumped = bumped
        if self._backoff is not None or (held and self.backoff_settings is not None):
            backing = await self._back_off(obs, bumped, tick, lateness, events)
            if backing is not None:
                return backing

        if self._retracer is not None:
            turn = self._retracer.step(obs)
            if turn is not None:
                self.stats.retrace_ticks += 1
                action = await self._command_safely(turn, bumped, tick, events)
                return TickRecord(
                    tick,
                    robot_time_s,
                    None,
                    action,
                    None,
                    "retrace",
                    obs.sonar_m,
                    bumped,
                    self._policy_id(),
                    lateness,
                )
            self._finish_retrace(tick)

        brain = self.brain
        state: int | None = None
        reward: float | None = None
        kind = self._brain_kind
        if kind[0] != id(brain):
            kind = self._brain_kind = (id(brain), callable(getattr(brain, "act", None)))
        if kind[1]:
            learner: Any = brain
            decision = learner.act(obs)
            status = learner.status
            if status is None:
                stage = "learn"
            else:
                state = _opt_int(status.state)
                reward = _opt_float(status.reward)
                stage = str(status.stage)
        else:
            policy: Any = brain
            decision = policy.decide(obs)
            state = self._policy_state(brain, obs)
            reward = None if self.reward_fn is None else float(self.reward_fn(obs))
            stage = "run"

        if isinstance(decision, (int, float)):
            if self.guard is not None and not kind[1] and not (bumped or self._bumper_latched):
                action = await self._command_guarded(float(decision), obs, events)
            elif bumped or self._bumper_latched:
                action = await self._command_safely(float(decision), bumped, tick, events)
            else:
                # The common case, inline: a coroutine call is a measurable share of
                # a fast twin tick.
                action = float(decision)
                if not -MAX_TURN_DEG_S <= action <= MAX_TURN_DEG_S:
                    if action != action:  # NaN
                        raise ValueError(f"the brain chose a turn rate of {decision!r} deg/s")
                    action = clip_turn(action)
                if self._command_now is not None:
                    self._command_now(action)
                else:
                    await self.driver.command(action)
        else:
            action = None
            await self._relocate(decision, obs, tick, events)
        return TickRecord(
            tick,
            robot_time_s,
            state,
            action,
            reward,
            stage,
            obs.sonar_m,
            bumped,
            self._policy_id(),
            lateness,
        )

    async def _command_guarded(self, decision: float, obs: Observation, events: list[str]) -> float:
        """Command the guard's answer to the policy's turn; returns the turn commanded."""
        assert self.guard is not None
        if decision != decision:  # NaN
            raise ValueError(f"the brain chose a turn rate of {decision!r} deg/s")
        chosen = clip_turn(decision)
        turn, speed = self.guard.check(obs, chosen)
        if speed == 0.0:
            events.append("guard_stop")
            self.stats.guard_stops += 1
        elif turn != chosen:
            events.append("guard_turn")
            self.stats.guard_turns += 1
        await self.driver.command(turn, speed_m_s=speed)
        return turn

    async def _command_safely(
        self, turn_deg_s: float, bumped: bool, tick: int, events: list[str]
    ) -> float | None:
        """Command ``turn_deg_s`` unless a bumper is closed; returns what was commanded."""
        if bumped:
            await self._stop()
            events.append("bumper_stop")
            if not self._bumper_latched:
                self.stats.bumper_stops += 1
                self._bumped_ticks = 0
                log.warning(
                    "bumper contact at tick %d: stopped the robot; %s",
                    tick,
                    "it stays stopped while the contact lasts"
                    if self.backoff_settings is None
                    else "it backs away if the contact holds it",
                    extra={"event": "bumper_stop", "tick": tick},
                )
            self._bumper_latched = True
            self._bumped_ticks += 1
            if self.stuck_after_ticks is not None and self._bumped_ticks >= self.stuck_after_ticks:
                raise RobotStuckError(
                    f"the robot has been pressed against an obstacle for {self._bumped_ticks} "
                    "ticks and, with backing off disabled, drives forward only, so it cannot "
                    "back away: move it clear and start again"
                )
            return None
        if self._bumper_latched:
            log.info(
                "bumper contact cleared at tick %d: moving again",
                tick,
                extra={"event": "bumper_clear", "tick": tick},
            )
            self._bumper_latched = False
        turn = clip_turn(turn_deg_s)
        if not math.isfinite(turn):
            raise ValueError(f"the brain chose a turn rate of {turn_deg_s!r} deg/s")
        await self.driver.command(turn)
        return turn

    async def _back_off(
        self, obs: Observation, bumped: bool, tick: int, lateness: float, events: list[str]
    ) -> TickRecord | None:
        """One tick of backing away from a holding contact.

        Returns the tick's record while the back-off drives, or None once it has freed
        the robot (the brain or the retrace drives in this same tick).

        Raises:
            RobotStuckError: the robot is boxed in, or back-offs in a row left it held.
        """
        settings = self.backoff_settings or DEFAULT_BACKOFF
        backoff = self._backoff
        if backoff is None:
            if BackOff.boxed_in(obs):
                raise RobotStuckError(
                    "the robot is boxed in: bumper switches are closed all round it "
                    f"({_switches(obs)}), so no straight line leads away from them all: "
                    "move it clear and start again"
                )
            if self._backoff_attempts >= settings.max_attempts:
                raise RobotStuckError(
                    f"{self._backoff_attempts} back-offs in a row left the robot held by a "
                    f"bumper contact (switches {_switches(obs)}): move it clear and start "
                    "again"
                )
            backoff = self._backoff = BackOff(obs, settings)
            self._backoff_attempts += 1
            self.stats.backoffs += 1
            log.warning(
                "tick %d: a bumper contact at %.0f deg holds the robot; turning to face it, "
                "%s %d ticks away from it, then turning in place to the clearer side "
                "(attempt %d of %d)",
                tick,
                backoff.bearing_deg,
                "backing up" if backoff.direction < 0 else "driving forward",
                settings.move_ticks,
                self._backoff_attempts,
                settings.max_attempts,
                extra={"event": "backoff_start", "tick": tick},
            )
            events.append("backoff_start")
        motion = backoff.step(obs)
        if motion is not None:
            turn, speed = motion
            self.stats.backoff_ticks += 1
            await self.driver.command(turn, speed_m_s=speed)
            return TickRecord(
                tick,
                tick * self.period_s,
                None,
                turn,
                None,
                "back_off",
                obs.sonar_m,
                bumped,
                self._policy_id(),
                lateness,
                (*events, "back_off"),
            )
        self._backoff = None
        note = getattr(self.brain, "note_retrace_ticks", None)
        if callable(note):
            note(backoff.ticks)  # robot time the learner did not see go by
        # Every end of a back-off commands stop: at once when it was blocked or is still
        # held; when free, so that the next motion starts from rest.
        await self._stop()
        if backoff.outcome is Outcome.FREE:
            self._backoff_attempts = 0
            self._bumper_latched = False
            events.append("backoff_free")
            log.info(
                "tick %d: backed off in %d ticks; the robot is free and drives on",
                tick,
                backoff.ticks,
                extra={"event": "backoff_free", "tick": tick},
            )
            return None
        self._bumper_latched = True
        self._prev_bumped = True  # a contact still there next tick starts another back-off
        outcome = "blocked by a new contact" if backoff.outcome is Outcome.BLOCKED else "held"
        log.warning(
            "tick %d: the back-off ended %s after %d ticks (switches %s): stopped the robot",
            tick,
            outcome,
            backoff.ticks,
            _switches(obs),
            extra={"event": "backoff_stop", "tick": tick},
        )
        return TickRecord(
            tick,
            tick * self.period_s,
            None,
            None,
            None,
            "back_off",
            obs.sonar_m,
            bumped,
            self._policy_id(),
            lateness,
            (*events, "bumper_stop"),
        )

    async def _relocate(self, request: Any, obs: Observation, tick: int, events: list[str]) -> None:
        """Put the robot at the learner's start pose: teleport if the body can, else retrace."""
        pose: Pose = request.pose
        path: Sequence[Pose] = tuple(request.path)
        self.stats.relocations += 1
        await self._stop()
        if self.driver.capabilities.place:
            await self.driver.place(pose)
            events.append("placed")
            log.debug(
                "tick %d: placed the robot at the learner's start pose (%.2f, %.2f)",
                tick,
                pose.x,
                pose.y,
                extra={"event": "place", "tick": tick},
            )
            return
        if not path:
            # No recorded way there (a fresh start the learner picked from the map): the
            # robot knows no free path to it, so the next episode begins where it is.
            events.append("start_here")
            log.info(
                "tick %d: this body cannot be placed and there is no recorded path to the "
                "start pose (%.2f, %.2f); the next episode starts where the robot is",
                tick,
                pose.x,
                pose.y,
                extra={"event": "start_here", "tick": tick},
            )
            return
        self._retracer = Retracer(pose, path, obs.pose, self.retrace_settings)
        events.append("retrace_start")
        log.info(
            "tick %d: this body cannot be placed; driving back %.1f m along the recorded "
            "path to the start pose (%.2f, %.2f)",
            tick,
            self._retracer.length_m,
            pose.x,
            pose.y,
            extra={"event": "retrace_start", "tick": tick},
        )

    def _finish_retrace(self, tick: int) -> None:
        retracer = self._retracer
        assert retracer is not None
        self._retracer = None
        note = getattr(self.brain, "note_retrace_ticks", None)
        if callable(note):
            note(retracer.ticks)
        log.info(
            "tick %d: retrace %s after %d ticks, %.2f m and %.0f deg from the start pose",
            tick,
            "reached the start" if retracer.reached else "gave up",
            retracer.ticks,
            retracer.final_error_m,
            math.degrees(retracer.final_heading_error),
            extra={"event": "retrace_end", "tick": tick},
        )

    # ------------------------------------------------------------------ helpers

    async def _stop(self) -> None:
        await self.driver.stop()

    async def _link_down(self, tick: int) -> None:
        now = self.clock.now()
        if self._link_down_since is None:
            self._link_down_since = now
            await self._stop()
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
        await self._stop()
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
        log.info(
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

    def _is_learner(self, brain: Any) -> bool:
        # Cached per brain: a runtime Protocol isinstance check costs more than a tick
        # of the fast twin's own bookkeeping.
        if self._brain_kind[0] != id(brain):
            self._brain_kind = (id(brain), callable(getattr(brain, "act", None)))
        return self._brain_kind[1]

    def _policy_id(self) -> str:
        brain = self.brain
        key = id(brain)
        if self._brain_id_cache[0] != key:
            pid = getattr(brain, "policy_id", None)
            if pid is None:
                for attr in ("pf", "policy", "policy_file"):
                    pid = getattr(getattr(brain, attr, None), "policy_id", None)
                    if pid is not None:
                        break
            self._brain_id_cache = (key, "" if pid is None else str(pid))
        return self._brain_id_cache[1]

    @staticmethod
    def _policy_state(brain: Any, obs: Observation) -> int | None:
        last = getattr(brain, "last_state", None)
        if last is not None:
            return int(last)
        state_of = getattr(brain, "state_of", None)
        return None if state_of is None else int(state_of(obs))


def _switches(obs: Observation) -> str:
    """The closed bumper switches, for messages."""
    return ",".join(str(int(k)) for k in np.flatnonzero(obs.bumpers)) or "none"


def _with_events(record: TickRecord, events: list[str], *, stopped: bool) -> TickRecord:
    return record._replace(
        events=tuple(dict.fromkeys((*record.events, *events))),
        action_deg_s=None if stopped else record.action_deg_s,
    )


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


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
        converged = bool(getattr(self.learner.status, "converged", False))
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
