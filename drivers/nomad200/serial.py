"""A Nomad 200 on a serial line, behind the async :class:`~drivers.base.Driver` interface.

The port's shell around :class:`~drivers.nomad200.session.Nomad200Session`: it opens,
reads, writes and closes the port with pyserial in asyncio, feeds the session the bytes
read and the time, and does what the session says (which request, when to send it
again, when to reconnect, what a bumper contact forbids). Everything that can go wrong
on a serial line is survived, not raised into the control loop:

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

import serial  # pyserial

from drivers.base import LINEAR_SPEED_M_S, Capabilities, Driver, DriverError, Observation
from drivers.nomad200 import protocol as p
from drivers.nomad200.session import (
    DEFAULT_FIRING_ORDER,
    DEFAULT_SONAR_RATE_4MS,
    LinkDownError,
    LinkStats,
    Nomad200Session,
    ObservationSource,
    Reply,
    Request,
    RobotConfigError,
    Send,
    Wait,
)

try:
    import termios

    _TERMIOS_ERROR: type[BaseException] = termios.error
except ImportError:  # pragma: no cover - not on POSIX, where a port raises no termios.error
    _TERMIOS_ERROR = OSError

__all__ = ["LinkDownError", "Nomad200Driver", "RobotConfigError", "SerialTransport"]

log = logging.getLogger(__name__)


class SerialTransport:
    """The port itself: pyserial opens and configures it (8N1, no flow control).

    Reads go straight to the file descriptor from the event loop's reader callback.
    """

    def __init__(self, port: str, baud: int) -> None:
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
        try:
            self._serial.write(data)
        except (serial.SerialException, OSError) as exc:
            raise LinkDownError(f"serial port {self.port} failed on write: {exc}") from exc

    def drain_input(self) -> bytes:
        """Discard input the OS holds (stale replies); return what was read of it."""
        got = bytearray()
        with contextlib.suppress(serial.SerialException, OSError, _TERMIOS_ERROR):
            self._serial.reset_input_buffer()
        while chunk := self.read_available():
            got += chunk
        return bytes(got)

    def close(self) -> None:
        """Close the port (idempotent)."""
        with contextlib.suppress(Exception):
            self._serial.close()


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

    Attributes:
        session: the conversation with the robot, its last observation and counters.

    Raises:
        DriverError: a setting the robot cannot take, naming it.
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
        self.session = Nomad200Session(
            port,
            scout=scout,
            watchdog_s=watchdog_s,
            reply_timeout_s=reply_timeout_s,
            bumper_angles_deg=bumper_angles_deg,
            observation=observation,
            sonar_rate_4ms=sonar_rate_4ms,
            firing_order=firing_order,
        )
        self.port = port
        self.baud = baud
        self._transport: SerialTransport | None = None
        self._data_ready = asyncio.Event()
        self._lost: LinkDownError | None = None
        self._lock = asyncio.Lock()
        self._closed = False

    # ------------------------------------------------------------------ Driver API

    @property
    def link_up(self) -> bool:
        """The port is open and the robot has been configured."""
        return self._transport is not None

    @property
    def stats(self) -> LinkStats:
        """What the serial line did: exchanges, timeouts, reconnections, ..."""
        return self.session.stats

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
        request = self.session.observe_request()
        if request is None:
            assert self.session.observation is not None
            return self.session.observation
        if await self._ensure_link():
            with contextlib.suppress(p.ProtocolError, LinkDownError):
                await self._exchange(request)
                assert self.session.observation is not None
                return self.session.observation
        return self.session.stale_observation()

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
        request = self.session.motion(turn_deg_s, speed_m_s)
        if request.command == p.Command.ST:  # the bumper interlock
            await self._stop_exchange(request)
            return
        with contextlib.suppress(p.ProtocolError, LinkDownError):
            await self._exchange(request)

    async def stop(self) -> None:
        """Send ``st``; never raises for a bad link.

        A corrupted reply is retried at once; an unanswered ``st`` is not waited for a
        second time (the loop, which calls this on every overrun, would stop ticking for
        as long): the robot's ``conf_tm`` watchdog is the backstop.

        If the link is down the robot stops by itself within ``conf_tm`` seconds of
        the last motion command; that is logged instead.
        """
        if self._closed:
            self.session.clear_contact()
            return
        if not await self._ensure_link():
            self.session.log_once(
                "stop-down",
                logging.WARNING,
                f"nomad200 {self.port}: link down, cannot send st; the robot's own watchdog "
                f"stops it within {self.session.watchdog_s} s of the last motion command",
            )
            self.session.clear_contact()
            return
        await self._stop_exchange(self.session.stop_request())
        # The controller has stopped the robot knowing what the replies said (the st
        # reply's own included): motion commands go through again.
        self.session.clear_contact()

    async def close(self) -> None:
        """Close the port. The robot has been stopped (and conf_tm still watches it)."""
        self._closed = True
        self._drop_transport()

    async def zero(self) -> None:
        """``zr``: zero the position and align steering and turret (up to 120 s)."""
        await self._exchange(self.session.zero_request())

    async def define_position(self, x_m: float, y_m: float) -> None:
        """``dp``: tell the robot it is at (x_m, y_m) (odometry frame)."""
        await self._exchange(self.session.define_position_request(x_m, y_m))

    # ------------------------------------------------------------------ connection

    async def _open_and_configure(self) -> None:
        self._drop_transport()
        transport = SerialTransport(self.port, self.baud)
        self._transport = transport
        self._lost = None
        try:
            asyncio.get_running_loop().add_reader(transport.fd, self._on_readable)
            for request in self.session.setup_requests():
                await self._exchange(request)
        except BaseException:
            self._drop_transport()
            raise
        log.info(
            "nomad200 %s: connected at %d baud (%s mask, conf_tm %d s, observation from %s)",
            self.port,
            self.baud,
            "Scout fixed" if self.session.scout else "project",
            self.session.watchdog_s,
            self.session.observation_source,
        )
        self.session.connected(time.monotonic())

    async def _ensure_link(self) -> bool:
        """True when the link is up; otherwise try to reopen it if the backoff allows."""
        if self._transport is not None and self._lost is None:
            return True
        if self._closed:
            return False
        if self._transport is not None:  # lost since the last call
            self._link_lost(self._lost or LinkDownError(f"serial port {self.port} lost"))
        if not self.session.reconnect_due(time.monotonic()):
            return False
        try:
            await self._open_and_configure()
        except (LinkDownError, p.ProtocolError, RobotConfigError) as exc:
            self.session.reconnect_failed(exc, time.monotonic())
            return False
        return True

    def _link_lost(self, exc: LinkDownError) -> None:
        self.session.link_lost(exc, time.monotonic())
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
            self.session.receive_data(data)
        self._data_ready.set()

    # ------------------------------------------------------------------ exchanges

    async def _stop_exchange(self, request: Request) -> None:
        with contextlib.suppress(p.ProtocolError, LinkDownError):
            await self._exchange(request)
            return
        self.session.log_once(
            "stop-unanswered",
            logging.ERROR,
            f"nomad200 {self.port}: st went unanswered; the robot's own watchdog stops it "
            f"within {self.session.watchdog_s} s",
        )

    async def _exchange(self, request: Request) -> Reply:
        """Send ``request`` and do what the session says until it is answered.

        Raises:
            LinkDownError: the port is not open or went away (reconnection is scheduled).
            ProtocolError: the session gave up on the request (see
                :meth:`Nomad200Session.next_action`).
            RobotConfigError: the robot refused the set-up.
        """
        async with self._lock:
            try:
                transport = self._transport
                if transport is None or self._lost is not None:
                    raise self._lost or LinkDownError(f"serial port {self.port} is not open")
                action: Send | Wait | Reply = self.session.send(request, time.monotonic())
                while not isinstance(action, Reply):
                    if self._lost is not None:
                        raise self._lost
                    if isinstance(action, Send):
                        self.session.discard_stale(transport.drain_input())
                        self._data_ready.clear()
                        transport.write(action.data)
                    else:
                        await self._wait_data(action.until - time.monotonic())
                    action = self.session.next_action(time.monotonic())
            except LinkDownError as exc:
                self._lost = exc
                self._link_lost(exc)
                raise
        return action

    async def _wait_data(self, timeout: float) -> bool:
        self._data_ready.clear()
        try:
            async with asyncio.timeout(max(0.0, timeout)):
                await self._data_ready.wait()
        except TimeoutError:
            return False
        return True
