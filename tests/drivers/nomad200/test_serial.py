"""The serial driver against the virtual Nomad 200 over a real pseudo-terminal."""

from __future__ import annotations

import asyncio
import logging
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.base import Pose
from drivers.nomad200 import protocol as p
from drivers.nomad200.serial import LinkDownError, Nomad200Driver, RobotConfigError
from sim.maps import load_map
from sim.twin import Twin
from sim.virtual_nomad200 import PtyServer, VirtualNomad200

C = p.Command


def make_twin(seed: int = 0) -> Twin:
    twin = Twin(load_map("training"), np.random.default_rng(seed), noise=False)
    x, y, h = twin.map_spec.starts[0]
    twin.place(x, y, math.radians(h))
    return twin


@pytest.fixture
def server() -> Iterator[PtyServer]:
    with PtyServer(VirtualNomad200(make_twin())) as srv:
        yield srv


async def test_connect_configures_the_robot(server: PtyServer) -> None:
    robot = server.robot
    async with Nomad200Driver(server.path) as driver:
        assert driver.link_up
        assert robot.received[:5] == [C.ST, C.CT, C.CONF_SN, C.CONF_TM, C.GS]
        assert robot.mask == p.PROJECT_MASK
        assert robot.watchdog_s == 2
        assert sorted(robot.firing_order) == list(range(16))
    assert robot.received[-1] == C.ST  # stopped on the way out


async def test_observation_is_the_twins_state_in_si(server: PtyServer) -> None:
    twin = server.robot.twin
    async with Nomad200Driver(server.path) as driver:
        for _ in range(5):
            await driver.command(20.0)
        obs = await driver.observe()
        np.testing.assert_allclose(obs.sonar_m, twin.sonar_m(), atol=1e-9)
        x, y, h = twin.pose
        assert obs.pose.x == pytest.approx(x, abs=0.00127)  # half a 0.1 in unit
        assert obs.pose.y == pytest.approx(y, abs=0.00127)
        assert obs.pose.heading == pytest.approx(h, abs=math.radians(0.05))
        assert obs.time_s == pytest.approx(twin.time_s)
        assert not obs.bumped
        # vm(60, w, w) with w in 0.1 deg/s: steering and turret together.
        assert (server.robot.trans, server.robot.steer_vel, server.robot.turret_vel) == (
            60,
            200,
            200,
        )


async def test_vm_reply_mode_is_one_tick_old(server: PtyServer) -> None:
    twin = server.robot.twin
    async with Nomad200Driver(server.path, observation="vm-reply") as driver:
        await driver.observe()
        before = twin.pose
        await driver.command(0.0)
        n = len(server.robot.received)
        obs = await driver.observe()
        assert len(server.robot.received) == n  # no gs: the vm reply was used
        assert obs.pose.x == pytest.approx(before[0], abs=0.002)
        assert twin.pose[0] != pytest.approx(before[0], abs=0.01)


async def test_bad_checksum_reply_is_logged_and_retried(
    server: PtyServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING)
    async with Nomad200Driver(server.path) as driver:
        good = await driver.observe()
        server.robot.corrupt_next()
        t0 = time.monotonic()
        obs = await driver.observe()
        assert time.monotonic() - t0 < 0.5  # retried at once, not after a timeout
        assert obs.time_s == good.time_s and driver.stats.corrupted == 1
        await driver.command(0.0)
        assert (await driver.observe()).time_s > good.time_s  # driving resumed
    lines = [r.getMessage() for r in caplog.records if "checksum" in r.getMessage()]
    assert len(lines) == 1 and "gs" in lines[0] and "retrying" in lines[0]


async def test_junk_between_packets_is_skipped(
    server: PtyServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING)
    async with Nomad200Driver(server.path) as driver:
        # Noise on an idle line, drained before the next request...
        os.write(server.master, b"\x5c\x00\xff\x01\x02")
        await driver.command(5.0)
        # ...and junk (a false start byte with a plausible LEN) right before a reply.
        server.robot.junk_before_next(bytes.fromhex("5c 01 c8 00 07 aa"))
        obs = await driver.observe()
        assert obs.time_s == pytest.approx(server.robot.twin.time_s)
        assert driver.stats.timeouts == 0
    lines = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(lines) == 1 and "bytes" in lines[0]


