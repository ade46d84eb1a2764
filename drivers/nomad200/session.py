"""The Nomad 200 host session, sans-IO: bytes and times in, requests and decisions out.

:mod:`~drivers.nomad200.protocol` frames packets; this module holds the rules of a
conversation with the robot, with no port, no task and no clock inside (every time is
a number the caller passes in):

- which requests to send (the connection set-up, ``gs``, ``vm``, ``st``, ...) and, for
  each, how its reply is judged: a corrupted or mis-typed reply, or a state payload of
  the wrong length, is sent again once; a timeout is not (it has spent the tick), and a
  NAK never is; a refused set-up is a :class:`RobotConfigError`;
- each state reply decoded once, into the last :class:`~drivers.base.Observation`;
- the bumper interlock: after a reply showed a contact, what would press on into it is
  replaced by ``st`` until the controller has stopped the robot itself;
- the reconnect schedule: after the link is lost, attempts 0.25, 0.5, 1, 2, 4, 8 and
  16 s later, then every 8 s;
- the counters (:class:`LinkStats`) and the log lines a person reads about the link,
  each said once per bad spell.

:class:`~drivers.nomad200.serial.Nomad200Driver` is the shell around it: it opens the
port, takes a :class:`Request` from the session, calls :meth:`Nomad200Session.send`,
then obeys the actions :meth:`Nomad200Session.next_action` returns (:class:`Send`:
drain the port, write; :class:`Wait`: wait for bytes, fed back with
:meth:`~Nomad200Session.receive_data`, or for the time given) until a :class:`Reply`
or a typed error; it tells the session when the port is lost or reopened.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NoReturn

import numpy as np

from drivers.base import (
    LINEAR_SPEED_M_S,
    N_BUMPERS,
    REAR_BUMPERS,
    DriverError,
    Observation,
    Pose,
    clip_speed,
    clip_turn,
)
from drivers.nomad200 import protocol as p

log = logging.getLogger(__name__)

ObservationSource = Literal["gs", "vm-reply"]

# Each request goes out at most twice: a corrupted reply is worth one more try within
# the tick, a second failure is left to the next call.
ATTEMPTS = 2
ZR_TIMEOUT_S = 120.0
# After a complete but corrupted reply the robot has nothing more to say: wait this
# long for anything else before retrying, rather than the whole reply timeout.
CORRUPT_REPLY_GRACE_S = 0.05
# Sonar firing: one sonar every rate x 4 ms. 40 ms lets an echo return from 6.5 m
# (2 x 6.48 m / 343 m/s = 38 ms) before the next sonar fires; the order alternates
# across the ring so that consecutive pings are far apart (less cross-talk).
DEFAULT_SONAR_RATE_4MS = 10
DEFAULT_FIRING_ORDER = (0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15)
RECONNECT_BACKOFF_S = (0.25, 8.0)  # first retry after 0.25 s, doubling up to 8 s
# Given up on at once: a timed-out request has already spent the tick (the next call
# tries again), and a refusal would only be refused again.
NOT_RETRIED = (p.ReplyTimeout, p.NakError)


class LinkDownError(DriverError):
    """The serial port is gone (unplugged, closed by the other end)."""


class RobotConfigError(DriverError):
    """The robot refused the connection set-up (a wrong model or mask setting)."""


@dataclass
class LinkStats:
    """Counters of what the serial line did (for logs and tests).

    Attributes:
        exchanges: requests answered.
        timeouts: requests with no complete reply in time.
        corrupted: attempts that failed on framing, checksum or end byte errors.
        unexpected: replies of the wrong TYPE, NAKs, or with a payload of the wrong length.
        bytes_discarded: bytes dropped by the decoder or drained as stale.
        reconnects: successful reopenings of the port.
        bumper_stops: motion commands replaced by ``st`` after a bumper bit.
        stale_observations: observations that repeated the last one (no fresh state).
        errors: the last 50 failures, each as ``"request: what went wrong"``.
    """

    exchanges: int = 0
    timeouts: int = 0
    corrupted: int = 0
    unexpected: int = 0
    bytes_discarded: int = 0
    reconnects: int = 0
    bumper_stops: int = 0
    stale_observations: int = 0
    errors: list[str] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class Request:
    """One request and how its reply is read.

    Attributes:
        command: the request's TYPE (its reply echoes it).
        data: the framed packet.
        timeout_s: how long to wait for the reply.
        state_reply: decode the reply as a state packet laid out by the session's mask.
        setup: part of the connection set-up, where a refusal means a wrong setting.
    """

    command: p.Command
    data: bytes
    timeout_s: float
    state_reply: bool = True
    setup: bool = False


@dataclass(frozen=True, slots=True)
class Send:
    """Write ``data`` to the port, once its stale input is drained.

    What the port still held goes to :meth:`Nomad200Session.discard_stale`.
    """

    data: bytes


@dataclass(frozen=True, slots=True)
class Wait:
    """Wait for bytes from the port, or until the time ``until``, then ask again."""

    until: float


@dataclass(frozen=True, slots=True)
class Reply:
    """The request is answered.

    Attributes:
        packet: the reply.
        state: its state packet in SI units (already taken into the observation), or
            ``None`` for a reply that is not read as one.
    """

    packet: p.Packet
    state: p.RobotState | None


@dataclass
class _InFlight:
    request: Request
    attempt: int
    deadline: float
    noise: list[p.ProtocolError] = field(default_factory=list)
    grace_until: float | None = None


class Nomad200Session:
    """The host side of a conversation with a Nomad 200, without I/O.

    Args:
        port: names the link in messages (the shell's serial device).
        scout: the robot is a Scout or N150: no ``ct`` (its mask is fixed), bumper
            bytes least significant first.
        watchdog_s: ``conf_tm`` seconds (1-255; 0 would disable the robot's watchdog).
        reply_timeout_s: how long to wait for a reply (``zr`` waits 120 s).
        bumper_angles_deg: angle of each of the 20 bumper bits, CCW from the front;
            default bit k at k x 18 degrees.
        observation: ``"gs"`` (fresh state each tick) or ``"vm-reply"`` (the last
            ``vm`` reply when it is the newest state, one tick old).
        sonar_rate_4ms: ``conf_sn`` rate (units of 4 ms between firings).
        firing_order: ``conf_sn`` firing order.

    Attributes:
        observation: the last state read, as the controller sees it (odometry unwrapped
            across the 16-bit counters, the robot's clock in seconds); None until then.
        state: the same reply in SI units, field by field.

    Raises:
        DriverError: a setting the robot cannot take, naming it.
    """

    def __init__(
        self,
        port: str,
        *,
        scout: bool = False,
        watchdog_s: int = 2,
        reply_timeout_s: float = 1.0,
        bumper_angles_deg: Sequence[float] | None = None,
        observation: ObservationSource = "gs",
        sonar_rate_4ms: int = DEFAULT_SONAR_RATE_4MS,
        firing_order: Sequence[int] = DEFAULT_FIRING_ORDER,
    ) -> None:
        if not 1 <= int(watchdog_s) <= 255:
            raise DriverError(
                f"watchdog_s {watchdog_s}: conf_tm needs 1-255 whole seconds (1-2 advised)"
            )
        if observation not in ("gs", "vm-reply"):
            raise DriverError(f"observation {observation!r}: choose 'gs' or 'vm-reply'")
        if bumper_angles_deg is not None and len(bumper_angles_deg) != N_BUMPERS:
            raise DriverError(
                f"bumper_angles_deg has {len(bumper_angles_deg)} entries, needs {N_BUMPERS}"
            )
        try:
            self._conf_sn = p.conf_sn(sonar_rate_4ms, firing_order)
        except ValueError as exc:
            raise DriverError(f"conf_sn settings: {exc}") from exc
        self.port = port
        self.scout = scout
        self.watchdog_s = int(watchdog_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self.bumper_angles_deg = tuple(bumper_angles_deg) if bumper_angles_deg is not None else None
        self.observation_source: ObservationSource = observation
        self.mask = p.SCOUT_MASK if scout else p.PROJECT_MASK
        self._stats = LinkStats()
        self.observation: Observation | None = None
        self.state: p.RobotState | None = None

        self._decoder = p.Decoder()
        self._drained = 0
        self._in_flight: _InFlight | None = None
        self._odometry = p.Odometry()
        self._vm_reply_is_latest = False
        self._contact_pending = False
        # Reconnection: the next attempt is booked when one starts.
        self._next_attempt = -math.inf
        self._backoff_s = RECONNECT_BACKOFF_S[0]
        self._down_since: float | None = None
        self._reconnecting = False
        # What has been said about the current bad spell (reset by a good reply).
        self._failing: str | None = None
        self._failures_in_run = 0
        self._noisy = False
        self._said: set[str] = set()

    @property
    def stats(self) -> LinkStats:
        """What the line has done so far."""
        self._stats.bytes_discarded = self._decoder.bytes_discarded + self._drained
        return self._stats

    # ------------------------------------------------------------------ requests

    def setup_requests(self) -> tuple[Request, ...]:
        """The connection set-up, in order: ``st``, ``ct``, ``conf_sn``, ``conf_tm``, ``gs``.

        ``st`` comes first because the robot may still be moving from before the link
        broke; its reply is laid out by whatever mask the robot had, so it is not read.
        A Scout or N150 gets no ``ct`` (its mask is fixed).
        """

        def config(command: p.Command, data: bytes) -> Request:
            return Request(command, data, self.reply_timeout_s, state_reply=False, setup=True)

        requests = [config(p.Command.ST, p.st())]
        if not self.scout:
            requests.append(config(p.Command.CT, p.ct(self.mask)))
        requests += [
            config(p.Command.CONF_SN, self._conf_sn),
            config(p.Command.CONF_TM, p.conf_tm(self.watchdog_s)),
            Request(p.Command.GS, p.gs(), self.reply_timeout_s, setup=True),
        ]
        return tuple(requests)

    def observe_request(self) -> Request | None:
        """``gs`` for a fresh observation, or None when the last ``vm`` reply serves.

        With ``observation="vm-reply"`` a ``vm`` reply newer than the last observation
        taken is returned (by :attr:`observation`) instead of asking again.
        """
        latest, self._vm_reply_is_latest = self._vm_reply_is_latest, False
        if self.observation_source == "vm-reply" and latest and self.observation is not None:
            return None
        return Request(p.Command.GS, p.gs(), self.reply_timeout_s)

    def motion(self, turn_deg_s: float, speed_m_s: float = LINEAR_SPEED_M_S) -> Request:
        """``vm(v, w, w)`` for a turn rate and speed, or ``st`` where a contact forbids it.

        ``v`` is in 0.1 in/s (60 for the default 15.24 cm/s, exactly; negative
        backwards, zero turns in place), ``w`` in 0.1 deg/s; both are clipped to what
        the robot is asked for. After a reply that showed a bumper contact, until
        :meth:`clear_contact`, a forward command becomes ``st``; a turn in place goes
        through, and so does a backwards one unless a switch of the rear half is closed
        in the last reply, so that the controller can back away.
        """
        trans = (
            p.LINEAR_SPEED_WIRE
            if speed_m_s == LINEAR_SPEED_M_S
            else round(clip_speed(speed_m_s) / p.TENTH_INCH_M)
        )
        # A contact blocks what would press on into it: any forward motion, and
        # backwards motion only while a rear switch is closed. Turning in place presses
        # a round robot into nothing.
        if self._contact_pending and (trans > 0 or (trans < 0 and self._rear_contact())):
            self._stats.bumper_stops += 1
            log.warning(
                "nomad200 %s: the last reply showed bumper contact (switches %s): "
                "sending st instead of vm",
                self.port,
                _switch_list(self.state),
            )
            return self.stop_request()
        w = round(clip_turn(turn_deg_s) * 10)
        return Request(p.Command.VM, p.vm(trans, w, w), self.reply_timeout_s)

    def stop_request(self) -> Request:
        """``st``: stop and hold position."""
        return Request(p.Command.ST, p.st(), self.reply_timeout_s)

    def zero_request(self) -> Request:
        """``zr``: zero the position and align steering and turret (waits up to 120 s)."""
        return Request(p.Command.ZR, p.zr(), ZR_TIMEOUT_S)

    def define_position_request(self, x_m: float, y_m: float) -> Request:
        """``dp``: the robot is at (x_m, y_m) in the odometry frame (clamped to the wire)."""
        x = p.clamp_s16(x_m / p.TENTH_INCH_M)
        y = p.clamp_s16(y_m / p.TENTH_INCH_M)
        return Request(p.Command.DP, p.dp(x, y), self.reply_timeout_s)

    # ------------------------------------------------------------------ an exchange

    def send(self, request: Request, now: float) -> Send:
        """Start ``request`` at time ``now``; return the bytes to write.

        An exchange left unfinished (cancelled) is dropped, and whatever bytes the
        session holds from before are stale: discarded, never read as this reply.
        """
        if request.command == p.Command.DP:
            # The robot's counters restart at the given position: no step across it.
            self._odometry.reset()
        self._in_flight = _InFlight(request, 1, now + request.timeout_s)
        return self._start_attempt()

    def discard_stale(self, data: bytes) -> None:
        """Count input the port still held before a send: stale, never decoded."""
        if data:
            self._drained += len(data)
            log.debug("nomad200 %s: drained %d stale bytes", self.port, len(data))

    def receive_data(self, data: bytes) -> None:
        """Take bytes read from the port (any chunking, at any time)."""
        self._decoder.feed(data)
        if data and self._in_flight is not None:
            self._in_flight.grace_until = None  # more came: look again before giving up

    def next_action(self, now: float) -> Send | Wait | Reply:
        """What to do next for the request in flight, judged at time ``now``.

        Raises:
            NakError: the robot refused the request (never retried).
            ReplyTimeout: no reply in time (not retried within the call).
            ProtocolError: the last attempt's reply was corrupted, of the wrong TYPE or
                (``PayloadLengthError``) laid out by another mask.
            RobotConfigError: the set-up was refused (a Scout without ``scout``, a
                state packet of another model).
            RuntimeError: no request is in flight (a bug in the caller).
        """
        ex = self._in_flight
        if ex is None:
            raise RuntimeError("no request in flight: send() one first")
        command = ex.request.command
        for event in self._decoder.events():
            if isinstance(event, p.ProtocolError):
                ex.noise.append(event)
                continue
            try:
                p.check_reply(command, event)
            except p.NakError as exc:
                self._stats.unexpected += 1
                return self._attempt_failed("nak", exc, now)
            except p.UnexpectedTypeError as exc:
                self._stats.unexpected += 1
                ex.noise.append(exc)
                continue
            if not ex.request.state_reply:
                return self._answered(ex, event, None)
            try:
                wire = p.decode_state(event.payload, self.mask, scout=self.scout)
            except p.PayloadLengthError as exc:
                self._stats.unexpected += 1
                return self._attempt_failed("payload", exc, now)
            return self._answered(ex, event, wire)
        if ex.noise and not self._decoder.buffered:
            # A corrupted reply and nothing after it: give it a moment, then retry.
            if ex.grace_until is None:
                ex.grace_until = min(now + CORRUPT_REPLY_GRACE_S, ex.deadline)
            if now >= ex.grace_until:
                return self._noise_failed(ex, now)
            return Wait(ex.grace_until)
        if now >= ex.deadline:
            if ex.noise:
                return self._noise_failed(ex, now)
            self._stats.timeouts += 1
            buffered = self._decoder.buffered
            return self._attempt_failed(
                "timeout",
                p.ReplyTimeout(
                    f"no reply to {command.name.lower()} within {ex.request.timeout_s:.1f} s"
                    + (f" ({buffered} bytes of an incomplete packet buffered)" if buffered else "")
                ),
                now,
            )
        return Wait(ex.deadline)

    def _start_attempt(self) -> Send:
        ex = self._in_flight
        assert ex is not None
        stale = self._decoder.clear()
        if stale:
            log.debug("nomad200 %s: dropped %d buffered stale bytes", self.port, len(stale))
        return Send(ex.request.data)

    def _noise_failed(self, ex: _InFlight, now: float) -> Send:
        first = ex.noise[0]
        if not isinstance(first, p.UnexpectedTypeError):  # counted as it came
            self._stats.corrupted += 1
        return self._attempt_failed(type(first).__name__, first, now)

    def _attempt_failed(self, kind: str, exc: p.ProtocolError, now: float) -> Send:
        """Send again if the error and the attempts allow it; otherwise raise."""
        ex = self._in_flight
        assert ex is not None
        again = ex.attempt < ATTEMPTS and not isinstance(exc, NOT_RETRIED)
        self._note_failure(kind, exc, again=again)
        if not again:
            self._in_flight = None
            self._give_up(ex.request, exc)
        self._in_flight = _InFlight(ex.request, ex.attempt + 1, now + ex.request.timeout_s)
        return self._start_attempt()

    def _give_up(self, request: Request, exc: p.ProtocolError) -> NoReturn:
        """Raise ``exc``, or in the set-up the config error it means."""
        if request.setup and isinstance(exc, p.NakError) and request.command == p.Command.CT:
            raise RobotConfigError(
                f"the robot on {self.port} refused ct ({exc}): a Scout or N150 has a "
                "fixed mask, set scout = true for it"
            ) from exc
        if request.setup and isinstance(exc, p.PayloadLengthError):
            raise RobotConfigError(
                f"the robot on {self.port} sends state packets that do not fit the "
                f"{'Scout' if self.scout else 'Nomad 200'} mask ({exc}); check the "
                "scout setting"
            ) from exc
        raise exc

    def _answered(self, ex: _InFlight, packet: p.Packet, wire: p.StateWire | None) -> Reply:
        self._in_flight = None
        self._stats.exchanges += 1
        self._note_noise(ex.request.command, ex.noise)
        self._note_success()
        state = None if wire is None else self._absorb(wire, ex.request.command)
        return Reply(packet, state)

    # ------------------------------------------------------------------ state

    def _absorb(self, wire: p.StateWire, command: p.Command) -> p.RobotState:
        state = wire.to_si(self.bumper_angles_deg)
        x, y, heading = self._odometry.update(wire.x or 0, wire.y or 0, wire.steer or 0)
        time_s = self._odometry.update_time(wire.time_ms)
        self.state = state
        self.observation = Observation(
            sonar_m=state.sonar_m,
            bumpers=state.bumpers,
            pose=Pose(x, y, heading),
            time_s=time_s,
        )
        if state.bumped:
            self._contact_pending = True
        if command == p.Command.VM:
            self._vm_reply_is_latest = True
        elif command == p.Command.ZR:
            # Zeroed counters: the next reading starts the odometry afresh.
            self._odometry.reset()
        return state

    @property
    def contact_pending(self) -> bool:
        """A reply has shown a bumper contact since the controller last stopped the robot."""
        return self._contact_pending

    def clear_contact(self) -> None:
        """The controller has stopped the robot knowing what the replies said.

        Motion commands go through again; a contact in a later reply blocks them again.
        """
        self._contact_pending = False

    def _rear_contact(self) -> bool:
        state = self.state
        return state is None or bool(state.bumpers[list(REAR_BUMPERS)].any())

    def stale_observation(self) -> Observation:
        """The last observation again, counted, when no fresh state could be read.

        Its ``time_s`` (the robot's clock) does not advance, which is how a consumer
        can tell.

        Raises:
            LinkDownError: no state has been read yet.
        """
        if self.observation is None:
            raise LinkDownError(f"no state has been read from {self.port} yet")
        self._stats.stale_observations += 1
        return self.observation

    # ------------------------------------------------------------------ the link

    def link_lost(self, exc: LinkDownError, now: float) -> None:
        """The port has gone at time ``now``: drop the exchange, schedule reconnection."""
        self._in_flight = None
        if self._down_since is None:
            self._down_since = now
            self._next_attempt = now + self._backoff_s
            log.error(
                "nomad200 %s: %s; the robot stops by itself within %d s (conf_tm); "
                "reconnecting with backoff",
                self.port,
                exc,
                self.watchdog_s,
            )

    def reconnect_due(self, now: float) -> bool:
        """Whether to try reopening the port at time ``now``; if so the attempt is booked.

        The next attempt is booked before this one runs, so that an attempt cut short
        (cancelled by the control loop's watchdog) does not make every later call retry
        at once.
        """
        if now < self._next_attempt:
            return False
        self._next_attempt = now + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2, RECONNECT_BACKOFF_S[1])
        self._reconnecting = True
        return True

    def reconnect_failed(self, exc: DriverError, now: float) -> None:
        """A reconnection attempt failed at ``now``: say so once, with the next attempt."""
        self.log_once(
            f"reconnect-{type(exc).__name__}",
            logging.WARNING,
            f"nomad200 {self.port}: reconnection failed ({exc}); trying again with "
            f"backoff (next in {self._next_attempt - now:.2f} s, at most "
            f"every {RECONNECT_BACKOFF_S[1]:.0f} s)",
        )

    def connected(self, now: float) -> None:
        """The port is open and the set-up answered, at time ``now``."""
        self._backoff_s = RECONNECT_BACKOFF_S[0]
        if self._reconnecting:
            down_for = 0.0 if self._down_since is None else now - self._down_since
            self._stats.reconnects += 1
            log.warning(
                "nomad200 %s: reconnected after %.1f s; sent st, mask, sonar order and "
                "conf_tm again",
                self.port,
                down_for,
            )
        self._reconnecting = False
        self._down_since = None

    # ------------------------------------------------------------------ logging

    def log_once(self, key: str, level: int, message: str) -> None:
        """Log ``message`` once until a reply is good again (then at debug level only)."""
        if key in self._said:
            log.debug("%s (again)", message)
            return
        self._said.add(key)
        log.log(level, message)

    def _note_failure(self, kind: str, exc: p.ProtocolError, *, again: bool) -> None:
        assert self._in_flight is not None
        what = self._in_flight.request.command.name.lower()
        self._stats.errors.append(f"{what}: {exc}")
        del self._stats.errors[:-50]
        self._failures_in_run += 1
        if self._failing == kind:
            log.debug("nomad200 %s: %s again: %s", self.port, what, exc)
            return
        self._failing = kind
        then = "retrying" if again else "trying again on the next call"
        log.warning("nomad200 %s: %s: %s; %s", self.port, what, exc, then)

    def _note_noise(self, command: p.Command, noise: list[p.ProtocolError]) -> None:
        """A good reply came with discarded bytes before it: say so once per noisy run."""
        if not noise:
            self._noisy = False
            return
        what = command.name.lower()
        detail = "; ".join(str(e) for e in noise[:3]) + (" ..." if len(noise) > 3 else "")
        if self._noisy:
            log.debug("nomad200 %s: %s: noise again before the reply: %s", self.port, what, detail)
            return
        self._noisy = True
        log.warning(
            "nomad200 %s: %s: reply recovered from line noise (%s)", self.port, what, detail
        )

    def _note_success(self) -> None:
        self._said.clear()
        if self._failing is not None:
            log.info(
                "nomad200 %s: replies are good again after %d failed attempts",
                self.port,
                self._failures_in_run,
            )
        self._failing = None
        self._failures_in_run = 0


def _switch_list(state: p.RobotState | None) -> str:
    if state is None:
        return "?"
    return ",".join(str(i) for i in np.flatnonzero(state.bumpers)) or "none"
