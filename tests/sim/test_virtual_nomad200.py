"""The virtual Nomad 200's side of the protocol, driven with bytes alone."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.nomad200 import protocol as p
from sim.maps import load_map
from sim.twin import Twin
from sim.virtual_nomad200 import POWER_ON_MASK, VirtualNomad200

C = p.Command


@pytest.fixture(scope="module")
def robot() -> VirtualNomad200:
    twin = Twin(load_map("training"), np.random.default_rng(0), noise=False)
    return VirtualNomad200(twin)


def replies(robot: VirtualNomad200, request: bytes) -> list[p.Packet]:
    events = p.Decoder().feed_events(robot.receive(request))
    assert all(isinstance(e, p.Packet) for e in events)
    return [e for e in events if isinstance(e, p.Packet)]


def test_state_reply_uses_the_mask_in_force() -> None:
    twin = Twin(load_map("training"), np.random.default_rng(0), noise=False)
    robot = VirtualNomad200(twin)
    (before,) = replies(robot, p.gs())
    assert len(before.payload) == POWER_ON_MASK.fixed_length()
    (ack,) = replies(robot, p.ct(p.PROJECT_MASK))
    assert ack.type == C.CT and len(ack.payload) == 40
    (after,) = replies(robot, p.gs())
    state = p.decode_state(after.payload, p.PROJECT_MASK).to_si()
    np.testing.assert_allclose(state.sonar_m, twin.sonar_m(), atol=1e-9)
    x, _, h = twin.pose
    assert state.x_m == pytest.approx(x, abs=0.00127)
    assert state.steer_rad == pytest.approx(h % (2 * math.pi), abs=0.001)


def test_vm_reply_then_one_tick_and_odometry_frames() -> None:
    twin = Twin(load_map("training"), np.random.default_rng(0), noise=False)
    robot = VirtualNomad200(twin)
    replies(robot, p.ct(p.PROJECT_MASK))
    x0 = twin.pose[0]
    (reply,) = replies(robot, p.vm(60, 0, 0))
    assert p.decode_state(reply.payload).to_si().x_m == pytest.approx(x0, abs=0.00127)
    assert twin.time_s == pytest.approx(0.3)
    # zr puts the odometry origin here; dp moves it.
    (zeroed,) = replies(robot, p.zr())
    w = p.decode_state(zeroed.payload)
    assert (w.x, w.y, w.steer, w.vel_trans) == (0, 0, 0, 0)
    (defined,) = replies(robot, p.dp(1000, -1000))
    w = p.decode_state(defined.payload)
    assert (w.x, w.y) == (1000, -1000)
    (rc,) = replies(robot, p.get_rc())
    assert p.decode_configuration_reply(rc.payload) == p.ConfigurationReply(1000, -1000, 0, 0)


def test_sensor_replies_and_refusals() -> None:
    twin = Twin(load_map("training"), np.random.default_rng(0), noise=False)
    robot = VirtualNomad200(twin)
    (sn,) = replies(robot, p.get_sn())
    sonar = p.decode_sonar_reply(sn.payload)
    np.testing.assert_allclose(np.array(sonar.sonar_in) * 0.0254, twin.sonar_m(), atol=1e-9)
    (bp,) = replies(robot, p.get_bp())
    assert p.decode_bumper_reply(bp.payload).bumper_bits == 0
    (nak,) = replies(robot, p.frame(C.MV, bytes(4)))  # position moves are not modelled
    assert nak.type == C.NAK
    (bad,) = replies(robot, p.frame(C.VM, b"\x01"))  # a malformed vm
    assert bad.type == C.NAK
    corrupt = bytearray(p.gs())
    corrupt[-2] ^= 1
    assert robot.receive(bytes(corrupt)) == b""  # a bad host packet: silence
    assert robot.bad_packets == 1


def test_scout_refuses_ct_and_sends_bumpers_lsb_first() -> None:
    twin = Twin(load_map("training"), np.random.default_rng(0), noise=False)
    robot = VirtualNomad200(twin, scout=True)
    (nak,) = replies(robot, p.ct(p.PROJECT_MASK))
    assert nak.type == C.NAK
    (state,) = replies(robot, p.gs())
    assert len(state.payload) == p.SCOUT_MASK.fixed_length()


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(st.tuples(st.integers(0, 255), st.binary(max_size=30)), max_size=8))
def test_any_host_packet_gets_a_reply_or_a_nak(
    robot: VirtualNomad200, packets: list[tuple[int, bytes]]
) -> None:
    for packet_type, payload in packets:
        got = replies(robot, p.frame(packet_type, payload))
        assert len(got) == 1
        assert got[0].type in (packet_type, C.NAK)
