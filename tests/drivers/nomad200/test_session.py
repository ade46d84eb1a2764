"""The Nomad 200 session with byte strings and fake times only: no port, no event loop."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.base import LINEAR_SPEED_M_S, DriverError
from drivers.nomad200 import protocol as p
from drivers.nomad200.session import (
    CORRUPT_REPLY_GRACE_S,
    LinkDownError,
    Nomad200Session,
    Reply,
    Request,
    RobotConfigError,
    Send,
    Wait,
)

C = p.Command
# Far from any real monotonic clock: a session that read one would not keep to these.
T0 = 5000.0
FRONT = 1 << 0  # the switch at 0 degrees
REAR = 1 << 10  # the switch at 180 degrees
LOST = LinkDownError("serial port /dev/ttyTEST failed on read: gone")


def session(**kwargs: Any) -> Nomad200Session:
    return Nomad200Session("/dev/ttyTEST", **kwargs)


def state_reply(
    command: int = C.GS,
    *,
    bumper_bits: int = 0,
    time_ms: int = 12345,
    x: int = 0,
    mask: p.SensorMask = p.PROJECT_MASK,
) -> bytes:
    wire = p.StateWire(
        sonar_in=(100,) * 16,
        bumper_bits=bumper_bits,
        x=x,
        y=0,
        steer=0,
        turret=0,
        vel_trans=0,
        vel_steer=0,
        vel_turret=0,
        time_ms=time_ms,
    )
    return p.frame(command, p.encode_state(wire, mask))


def corrupted(packet: bytes) -> bytes:
    """The packet with its checksum byte off by one."""
    return packet[:-2] + bytes(((packet[-2] + 1) & 0xFF,)) + packet[-1:]


def answer(s: Nomad200Session, request: Request, reply: bytes, now: float = T0) -> Reply:
    assert s.send(request, now) == Send(request.data)
    s.receive_data(reply)
    action = s.next_action(now + 0.01)
    assert isinstance(action, Reply), action
    return action


# --------------------------------------------------------------------------- requests


def test_the_setup_stops_configures_then_reads_a_state() -> None:
    n200 = session(watchdog_s=2).setup_requests()
    assert [r.command for r in n200] == [C.ST, C.CT, C.CONF_SN, C.CONF_TM, C.GS]
    assert n200[1].data == bytes.fromhex("01 09 00 06 00 00 ff ff ff 00 00 0d 5c")
    assert n200[3].data == p.conf_tm(2)
    # Only the gs reply is read as a state: the st reply is laid out by an unknown mask.
    assert [r.state_reply for r in n200] == [False, False, False, False, True]
    scout = session(scout=True).setup_requests()
    assert [r.command for r in scout] == [C.ST, C.CONF_SN, C.CONF_TM, C.GS]


def test_motion_goes_out_as_vm_with_the_turret_turning_with_the_steering() -> None:
    s = session()
    assert s.motion(-15.0).data == bytes.fromhex("01 08 00 05 3c 00 96 80 96 80 76 5c")
    assert s.motion(0.0, 0.0).data == p.vm(0, 0, 0)
    assert s.motion(90.0, -5.0).data == p.vm(-p.LINEAR_SPEED_WIRE, 600, 600)  # clipped


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"watchdog_s": 0}, "conf_tm needs 1-255"),
        ({"observation": "sometimes"}, "choose 'gs' or 'vm-reply'"),
        ({"bumper_angles_deg": [0.0] * 19}, "19 entries, needs 20"),
        ({"firing_order": [16]}, "0-15"),
    ],
)
def test_bad_settings_are_refused_by_name(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(DriverError, match=message):
        session(**kwargs)


# --------------------------------------------------------------------------- decoding


def test_a_state_reply_is_decoded_once_into_the_observation(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls = []
    decode = p.decode_state

    def counting(*args: Any, **kwargs: Any) -> p.StateWire:
        calls.append(args[0])
        return decode(*args, **kwargs)

    monkeypatch.setattr(p, "decode_state", counting)
    s = session()
    for request in s.setup_requests()[:-1]:
        answer(s, request, state_reply(request.command))
    assert calls == []  # st, ct, conf_sn, conf_tm: not read
    reply = answer(s, s.setup_requests()[-1], state_reply(time_ms=2500, x=1000))
    assert len(calls) == 1
    assert reply.state is not None and reply.state is s.state
    obs = s.observation
    assert obs is not None
    np.testing.assert_allclose(obs.sonar_m, 100 * 0.0254)
    assert obs.pose.x == pytest.approx(2.54) and obs.time_s == pytest.approx(2.5)
    answer(s, s.motion(0.0), state_reply(C.VM, time_ms=2800))
    assert len(calls) == 2 and s.observation is not None and s.observation.time_s == 2.8
    assert s.stats.exchanges == 6


def test_bytes_before_a_request_are_stale() -> None:
    s = session()
    s.receive_data(state_reply(time_ms=1))  # a reply nobody waits for
    request = s.observe_request()
    assert request is not None
    s.send(request, T0)
    s.discard_stale(b"\x00\x01")  # what the port still held
    assert s.next_action(T0) == Wait(T0 + 1.0)
    s.receive_data(state_reply(time_ms=2))
    assert isinstance(s.next_action(T0 + 0.1), Reply)
    assert s.observation is not None and s.observation.time_s == 0.002
    assert s.stats.bytes_discarded == len(state_reply()) + 2


# --------------------------------------------------------------------------- retries


def test_a_corrupted_reply_is_sent_again_after_a_short_grace(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    s = session()
    gs = s.observe_request()
    assert gs is not None
    s.send(gs, T0)
    s.receive_data(corrupted(state_reply()))
    grace = s.next_action(T0 + 0.01)
    assert grace == Wait(T0 + 0.01 + CORRUPT_REPLY_GRACE_S)  # not the whole second
    assert s.next_action(grace.until - 0.001) == grace
    assert s.next_action(grace.until) == Send(gs.data)
    assert s.stats.corrupted == 1
    s.receive_data(state_reply())
    assert isinstance(s.next_action(grace.until + 0.01), Reply)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "gs" in warnings[0] and "checksum" in warnings[0] and "retrying" in warnings[0]
    assert any("good again after 1 failed attempts" in r.getMessage() for r in caplog.records)


def test_more_bytes_within_the_grace_are_read_before_giving_up(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING)
    s = session()
    s.send(s.stop_request(), T0)
    s.receive_data(b"\x5c\xff")  # junk on the line
    assert s.next_action(T0) == Wait(T0 + CORRUPT_REPLY_GRACE_S)
    s.receive_data(state_reply(C.ST))
    assert isinstance(s.next_action(T0 + 0.03), Reply)
    assert s.stats.corrupted == 0
    (line,) = [r.getMessage() for r in caplog.records]
    assert "st: reply recovered from line noise (skipped 2 bytes" in line


def test_a_second_corrupted_reply_is_given_up_on() -> None:
    s = session()
    gs = s.observe_request()
    assert gs is not None
    s.send(gs, T0)
    s.receive_data(corrupted(state_reply()))
    assert s.next_action(T0 + 1.0) == Send(gs.data)
    s.receive_data(corrupted(state_reply()))
    with pytest.raises(p.ChecksumError, match="checksum"):
        s.next_action(T0 + 2.0)
    assert s.stats.corrupted == 2 and s.stats.exchanges == 0
    with pytest.raises(RuntimeError, match="no request in flight"):
        s.next_action(T0 + 2.0)


def test_a_timeout_is_not_retried_within_the_call(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)
    s = session(reply_timeout_s=1.0)
    s.send(s.motion(10.0), T0)
    assert s.next_action(T0 + 0.5) == Wait(T0 + 1.0)
    s.receive_data(state_reply(C.VM)[:10])  # the start of a reply, then silence
    assert s.next_action(T0 + 0.99) == Wait(T0 + 1.0)
    with pytest.raises(p.ReplyTimeout, match=r"no reply to vm within 1\.0 s \(10 bytes"):
        s.next_action(T0 + 1.0)
    assert s.stats.timeouts == 1
    (line,) = [r.getMessage() for r in caplog.records]
    assert "no reply" in line and "trying again on the next call" in line
    # The next call's timeout is said no more (debug only) until a reply is good.
    s.send(s.motion(10.0), T0 + 1.0)
    with pytest.raises(p.ReplyTimeout):
        s.next_action(T0 + 2.0)
    assert len(caplog.records) == 1 and s.stats.timeouts == 2


def test_zr_waits_two_minutes() -> None:
    s = session()
    s.send(s.zero_request(), T0)
    assert s.next_action(T0 + 60.0) == Wait(T0 + 120.0)


def test_a_reply_of_another_type_is_noise_and_retried() -> None:
    s = session()
    gs = s.observe_request()
    assert gs is not None
    s.send(gs, T0)
    s.receive_data(state_reply(C.VM))
    assert s.next_action(T0) == Wait(T0 + CORRUPT_REPLY_GRACE_S)
    assert s.next_action(T0 + CORRUPT_REPLY_GRACE_S) == Send(gs.data)
    assert s.stats.unexpected == 1 and s.stats.corrupted == 0
    s.receive_data(state_reply(C.VM))
    with pytest.raises(p.UnexpectedTypeError, match=r"reply TYPE vm \(5\) to a gs \(7\)"):
        s.next_action(T0 + 2.0)
    assert s.stats.unexpected == 2 and s.stats.corrupted == 0


def test_a_nak_is_never_retried() -> None:
    s = session()
    s.send(s.motion(0.0), T0)
    s.receive_data(p.nak())
    with pytest.raises(p.NakError, match="refused vm"):
        s.next_action(T0)
    assert s.stats.unexpected == 1


def test_a_refused_ct_is_a_config_error_naming_the_scout_setting() -> None:
    s = session()
    st_, ct = s.setup_requests()[:2]
    answer(s, st_, state_reply(C.ST))
    s.send(ct, T0)
    s.receive_data(p.nak())
    with pytest.raises(RobotConfigError, match="set scout = true") as info:
        s.next_action(T0)
    assert isinstance(info.value.__cause__, p.NakError)


def test_a_state_packet_of_another_layout() -> None:
    scout_layout = state_reply(mask=p.SCOUT_MASK)  # 42 payload bytes, not 40
    s = session()
    setup_gs = s.setup_requests()[-1]
    s.send(setup_gs, T0)
    s.receive_data(scout_layout)
    assert s.next_action(T0) == Send(setup_gs.data)  # sent again once
    s.receive_data(scout_layout)
    with pytest.raises(RobotConfigError, match=r"do not fit the Nomad 200 mask.*scout"):
        s.next_action(T0)
    # Outside the set-up it is a protocol error, as any other bad reply.
    gs = s.observe_request()
    assert gs is not None
    s.send(gs, T0)
    s.receive_data(scout_layout)
    assert s.next_action(T0) == Send(gs.data)
    s.receive_data(scout_layout)
    with pytest.raises(p.PayloadLengthError, match="2 bytes past its layout"):
        s.next_action(T0)
    assert s.observation is None and s.stats.unexpected == 4


@given(
    chunks=st.lists(st.tuples(st.floats(0.0, 0.4), st.binary(max_size=80)), max_size=25),
    setup=st.booleans(),
)
def test_garbage_ends_in_a_reply_or_a_typed_error_by_the_last_deadline(
    chunks: list[tuple[float, bytes]], setup: bool
) -> None:
    s = session(reply_timeout_s=1.0)
    requests = s.setup_requests()
    request = requests[1] if setup else s.motion(5.0)  # ct, or vm
    now = T0
    s.send(request, now)
    try:
        for dt, data in chunks:
            now += dt
            s.receive_data(data)
            if isinstance(s.next_action(now), Reply):
                return
        for _ in range(5):  # then silence: two attempts of 1 s at most
            now += 0.5
            if isinstance(s.next_action(now), Reply):
                return
    except (p.ProtocolError, RobotConfigError):
        return
    pytest.fail("still waiting 2.5 s after the last byte")


# --------------------------------------------------------------------------- the interlock


def test_a_front_contact_forbids_forward_motion_until_the_robot_is_stopped(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING)
    s = session()
    answer(s, s.motion(0.0), state_reply(C.VM, bumper_bits=FRONT))
    assert s.contact_pending
    assert s.motion(10.0).command == C.ST
    assert s.motion(10.0, 0.05).command == C.ST
    assert s.stats.bumper_stops == 2
    assert "contact (switches 0): sending st instead of vm" in caplog.records[0].getMessage()
    assert s.motion(30.0, 0.0).data == p.vm(0, 300, 300)  # a turn in place
    assert s.motion(0.0, -0.1).data == p.vm(-39, 0, 0)  # backing away
    # A reply without contact does not lift the interlock: only the controller's stop does.
    answer(s, s.motion(0.0, -0.1), state_reply(C.VM))
    assert s.motion(0.0).command == C.ST
    answer(s, s.stop_request(), state_reply(C.ST, bumper_bits=FRONT))
    s.clear_contact()
    assert not s.contact_pending
    assert s.motion(0.0).command == C.VM
    assert s.stats.bumper_stops == 3


def test_a_rear_contact_forbids_backwards_motion_too() -> None:
    s = session()
    answer(s, s.motion(0.0), state_reply(C.VM, bumper_bits=REAR))
    assert s.motion(0.0, -0.1).command == C.ST
    assert s.motion(0.0, LINEAR_SPEED_M_S).command == C.ST
    assert s.motion(45.0, 0.0).command == C.VM
    assert s.stats.bumper_stops == 2


def test_no_contact_no_interlock() -> None:
    s = session()
    answer(s, s.motion(0.0), state_reply(C.VM))
    assert not s.contact_pending
    assert s.motion(10.0).command == C.VM and s.stats.bumper_stops == 0


# --------------------------------------------------------------------------- observations


def test_the_vm_reply_serves_as_the_next_observation_once() -> None:
    s = session(observation="vm-reply")
    assert s.observe_request() is not None  # nothing read yet
    answer(s, s.motion(0.0), state_reply(C.VM, time_ms=300))
    assert s.observe_request() is None  # the vm reply is the newest state
    gs = s.observe_request()
    assert gs is not None and gs.command == C.GS
    answer(s, s.motion(0.0), state_reply(C.VM))
    assert session().observe_request() is not None  # "gs": always a fresh state


def test_a_stale_observation_is_the_last_one_counted() -> None:
    s = session()
    with pytest.raises(LinkDownError, match="no state has been read from /dev/ttyTEST"):
        s.stale_observation()
    answer(s, s.motion(0.0), state_reply(C.VM, time_ms=900))
    assert s.stale_observation() is s.observation
    assert s.stats.stale_observations == 1


def test_dp_and_zr_restart_the_odometry() -> None:
    s = session()
    answer(s, s.motion(0.0), state_reply(C.VM, x=30000))
    answer(s, s.motion(0.0), state_reply(C.VM, x=-30000))  # across the 16-bit wrap
    obs = s.observation
    assert obs is not None and obs.pose.x == pytest.approx(35535 * 0.00254)
    # dp: the reply is read in the new frame, not as a step from the old counters.
    answer(s, s.define_position_request(1.0, 0.0), state_reply(C.DP, x=394))
    obs = s.observation
    assert obs is not None and obs.pose.x == pytest.approx(394 * 0.00254)
    # zr: the reading after its reply starts afresh (no wrap taken across the zeroing).
    answer(s, s.zero_request(), state_reply(C.ZR, x=30000))
    answer(s, s.motion(0.0), state_reply(C.VM, x=-30000))
    obs = s.observation
    assert obs is not None and obs.pose.x == pytest.approx(-30000 * 0.00254)


# --------------------------------------------------------------------------- reconnection


def test_the_reconnect_schedule_doubles_from_a_quarter_second_to_eight(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING)
    s = session()
    s.link_lost(LOST, T0)
    s.link_lost(LOST, T0 + 0.1)  # the same spell: said once, the schedule unmoved
    for after_s in (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 24.0, 32.0):
        assert not s.reconnect_due(T0 + after_s - 0.001)
        assert s.reconnect_due(T0 + after_s)
        s.reconnect_failed(LOST, T0 + after_s)
    messages = [r.getMessage() for r in caplog.records]
    assert sum("reconnecting with backoff" in m for m in messages) == 1
    failed = [m for m in messages if "reconnection failed" in m]
    assert len(failed) == 1 and "next in 0.25 s, at most every 8 s" in failed[0]
    s.connected(T0 + 33.0)
    assert s.stats.reconnects == 1
    assert "reconnected after 33.0 s" in caplog.records[-1].getMessage()
    # Up again, the schedule starts again from the shortest wait.
    s.link_lost(LOST, T0 + 100.0)
    assert not s.reconnect_due(T0 + 100.2) and s.reconnect_due(T0 + 100.25)


@given(st.lists(st.floats(0.001, 3.0), min_size=1, max_size=60))
def test_reconnect_attempts_come_at_the_first_call_once_due(gaps: list[float]) -> None:
    s = session()
    s.link_lost(LOST, T0)
    now, due, wait = T0, T0 + 0.25, 0.25
    for gap in gaps:
        now += gap
        expected = now >= due
        assert s.reconnect_due(now) is expected
        if expected:
            due, wait = now + wait, min(2 * wait, 8.0)


def test_only_a_booked_attempt_that_succeeds_is_a_reconnection() -> None:
    first = session()
    first.connected(T0)  # connect(): the first opening
    assert first.stats.reconnects == 0
    again = session()
    assert again.reconnect_due(T0)  # nothing booked yet: at once
    again.connected(T0 + 0.1)
    assert again.stats.reconnects == 1
