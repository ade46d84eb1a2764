"""A Nomad 200 on a serial line, behind the async :class:`~drivers.base.Driver` interface.

A thin shell around :mod:`drivers.nomad200.protocol`: it owns the port, keeps exactly
one request in flight, drains stale input before each send and waits up to the reply
timeout. Everything that can go wrong on a serial line is survived, not raised into the
control loop:

- a lost or corrupted reply (timeout, framing, checksum) is logged once with the facts
  and retried (at once for a corrupted reply, on the next call for a timeout);
- a vanished port (a USB adapter unplugged, a pty closed) is reopened with backoff, and
  the robot is sent ``st`` before anything else; meanwhile calls return at once, the
  loop keeps ticking, and the robot stops by itself through ``conf_tm``;
- a bumper bit in any reply turns the next motion command into ``st`` unless the
  controller has called :meth:`Nomad200Driver.stop` since.

While no fresh state could be read, :meth:`Nomad200Driver.observe` returns the last
observation again: its ``time_s`` (the robot's clock) does not advance, which is how a
consumer can tell; :attr:`Nomad200Driver.link_up` and :attr:`Nomad200Driver.stats` say
more.

Observation timing. A state reply carries the state at the moment its request arrived.
The reply to a tick's ``vm`` therefore describes the start of that tick, and used as
the next tick's observation it is one tick (300 ms, 4.6 cm, up to 18 degrees) old,
whereas the twin's ``observe()`` after ``command()`` returns the end of the tick. So by
default (``observation="gs"``) each tick costs two exchanges, ``gs`` in
:meth:`~Nomad200Driver.observe` and ``vm`` in :meth:`~Nomad200Driver.command`, and the
observation is as fresh as the twin's. ``observation="vm-reply"`` halves the traffic
(for a 4800 or 9600 baud line) by returning the last ``vm`` reply when it is the newest
state read, at the price of that one-tick lag.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from drivers.base import (
    LINEAR_SPEED_M_S,
    REAR_BUMPERS,
    Capabilities,
    Driver,
    DriverError,
    Observation,
    Pose,
    clip_speed,
    clip_turn,
)
from drivers.nomad200 import protocol as p

log = logging.getLogger(__name__)

ObservationSource = Literal["gs", "vm-reply"]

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
        corrupted: replies discarded for framing, checksum or end byte errors.
        unexpected: replies of the wrong TYPE, NAKs, or with a payload of the wrong length.
        bytes_discarded: bytes dropped by the decoder or drained as stale.
        reconnects: successful reopenings of the port.
        bumper_stops: motion commands replaced by ``st`` after a bumper bit.
        stale_observations: observations that repeated the last one (no fresh state).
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


class SerialTransport:
    """The port itself: pyserial opens and configures it (8N1, no flow control).

    Reads go straight to the file descriptor from the event loop's reader callback.
    """

    def __init__(self, port: str, baud: int) -> None:
        import serial  # pyserial

        try:
            self._serial = serial.Serial(
                port,
                baudrate=baud,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0,
                write_timeout=1.0,
                xonxoff=False,
                rtscts=False,
                dsrdtr=False,
                exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkDownError(f"cannot open serial port {port} at {baud} baud: {exc}") from exc
        self.port = port
        self.fd = self._serial.fileno()

    def read_available(self, *, ready: bool = False) -> bytes:
        """Bytes waiting now; raises LinkDownError when the port has gone.

        Args:
            ready: the port was just reported readable. A tty in raw mode reads zero
                bytes when it has none, so only then does an empty read mean the device
                has gone (as pyserial itself judges it).
        """
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EINTR):
                return b""
            raise LinkDownError(f"serial port {self.port} failed on read: {exc}") from exc
        if not data and ready:
            raise LinkDownError(f"serial port {self.port} reports data but reads none: gone")
        return data

    def write(self, data: bytes) -> None:
        """Write a whole packet; raises LinkDownError when the port has gone."""
        import serial

        try:
            self._serial.write(data)
        except (serial.SerialException, OSError) as exc:
            raise LinkDownError(f"serial port {self.port} failed on write: {exc}") from exc

    def drain_input(self) -> bytes:
        """Discard input the OS holds (stale replies); return what was read of it."""
        import serial

        got = bytearray()
        with contextlib.suppress(serial.SerialException, OSError, termios_error()):
            self._serial.reset_input_buffer()
        while chunk := self.read_available():
            got += chunk
        return bytes(got)

    def close(self) -> None:
        """Close the port (idempotent)."""
        with contextlib.suppress(Exception):
            self._serial.close()


def termios_error() -> type[BaseException]:
    """termios.error where termios exists (a pty or tty), else a never-raised class."""
    try:
        import termios

        return termios.error
    except ImportError:  # pragma: no cover - not on POSIX
        return OSError


class Nomad200Driver(Driver):
    """A Nomad 200 (or Scout/N150) on a serial port.

    Args:
        port: the serial device (``/dev/ttyUSB0``, a ``/dev/serial/by-id/`` link, a pty).
        baud: 4800, 9600, 19200 or 38400.
        scout: the robot is a Scout or N150: no ``ct`` (its mask is fixed), bumper
            bytes least significant first.
        watchdog_s: ``conf_tm`` seconds: the robot stops by itself when no motion
            command arrives for this long (1-2 s; 0 would disable it and is refused).
        reply_timeout_s: how long to wait for a reply (``zr`` waits 120 s).
        bumper_angles_deg: angle of each of the 20 bumper bits, CCW from the front;
            default bit k at k x 18 degrees.
        observation: ``"gs"`` (fresh state each tick, two exchanges) or
            ``"vm-reply"`` (the last ``vm`` reply, one exchange, one tick old).
        sonar_rate_4ms: ``conf_sn`` rate (units of 4 ms between firings).
        firing_order: ``conf_sn`` firing order.
    """

    capabilities = Capabilities(place=False, ground_truth=False)

    def __init__(
        self,
        port: str,
        *,
        baud: int = 38400,
        scout: bool = False,
        watchdog_s: int = 2,
        reply_timeout_s: float = 1.0,
        bumper_angles_deg: Sequence[float] | None = None,
        observation: ObservationSource = "gs",
        sonar_rate_4ms: int = DEFAULT_SONAR_RATE_4MS,
        firing_order: Sequence[int] = DEFAULT_FIRING_ORDER,
    ) -> None:
        if baud not in (4800, 9600, 19200, 38400):
            raise DriverError(f"baud {baud} is not one the Nomad 200 speaks (4800-38400)")
        if not 1 <= int(watchdog_s) <= 255:
            raise DriverError(
                f"watchdog_s {watchdog_s}: conf_tm needs 1-255 whole seconds (1-2 advised)"
            )
        if observation not in ("gs", "vm-reply"):
            raise DriverError(f"observation {observation!r}: choose 'gs' or 'vm-reply'")
        if bumper_angles_deg is not None and len(bumper_angles_deg) != p.N_BUMPERS:
            raise DriverError(
                f"bumper_angles_deg has {len(bumper_angles_deg)} entries, needs {p.N_BUMPERS}"
            )
        p.conf_sn(sonar_rate_4ms, firing_order)  # validates both
        self.port = port
        self.baud = baud
        self.scout = scout
        self.watchdog_s = int(watchdog_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self.bumper_angles_deg = tuple(bumper_angles_deg) if bumper_angles_deg is not None else None
        self.observation = observation
        self.sonar_rate_4ms = sonar_rate_4ms
        self.firing_order = tuple(firing_order)
        self.mask = p.SCOUT_MASK if scout else p.PROJECT_MASK
        self.stats = LinkStats()

        self._transport: SerialTransport | None = None
        self._decoder = p.Decoder()
        self._data_ready = asyncio.Event()
        self._lost: LinkDownError | None = None
        self._lock = asyncio.Lock()
        self._odometry = p.Odometry()
        self._last_obs: Observation | None = None
        self._last_state: p.RobotState | None = None
        self._vm_reply_is_latest = False
        self._contact_pending = False
        self._closed = False
        self._next_attempt = 0.0
        self._backoff_s = RECONNECT_BACKOFF_S[0]
        self._down_since: float | None = None
        self._failing: str | None = None  # kind of the current run of failures
        self._failures_in_run = 0
        self._drained_total = 0
        self._noisy = False
        self._said: set[str] = set()

    # ------------------------------------------------------------------ Driver API

    @property
    def link_up(self) -> bool:
        """The port is open and the robot has been configured."""
        return self._transport is not None

    async def connect(self) -> None:
        """Open the port, stop the robot, configure it and read a first state.

        Raises:
            LinkDownError: the port cannot be opened or the robot does not answer.
            RobotConfigError: the robot refuses ``ct`` or its replies do not fit the mask.
        """
        self._closed = False
        await self._open_and_configure()

    async def observe(self) -> Observation:
        """This tick's observation (see the module docstring on timing)."""
        if self.observation == "vm-reply" and self._vm_reply_is_latest and self._last_obs:
            self._vm_reply_is_latest = False
            return self._last_obs
        if await self._ensure_link():
            with contextlib.suppress(p.ProtocolError, LinkDownError):
                await self._state_exchange(p.gs(), p.Command.GS)
                self._vm_reply_is_latest = False
                assert self._last_obs is not None
                return self._last_obs
        if self._last_obs is None:
            raise LinkDownError(f"no state has been read from {self.port} yet")
        self.stats.stale_observations += 1
        return self._last_obs

    async def command(self, turn_deg_s: float, *, speed_m_s: float = LINEAR_SPEED_M_S) -> None:
        """Drive at ``speed_m_s`` turning at ``turn_deg_s``: ``vm(v, w, w)``.

        ``v`` is in 0.1 in/s (60 for the default 15.24 cm/s; negative backwards, zero
        turns in place), ``w`` in 0.1 deg/s. Steering and turret turn together so
        sonar 0 keeps facing the heading. After a reply that showed a bumper contact a
        forward command is replaced by a stop until :meth:`stop` acknowledges the
        contact; a turn in place is let through, and so is a backwards one unless a
        switch of the rear half is closed, so that the controller can back away.
        """
        if not (math.isfinite(turn_deg_s) and math.isfinite(speed_m_s)):
            # A broken policy must not move the robot: stop, as the twin's driver does.
            log.error(
                "nomad200 %s: turn rate %r deg/s or speed %r m/s is not a number: stopping",
                self.port,
                turn_deg_s,
                speed_m_s,
            )
            await self.stop()
            return
        if not await self._ensure_link():
            return
        trans = (
            p.LINEAR_SPEED_WIRE
            if speed_m_s == LINEAR_SPEED_M_S
            else round(clip_speed(speed_m_s) / p.TENTH_INCH_M)
        )
        # A contact blocks what would press on into it: any forward motion, as before,
        # and backwards motion only while a rear switch is closed. Turning in place
        # presses a round robot into nothing.
        if self._contact_pending and (trans > 0 or (trans < 0 and self._rear_contact())):
            self.stats.bumper_stops += 1
            log.warning(
                "nomad200 %s: the last reply showed bumper contact (switches %s): "
                "sending st instead of vm",
                self.port,
                _switch_list(self._last_state),
            )
            await self._stop_exchange()
            return
        w = round(clip_turn(turn_deg_s) * 10)
        with contextlib.suppress(p.ProtocolError, LinkDownError):
            await self._state_exchange(p.vm(trans, w, w), p.Command.VM)
            self._vm_reply_is_latest = True

    def _rear_contact(self) -> bool:
        """True when the last reply showed a switch of the rear half closed."""
        state = self._last_state
        return state is None or bool(state.bumpers[list(REAR_BUMPERS)].any())

    async def stop(self) -> None:
        """Send ``st``; never raises for a bad link.

        A corrupted reply is retried at once; an unanswered ``st`` is not waited for a
        second time (the loop, which calls this on every overrun, would stop ticking for
        as long): the robot's ``conf_tm`` watchdog is the backstop.

        If the link is down the robot stops by itself within ``conf_tm`` seconds of
        the last motion command; that is logged instead.
        """
        if self._closed:
            self._contact_pending = False
            return
        if not await self._ensure_link():
            self._log_once(
                "stop-down",
                logging.WARNING,
                f"nomad200 {self.port}: link down, cannot send st; the robot's own watchdog "
                f"stops it within {self.watchdog_s} s of the last motion command",
            )
            self._contact_pending = False
            return
        await self._stop_exchange()
        # The controller has stopped the robot knowing what the replies said: motion
        # commands go through again (a new contact in a later reply stops it again).
        self._contact_pending = False

    async def close(self) -> None:
        """Close the port. The robot has been stopped (and conf_tm still watches it)."""
        self._closed = True
        self._drop_transport()

    async def zero(self) -> None:
        """``zr``: zero the position and align steering and turret (up to 120 s)."""
        await self._state_exchange(p.zr(), p.Command.ZR, timeout_s=ZR_TIMEOUT_S)
        self._odometry.reset()

    async def define_position(self, x_m: float, y_m: float) -> None:
        """``dp``: tell the robot it is at (x_m, y_m) (odometry frame)."""
        x = p.clamp_s16(x_m / p.TENTH_INCH_M)
        y = p.clamp_s16(y_m / p.TENTH_INCH_M)
        self._odometry.reset()
        await self._state_exchange(p.dp(x, y), p.Command.DP)

    # ------------------------------------------------------------------ connection

    async def _open_and_configure(self) -> None:
        self._drop_transport()
        transport = SerialTransport(self.port, self.baud)
        loop = asyncio.get_running_loop()
        self._transport = transport
        self._lost = None
        self._decoder.clear()
        try:
            loop.add_reader(transport.fd, self._on_readable)
            # Stop first: the robot may still be moving from before the link broke. Its
            # reply is laid out by whatever mask it had, so it is not decoded.
            await self._exchange(p.st(), p.Command.ST, attempts=2)
            if not self.scout:
                try:
                    await self._exchange(p.ct(self.mask), p.Command.CT, attempts=2)
                except p.NakError as exc:
                    raise RobotConfigError(
                        f"the robot on {self.port} refused ct ({exc}): a Scout or N150 has a "
                        "fixed mask, set scout = true for it"
                    ) from exc
            await self._exchange(
                p.conf_sn(self.sonar_rate_4ms, self.firing_order), p.Command.CONF_SN, attempts=2
            )
            await self._exchange(p.conf_tm(self.watchdog_s), p.Command.CONF_TM, attempts=2)
            try:
                await self._state_exchange(p.gs(), p.Command.GS, attempts=2)
            except p.PayloadLengthError as exc:
                raise RobotConfigError(
                    f"the robot on {self.port} sends state packets that do not fit the "
                    f"{'Scout' if self.scout else 'Nomad 200'} mask ({exc}); check the "
                    "scout setting"
                ) from exc
        except (p.ProtocolError, LinkDownError, RobotConfigError):
            self._drop_transport()
            raise
        except BaseException:
            self._drop_transport()
            raise
        self._backoff_s = RECONNECT_BACKOFF_S[0]
        log.info(
            "nomad200 %s: connected at %d baud (%s mask, conf_tm %d s, observation from %s)",
            self.port,
            self.baud,
            "Scout fixed" if self.scout else "project",
            self.watchdog_s,
            self.observation,
        )

    async def _ensure_link(self) -> bool:
        """True when the link is up; otherwise try to reopen it if the backoff allows."""
        if self._transport is not None and self._lost is None:
            return True
        if self._closed:
            return False
        if self._transport is not None:  # lost since the last call
            self._link_lost(self._lost or LinkDownError(f"serial port {self.port} lost"))
        now = time.monotonic()
        if now < self._next_attempt:
            return False
        # Book the next attempt first: an attempt cut short by the loop's watchdog
        # (a cancellation) must not make every later call retry at once.
        self._next_attempt = now + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2, RECONNECT_BACKOFF_S[1])
        try:
            await self._open_and_configure()
        except (LinkDownError, p.ProtocolError, RobotConfigError) as exc:
            self._log_once(
                f"reconnect-{type(exc).__name__}",
                logging.WARNING,
                f"nomad200 {self.port}: reconnection failed ({exc}); trying again with "
                f"backoff (next in {self._next_attempt - time.monotonic():.2f} s, at most "
                f"every {RECONNECT_BACKOFF_S[1]:.0f} s)",
            )
            return False
        down_for = 0.0 if self._down_since is None else time.monotonic() - self._down_since
        self._down_since = None
        self.stats.reconnects += 1
        log.warning(
            "nomad200 %s: reconnected after %.1f s; sent st, mask, sonar order and conf_tm again",
            self.port,
            down_for,
        )
        return True

    def _link_lost(self, exc: LinkDownError) -> None:
        if self._down_since is None:
            self._down_since = time.monotonic()
            self._next_attempt = self._down_since + self._backoff_s
            log.error(
                "nomad200 %s: %s; the robot stops by itself within %d s (conf_tm); "
                "reconnecting with backoff",
                self.port,
                exc,
                self.watchdog_s,
            )
        self._drop_transport()

    def _drop_transport(self) -> None:
        transport, self._transport = self._transport, None
        if transport is None:
            return
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(transport.fd)
        transport.close()
        self._data_ready.set()

    def _on_readable(self) -> None:
        transport = self._transport
        if transport is None:
            return
        try:
            data = transport.read_available(ready=True)
        except LinkDownError as exc:
            self._lost = exc
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(transport.fd)
        else:
            self._decoder.feed(data)
        self._data_ready.set()

    # ------------------------------------------------------------------ exchanges

    async def _stop_exchange(self) -> None:
        with contextlib.suppress(p.ProtocolError, LinkDownError):
            await self._state_exchange(p.st(), p.Command.ST, attempts=2)
            return
        self._log_once(
            "stop-unanswered",
            logging.ERROR,
            f"nomad200 {self.port}: st went unanswered; the robot's own watchdog stops it "
            f"within {self.watchdog_s} s",
        )

    async def _state_exchange(
        self,
        request: bytes,
        request_type: int,
        *,
        timeout_s: float | None = None,
        attempts: int = 2,
        retry_timeouts: bool = False,
    ) -> p.RobotState:
        packet = await self._exchange(
            request,
            request_type,
            timeout_s=timeout_s,
            attempts=attempts,
            retry_timeouts=retry_timeouts,
            decode=True,
        )
        wire = p.decode_state(packet.payload, self.mask, scout=self.scout)
        self._absorb(wire)
        assert self._last_state is not None
        return self._last_state

    def _absorb(self, wire: p.StateWire) -> None:
        state = wire.to_si(self.bumper_angles_deg)
        x, y, heading = self._odometry.update(wire.x or 0, wire.y or 0, wire.steer or 0)
        time_s = self._odometry.update_time(wire.time_ms)
        self._last_state = state
        self._last_obs = Observation(
            sonar_m=state.sonar_m,
            bumpers=state.bumpers,
            pose=Pose(x, y, heading),
            time_s=time_s,
        )
        if state.bumped:
            self._contact_pending = True

    async def _exchange(
        self,
        request: bytes,
        request_type: int,
        *,
        timeout_s: float | None = None,
        attempts: int = 2,
        retry_timeouts: bool = False,
        decode: bool = False,
    ) -> p.Packet:
        """Send one request and return its reply, retrying corrupted replies.

        A timeout is retried only with ``retry_timeouts`` (a timed-out call has already
        spent the tick); corrupted or mis-typed replies are retried at once. The last
        error is raised when the attempts are spent.
        """
        timeout = self.reply_timeout_s if timeout_s is None else timeout_s
        last: p.ProtocolError | LinkDownError | None = None
        for attempt in range(1, attempts + 1):
            try:
                async with self._lock:
                    packet = await self._one_exchange(request, request_type, timeout)
                    if decode:
                        # Checked under the lock's attempt so a bad layout is retried too.
                        p.decode_state(packet.payload, self.mask, scout=self.scout)
            except LinkDownError as exc:
                self._lost = exc
                self._link_lost(exc)
                raise
            except p.NakError as exc:
                self._note_failure("nak", exc, request_type, False)
                raise
            except p.ReplyTimeout as exc:
                self.stats.timeouts += 1
                again = retry_timeouts and attempt < attempts
                self._note_failure("timeout", exc, request_type, again)
                last = exc
                if not again:
                    raise
            except p.PayloadLengthError as exc:
                self.stats.unexpected += 1
                self._note_failure("payload", exc, request_type, attempt < attempts)
                last = exc
            except p.ProtocolError as exc:
                self.stats.corrupted += 1
                self._note_failure(type(exc).__name__, exc, request_type, attempt < attempts)
                last = exc
            else:
                self.stats.exchanges += 1
                self._note_success()
                return packet
        assert last is not None
        raise last

    async def _one_exchange(self, request: bytes, request_type: int, timeout: float) -> p.Packet:
        transport = self._transport
        if transport is None or self._lost is not None:
            raise self._lost or LinkDownError(f"serial port {self.port} is not open")
        drained = transport.drain_input()
        stale = drained + self._decoder.clear()
        self.stats.bytes_discarded = self._decoder.bytes_discarded + self._drained_total
        if drained:
            self._drained_total += len(drained)
            self.stats.bytes_discarded += len(drained)
        if stale:
            log.debug("nomad200 %s: drained %d stale bytes", self.port, len(stale))
        self._data_ready.clear()
        transport.write(request)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        first_error: p.ProtocolError | None = None
        noise: list[p.ProtocolError] = []
        while True:
            for event in self._decoder.events():
                if isinstance(event, p.ProtocolError):
                    first_error = first_error or event
                    noise.append(event)
                    continue
                try:
                    reply = p.check_reply(request_type, event)
                except p.NakError:
                    raise
                except p.UnexpectedTypeError as exc:
                    self.stats.unexpected += 1
                    first_error = first_error or exc
                    noise.append(exc)
                else:
                    self._note_noise(request_type, noise)
                    return reply
            if self._lost is not None:
                raise self._lost
            now = loop.time()
            if first_error is not None and self._decoder.buffered == 0:
                # A corrupted reply and nothing after it: give it a moment, then retry.
                wait = min(deadline - now, CORRUPT_REPLY_GRACE_S)
                if wait <= 0 or not await self._wait_data(wait):
                    raise first_error
                continue
            if now >= deadline:
                if first_error is not None:
                    raise first_error
                raise p.ReplyTimeout(
                    f"no reply to {p.Command(request_type).name.lower()} within {timeout:.1f} s"
                    + (
                        f" ({self._decoder.buffered} bytes of an incomplete packet buffered)"
                        if self._decoder.buffered
                        else ""
                    )
                )
            await self._wait_data(deadline - now)

    async def _wait_data(self, timeout: float) -> bool:
        self._data_ready.clear()
        try:
            async with asyncio.timeout(timeout):
                await self._data_ready.wait()
        except TimeoutError:
            return False
        return True

    # ------------------------------------------------------------------ logging

    def _note_failure(self, kind: str, exc: BaseException, request_type: int, again: bool) -> None:
        what = p.Command(request_type).name.lower()
        self.stats.errors.append(f"{what}: {exc}")
        del self.stats.errors[:-50]
        self._failures_in_run += 1
        if self._failing == kind:
            log.debug("nomad200 %s: %s again: %s", self.port, what, exc)
            return
        self._failing = kind
        then = "retrying" if again else "trying again on the next call"
        log.warning("nomad200 %s: %s: %s; %s", self.port, what, exc, then)

    def _note_noise(self, request_type: int, noise: list[p.ProtocolError]) -> None:
        """A good reply came with discarded bytes before it: say so once per noisy run."""
        if not noise:
            self._noisy = False
            return
        what = p.Command(request_type).name.lower()
        detail = "; ".join(str(e) for e in noise[:3]) + (" ..." if len(noise) > 3 else "")
        if self._noisy:
            log.debug("nomad200 %s: %s: noise again before the reply: %s", self.port, what, detail)
            return
        self._noisy = True
        log.warning(
            "nomad200 %s: %s: reply recovered from line noise (%s)", self.port, what, detail
        )

    def _log_once(self, key: str, level: int, message: str) -> None:
        """Log ``message`` once until the link is good again (then debug only)."""
        if key in self._said:
            log.debug("%s (again)", message)
            return
        self._said.add(key)
        log.log(level, message)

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
