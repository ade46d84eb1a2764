"""The Nomad 200 serial protocol as a pure codec: bytes in, packets and errors out.

Nothing here touches a port, a clock or a thread (the h11 pattern): the host driver
(:mod:`drivers.nomad200.serial`) and the virtual robot
(:mod:`sim.virtual_nomad200`) are thin shells around the same functions,
so every rule below is tested with byte strings alone.

The wire format (both directions)::

    0x01 | LEN_lo LEN_hi | TYPE | PAYLOAD ... | CHK | 0x5C

``LEN`` counts TYPE, PAYLOAD and CHK; ``CHK`` is the byte sum of everything before
it modulo 256. Signed 16-bit integers are little-endian *sign-magnitude* (bit 15 is
the sign). Distances are 0.1 inch, angles 0.1 degree, sonar ranges whole inches; they
are converted to SI once, in :meth:`StateWire.to_si` and :class:`Odometry`.

Where the robot's behaviour is not documented (which bumper bit is which angle, how
odometry counters wrap, what the compass reads in) the choice is a named constant.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from drivers.base import N_BUMPERS, N_SONARS, DriverError

START_BYTE = 0x01
END_BYTE = 0x5C
HEADER_BYTES = 3  # start byte and the two LEN bytes
MIN_LEN = 2  # TYPE and CHK with an empty payload
# A state packet with every sensor and a full laser scan stays under 600 bytes on the
# wire; a larger LEN is line noise, refused before anything is buffered for it.
MAX_LEN = 600

INCH_M = 0.0254
TENTH_INCH_M = 0.00254
TENTH_DEG_RAD = math.pi / 1800.0
S16_MAX = 32767
# How the robot's 16-bit position counters wrap is not documented. Sign-magnitude
# holds -32767..32767, a cycle of 65535 values; :class:`Odometry` unwraps with this
# period and the virtual robot wraps with it, so the two agree. Were the real robot
# to wrap with 65536 instead, each wrap (every 83 m driven) would cost 2.5 mm.
S16_WRAP_PERIOD = 2 * S16_MAX + 1
U32_WRAP_PERIOD = 1 << 32  # the robot's millisecond clock

# The paper's constant linear velocity, 15.24 cm/s, is exactly 6.0 in/s.
LINEAR_SPEED_WIRE = 60
CPU_VOLTAGE_RANGE_V = 12.0
MOTOR_VOLTAGE_RANGE_V = 12.85
# Which bumper bit is which angle is not documented: switch k is assumed at k x 18
# degrees counter-clockwise from the front; pass another table where a robot differs.
DEFAULT_BUMPER_ANGLES_DEG: tuple[float, ...] = tuple(18.0 * k for k in range(N_BUMPERS))
LASER_MAX_POINTS = 482


class Command(enum.IntEnum):
    """Packet TYPE codes (a reply's TYPE echoes its request's)."""

    AC = 1
    SP = 2
    PR = 3
    PA = 4
    VM = 5
    CT = 6
    GS = 7
    NAK = 8
    ST = 9
    LP = 10
    TK = 11
    DP = 12
    ZR = 13
    CONF_IR = 14
    CONF_SN = 15
    CONF_TM = 18
    GET_IR = 19
    GET_SN = 20
    GET_RC = 21
    GET_RV = 22
    GET_RA = 23
    GET_BP = 27
    WS = 31
    MV = 43
    SPECIAL = 128


# Requests whose reply is a state packet laid out by the sensor mask.
STATE_REPLY_COMMANDS = frozenset(
    {
        Command.AC,
        Command.SP,
        Command.PR,
        Command.PA,
        Command.VM,
        Command.MV,
        Command.CT,
        Command.GS,
        Command.ST,
        Command.LP,
        Command.DP,
        Command.WS,
        Command.ZR,
        Command.TK,
        Command.CONF_IR,
        Command.CONF_SN,
        Command.CONF_TM,
    }
)


# --------------------------------------------------------------------------- errors


class ProtocolError(DriverError):
    """Something on the serial line broke the protocol's rules.

    Decoder errors are *returned* as events (the stream carries on after them);
    reply checks raise them. Each message states the bytes or values involved.
    """


class FramingError(ProtocolError):
    """Bytes that do not start a packet (junk, a lost start byte, a LEN below 2)."""


class OversizeError(FramingError):
    """A LEN above :data:`MAX_LEN`: noise, refused without buffering for it."""


class ChecksumError(ProtocolError):
    """A complete packet whose checksum byte disagrees with its contents."""


class EndByteError(ProtocolError):
    """A complete packet whose last byte is not 0x5C."""


class UnexpectedTypeError(ProtocolError):
    """A reply whose TYPE is not the request's command code."""


