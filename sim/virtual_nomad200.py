"""A virtual Nomad 200: the robot's side of the serial protocol, answered from the twin.

It decodes host packets and encodes its replies with the same codec as the host driver
(:mod:`drivers.nomad200.protocol`), over a pseudo-terminal, so that the host driver is
exercised byte for byte as on the robot. It lives in ``drivers`` rather than ``sim`` so
that imports keep flowing one way (drivers -> sim).

How it maps the protocol onto the twin:

- Time advances in the twin's 300 ms ticks, one per motion command: a ``vm`` is answered
  with the state at the moment it arrived, then the twin steps one tick under it. A
  ``gs`` that follows reads the end of that tick, exactly what the twin's own driver
  returns after ``command()``.
- ``vm``'s translation drives the twin at that signed speed (negative backwards, zero
  turns in place), up to the twin's 15.24 cm/s either way (a faster one is clipped,
  logged once); the steering rate turns the robot; the twin's sonars are fixed to its
  body, so the turret is reported as the steering angle.
- ``conf_tm`` is kept in wall-clock time: with no motion command for that long the
  robot stops (velocities and motor status read zero) until the next ``vm``.
- Odometry starts in the map's frame; ``dp`` and ``zr`` move the frame as on the robot.
- A bad host packet (framing, checksum, end byte) gets no reply, the assumption the
  protocol file makes of the real robot; a request it cannot model gets a NAK.
- ``scout=True`` behaves as a Scout/N150: ``ct`` is refused, the mask is fixed and the
  bumper bytes go least significant first.

Faults can be injected for tests of the host side: :meth:`VirtualNomad200.corrupt_next`,
:meth:`~VirtualNomad200.junk_before_next` and :meth:`~VirtualNomad200.silence`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import threading
import time
import tty
from collections.abc import Callable, Sequence

from drivers.nomad200 import protocol as p
from sim.twin import LINEAR_SPEED_M_S, Twin

log = logging.getLogger(__name__)

# The mask a Nomad 200 has before the host sends ``ct`` is not documented; sonars and
# bumper only is assumed (and differs from the project's mask on purpose, so that a
# host which decodes replies before configuring the mask is caught).
POWER_ON_MASK = p.SensorMask(sonar=0xFFFF, b4=0x01)
CPU_VOLTS = 11.8
MOTOR_VOLTS = 12.4


class VirtualNomad200:
    """The robot's side of the protocol, answered from a :class:`~sim.twin.Twin`.

    Args:
        twin: the simulated robot and its map (already placed at its start pose).
        scout: behave as a Scout/N150 (fixed mask, no ``ct``, bumper LSB first).
        bumper_angles_deg: which bumper bit is which angle (default bit k at k x 18 deg).
        clock: wall-clock seconds (for ``conf_tm`` and silences).
    """

    def __init__(
        self,
        twin: Twin,
        *,
        scout: bool = False,
        bumper_angles_deg: Sequence[float] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.twin = twin
        self.scout = scout
        self.mask = p.SCOUT_MASK if scout else POWER_ON_MASK
        self.bumper_angles_deg = bumper_angles_deg
        self._clock = clock
        self._decoder = p.Decoder()
        self._lock = threading.Lock()
        # Motion as last commanded, wire units.
        self.trans = 0
        self.steer_vel = 0
        self.turret_vel = 0
        self.watchdog_s = 0
        self.sonar_rate = 0
        self.firing_order: tuple[int, ...] = tuple(range(16))
        self._last_motion = clock()
        # Odometry frame: reported = R(-frame_h) (pose - frame_xy) + origin_xy.
        self._frame = (0.0, 0.0, 0.0)
        self._origin = (0.0, 0.0)
        # Counters and a log of the request types, for tests and the CLI summary.
        self.requests = 0
        self.bad_packets = 0  # complete packets with a bad checksum or end byte
        self.junk_runs = 0  # stretches of bytes that started no packet
        self.received: list[int] = []
        self.watchdog_stops = 0
        # Every motion command as the twin's driver records them: the turn in deg/s of
        # each vm that moves the robot, None for st, lp, zr or a vm of all zeros.
        self.commands: list[float | None] = []
        self.true_wall_m: list[float] = []  # ground truth after each step, if tracked
        self.track_wall = False
        # Faults to inject (test support).
        self._corrupt = 0
        self._junk = b""
        self._silent_until = 0.0
        self._warned: set[str] = set()

    # ------------------------------------------------------------------ faults

    def corrupt_next(self, n: int = 1) -> None:
        """Send the next ``n`` replies with a wrong checksum byte."""
        with self._lock:
            self._corrupt += n

    def junk_before_next(self, junk: bytes) -> None:
        """Send ``junk`` on the line just before the next reply."""
        with self._lock:
            self._junk += junk

    def silence(self, seconds: float) -> None:
        """Ignore every request for ``seconds`` (a dead line, as seen from the host)."""
        with self._lock:
            self._silent_until = self._clock() + seconds

    # ------------------------------------------------------------------ protocol

    def receive(self, data: bytes) -> bytes:
        """Take bytes from the host; return the bytes to send back."""
        out = bytearray()
        with self._lock:
            self._decoder.feed(data)
            for event in self._decoder.events():
                if isinstance(event, p.ProtocolError):
                    if isinstance(event, p.ChecksumError | p.EndByteError):
                        self.bad_packets += 1
                    else:
                        self.junk_runs += 1
                    log.debug("virtual Nomad 200: bad host packet, no reply: %s", event)
                    continue
                if self._clock() < self._silent_until:
                    continue
                reply = self._handle(event)
                if self._junk:
                    out += self._junk
                    self._junk = b""
                if self._corrupt:
                    self._corrupt -= 1
                    reply = reply[:-2] + bytes(((reply[-2] + 1) & 0xFF,)) + reply[-1:]
                out += reply
        return bytes(out)

    def tick_watchdog(self) -> None:
        """Apply ``conf_tm``: stop when no motion command came within it."""
        with self._lock:
            self._check_watchdog()

    def _check_watchdog(self) -> None:
        moving = self.trans or self.steer_vel or self.turret_vel
        if self.watchdog_s and moving and self._clock() - self._last_motion > self.watchdog_s:
            self.trans = self.steer_vel = self.turret_vel = 0
            self.twin.halt()
            self.watchdog_stops += 1
            log.info(
                "virtual Nomad 200: no motion command for %d s (conf_tm): stopped",
                self.watchdog_s,
            )

    def _handle(self, packet: p.Packet) -> bytes:
        self.requests += 1
        self.received.append(packet.type)
        self._check_watchdog()
        cmd = packet.type
        try:
            if cmd == p.Command.VM:
                return self._vm(p.decode_vm(packet.payload))
            if cmd in (p.Command.ST, p.Command.LP):
                self._expect_empty(packet)
                self.commands.append(None)
                self._motion(0, 0, 0)
                self.twin.halt()
                return self._state_reply(cmd)
            if cmd == p.Command.GS:
                self._expect_empty(packet)
                return self._state_reply(cmd)
            if cmd == p.Command.CT:
                if self.scout:
                    return p.nak()
                self.mask = p.SensorMask.from_bytes(packet.payload)
                return self._state_reply(cmd)
            if cmd == p.Command.CONF_SN:
                conf = p.decode_conf_sn(packet.payload)
                self.sonar_rate, self.firing_order = conf.rate, conf.order
                return self._state_reply(cmd)
            if cmd == p.Command.CONF_TM:
                self.watchdog_s = p.decode_conf_tm(packet.payload)
                return self._state_reply(cmd)
            if cmd == p.Command.DP:
                x, y = p.decode_dp(packet.payload)
                self._define_position(x * p.TENTH_INCH_M, y * p.TENTH_INCH_M)
                return self._state_reply(cmd)
            if cmd == p.Command.ZR:
                self._expect_empty(packet)
                self.commands.append(None)
                self._motion(0, 0, 0)
                self.twin.halt()
                tx, ty, th = self.twin.pose
                self._frame, self._origin = (tx, ty, th), (0.0, 0.0)
                return self._state_reply(cmd)
            if cmd in (p.Command.AC, p.Command.SP, p.Command.WS, p.Command.TK, p.Command.CONF_IR):
                # Accelerations, speed limits, waits, speech, IR set-up: nothing to model.
                return self._state_reply(cmd)
            if cmd == p.Command.GET_SN:
                self._expect_empty(packet)
                sonar, _, _ = self._sensors()
                return p.frame(cmd, p.encode_sonar_reply(p.SonarReply(sonar, self._time_ms())))
            if cmd == p.Command.GET_BP:
                self._expect_empty(packet)
                _, bits, _ = self._sensors()
                reply = p.BumperReply(bits, self._time_ms())
                return p.frame(cmd, p.encode_bumper_reply(reply, scout=self.scout))
            if cmd == p.Command.GET_RC:
                self._expect_empty(packet)
                x, y, steer = self._odometry()
                rc = p.ConfigurationReply(x, y, steer, steer)
                return p.frame(cmd, p.encode_configuration_reply(rc))
        except p.ProtocolError as exc:
            self._warn_once(f"bad {cmd}", f"refused a malformed request TYPE {cmd}: {exc}")
            return p.nak()
        # Position moves (pr, pa, mv), other sensors, user packets: not modelled.
        self._warn_once(f"nak {cmd}", f"request TYPE {cmd} is not modelled: answered NAK")
        return p.nak()

    @staticmethod
    def _expect_empty(packet: p.Packet) -> None:
        if packet.payload:
            raise p.PayloadLengthError(f"{len(packet.payload)} payload bytes, expected none")

    def _motion(self, trans: int, steer_vel: int, turret_vel: int) -> None:
        self.trans, self.steer_vel, self.turret_vel = trans, steer_vel, turret_vel
        self._last_motion = self._clock()

    def _vm(self, req: p.VmRequest) -> bytes:
        # The reply carries the state at the moment the command arrived.
        reply = self._state_reply(p.Command.VM)
        self._motion(req.trans, req.steer, req.turret)
        if abs(req.trans) > p.LINEAR_SPEED_WIRE:
            self._warn_once(
                "speed",
                f"vm translation {req.trans} (0.1 in/s): the twin drives at most 15.24 cm/s "
                "either way",
            )
        if req.turret != req.steer:
            self._warn_once(
                "turret", "vm turret rate differs from steering: the twin's sonars follow the body"
            )
        # The fixed speed goes through as the twin's own constant (the same physics, to
        # the last bit, as the twin's driver); any other is converted from 0.1 in/s.
        speed = LINEAR_SPEED_M_S if req.trans == p.LINEAR_SPEED_WIRE else req.trans * p.TENTH_INCH_M
        moving = bool(req.trans or req.steer)
        self.commands.append(req.steer / 10.0 if moving else None)
        self.twin.step(req.steer / 10.0, moving=moving, speed_m_s=speed)
        if self.track_wall:
            self.true_wall_m.append(self.twin.right_wall_distance_m())
        return reply

    # ------------------------------------------------------------------ state

    def _define_position(self, x_m: float, y_m: float) -> None:
        tx, ty, _ = self.twin.pose
        self._frame = (tx, ty, self._frame[2])
        self._origin = (x_m, y_m)

    def _odometry(self) -> tuple[int, int, int]:
        tx, ty, th = self.twin.pose
        fx, fy, fh = self._frame
        c, s = math.cos(fh), math.sin(fh)
        dx, dy = tx - fx, ty - fy
        x = self._origin[0] + c * dx + s * dy
        y = self._origin[1] - s * dx + c * dy
        steer = round(math.degrees(th - fh) * 10) % 3600
        return (
            p.wrap_s16(round(x / p.TENTH_INCH_M)),
            p.wrap_s16(round(y / p.TENTH_INCH_M)),
            steer,
        )

    def _sensors(self) -> tuple[tuple[int, ...], int, int]:
        sonar = tuple(int(min(255, max(0, round(r / p.INCH_M)))) for r in self.twin.sonar_m())
        bits = p.switches_to_bumper_bits(self.twin.bumpers(), self.bumper_angles_deg)
        status = (
            (1 if self.trans else 0) | (2 if self.steer_vel else 0) | (4 if self.turret_vel else 0)
        )
        return sonar, bits, status

    def _time_ms(self) -> int:
        return round(self.twin.time_s * 1000) % p.U32_WRAP_PERIOD

    def state(self) -> p.StateWire:
        """The robot's state now, in wire units (every field filled)."""
        sonar, bits, status = self._sensors()
        x, y, steer = self._odometry()
        return p.StateWire(
            ir=(15,) * 16,
            sonar_in=sonar,
            bumper_bits=bits,
            x=x,
            y=y,
            steer=steer,
            turret=steer,
            vel_trans=self.trans,
            vel_steer=self.steer_vel,
            vel_turret=self.turret_vel,
            compass=steer,
            laser=(0,),
            motor_status=status,
            time_ms=self._time_ms(),
            cpu_raw=p.volts_to_raw(CPU_VOLTS, p.CPU_VOLTAGE_RANGE_V),
            motor_raw=p.volts_to_raw(MOTOR_VOLTS, p.MOTOR_VOLTAGE_RANGE_V),
        )

    def _state_reply(self, cmd: int) -> bytes:
        payload = p.encode_state(self.state(), self.mask, scout=self.scout)
        return p.frame(cmd, payload)

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning("virtual Nomad 200: %s", message)

    # ------------------------------------------------------------------ serving

    def serve_fd(self, fd: int, stop: threading.Event | None = None) -> None:
        """Answer requests on ``fd`` (a pty master) until ``stop`` is set or it closes."""
        while stop is None or not stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.05)
            except (OSError, ValueError):
                return
            self.tick_watchdog()
            if not ready:
                continue
            try:
                data = os.read(fd, 4096)
            except OSError:
                return  # the pty is gone
            if not data:
                return
            reply = self.receive(data)
            if reply:
                try:
                    os.write(fd, reply)
                except OSError:
                    return

    def close(self) -> None:
        """Stop the twin (nothing else is held)."""
        with self._lock:
            self.trans = self.steer_vel = self.turret_vel = 0
            self.twin.halt()


def open_pty() -> tuple[int, int, str]:
    """Open a pseudo-terminal in raw mode; return (master fd, slave fd, slave path).

    The caller keeps the slave fd open while serving so that hosts may open, close
    and reopen the path without the master seeing end of file, and so that the raw
    settings persist between them.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


class PtyServer:
    """A :class:`VirtualNomad200` served on a fresh pty from a background thread.

    Use as a context manager; ``path`` is the slave device to connect to.
    ``close()`` closes the pty, which a connected host sees as a vanished port.
    """

    def __init__(self, robot: VirtualNomad200) -> None:
        self.robot = robot
        self.master, self._slave, self.path = open_pty()
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=robot.serve_fd, args=(self.master, self._stop), daemon=True, name="nomad200-pty"
        )

    def start(self) -> PtyServer:
        """Start serving."""
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and close both ends of the pty."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
