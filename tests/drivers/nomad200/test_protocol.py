"""The Nomad 200 codec against the protocol file's facts, with bytes and hypothesis only."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drivers.nomad200 import protocol as p

# The wire protocol's published test vectors (docs/architecture.md), verbatim.
VECTORS = [
    (p.vm(60, 0, 0), "01 08 00 05 3c 00 00 00 00 00 4a 5c"),
    (p.vm(60, -150, -150), "01 08 00 05 3c 00 96 80 96 80 76 5c"),
    (p.vm(-100, 450, 0), "01 08 00 05 64 80 c2 01 00 00 b5 5c"),
    (p.gs(), "01 02 00 07 0a 5c"),
    (p.st(), "01 02 00 09 0c 5c"),
    (p.zr(), "01 02 00 0d 10 5c"),
    (p.get_sn(), "01 02 00 14 17 5c"),
    (p.get_bp(), "01 02 00 1b 1e 5c"),
    (p.conf_tm(1), "01 03 00 12 01 17 5c"),
    (
        p.conf_sn(15, range(16)),
        "01 13 00 0f 0f 00 01 02 03 04 05 06 07 08 09 0a 0b 0c 0d 0e 0f aa 5c",
    ),
    (p.ct(p.PROJECT_MASK), "01 09 00 06 00 00 ff ff ff 00 00 0d 5c"),
]


@pytest.mark.parametrize(("encoded", "expected"), VECTORS)
def test_vectors_encode(encoded: bytes, expected: str) -> None:
    assert encoded == bytes.fromhex(expected)


def test_vectors_decode() -> None:
    stream = b"".join(bytes.fromhex(h) for _, h in VECTORS)
    events = p.Decoder().feed_events(stream)
    assert all(isinstance(e, p.Packet) for e in events)
    assert [e.to_bytes() for e in events if isinstance(e, p.Packet)] == [e for e, _ in VECTORS]
    vm1, vm2, vm3 = (e for e in events if isinstance(e, p.Packet) and e.type == p.Command.VM)
    assert p.decode_vm(vm1.payload) == p.VmRequest(60, 0, 0)
    assert p.decode_vm(vm2.payload) == p.VmRequest(60, -150, -150)
    assert p.decode_vm(vm3.payload) == p.VmRequest(-100, 450, 0)
    by_type = {e.type: e for e in events if isinstance(e, p.Packet)}
    assert p.decode_conf_tm(by_type[p.Command.CONF_TM].payload) == 1
    assert p.decode_conf_sn(by_type[p.Command.CONF_SN].payload) == p.ConfSnRequest(
        15, tuple(range(16))
    )
    assert p.SensorMask.from_bytes(by_type[p.Command.CT].payload) == p.PROJECT_MASK


def test_sign_magnitude() -> None:
    assert p.encode_s16(-100) == bytes.fromhex("64 80")
    assert p.encode_s16(100) == bytes.fromhex("64 00")
    assert p.decode_s16(0x64, 0x80) == -100
    assert p.decode_s16(0x00, 0x80) == 0  # negative zero
    assert p.decode_s16(0xFF, 0xFF) == -32767
    with pytest.raises(ValueError, match="32767"):
        p.encode_s16(32768)


@given(st.integers(-32767, 32767))
def test_s16_round_trip(n: int) -> None:
    lo, hi = p.encode_s16(n)
    assert p.decode_s16(lo, hi) == n


def test_mask_lengths() -> None:
    assert p.PROJECT_MASK.fixed_length() == 40  # LEN 42, as the protocol file says
    assert p.SCOUT_MASK.fixed_length() == 42  # the project mask plus a 2-byte compass


# A state packet in the project mask, written out field by field:
# sonars 24, 30, 255, 6, then twelve at 100 in; bumper 00 00 05 (N200: MSB first);
# x e8 03 = 1000, y f4 81 = -500 (0.1 in); steer and turret 84 03 = 900 (0.1 deg);
# velocities 3c 00 = 60, 96 80 = -150, 96 80; motors 07; clock 39 30 00 00 = 12345 ms;
# voltages c8, d2.
RECORDED = bytes.fromhex(
    "01 2a 00 07 18 1e ff 06 64 64 64 64 64 64 64 64 64 64 64 64 00 00 05 e8 03 f4 81"
    " 84 03 84 03 3c 00 96 80 96 80 07 39 30 00 00 c8 d2 02 5c"
)


def test_recorded_state_packet_in_si() -> None:
    (packet,) = p.Decoder().feed_events(RECORDED)
    assert isinstance(packet, p.Packet)
    assert packet.type == p.Command.GS
    state = p.decode_state(packet.payload, p.PROJECT_MASK).to_si()
    np.testing.assert_allclose(
        state.sonar_m[:4], [24 * 0.0254, 30 * 0.0254, 255 * 0.0254, 6 * 0.0254]
    )
    np.testing.assert_allclose(state.sonar_m[4:], 100 * 0.0254)
    assert state.x_m == pytest.approx(2.54)
    assert state.y_m == pytest.approx(-1.27)
    assert state.steer_rad == pytest.approx(math.pi / 2)
    assert state.turret_rad == pytest.approx(math.pi / 2)
    assert state.vel_trans_m_s == pytest.approx(0.1524)
    assert state.vel_steer_rad_s == pytest.approx(-math.radians(15))
    assert state.time_s == pytest.approx(12.345)
    assert state.motors_active == 7
    assert state.cpu_v == pytest.approx((2 + 200 * 3 / 255) * 12.0 / 5)
    assert state.motor_v == pytest.approx((2 + 210 * 3 / 255) * 12.85 / 5)
    # Bits 0 and 2: the switches at 0 and 36 degrees.
    assert list(np.flatnonzero(state.bumpers)) == [0, 2]


def test_bumper_byte_order_scout_vs_n200() -> None:
    raw = bytes.fromhex("01 00 80")
    n200 = p.decode_bumper_reply(raw + bytes(4))
    scout = p.decode_bumper_reply(raw + bytes(4), scout=True)
    assert n200.bumper_bits == 0x010080
    assert scout.bumper_bits == 0x800001
    assert list(np.flatnonzero(p.bumper_bits_to_switches(n200.bumper_bits))) == [7, 16]
    assert list(np.flatnonzero(p.bumper_bits_to_switches(scout.bumper_bits))) == [0]


def test_bumper_angle_table() -> None:
    # A robot whose bits run clockwise: bit k at -k x 18 degrees.
    table = [-18.0 * k for k in range(20)]
    switches = p.bumper_bits_to_switches(0b10, table)
    assert list(np.flatnonzero(switches)) == [19]  # 342 degrees CCW
    assert p.switches_to_bumper_bits(switches, table) == 0b10
    with pytest.raises(ValueError, match="20 entries"):
        p.bumper_bits_to_switches(1, [0.0] * 19)


def test_scout_state_packet_has_compass_and_lsb_first_bumper() -> None:
    wire = p.StateWire(
        sonar_in=(50,) * 16, bumper_bits=0x000001, x=1, y=2, steer=3, turret=4, compass=-7
    )
    payload = p.encode_state(wire, p.SCOUT_MASK, scout=True)
    assert len(payload) == 42
    assert payload[16:19] == bytes.fromhex("01 00 00")
    back = p.decode_state(payload, p.SCOUT_MASK, scout=True)
    assert back.compass == -7 and back.bumper_bits == 1
    with pytest.raises(p.PayloadLengthError):
        p.decode_state(payload, p.PROJECT_MASK)


def test_all_sensors_mask_with_ir_nibbles_and_laser() -> None:
    wire = p.StateWire(
        ir=tuple(range(16)),
        sonar_in=tuple(range(10, 26)),
        bumper_bits=0xFFFFF,
        x=-1,
        y=-2,
        steer=3599,
        turret=0,
        vel_trans=0,
        vel_steer=0,
        vel_turret=0,
        compass=900,
        laser=(2, 100, 200),
        motor_status=0,
        time_ms=2**32 - 1,
        cpu_raw=255,
        motor_raw=0,
    )
    payload = p.encode_state(wire, p.ALL_SENSORS_MASK)
    assert payload[:2] == bytes((0x10, 0x32))  # low nibble first
    assert p.decode_state(payload, p.ALL_SENSORS_MASK) == wire


def test_short_payload_names_the_field() -> None:
    payload = p.encode_state(p.StateWire(), p.PROJECT_MASK)
    with pytest.raises(p.ShortPayloadError, match="bumper"):
        p.decode_state(payload[:17], p.PROJECT_MASK)
    with pytest.raises(p.ShortPayloadError):
        p.decode_state(payload[:-1], p.PROJECT_MASK)


def test_check_reply_nak_and_unexpected_type() -> None:
    with pytest.raises(p.NakError, match="ct"):
        p.check_reply(p.Command.CT, p.Packet(p.Command.NAK, b""))
    with pytest.raises(p.UnexpectedTypeError, match="gs"):
        p.check_reply(p.Command.VM, p.Packet(p.Command.GS, b""))
    ok = p.Packet(p.Command.VM, b"")
    assert p.check_reply(p.Command.VM, ok) is ok


# --------------------------------------------------------------------------- decoder


def test_bad_checksum_is_reported_and_the_next_packet_recovered() -> None:
    bad = bytearray(p.gs())
    bad[-2] ^= 0xFF
    events = p.Decoder().feed_events(bytes(bad) + p.st())
    assert isinstance(events[0], p.ChecksumError)
    assert "checksum" in str(events[0])
    assert events[-1] == p.Packet(p.Command.ST, b"")


def test_bad_end_byte() -> None:
    bad = bytearray(p.gs())
    bad[-1] = 0x00
    events = p.Decoder().feed_events(bytes(bad) + p.gs())
    assert isinstance(events[0], p.EndByteError)
    assert events[-1] == p.Packet(p.Command.GS, b"")


def test_oversize_length_refused_without_buffering() -> None:
    decoder = p.Decoder()
    events = decoder.feed_events(bytes.fromhex("01 ff ff") + p.gs())
    assert isinstance(events[0], p.OversizeError)
    assert events[-1] == p.Packet(p.Command.GS, b"")
    assert decoder.buffered == 0


def test_junk_and_a_plausible_false_start_before_a_packet() -> None:
    # 0x01 then LEN 200: a packet start that never completes, then a real reply.
    junk = bytes.fromhex("5c 00 ff 01 c8 00 33 44")
    decoder = p.Decoder()
    events = decoder.feed_events(junk + p.vm(60, 10, 10))
    assert all(isinstance(e, p.FramingError) for e in events[:-1])
    assert events[-1] == p.Packet(p.Command.VM, p.vm(60, 10, 10)[4:-2])
    assert decoder.buffered == 0


def test_incomplete_packet_waits_for_the_rest() -> None:
    decoder = p.Decoder()
    data = p.vm(60, 1, 1)
    assert decoder.feed_events(data[:5]) == []
    assert decoder.feed_events(data[5:]) == [p.Packet(p.Command.VM, data[4:-2])]


@st.composite
def chunked(draw: st.DrawFn, data: bytes) -> list[bytes]:
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=12)))
    bounds = [0, *cuts, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(bounds)]


@settings(max_examples=100, deadline=None)
@given(st.data(), st.binary(max_size=1500))
def test_any_stream_gives_only_packets_or_typed_errors(data: st.DataObject, blob: bytes) -> None:
    decoder = p.Decoder()
    for chunk in data.draw(chunked(blob)):
        for event in decoder.feed_events(chunk):
            assert isinstance(event, p.Packet | p.ProtocolError)
            if isinstance(event, p.Packet):
                assert 0 <= event.type <= 255
                assert len(event.payload) <= p.MAX_LEN - 2
        # Never more held than one maximal packet (plus what the last chunk brought).
        assert decoder.buffered <= p.MAX_LEN + 4 + len(chunk)


packets = st.builds(
    p.Packet,
    st.integers(0, 255),
    st.binary(max_size=60).filter(lambda b: p.START_BYTE not in b),
)
junk = st.binary(max_size=40).filter(lambda b: p.START_BYTE not in b)


@settings(max_examples=100, deadline=None)
@given(st.data(), st.lists(st.tuples(junk, packets), max_size=6))
def test_packets_are_recovered_through_junk(
    data: st.DataObject, parts: list[tuple[bytes, p.Packet]]
) -> None:
    stream = b"".join(j + pk.to_bytes() for j, pk in parts)
    decoder = p.Decoder()
    got: list[p.Packet] = []
    for chunk in data.draw(chunked(stream)):
        got += [e for e in decoder.feed_events(chunk) if isinstance(e, p.Packet)]
    assert got == [pk for _, pk in parts]


def _holds_inner_frame(payload: bytes) -> bool:
    buf = bytearray(payload)
    return any(p._valid_at(buf, i, p.MAX_LEN) for i in range(len(buf)))


@settings(max_examples=100, deadline=None)
@given(st.data(), st.lists(st.builds(p.Packet, st.integers(0, 255), st.binary(max_size=80))))
def test_any_packets_round_trip_in_any_chunking(data: st.DataObject, sent: list[p.Packet]) -> None:
    # A payload that itself holds a complete valid frame could be taken for one while
    # its packet is still arriving; that needs a matching LEN, checksum and end byte
    # inside a reply and is left out here.
    assume(not any(_holds_inner_frame(pk.payload) for pk in sent))
    stream = b"".join(pk.to_bytes() for pk in sent)
    decoder = p.Decoder()
    got: list[p.Packet | p.ProtocolError] = []
    for chunk in data.draw(chunked(stream)):
        got += decoder.feed_events(chunk)
    assert got == sent


# --------------------------------------------------------------------------- round trips


s16 = st.integers(-32767, 32767)


@st.composite
def wires(draw: st.DrawFn, mask: p.SensorMask) -> p.StateWire:
    def maybe(bit: int) -> int | None:
        return draw(s16) if mask.has(bit) else None

    laser: tuple[int, ...] = ()
    if mask.laser:
        points = draw(st.lists(st.integers(0, 65535), max_size=10))
        laser = (len(points), *points)
    return p.StateWire(
        ir=tuple(draw(st.integers(0, 15)) if mask.ir >> i & 1 else None for i in range(16)),
        sonar_in=tuple(
            draw(st.integers(0, 255)) if mask.sonar >> i & 1 else None for i in range(16)
        ),
        bumper_bits=draw(st.integers(0, 0xFFFFFF)) if mask.bumper else None,
        x=maybe(1),
        y=maybe(2),
        steer=maybe(3),
        turret=maybe(4),
        vel_trans=maybe(5),
        vel_steer=maybe(6),
        vel_turret=maybe(7),
        compass=draw(s16) if mask.compass else None,
        laser=laser,
        motor_status=draw(st.integers(0, 255)),
        time_ms=draw(st.integers(0, 2**32 - 1)),
        cpu_raw=draw(st.integers(0, 255)),
        motor_raw=draw(st.integers(0, 255)),
    )


masks = st.builds(
    p.SensorMask,
    ir=st.integers(0, 0xFFFF),
    sonar=st.integers(0, 0xFFFF),
    b4=st.integers(0, 0xFF),
    laser=st.booleans(),
    compass=st.booleans(),
)


@settings(max_examples=100, deadline=None)
@given(
    st.data(),
    st.one_of(st.sampled_from([p.PROJECT_MASK, p.SCOUT_MASK, p.ALL_SENSORS_MASK]), masks),
    st.booleans(),
)
def test_state_packet_round_trip_any_mask(
    data: st.DataObject, mask: p.SensorMask, scout: bool
) -> None:
    wire = data.draw(wires(mask))
    packet_bytes = p.frame(p.Command.VM, p.encode_state(wire, mask, scout=scout))
    (packet,) = p.Decoder().feed_events(packet_bytes)
    assert isinstance(packet, p.Packet)
    assert p.decode_state(packet.payload, mask, scout=scout) == wire
    assert p.SensorMask.from_bytes(mask.to_bytes()) == mask


@given(st.lists(st.integers(0, 255), min_size=16, max_size=16), st.integers(0, 2**32 - 1))
def test_sonar_reply_round_trip(sonar: list[int], time_ms: int) -> None:
    reply = p.SonarReply(tuple(sonar), time_ms)
    assert p.decode_sonar_reply(p.encode_sonar_reply(reply)) == reply


@given(st.integers(0, 0xFFFFFF), st.integers(0, 2**32 - 1), st.booleans())
def test_bumper_reply_round_trip(bits: int, time_ms: int, scout: bool) -> None:
    reply = p.BumperReply(bits, time_ms)
    assert p.decode_bumper_reply(p.encode_bumper_reply(reply, scout=scout), scout=scout) == reply


@given(s16, s16, s16, s16)
def test_configuration_reply_round_trip(x: int, y: int, steer: int, turret: int) -> None:
    reply = p.ConfigurationReply(x, y, steer, turret)
    assert p.decode_configuration_reply(p.encode_configuration_reply(reply)) == reply


@given(s16, s16, s16)
def test_host_requests_round_trip(a: int, b: int, c: int) -> None:
    (vm,) = p.Decoder().feed_events(p.vm(a, b, c))
    assert isinstance(vm, p.Packet) and p.decode_vm(vm.payload) == p.VmRequest(a, b, c)
    (dp,) = p.Decoder().feed_events(p.dp(a, b))
    assert isinstance(dp, p.Packet) and p.decode_dp(dp.payload) == (a, b)
    for request, code in [
        (p.gs(), p.Command.GS),
        (p.st(), p.Command.ST),
        (p.lp(), p.Command.LP),
        (p.zr(), p.Command.ZR),
        (p.get_sn(), p.Command.GET_SN),
        (p.get_bp(), p.Command.GET_BP),
        (p.get_rc(), p.Command.GET_RC),
        (p.nak(), p.Command.NAK),
    ]:
        assert p.Decoder().feed_events(request) == [p.Packet(code, b"")]


def test_conf_sn_short_order_ends_with_255() -> None:
    encoded = p.conf_sn(10, [3, 2, 1])
    (packet,) = p.Decoder().feed_events(encoded)
    assert isinstance(packet, p.Packet)
    assert packet.payload == bytes([10, 3, 2, 1] + [255] * 13)
    assert p.decode_conf_sn(packet.payload) == p.ConfSnRequest(10, (3, 2, 1))


# --------------------------------------------------------------------------- odometry


def test_odometry_across_the_16_bit_wrap() -> None:
    odo = p.Odometry()
    x0, _, _ = odo.update(32700, 0, 0)
    assert x0 == pytest.approx(32700 * 0.00254)
    # 100 units further: the field wrapped to the negative end.
    x1, _, _ = odo.update(p.wrap_s16(32800), 0, 0)
    assert p.wrap_s16(32800) < 0
    assert x1 == pytest.approx(32800 * 0.00254)
    x2, _, _ = odo.update(p.wrap_s16(32700), 0, 0)  # and back
    assert x2 == pytest.approx(32700 * 0.00254)


def test_heading_across_3600_and_in_minus_pi_pi() -> None:
    odo = p.Odometry()
    _, _, h0 = odo.update(0, 0, 3590)
    assert h0 == pytest.approx(math.radians(359.0) - 2 * math.pi)
    _, _, h1 = odo.update(0, 0, 10)  # two degrees further CCW
    assert h1 == pytest.approx(math.radians(1.0))
    _, _, h2 = odo.update(0, 0, 1800)
    assert h2 == pytest.approx(math.pi)


def test_robot_clock_wrap() -> None:
    odo = p.Odometry()
    assert odo.update_time(2**32 - 100) == pytest.approx((2**32 - 100) / 1000)
    assert odo.update_time(200) == pytest.approx((2**32 + 200) / 1000)