class NakError(ProtocolError):
    """The robot refused the request (TYPE 8)."""


class PayloadLengthError(ProtocolError):
    """A reply payload whose length does not fit its layout (a wrong mask?)."""


class ShortPayloadError(PayloadLengthError):
    """A reply payload shorter than its layout needs."""


class ReplyTimeout(ProtocolError):
    """No complete reply within the reply timeout."""


# --------------------------------------------------------------------------- integers


def encode_s16(value: int) -> bytes:
    """Encode a signed 16-bit sign-magnitude integer, little endian.

    Raises:
        ValueError: when ``|value|`` exceeds 32767.
    """
    value = int(value)
    if abs(value) > S16_MAX:
        raise ValueError(f"{value} does not fit a sign-magnitude 16-bit field (+-{S16_MAX})")
    raw = abs(value) | (0x8000 if value < 0 else 0)
    return bytes((raw & 0xFF, raw >> 8))


def decode_s16(lo: int, hi: int) -> int:
    """Decode a sign-magnitude 16-bit integer from its two bytes (``80 00`` is -0 = 0)."""
    magnitude = ((hi & 0x7F) << 8) | lo
    return -magnitude if hi & 0x80 else magnitude


def encode_u16(value: int) -> bytes:
    """Encode an unsigned 16-bit integer, little endian."""
    return int(value).to_bytes(2, "little")


def encode_u32(value: int) -> bytes:
    """Encode an unsigned 32-bit integer, little endian (the robot's clock wraps)."""
    return (int(value) % U32_WRAP_PERIOD).to_bytes(4, "little")


def wrap_s16(value: int) -> int:
    """Fold an unbounded counter into the sign-magnitude range, as a robot counter wraps."""
    return (int(value) + S16_MAX) % S16_WRAP_PERIOD - S16_MAX


def clamp_s16(value: float) -> int:
    """Round and clamp a value into the sign-magnitude range."""
    return max(-S16_MAX, min(S16_MAX, round(value)))


# --------------------------------------------------------------------------- framing


def checksum(data: bytes | bytearray | memoryview) -> int:
    """The packet checksum: byte sum modulo 256."""
    return sum(data) & 0xFF


def frame(packet_type: int, payload: bytes = b"") -> bytes:
    """Wrap a payload into a packet: start, LEN, TYPE, payload, checksum, end.

    Raises:
        ValueError: when the TYPE is not a byte or the packet would exceed MAX_LEN.
    """
    if not 0 <= packet_type <= 0xFF:
        raise ValueError(f"packet TYPE {packet_type} is not a byte")
    length = len(payload) + 2
    if length > MAX_LEN:
        raise ValueError(f"packet LEN {length} exceeds {MAX_LEN}")
    head = bytes((START_BYTE, length & 0xFF, length >> 8, packet_type)) + bytes(payload)
    return head + bytes((checksum(head), END_BYTE))


@dataclass(frozen=True, slots=True)
class Packet:
    """One well-formed packet (framing, checksum and end byte verified)."""

    type: int
    payload: bytes

    def to_bytes(self) -> bytes:
        """The packet as it goes on the wire."""
        return frame(self.type, self.payload)


def _hex(data: bytes | bytearray, limit: int = 16) -> str:
    shown = bytes(data[:limit]).hex(" ")
    return shown + (f" ... ({len(data)} bytes)" if len(data) > limit else "")


def _valid_at(buf: bytearray, i: int, max_len: int) -> int:
    """Length of a complete, valid packet starting at ``buf[i]``, or 0."""
    if buf[i] != START_BYTE or len(buf) - i < HEADER_BYTES:
        return 0
    length = buf[i + 1] | (buf[i + 2] << 8)
    total = length + 4
    if not MIN_LEN <= length <= max_len or len(buf) - i < total:
        return 0
    if buf[i + total - 1] != END_BYTE:
        return 0
    if checksum(memoryview(buf)[i : i + total - 2]) != buf[i + total - 2]:
        return 0
    return total


