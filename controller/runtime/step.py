"""One tick, decided: the safety rules between the brain and the body, sans-IO.

:class:`TickStep` takes what the body reported this tick (an :class:`Observation`) and
the brain, and returns what the body is to be told (:class:`Move`, :data:`STOP`,
:class:`Place`, in order) with the tick's safety events. It does no I/O and keeps no
clock: the asyncio :class:`~controller.runtime.loop.ControlLoop` (real time on a robot,
the fast clock on the twin, and so ``train``, ``evaluate``, ``run`` and every bench)
and the Gymnasium env apply its commands to a body. The rules, in the order they act:

1. **Scoring** (a policy driving): every observation is scored by the task's rules
   (:class:`~controller.runtime.score.TaskScore`). On a body that can be placed, a
   crossed door puts the robot at the next start, as a learner's episode would end.
2. **Back-off**: a bumper contact that is still there on the next tick holds the
   robot (the task drives forward only). The tick takes the body over and backs it
   away (:mod:`controller.runtime.backoff`), then the brain drives again. Contacts all
   round, or a robot still held after a few back-offs in a row, end the run
   (:class:`RobotStuckError`). With backing off disabled the robot stays stopped, and
   a contact that lasts ``stuck_after_ticks`` ends the run.
3. **Retrace**: a learner's relocation on a body that cannot be placed is driven back
   along the recorded path (:mod:`controller.runtime.retrace`).
4. **The brain's proposal**: a turn rate, or a learner's relocation. A turn that is not
   a finite number ends the run (:class:`BrainError`): a broken policy is not driven.
5. **Bumper stop**: a closed bumper stops the robot in the same tick, whatever the
   brain chose.
6. **Wall search**: a wall-following policy that has been out of reach of its wall for
   too long is driven straight ahead until it finds one
   (:mod:`controller.runtime.wall_search`); never a learner.
7. **Guard**: a policy's turn (never a learner's: learning stays the paper's) passes
   the collision guard (:mod:`controller.runtime.guard`): bent to the nearest clear
   turn, or replaced by a stop and a turn in place.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, NamedTuple

import numpy as np

from controller.learning.api import Decision, Relocate
from controller.runtime.backoff import BackOff, BackOffSettings, Outcome
from controller.runtime.brain import Brain
from controller.runtime.guard import CollisionGuard
from controller.runtime.retrace import Retracer, RetraceSettings
from controller.runtime.score import TaskScore
from controller.runtime.wall_search import WallSearch
from drivers.base import LINEAR_SPEED_M_S, MAX_TURN_DEG_S, DriverError, Observation, Pose
from drivers.errors import NomadLearnError

log = logging.getLogger("controller.runtime.loop")


class RobotStuckError(DriverError):
    """The robot is held by a bumper contact it cannot drive away from."""


class BrainError(NomadLearnError, ValueError):
    """The brain proposed something no body can be driven with (a turn that is not finite)."""


class Event(StrEnum):
    """A safety event of a tick (in the tick's record and its telemetry)."""

    BUMPER_STOP = "bumper_stop"
    BACKOFF_START = "backoff_start"
    BACK_OFF = "back_off"
    BACKOFF_FREE = "backoff_free"
    GUARD_TURN = "guard_turn"
    GUARD_STOP = "guard_stop"
    WALL_SEARCH = "wall_search"
    PLACED = "placed"
    RETRACE_START = "retrace_start"
    START_HERE = "start_here"
    EPISODE_RESTART = "episode_restart"
    OVERRUN_STOP = "overrun_stop"
    LINK_DOWN = "link_down"


class Move(NamedTuple):
    """Drive this tick: turn at ``turn_deg_s``, along the heading at ``speed_m_s``."""

    turn_deg_s: float
    speed_m_s: float = LINEAR_SPEED_M_S


class Stop:
    """Stop the robot now."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "STOP"


#: The one stop command.
STOP = Stop()


class Place(NamedTuple):
    """Put the robot at ``pose`` (bodies that can be placed: the twin)."""

    pose: Pose


Command = Move | Stop | Place


class TickResult(NamedTuple):
    """What a tick decided.

    Attributes:
        commands: what the body is told, in order.
        state: the brain's perceptual state, if it has one.
        action_deg_s: the turn commanded; None when the robot was stopped or placed.
        reward: this tick's reinforcement, if known.
        stage: what drove ("run", a learner's stage, "retrace", "back_off", ...).
        events: the tick's safety events.
        fault: an error that ends the run, raised once ``commands`` are applied.
        bumped: a bumper switch was closed in the observation (worked out once a tick).
    """

    commands: tuple[Command, ...]
    state: int | None
    action_deg_s: float | None
    reward: float | None
    stage: str
    events: tuple[Event, ...]
    fault: NomadLearnError | None = None
    bumped: bool = False


@dataclass(slots=True)
class LoopStats:
    """Counters a run ends with (also readable while it runs).

    The control loop keeps the clock's (ticks, overruns, missed ticks, lateness); the
    tick keeps the safety rules' (bumper stops, guard, back-offs, relocations).
    """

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


#: The back-off from a contact that holds the robot, unless told otherwise.
DEFAULT_BACKOFF = BackOffSettings()


class TickStep:
    """The safety rules of a tick, between the brain and the body.

    Args:
        can_place: the body can be placed (the twin); else relocations are retraced.
        guard: the collision guard a policy's turns pass (None: commanded as chosen).
        search: the lost-wall rule of a wall-following policy (None: the policy's turns
            only).
        backoff: how a robot held by a contact is backed away (None: it stays stopped).
        retrace: settings of the odometry retrace on bodies that cannot be placed.
        stuck_after_ticks: with ``backoff`` None, a contact lasting this many ticks
            while the brain wants to move ends the run (None: wait for ever).
        score: the task's score of a driven policy (None: the brain scores, or nobody).
        restart: on a body that can be placed, where the next episode starts after a
            policy's success (a crossed door); None: the robot drives on from there.
        stats: the counters to keep (shared with the loop that applies the commands).
    """

    def __init__(
        self,
        *,
        can_place: bool,
        guard: CollisionGuard | None = None,
        search: WallSearch | None = None,
        backoff: BackOffSettings | None = DEFAULT_BACKOFF,
        retrace: RetraceSettings | None = None,
        stuck_after_ticks: int | None = 20,
        score: TaskScore | None = None,
        restart: Callable[[TaskScore], Pose] | None = None,
        stats: LoopStats | None = None,
    ) -> None:
        self.can_place = can_place
        self.guard = guard
        self.search = search
        self.backoff_settings = backoff
        self.retrace_settings = retrace or RetraceSettings()
        self.stuck_after_ticks = stuck_after_ticks
        self.score = score
        self.restart = restart if can_place else None
        self.stats = stats if stats is not None else LoopStats()
        self._backoff: BackOff | None = None
        self._backoff_attempts = 0
        self._prev_bumped = False
        self._retracer: Retracer | None = None
        self._bumper_latched = False
        self._bumped_ticks = 0

    @property
    def retracing(self) -> bool:
        """True while the robot is driving back to a learner's start pose."""
        return self._retracer is not None

    def snapshot(self) -> dict[str, Any] | None:
        """What the next tick reads of the earlier ones, and the counters; None mid
        back-off or retrace, or with a scorer (a policy's run), which a snapshot does not
        hold: a learner on the twin has neither between its ticks but for a tick or two
        after a contact."""
        if self._backoff is not None or self._retracer is not None or self.score is not None:
            return None
        return {
            "prev_bumped": self._prev_bumped,
            "bumper_latched": self._bumper_latched,
            "backoff_attempts": self._backoff_attempts,
            "bumped_ticks": self._bumped_ticks,
            "stats": dataclasses.asdict(self.stats),
        }

    def restore(self, state: object) -> None:
        """Put back what :meth:`snapshot` gave (the counters into :attr:`stats`).

        Raises:
            ValueError: ``state`` is not a snapshot of a tick.
        """
        if not isinstance(state, dict):
            raise ValueError("tick: expected a map")
        prev_bumped, latched = state.get("prev_bumped"), state.get("bumper_latched")
        attempts, bumped_ticks = state.get("backoff_attempts"), state.get("bumped_ticks")
        if not (
            isinstance(prev_bumped, bool)
            and isinstance(latched, bool)
            and type(attempts) is int
            and type(bumped_ticks) is int
            and attempts >= 0
            and bumped_ticks >= 0
        ):
            raise ValueError("tick: the bumper flags and counts are malformed")
        stats = state.get("stats")
        fields = {f.name: f.type for f in dataclasses.fields(LoopStats)}
        if not isinstance(stats, dict) or set(stats) != set(fields):
            raise ValueError("tick: 'stats' must hold the loop's counters")
        for name, kind in fields.items():
            value = stats[name]
            ok = {"int": type(value) is int, "str": isinstance(value, str)}.get(
                str(kind), isinstance(value, (int, float)) and not isinstance(value, bool)
            )
            if not ok:
                raise ValueError(f"tick: counter {name!r} is malformed")
            setattr(self.stats, name, value)
        self._prev_bumped, self._bumper_latched = prev_bumped, latched
        self._backoff_attempts, self._bumped_ticks = attempts, bumped_ticks

    def tick(self, obs: Observation, brain: Brain, tick: int) -> TickResult:
        """Decide tick ``tick`` from this observation.

        A rule that ends the run does not raise here: the result carries the error in
        :attr:`TickResult.fault`, with the commands to apply first (a stop), and the
        loop raises it once they are applied.
        """
        if not (
            self._prev_bumped
            or self._bumper_latched
            or self._backoff is not None
            or self._retracer is not None
            or self.score is not None
            or (brain.guarded and (self.guard is not None or self.search is not None))
            or obs.bumped
        ):
            # The common tick with nothing for a safety rule to do, in one pass: the
            # fast twin ticks in tens of microseconds, and this is most of them.
            decision = brain.propose(obs)
            if type(decision) is float and -MAX_TURN_DEG_S <= decision <= MAX_TURN_DEG_S:
                state, reward, stage = brain.report()
                return TickResult((Move(decision),), state, decision, reward, stage, ())
            return self._proposed(decision, obs, brain, tick)
        commands: list[Command] = []
        events: list[Event] = []
        try:
            result = self._decide(obs, brain, tick, commands, events)
        except (RobotStuckError, BrainError) as exc:
            result = TickResult(tuple(commands), None, None, None, "fault", tuple(events), exc)
        return result._replace(bumped=True) if obs.bumped else result

    def _proposed(
        self, decision: Decision, obs: Observation, brain: Brain, tick: int
    ) -> TickResult:
        """The rest of a tick whose proposal the fast path could not command as it was."""
        commands: list[Command] = []
        events: list[Event] = []
        try:
            return self._after_proposal(decision, obs, brain, tick, None, commands, events)
        except (RobotStuckError, BrainError) as exc:
            return TickResult(tuple(commands), None, None, None, "fault", tuple(events), exc)

    def _decide(
        self,
        obs: Observation,
        brain: Brain,
        tick: int,
        commands: list[Command],
        events: list[Event],
    ) -> TickResult:
        """The rules in order (see the module's docstring).

        Raises:
            RobotStuckError: the robot is boxed in, held after back-offs in a row, or
                (backing off disabled) pressed against something too long.
            BrainError: the brain proposed a turn that is not a finite number.
        """
        reward: float | None = None
        score = self.score
        if score is not None:
            outcome = score.score(obs)
            reward = outcome.reward
            if outcome.succeeded and self.restart is not None:
                return self._restart_episode(score, reward, events)
        bumped = obs.bumped
        # A contact seen on the last tick too holds the robot: back away before anything
        # else drives it (the brain's and the retrace's motions are forward only).
        held = bumped and self._prev_bumped
        self._prev_bumped = bumped
        if self._backoff is not None or (held and self.backoff_settings is not None):
            backing = self._back_off(obs, tick, brain, reward, events, commands)
            if backing is not None:
                return backing

        if self._retracer is not None:
            turn = self._retracer.step(obs)
            if turn is not None:
                self.stats.retrace_ticks += 1
                action = self._command(turn, obs, False, tick, events, commands)
                return TickResult(tuple(commands), None, action, reward, "retrace", tuple(events))
            self._finish_retrace(tick, brain)

        decision = brain.propose(obs)
        return self._after_proposal(decision, obs, brain, tick, reward, commands, events)

    def _after_proposal(
        self,
        decision: Decision,
        obs: Observation,
        brain: Brain,
        tick: int,
        reward: float | None,
        commands: list[Command],
        events: list[Event],
    ) -> TickResult:
        """Rules 4 to 6 on the brain's proposal."""
        state, brain_reward, stage = brain.report()
        if self.score is None:
            reward = brain_reward
        if isinstance(decision, Relocate):
            self._relocate(decision, obs, tick, events, commands)
            return TickResult(tuple(commands), state, None, reward, stage, tuple(events))
        action = self._command(decision, obs, brain.guarded, tick, events, commands)
        return TickResult(tuple(commands), state, action, reward, stage, tuple(events))

    # ------------------------------------------------------------------ the rules

    def _command(
        self,
        turn_deg_s: float,
        obs: Observation,
        guarded: bool,
        tick: int,
        events: list[Event],
        commands: list[Command],
    ) -> float | None:
        """Command a proposed turn, as the bumper and the guard allow; returns the turn."""
        turn = float(turn_deg_s)
        if not -MAX_TURN_DEG_S <= turn <= MAX_TURN_DEG_S:
            if not math.isfinite(turn):
                raise BrainError(f"the brain chose a turn rate of {turn_deg_s!r} deg/s")
            turn = MAX_TURN_DEG_S if turn > 0 else -MAX_TURN_DEG_S
        if obs.bumped:
            commands.append(STOP)
            self._bumper_stop(tick, events)
            return None
        if self._bumper_latched:
            log.info(
                "bumper contact cleared at tick %d: moving again",
                tick,
                extra={"event": "bumper_clear", "tick": tick},
            )
            self._bumper_latched = False
        if guarded and self.search is not None:
            turn, speed = self.search.check(obs, turn)
            if self.search.searching:
                events.append(Event.WALL_SEARCH)
                if speed == 0.0:
                    # A turn in place sweeps nothing (the body is round): no guard to pass.
                    commands.append(Move(turn, speed))
                    return turn
        if guarded and self.guard is not None:
            chosen = turn
            turn, speed = self.guard.check(obs, chosen)
            if speed == 0.0:
                events.append(Event.GUARD_STOP)
                self.stats.guard_stops += 1
                if self.search is not None:
                    self.search.blocked()
            elif turn != chosen:
                events.append(Event.GUARD_TURN)
                self.stats.guard_turns += 1
            commands.append(Move(turn, speed))
            return turn
        commands.append(Move(turn))
        return turn

    def _bumper_stop(self, tick: int, events: list[Event]) -> None:
        events.append(Event.BUMPER_STOP)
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

    def _back_off(
        self,
        obs: Observation,
        tick: int,
        brain: Brain,
        reward: float | None,
        events: list[Event],
        commands: list[Command],
    ) -> TickResult | None:
        """One tick of backing away from a holding contact.

        Returns the tick's result while the back-off drives or has stopped the robot,
        or None once it has freed it (the brain, or the retrace, drives in this tick,
        after the stop already in ``commands``).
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
            events.append(Event.BACKOFF_START)
        motion = backoff.step(obs)
        if motion is not None:
            turn, speed = motion
            self.stats.backoff_ticks += 1
            events.append(Event.BACK_OFF)
            return TickResult((Move(turn, speed),), None, turn, reward, "back_off", tuple(events))
        self._backoff = None
        brain.note_unseen_ticks(backoff.ticks)
        # Every end of a back-off commands stop: at once when it was blocked or is still
        # held; when free, so that the next motion starts from rest.
        commands.append(STOP)
        if backoff.outcome is Outcome.FREE:
            self._backoff_attempts = 0
            self._bumper_latched = False
            events.append(Event.BACKOFF_FREE)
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
        events.append(Event.BUMPER_STOP)
        return TickResult(tuple(commands), None, None, reward, "back_off", tuple(events))

    def _relocate(
        self,
        request: Relocate,
        obs: Observation,
        tick: int,
        events: list[Event],
        commands: list[Command],
    ) -> None:
        """Put the robot at the learner's start pose: placed if the body can, else retraced."""
        pose = request.pose
        path: Sequence[Pose] = tuple(request.path)
        self.stats.relocations += 1
        commands.append(STOP)
        if self.can_place:
            commands.append(Place(pose))
            events.append(Event.PLACED)
            return
        if not path:
            # No recorded way there (a fresh start the learner picked from the map): the
            # robot knows no free path to it, so the next episode begins where it is.
            events.append(Event.START_HERE)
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
        events.append(Event.RETRACE_START)
        log.info(
            "tick %d: this body cannot be placed; driving back %.1f m along the recorded "
            "path to the start pose (%.2f, %.2f)",
            tick,
            self._retracer.length_m,
            pose.x,
            pose.y,
            extra={"event": "retrace_start", "tick": tick},
        )

    def _finish_retrace(self, tick: int, brain: Brain) -> None:
        retracer = self._retracer
        assert retracer is not None
        self._retracer = None
        brain.note_unseen_ticks(retracer.ticks)
        log.info(
            "tick %d: retrace %s after %d ticks, %.2f m and %.0f deg from the start pose",
            tick,
            "reached the start" if retracer.reached else "gave up",
            retracer.ticks,
            retracer.final_error_m,
            math.degrees(retracer.final_heading_error),
            extra={"event": "retrace_end", "tick": tick},
        )

    def _restart_episode(
        self, score: TaskScore, reward: float | None, events: list[Event]
    ) -> TickResult:
        """A policy's episode ended well on a body that can be placed: start the next."""
        assert self.restart is not None
        pose = self.restart(score)
        score.reset(pose)
        if self.guard is not None:
            self.guard.reset()
        if self.search is not None:
            self.search.reset()
        self._prev_bumped = False
        self._backoff = None
        self._bumper_latched = False
        events.append(Event.EPISODE_RESTART)
        return TickResult((Place(pose),), None, None, reward, "run", tuple(events))


def _switches(obs: Observation) -> str:
    """The closed bumper switches, for messages."""
    return ",".join(str(int(k)) for k in np.flatnonzero(obs.bumpers)) or "none"
