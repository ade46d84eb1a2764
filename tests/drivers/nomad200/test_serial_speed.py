"""The serial driver's linear speed: the vm bytes it sends, and the contact guard."""

from __future__ import annotations

import math

import numpy as np

from drivers.nomad200 import protocol as p
from drivers.nomad200.serial import Nomad200Driver
from sim.maps import load_map
from sim.twin import Twin
from sim.virtual_nomad200 import PtyServer, VirtualNomad200

C = p.Command


class RecordingRobot(VirtualNomad200):
    """The virtual robot, keeping every vm request's payload as it arrived."""

    def __init__(self, twin: Twin) -> None:
        super().__init__(twin)
        self.vm_frames: list[bytes] = []

    def _handle(self, packet: p.Packet) -> bytes:
        if packet.type == C.VM:
            self.vm_frames.append(p.frame(C.VM, packet.payload))
        return super()._handle(packet)


def _twin(x: float, y: float, heading_deg: float) -> Twin:
    twin = Twin(load_map("training"), np.random.default_rng(0), noise=False)
    twin.place(x, y, math.radians(heading_deg))
    return twin


async def test_the_default_command_sends_the_fixed_speed_unchanged() -> None:
    robot = RecordingRobot(_twin(5.0, 1.0, 0.0))
    with PtyServer(robot) as server:
        async with Nomad200Driver(server.path) as driver:
            await driver.command(-15.0)
    # vm(60, -150, -150), byte for byte as the protocol's published table gives it.
    assert robot.vm_frames == [bytes.fromhex("01 08 00 05 3c 00 96 80 96 80 76 5c")]


async def test_a_backwards_speed_goes_out_in_sign_magnitude() -> None:
    robot = RecordingRobot(_twin(5.0, 1.0, 0.0))
    with PtyServer(robot) as server:
        async with Nomad200Driver(server.path) as driver:
            before = driver.session.observation
            await driver.command(-20.0, speed_m_s=-0.1)
            # -0.1 m/s is -39 tenths of an inch per second (0x8027), -20 deg/s is -200
            # tenths of a degree (0x80c8); checksum 0x45.
            assert robot.vm_frames[-1] == bytes.fromhex("01 08 00 05 27 80 c8 80 c8 80 45 5c")
            assert robot.trans == -39
            obs = await driver.observe()
    assert before is not None
    # The virtual robot drove the twin backwards: odometry x went down, heading right.
    assert obs.pose.x < before.pose.x - 0.01
    assert obs.pose.heading < before.pose.heading


async def test_a_speed_beyond_the_limit_is_clipped_and_zero_turns_in_place() -> None:
    robot = RecordingRobot(_twin(5.0, 1.0, 0.0))
    with PtyServer(robot) as server:
        async with Nomad200Driver(server.path) as driver:
            await driver.command(0.0, speed_m_s=-5.0)
            assert robot.trans == -p.LINEAR_SPEED_WIRE
            await driver.command(60.0, speed_m_s=0.0)
            assert robot.trans == 0 and robot.steer_vel == 600
            # The first 100 ms of a tick still carry the last command (the motors' lag);
            # a whole tick in place moves the robot nowhere.
            x0, y0, h0 = robot.twin.pose
            await driver.command(60.0, speed_m_s=0.0)
    x1, y1, h1 = robot.twin.pose
    assert math.hypot(x1 - x0, y1 - y0) < 1e-3
    assert math.degrees(h1 - h0) > 10.0
    assert robot.commands[-3:] == [60.0, 60.0, None]  # then st on the way out


async def test_after_a_front_contact_backwards_goes_through_and_forwards_does_not() -> None:
    # Facing the bottom wall (y = 0) and touching it.
    robot = RecordingRobot(_twin(5.0, 0.226, -90.0))
    assert robot.twin.bumped
    with PtyServer(robot) as server:
        async with Nomad200Driver(server.path) as driver:
            assert (await driver.observe()).bumped
            await driver.command(0.0)
            assert robot.received[-1] == C.ST  # forward into the contact: refused
            assert (await driver.observe()).bumped
            await driver.command(0.0, speed_m_s=-0.1)
            assert robot.received[-1] == C.VM and robot.trans == -39
            await driver.command(0.0, speed_m_s=-0.1)
            obs = await driver.observe()
    assert not obs.bumped  # backed off the wall
    assert robot.twin.pose[1] > 0.226 + 0.01


async def test_after_a_rear_contact_backwards_is_refused() -> None:
    # Facing away from the bottom wall and touching it behind.
    robot = RecordingRobot(_twin(5.0, 0.226, 90.0))
    with PtyServer(robot) as server:
        async with Nomad200Driver(server.path) as driver:
            assert (await driver.observe()).bumped
            await driver.command(0.0, speed_m_s=-0.1)
            assert robot.received[-1] == C.ST
            assert driver.stats.bumper_stops == 1


async def test_the_loop_backs_a_robot_on_the_serial_line_off_a_wall() -> None:
    from controller.runtime.clock import FastClock
    from controller.runtime.loop import ControlLoop

    class Straight:
        policy_id = "straight"
        last_state = None

        def decide(self, obs: object) -> float:
            return 0.0

    robot = RecordingRobot(_twin(5.0, 0.8, -90.0))  # 0.8 m from the bottom wall, facing it
    with PtyServer(robot) as server:
        async with Nomad200Driver(server.path) as driver:
            trace: list[tuple[tuple[str, ...], float, bool]] = []
            loop = ControlLoop(
                driver,
                FastClock(),
                Straight(),
                max_ticks=30,
                sinks=[lambda r: trace.append((r.events, robot.twin.pose[1], robot.twin.bumped))],
            )
            stats = await loop.run()
    assert stats.end_reason.startswith("tick budget") and stats.backoffs >= 1
    # The back-off went out as backwards vm requests, and the robot left the wall, free.
    assert any(p.decode_vm(f[4:-2]).trans < 0 for f in robot.vm_frames)
    free = next(i for i, (events, _, _) in enumerate(trace) if "backoff_free" in events)
    assert trace[free - 1][1] > 0.226 + 0.05 and not trace[free - 1][2]