class Decoder:
    """Incremental packet decoder: feed it byte chunks, take packets and errors out.

    ``feed`` never raises and ``next_event`` returns a :class:`Packet`, a
    :class:`ProtocolError` instance describing what was discarded, or ``None`` when
    more bytes are needed. On anything that is not a valid packet it skips to the next
    0x01 whose LEN, checksum and end byte agree. A plausible LEN whose bytes have not
    all arrived is waited for, unless a later complete valid packet is already
    buffered (then the earlier start byte was junk).

    Args:
        max_len: largest LEN accepted; larger ones are refused at once.
    """

    def __init__(self, *, max_len: int = MAX_LEN) -> None:
        self._buf = bytearray()
        self._max_len = max_len
        self.bytes_discarded = 0

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a packet."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        """Append received bytes (any chunking)."""
        self._buf += data

    def clear(self) -> bytes:
        """Drop everything buffered (stale input before a new request); return it."""
        dropped = bytes(self._buf)
        self._buf.clear()
        self.bytes_discarded += len(dropped)
        return dropped

    def _discard(self, n: int) -> bytes:
        dropped = bytes(self._buf[:n])
        del self._buf[:n]
        self.bytes_discarded += n
        return dropped

    def next_event(self) -> Packet | ProtocolError | None:
        """Return the next packet or error, or None when more bytes are needed."""
        buf = self._buf
        if not buf:
            return None
        if buf[0] != START_BYTE:
            nxt = buf.find(START_BYTE)
            junk = self._discard(len(buf) if nxt < 0 else nxt)
            return FramingError(f"skipped {len(junk)} bytes that start no packet: {_hex(junk)}")
        if len(buf) < HEADER_BYTES:
            return None
        length = buf[1] | (buf[2] << 8)
        if length < MIN_LEN:
            junk = self._discard(1)
            return FramingError(
                f"start byte followed by LEN {length} (< {MIN_LEN}): {_hex(junk + buf[:2])}"
            )
        if length > self._max_len:
            self._discard(1)
            return OversizeError(
                f"start byte followed by LEN {length} (> {self._max_len}): refused as noise"
            )
        total = length + 4
        if len(buf) < total:
            later = self._later_valid_packet()
            if later < 0:
                return None
            junk = self._discard(later)
            return FramingError(
                f"skipped {len(junk)} bytes of an incomplete packet (LEN {length}) "
                f"before a valid one: {_hex(junk)}"
            )
        if buf[total - 1] != END_BYTE:
            bad = bytes(buf[:total])
            self._discard(1)
            return EndByteError(
                f"packet TYPE {bad[3]} LEN {length} ends with 0x{bad[-1]:02x}, not 0x5c: "
                f"{_hex(bad)}"
            )
        expected = checksum(memoryview(buf)[: total - 2])
        if expected != buf[total - 2]:
            bad = bytes(buf[:total])
            self._discard(1)
            return ChecksumError(
                f"packet TYPE {bad[3]} LEN {length} has checksum 0x{bad[-2]:02x}, "
                f"contents sum to 0x{expected:02x}: {_hex(bad)}"
            )
        packet = Packet(buf[3], bytes(buf[4 : total - 2]))
        del buf[:total]
        return packet

    def _later_valid_packet(self) -> int:
        buf = self._buf
        i = buf.find(START_BYTE, 1)
        while i >= 0:
            if _valid_at(buf, i, self._max_len):
                return i
            i = buf.find(START_BYTE, i + 1)
        return -1

    def events(self) -> Iterator[Packet | ProtocolError]:
        """Yield every packet and error the buffered bytes hold now."""
        while (event := self.next_event()) is not None:
            yield event

    def feed_events(self, data: bytes | bytearray | memoryview) -> list[Packet | ProtocolError]:
        """Feed ``data`` and return the events it completes."""
        self.feed(data)
        return list(self.events())


# --------------------------------------------------------------------------- sensor mask


@dataclass(frozen=True, slots=True)
class SensorMask:
    """Which fields a state packet carries (the 7 bytes of ``ct``).

    Attributes:
        ir: bit i set = infrared i reported (16 bits: bytes b0, b1).
        sonar: bit i set = sonar i reported (16 bits: bytes b2, b3).
        b4: bit0 bumper, bit1 x, bit2 y, bit3 steer, bit4 turret, bit5 translation
            velocity, bit6 steer velocity, bit7 turret velocity.
        laser: b5 bit 0.
        compass: b6 bit 0 (bits 1-5, position attachments, are never set).
    """

    ir: int = 0
    sonar: int = 0
    b4: int = 0
    laser: bool = False
    compass: bool = False

    @classmethod
    def from_bytes(cls, data: bytes | bytearray) -> SensorMask:
        """Parse a ``ct`` payload.

        Raises:
            PayloadLengthError: unless exactly 7 bytes.
            ProtocolError: when position-attachment flags (b6 bits 1-5) are set.
        """
        if len(data) != 7:
            raise PayloadLengthError(f"a sensor mask is 7 bytes, got {len(data)}: {_hex(data)}")
        if data[6] & 0x3E:
            raise ProtocolError(
                f"mask asks for position attachments (b6 = 0x{data[6]:02x}), not supported"
            )
        return cls(
            ir=data[0] | (data[1] << 8),
            sonar=data[2] | (data[3] << 8),
            b4=data[4],
            laser=bool(data[5] & 1),
            compass=bool(data[6] & 1),
        )

    def to_bytes(self) -> bytes:
        """The 7-byte ``ct`` payload."""
        return bytes(
            (
                self.ir & 0xFF,
                self.ir >> 8,
                self.sonar & 0xFF,
                self.sonar >> 8,
                self.b4,
                int(self.laser),
                int(self.compass),
            )
        )

    @property
    def bumper(self) -> bool:
        """The bumper field is present."""
        return bool(self.b4 & 0x01)

    def has(self, bit: int) -> bool:
        """Whether b4 bit ``bit`` is set (1 x, 2 y, 3 steer, 4 turret, 5-7 velocities)."""
        return bool(self.b4 & (1 << bit))

    def fixed_length(self) -> int:
        """Payload bytes of a state packet with this mask, not counting laser points."""
        n_ir = bin(self.ir).count("1")
        return (
            (n_ir + 1) // 2
            + bin(self.sonar).count("1")
            + (3 if self.bumper else 0)
            + 2 * bin(self.b4 & 0xFE).count("1")
            + (2 if self.compass else 0)
            + (2 if self.laser else 0)
            + 1  # motor status
            + 4  # time
            + 2  # voltages
        )


# Sonars 0-15, bumper, x, y, steer, turret and the three velocities.
PROJECT_MASK = SensorMask(sonar=0xFFFF, b4=0xFF)
# Every sensor the protocol knows (IR, sonar, b4, laser, compass).
ALL_SENSORS_MASK = SensorMask(ir=0xFFFF, sonar=0xFFFF, b4=0xFF, laser=True, compass=True)
# A Scout or N150 refuses ``ct``: its mask is fixed. Laid out by the field rules this
# is 42 payload bytes (the project's 40 plus a 2-byte compass); the protocol file's
# summary says 43, which no field accounts for: the decoder reports a mismatch, naming
# the lengths, rather than guessing where an extra byte would sit.
SCOUT_MASK = SensorMask(sonar=0xFFFF, b4=0xFF, compass=True)


# --------------------------------------------------------------------------- state packet


@dataclass(frozen=True, slots=True)
class StateWire:
    """A state packet's fields in wire units; ``None`` where the mask omits a field.

    Attributes:
        ir: 16 nibbles (0-15), ``None`` per unmasked infrared.
        sonar_in: 16 ranges in whole inches, ``None`` per unmasked sonar.
        bumper_bits: the 24-bit bumper word already assembled in the robot's byte order
            (bits 0-19 are the switches).
        x, y: position in 0.1 inch; steer, turret: angles in 0.1 degree.
        vel_trans: 0.1 in/s; vel_steer, vel_turret: 0.1 deg/s.
        compass: raw s16 (its unit is not documented).
        laser: raw laser words (count first), empty unless masked.
        motor_status: bit0 translation, bit1 steer, bit2 turret active.
        time_ms: the robot's millisecond clock (32 bits, wraps).
        cpu_raw, motor_raw: raw voltage bytes.
    """

    ir: tuple[int | None, ...] = (None,) * 16
    sonar_in: tuple[int | None, ...] = (None,) * N_SONARS
    bumper_bits: int | None = None
    x: int | None = None
    y: int | None = None
    steer: int | None = None
    turret: int | None = None
    vel_trans: int | None = None
    vel_steer: int | None = None
    vel_turret: int | None = None
    compass: int | None = None
    laser: tuple[int, ...] = ()
    motor_status: int = 0
    time_ms: int = 0
    cpu_raw: int = 0
    motor_raw: int = 0

    def to_si(self, bumper_angles_deg: Sequence[float] | None = None) -> RobotState:
        """Convert to SI once (metres, radians, seconds, volts).

        Args:
            bumper_angles_deg: angle of each bumper bit, counter-clockwise from the
                front; the bits are placed into the 20 slots of 18 degrees that the
                rest of the controller uses. Default :data:`DEFAULT_BUMPER_ANGLES_DEG`.
        """
        sonar = np.array(
            [np.nan if s is None else s * INCH_M for s in self.sonar_in], dtype=np.float64
        )
        bits = 0 if self.bumper_bits is None else self.bumper_bits
        bumpers = bumper_bits_to_switches(bits, bumper_angles_deg)

        def _scaled(value: int | None, scale: float) -> float:
            return math.nan if value is None else value * scale

        return RobotState(
            sonar_m=sonar,
            bumpers=bumpers,
            x_m=_scaled(self.x, TENTH_INCH_M),
            y_m=_scaled(self.y, TENTH_INCH_M),
            steer_rad=_scaled(self.steer, TENTH_DEG_RAD),
            turret_rad=_scaled(self.turret, TENTH_DEG_RAD),
            vel_trans_m_s=_scaled(self.vel_trans, TENTH_INCH_M),
            vel_steer_rad_s=_scaled(self.vel_steer, TENTH_DEG_RAD),
            vel_turret_rad_s=_scaled(self.vel_turret, TENTH_DEG_RAD),
            motors_active=self.motor_status & 0x07,
            time_s=self.time_ms / 1000.0,
            cpu_v=raw_to_volts(self.cpu_raw, CPU_VOLTAGE_RANGE_V),
            motor_v=raw_to_volts(self.motor_raw, MOTOR_VOLTAGE_RANGE_V),
        )


@dataclass(frozen=True, slots=True)
class RobotState:
    """A state packet in SI units (NaN where the mask omitted the field).

    Attributes:
        sonar_m: 16 ranges in metres, sonar 0 at the front, counter-clockwise.
        bumpers: 20 switches, slot j at j x 18 degrees counter-clockwise from the front.
        x_m, y_m: odometry position (one reading: see :class:`Odometry` for wraps).
        steer_rad, turret_rad: steering and turret angles.
        vel_trans_m_s, vel_steer_rad_s, vel_turret_rad_s: velocities.
        motors_active: bit0 translation, bit1 steer, bit2 turret.
        time_s: the robot's clock (one reading: wraps every 49.7 days).
        cpu_v, motor_v: supply voltages.
    """

    sonar_m: npt.NDArray[np.float64]
    bumpers: npt.NDArray[np.bool_]
    x_m: float
    y_m: float
    steer_rad: float
    turret_rad: float
    vel_trans_m_s: float
    vel_steer_rad_s: float
    vel_turret_rad_s: float
    motors_active: int
    time_s: float
    cpu_v: float
    motor_v: float

    @property
    def bumped(self) -> bool:
        """Any bumper switch closed."""
        return bool(self.bumpers.any())


def raw_to_volts(raw: int, range_v: float) -> float:
    """Voltage from its raw byte: (2 + raw * 3 / 255) * range / 5."""
    return (2.0 + raw * 3.0 / 255.0) * range_v / 5.0


def volts_to_raw(volts: float, range_v: float) -> int:
    """Raw voltage byte for ``volts`` (clamped to what a byte can say)."""
    raw = round(((volts * 5.0 / range_v) - 2.0) * 255.0 / 3.0)
    return max(0, min(255, raw))


def _slot_of_angle(angle_deg: float) -> int:
    return round(angle_deg / (360.0 / N_BUMPERS)) % N_BUMPERS


def _check_angles(bumper_angles_deg: Sequence[float] | None) -> Sequence[float]:
    angles = DEFAULT_BUMPER_ANGLES_DEG if bumper_angles_deg is None else bumper_angles_deg
    if len(angles) != N_BUMPERS:
        raise ValueError(f"bumper angle table needs {N_BUMPERS} entries, got {len(angles)}")
    return angles


def bumper_bits_to_switches(
    bits: int, bumper_angles_deg: Sequence[float] | None = None
) -> npt.NDArray[np.bool_]:
    """Place bumper bits 0-19 into the 20 angular slots (slot j at j x 18 degrees)."""
    angles = _check_angles(bumper_angles_deg)
    out = np.zeros(N_BUMPERS, dtype=bool)
    for k, angle in enumerate(angles):
        if bits >> k & 1:
            out[_slot_of_angle(angle)] = True
    return out


def switches_to_bumper_bits(
    switches: Iterable[bool], bumper_angles_deg: Sequence[float] | None = None
) -> int:
    """Inverse of :func:`bumper_bits_to_switches` (used by the virtual robot)."""
    angles = _check_angles(bumper_angles_deg)
    slots = [bool(s) for s in switches]
    bits = 0
    for k, angle in enumerate(angles):
        if slots[_slot_of_angle(angle)]:
            bits |= 1 << k
    return bits


def _bumper_word(data: bytes | bytearray, scout: bool) -> int:
    if scout:  # least significant byte first
        return data[0] | (data[1] << 8) | (data[2] << 16)
    return (data[0] << 16) | (data[1] << 8) | data[2]


def _bumper_bytes(word: int, scout: bool) -> bytes:
    le = bytes((word & 0xFF, (word >> 8) & 0xFF, (word >> 16) & 0xFF))
    return le if scout else le[::-1]


class _Reader:
    def __init__(self, data: bytes, what: str) -> None:
        self.data = data
        self.pos = 0
        self.what = what

    def take(self, n: int, field_name: str) -> bytes:
        if self.pos + n > len(self.data):
            raise ShortPayloadError(
                f"{self.what}: payload of {len(self.data)} bytes ends before {field_name} "
                f"(needs {self.pos + n} bytes so far)"
            )
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def s16(self, field_name: str) -> int:
        lo, hi = self.take(2, field_name)
        return decode_s16(lo, hi)

    def u16(self, field_name: str) -> int:
        lo, hi = self.take(2, field_name)
        return lo | (hi << 8)

    def u32(self, field_name: str) -> int:
        return int.from_bytes(self.take(4, field_name), "little")

    def done(self) -> None:
        if self.pos != len(self.data):
            raise PayloadLengthError(
                f"{self.what}: payload of {len(self.data)} bytes has "
                f"{len(self.data) - self.pos} bytes past its layout (mask mismatch?)"
            )


_B4_FIELDS = ("x", "y", "steer", "turret", "vel_trans", "vel_steer", "vel_turret")


def decode_state(
    payload: bytes,
    mask: SensorMask = PROJECT_MASK,
    *,
    scout: bool = False,
    laser_line: bool = False,
) -> StateWire:
    """Decode a state packet's payload laid out by ``mask``.

    Args:
        payload: the packet payload (without TYPE).
        mask: the mask in force (the project's, or the fixed one on a Scout/N150).
        scout: bumper bytes least significant first (Scout) instead of MSB first.
        laser_line: the laser is in line mode (4 words per count) rather than points.

    Raises:
        ShortPayloadError: the payload ends before the layout does.
        PayloadLengthError: bytes are left over, or the laser count is out of range.
    """
    r = _Reader(payload, "state packet")
    ir: list[int | None] = [None] * 16
    n_nibbles = 0
    current = 0
    for i in range(16):
        if mask.ir >> i & 1:
            if n_nibbles % 2 == 0:
                current = r.take(1, f"IR {i}")[0]
                ir[i] = current & 0x0F
            else:
                ir[i] = current >> 4
            n_nibbles += 1
    sonar: list[int | None] = [None] * N_SONARS
    for i in range(N_SONARS):
        if mask.sonar >> i & 1:
            sonar[i] = r.take(1, f"sonar {i}")[0]
    bumper = _bumper_word(r.take(3, "bumper"), scout) if mask.bumper else None
    b4: dict[str, int | None] = {}
    for bit, name in enumerate(_B4_FIELDS, start=1):
        b4[name] = r.s16(name) if mask.has(bit) else None
    compass = r.s16("compass") if mask.compass else None
    laser: tuple[int, ...] = ()
    if mask.laser:
        count = r.u16("laser count")
        words = 4 * count if laser_line else count
        if count > LASER_MAX_POINTS:
            raise PayloadLengthError(f"state packet: laser count {count} > {LASER_MAX_POINTS}")
        read = r.s16 if laser_line else r.u16
        laser = (count, *(read("laser data") for _ in range(words)))
    motor_status = r.take(1, "motor status")[0]
    time_ms = r.u32("time")
    cpu_raw, motor_raw = r.take(2, "voltages")
    r.done()
    return StateWire(
        ir=tuple(ir),
        sonar_in=tuple(sonar),
        bumper_bits=bumper,
        compass=compass,
        laser=laser,
        motor_status=motor_status,
        time_ms=time_ms,
        cpu_raw=cpu_raw,
        motor_raw=motor_raw,
        **b4,
    )


def encode_state(
    state: StateWire,
    mask: SensorMask = PROJECT_MASK,
    *,
    scout: bool = False,
    laser_line: bool = False,
) -> bytes:
    """Encode a state packet's payload (the robot's side), the inverse of decode_state.

    Fields the mask asks for but ``state`` leaves ``None`` are sent as zero.
    """
    out = bytearray()
    nibbles = [(state.ir[i] or 0) & 0x0F for i in range(16) if mask.ir >> i & 1]
    for j in range(0, len(nibbles), 2):
        high = nibbles[j + 1] if j + 1 < len(nibbles) else 0
        out.append(nibbles[j] | (high << 4))
    for i in range(N_SONARS):
        if mask.sonar >> i & 1:
            out.append(max(0, min(255, state.sonar_in[i] or 0)))
    if mask.bumper:
        out += _bumper_bytes(state.bumper_bits or 0, scout)
    for bit, name in enumerate(_B4_FIELDS, start=1):
        if mask.has(bit):
            value = getattr(state, name)
            out += encode_s16(value or 0)
    if mask.compass:
        out += encode_s16(state.compass or 0)
    if mask.laser:
        count = state.laser[0] if state.laser else 0
        out += encode_u16(count)
        for word in state.laser[1:]:
            out += encode_s16(word) if laser_line else encode_u16(word)
    out.append(state.motor_status & 0xFF)
    out += encode_u32(state.time_ms)
    out += bytes((state.cpu_raw & 0xFF, state.motor_raw & 0xFF))
    return bytes(out)


# --------------------------------------------------------------------------- other replies


@dataclass(frozen=True, slots=True)
class SonarReply:
    """Reply to ``get_sn``: 16 ranges (inches) and the robot clock (ms)."""

    sonar_in: tuple[int, ...]
    time_ms: int


@dataclass(frozen=True, slots=True)
class BumperReply:
    """Reply to ``get_bp``: the 24-bit bumper word and the robot clock (ms)."""

    bumper_bits: int
    time_ms: int


@dataclass(frozen=True, slots=True)
class ConfigurationReply:
    """Reply to ``get_rc``: x, y (0.1 in), steer, turret (0.1 deg)."""

    x: int
    y: int
    steer: int
    turret: int


def decode_sonar_reply(payload: bytes) -> SonarReply:
    """Decode a ``get_sn`` reply payload."""
    r = _Reader(payload, "get_sn reply")
    sonar = tuple(r.take(N_SONARS, "sonars"))
    time_ms = r.u32("time")
    r.done()
    return SonarReply(sonar, time_ms)


def encode_sonar_reply(reply: SonarReply) -> bytes:
    """Encode a ``get_sn`` reply payload (robot side)."""
    return bytes(max(0, min(255, s)) for s in reply.sonar_in) + encode_u32(reply.time_ms)


def decode_bumper_reply(payload: bytes, *, scout: bool = False) -> BumperReply:
    """Decode a ``get_bp`` reply payload (bumper byte order as in state packets)."""
    r = _Reader(payload, "get_bp reply")
    word = _bumper_word(r.take(3, "bumper"), scout)
    time_ms = r.u32("time")
    r.done()
    return BumperReply(word, time_ms)


def encode_bumper_reply(reply: BumperReply, *, scout: bool = False) -> bytes:
    """Encode a ``get_bp`` reply payload (robot side)."""
    return _bumper_bytes(reply.bumper_bits, scout) + encode_u32(reply.time_ms)


def decode_configuration_reply(payload: bytes) -> ConfigurationReply:
    """Decode a ``get_rc`` reply payload."""
    r = _Reader(payload, "get_rc reply")
    values = [r.s16(name) for name in ("x", "y", "steer", "turret")]
    r.done()
    return ConfigurationReply(*values)


def encode_configuration_reply(reply: ConfigurationReply) -> bytes:
    """Encode a ``get_rc`` reply payload (robot side)."""
    return b"".join(encode_s16(v) for v in (reply.x, reply.y, reply.steer, reply.turret))


def check_reply(request_type: int, packet: Packet) -> Packet:
    """Check that ``packet`` answers a request of ``request_type``.

    Raises:
        NakError: the robot answered NAK.
        UnexpectedTypeError: the reply's TYPE is another command's.
    """
    if packet.type == Command.NAK and request_type != Command.NAK:
        raise NakError(f"robot refused {_name(request_type)} (NAK, payload {_hex(packet.payload)})")
    if packet.type != request_type:
        raise UnexpectedTypeError(
            f"reply TYPE {_name(packet.type)} to a {_name(request_type)} request"
        )
    return packet


def _name(packet_type: int) -> str:
    try:
        return f"{Command(packet_type).name.lower()} ({packet_type})"
    except ValueError:
        return str(packet_type)


# --------------------------------------------------------------------------- host requests


def vm(trans: int, steer: int, turret: int) -> bytes:
    """Velocity mode: translation (0.1 in/s), steer and turret (0.1 deg/s)."""
    return frame(Command.VM, encode_s16(trans) + encode_s16(steer) + encode_s16(turret))


def gs() -> bytes:
    """Get state."""
    return frame(Command.GS)


def st() -> bytes:
    """Stop and hold position."""
    return frame(Command.ST)


def lp() -> bytes:
    """Motors limp."""
    return frame(Command.LP)


def ct(mask: SensorMask = PROJECT_MASK) -> bytes:
    """Configure the sensor mask (Nomad 200 only)."""
    return frame(Command.CT, mask.to_bytes())


def dp(x: int, y: int) -> bytes:
    """Define the robot's position (0.1 in)."""
    return frame(Command.DP, encode_s16(x) + encode_s16(y))