async def test_silence_is_survived_and_the_robot_stops_itself(
    server: PtyServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    robot = server.robot
    async with Nomad200Driver(server.path) as driver:
        await driver.command(10.0)
        robot.silence(2.5)
        t0 = time.monotonic()
        ticks = 0
        while time.monotonic() - t0 < 3.0:
            obs = await driver.observe()  # stale while silent, never raises
            await driver.command(10.0)
            ticks += 1
        assert robot.watchdog_stops == 1  # conf_tm stopped it during the silence
        moved_from = robot.twin.time_s
        await driver.command(10.0)
        obs = await driver.observe()
        assert robot.trans == 60 and robot.twin.time_s > moved_from  # driving resumed
        assert obs.time_s == pytest.approx(robot.twin.time_s)
        assert driver.stats.timeouts >= 2
        assert ticks >= 2
    timeouts = [r for r in caplog.records if "no reply" in r.getMessage()]
    assert len(timeouts) == 1 and timeouts[0].levelno == logging.WARNING
    assert any("good again" in r.getMessage() for r in caplog.records)


async def test_bumper_bit_stops_the_robot_on_the_next_command(server: PtyServer) -> None:
    twin = server.robot.twin
    async with Nomad200Driver(server.path) as driver:
        # Drive the twin into a wall: place it facing one, just clear of it.
        x1, y1, x2, y2 = twin.map_spec.walls[0]
        mx, my = (x1 + x2) / 2, (y1 + y2) / 2
        nx, ny = -(y2 - y1), x2 - x1
        norm = math.hypot(nx, ny)
        nx, ny = nx / norm, ny / norm
        for side in (1, -1):
            px, py = mx + side * nx * 0.226, my + side * ny * 0.226
            twin.place(px, py, math.atan2(-side * ny, -side * nx))
            if twin.bumpers().any():
                break
        assert twin.bumpers().any()
        obs = await driver.observe()
        assert obs.bumped
        await driver.command(0.0)
        assert server.robot.received[-1] == C.ST
        assert driver.stats.bumper_stops == 1
        await driver.stop()  # the controller acknowledges the contact
        await driver.command(0.0)
        assert server.robot.received[-1] == C.VM


async def test_reconnect_after_the_port_closes_and_reopens(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    twin = make_twin()
    link = tmp_path / "nomad200"
    first = PtyServer(VirtualNomad200(twin)).start()
    link.symlink_to(first.path)
    async with Nomad200Driver(str(link)) as driver:
        await driver.command(10.0)
        last = await driver.observe()
        first.close()  # the adapter vanishes
        await asyncio.sleep(0.05)
        for _ in range(3):
            obs = await driver.observe()
            await driver.command(10.0)
            assert obs.time_s == last.time_s  # the last observation, stale
        assert not driver.link_up
        second = PtyServer(VirtualNomad200(twin)).start()
        try:
            link.unlink()
            link.symlink_to(second.path)
            t0 = time.monotonic()
            while not driver.link_up and time.monotonic() - t0 < 5.0:
                await asyncio.sleep(0.1)
                await driver.command(10.0)
            assert driver.link_up
            assert second.robot.received[0] == C.ST  # st before anything else
            assert second.robot.received[:5] == [C.ST, C.CT, C.CONF_SN, C.CONF_TM, C.GS]
            await driver.command(10.0)
            obs = await driver.observe()
            assert obs.time_s > last.time_s
            assert driver.stats.reconnects == 1
        finally:
            await driver.close()
            second.close()
    messages = [r.getMessage() for r in caplog.records]
    assert sum("reconnecting with backoff" in m for m in messages) == 1
    assert sum("reconnected after" in m for m in messages) == 1


async def test_scout_fixed_mask() -> None:
    with PtyServer(VirtualNomad200(make_twin(), scout=True)) as srv:
        async with Nomad200Driver(srv.path, scout=True) as driver:
            assert C.CT not in srv.robot.received
            obs = await driver.observe()
            assert obs.sonar_m.shape == (16,) and np.isfinite(obs.sonar_m).all()
        with pytest.raises(RobotConfigError, match="scout"):
            await Nomad200Driver(srv.path).connect()


async def test_no_robot_on_the_line_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(LinkDownError, match="cannot open"):
        await Nomad200Driver(str(tmp_path / "absent")).connect()
    master, slave = os.openpty()
    try:
        driver = Nomad200Driver(os.ttyname(slave), reply_timeout_s=0.1)
        with pytest.raises(p.ReplyTimeout, match="st"):
            await driver.connect()
    finally:
        os.close(master)
        os.close(slave)


async def test_place_is_refused() -> None:
    driver = Nomad200Driver("/dev/null")
    assert not driver.capabilities.place
    with pytest.raises(Exception, match="retrace"):
        await driver.place(Pose(0, 0, 0))


async def test_cli_serve_serial_prints_the_pty_and_serves(tmp_path: Path) -> None:
    import json
    import signal
    import subprocess
    import sys

    record = tmp_path / "commands.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "controller.cli.main",
            "sim",
            "serve-serial",
            "--map",
            "corridor",
            "--record",
            str(record),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        async with Nomad200Driver(path) as driver:
            await driver.command(-12.5)
            obs = await driver.observe()
            assert obs.time_s == pytest.approx(0.3)
            assert (obs.sonar_m > 0.1).all()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "served 8 requests" in err and "drove 1 ticks" in err
    # The host's st at connect, the one vm, the st on the way out.
    assert json.loads(record.read_text()) == [None, -12.5, None]


def _follow_right_wall(sonar_m: np.ndarray) -> float:
    """A crude wall follower: hold the right sonar (index 12) near 0.5 m.

    Its turn rates are whole tenths of a deg/s, the wire's resolution, as a policy's
    action set is; finer rates would be rounded on the way to the robot.
    """
    error = float(sonar_m[12]) - 0.5
    if sonar_m[0] < 0.6 or sonar_m[1] < 0.5:
        return 60.0
    return round(max(-60.0, min(60.0, -120.0 * error)), 1)


async def test_same_run_through_the_serial_path_as_on_the_twin() -> None:
    from sim.driver import SimDriver

    m = load_map("training")
    ticks = 80
    sim_driver = SimDriver(m, seed=7)
    sim_trace = []
    async with sim_driver:
        for _ in range(ticks):
            obs = await sim_driver.observe()
            turn = _follow_right_wall(obs.sonar_m)
            sim_trace.append((obs, turn))
            # As the control loop does: a bumper contact stops the robot instead.
            await (sim_driver.stop() if obs.bumped else sim_driver.command(turn))

    twin = Twin(m, np.random.default_rng(7))  # noise on, as the sim driver's
    x, y, h = m.starts[0]
    twin.place(x, y, math.radians(h))
    with PtyServer(VirtualNomad200(twin)) as srv:
        async with Nomad200Driver(srv.path) as driver:
            for sim_obs, sim_turn in sim_trace:
                obs = await driver.observe()
                turn = _follow_right_wall(obs.sonar_m)
                np.testing.assert_allclose(obs.sonar_m, sim_obs.sonar_m, atol=1e-9)
                assert (obs.bumpers == sim_obs.bumpers).all()
                assert obs.pose.x == pytest.approx(sim_obs.pose.x, abs=0.0013)
                assert obs.pose.y == pytest.approx(sim_obs.pose.y, abs=0.0013)
                assert obs.time_s == pytest.approx(sim_obs.time_s)
                assert turn == sim_turn
                await (driver.stop() if obs.bumped else driver.command(turn))
    # The run went somewhere: the robot drove and turned.
    assert sim_trace[-1][0].time_s > 0.3 * 20
    assert len({round(t) for _, t in sim_trace}) > 3


async def test_a_nan_turn_stops_the_robot(server: PtyServer) -> None:
    async with Nomad200Driver(server.path) as driver:
        await driver.command(30.0)
        assert server.robot.trans == 60
        await driver.command(float("nan"))
        assert server.robot.received[-1] == C.ST and server.robot.trans == 0


async def test_each_state_reply_is_decoded_once(
    server: PtyServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    decoded: list[bytes] = []
    decode = p.decode_state

    def counting(payload: bytes, *args: Any, **kwargs: Any) -> p.StateWire:
        decoded.append(payload)
        return decode(payload, *args, **kwargs)

    monkeypatch.setattr(p, "decode_state", counting)
    async with Nomad200Driver(server.path) as driver:
        assert len(decoded) == 1  # the set-up's gs; st, ct and the conf replies are not read
        await driver.observe()
        await driver.command(10.0)
        assert len(decoded) == 3
        assert driver.stats.exchanges == 7