def zr() -> bytes:
    """Zero the position and align steering and turret (slow: up to 120 s)."""
    return frame(Command.ZR)


def conf_sn(rate: int, order: Sequence[int]) -> bytes:
    """Configure sonar firing: rate in 4 ms units, then the firing order.

    A list shorter than 16 is ended with 255 and padded to 16 bytes.

    Raises:
        ValueError: a rate or sonar number that is not a byte, or more than 16 sonars.
    """
    if not 0 <= rate <= 255:
        raise ValueError(f"sonar rate {rate} is not a byte")
    if len(order) > N_SONARS or any(not 0 <= s < N_SONARS for s in order):
        raise ValueError(f"sonar firing order {list(order)} needs up to 16 numbers 0-15")
    body = bytes(order) + bytes([255] * (N_SONARS - len(order)))
    return frame(Command.CONF_SN, bytes((rate,)) + body)


def conf_tm(timeout_s: int) -> bytes:
    """Set the robot's motion watchdog in whole seconds (0 disables it)."""
    if not 0 <= timeout_s <= 255:
        raise ValueError(f"watchdog timeout {timeout_s} s is not a byte")
    return frame(Command.CONF_TM, bytes((timeout_s,)))


def get_sn() -> bytes:
    """Read the sonars."""
    return frame(Command.GET_SN)


def get_bp() -> bytes:
    """Read the bumpers."""
    return frame(Command.GET_BP)


def get_rc() -> bytes:
    """Read the configuration (x, y, steer, turret)."""
    return frame(Command.GET_RC)


def nak() -> bytes:
    """A NAK packet (robot side: request refused)."""
    return frame(Command.NAK)


# --------------------------------------------------------------------------- robot side


@dataclass(frozen=True, slots=True)
class VmRequest:
    """A decoded ``vm`` request (wire units)."""

    trans: int
    steer: int
    turret: int


@dataclass(frozen=True, slots=True)
class ConfSnRequest:
    """A decoded ``conf_sn`` request."""

    rate: int
    order: tuple[int, ...]


def decode_vm(payload: bytes) -> VmRequest:
    """Decode a ``vm`` request payload (robot side)."""
    r = _Reader(payload, "vm request")
    values = [r.s16(name) for name in ("translation", "steer", "turret")]
    r.done()
    return VmRequest(*values)


def decode_dp(payload: bytes) -> tuple[int, int]:
    """Decode a ``dp`` request payload: x, y in 0.1 in (robot side)."""
    r = _Reader(payload, "dp request")
    x, y = r.s16("x"), r.s16("y")
    r.done()
    return x, y


def decode_conf_sn(payload: bytes) -> ConfSnRequest:
    """Decode a ``conf_sn`` request payload; the order stops at the first 255."""
    r = _Reader(payload, "conf_sn request")
    rate = r.take(1, "rate")[0]
    order: list[int] = []
    for b in payload[1:]:
        if b == 255:
            break
        order.append(b)
    if len(payload) > 1 + N_SONARS:
        raise PayloadLengthError(f"conf_sn request: {len(payload) - 1} order bytes (> 16)")
    return ConfSnRequest(rate, tuple(order))


def decode_conf_tm(payload: bytes) -> int:
    """Decode a ``conf_tm`` request payload: the timeout in whole seconds."""
    r = _Reader(payload, "conf_tm request")
    (timeout_s,) = r.take(1, "timeout")
    r.done()
    return timeout_s


# --------------------------------------------------------------------------- odometry


@dataclass
class Odometry:
    """Continuous odometry from successive 16-bit readings.

    The robot's x and y (0.1 in) and steering angle (0.1 deg) are 16-bit fields that
    wrap; consecutive readings a tick apart differ by far less than half a wrap, so
    each step is taken as the shortest difference modulo :data:`S16_WRAP_PERIOD`.
    The heading is the steering angle (a synchro drive travels where its wheels
    point), reported in (-pi, pi].
    """

    _last: tuple[int, int, int] | None = None
    _acc: list[int] = field(default_factory=lambda: [0, 0, 0])
    _last_time_ms: int | None = None
    _time_acc_ms: int = 0

    def reset(self) -> None:
        """Forget the history (after ``dp``/``zr`` or a reconnection)."""
        self._last = None
        self._last_time_ms = None

    def update(self, x: int, y: int, steer: int) -> tuple[float, float, float]:
        """Take one reading; return (x_m, y_m, heading_rad)."""
        if self._last is None:
            self._acc = [x, y, steer]
        else:
            for i, (new, old) in enumerate(zip((x, y, steer), self._last, strict=True)):
                self._acc[i] += _shortest_step(new - old, S16_WRAP_PERIOD)
        self._last = (x, y, steer)
        heading = math.remainder(self._acc[2] * TENTH_DEG_RAD, math.tau)
        if heading == -math.pi:
            heading = math.pi
        return self._acc[0] * TENTH_INCH_M, self._acc[1] * TENTH_INCH_M, heading

    def update_time(self, time_ms: int) -> float:
        """Take one clock reading; return continuous robot time in seconds."""
        if self._last_time_ms is None:
            self._time_acc_ms = time_ms
        else:
            self._time_acc_ms += (time_ms - self._last_time_ms) % U32_WRAP_PERIOD
        self._last_time_ms = time_ms
        return self._time_acc_ms / 1000.0


def _shortest_step(delta: int, period: int) -> int:
    step = delta % period
    return step - period if step > period // 2 else step
