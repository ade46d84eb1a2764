"""``--foxglove``: a real WebSocket client against the live server while the loop runs."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import socket
import struct
from pathlib import Path
from typing import Any

import pytest
import websockets
from mcap.records import Schema

from controller.cli.main import main
from controller.observe import topics
from controller.observe.session import Address, ObserveSession
from controller.policy.file import PolicyFile
from controller.policy.greedy import GreedyPolicy
from controller.runtime.clock import RealClock
from controller.runtime.evaluation import policy_step
from controller.runtime.loop import ControlLoop, TickRecord
from drivers.base import Pose
from sim.driver import SimDriver
from sim.maps import load_map

from ..fakes import perception_model, turning_policy
from .reading import decode

# The subprotocol foxglove-sdk 0.30's server speaks (it refuses foxglove.websocket.v1).
SUBPROTOCOL = "foxglove.sdk.v1"
PERIOD_S = 0.02  # real time, 50 ticks a second: the loop runs while the client looks
PERIOD_NS = round(PERIOD_S * 1e9)
MESSAGE_DATA = 0x01  # the opcode of a binary message from the server


async def test_a_client_subscribes_to_the_pose_and_receives_the_robots_pose() -> None:
    spec = load_map("test")
    pf = PolicyFile.constant(perception_model(), "wall-following", (-30.0, 0.0, 30.0), 2, {})
    x, y, h = spec.starts[0]
    start = Pose.from_deg(x, y, h)
    driver = SimDriver(spec, start=start, seed=0)
    seen: dict[int, Pose] = {}

    def remember(record: TickRecord) -> None:
        assert record.pose is not None
        seen[record.tick] = record.pose

    loop = ControlLoop(
        driver,
        RealClock(),
        GreedyPolicy(pf),
        sinks=[remember],
        period_s=PERIOD_S,
        max_ticks=3000,  # a bound: the test stops the loop once it has what it needs
        step=policy_step(pf, spec, start=start, can_place=True, guard=None),
    )
    session = ObserveSession(
        spec,
        pf.task,
        server=Address("127.0.0.1", 0),
        robot_time=True,
        ground_truth=True,
        exit_on_sigterm=False,
    )
    with session:
        loop.sinks.append(session.watch(loop))
        running = asyncio.create_task(loop.run())
        try:
            poses = await asyncio.wait_for(_watch_poses(session.port, want=20), timeout=30)
        finally:
            loop.request_stop("the test has its poses")
            await running
    assert len(poses) == 20
    ticks = [log_ns // PERIOD_NS for log_ns, _ in poses]
    assert ticks == sorted(ticks) and len(set(ticks)) == 20
    for tick, (_, msg) in zip(ticks, poses, strict=True):
        pose = seen[tick]
        assert msg.frame_id == topics.MAP_FRAME
        assert msg.pose.position.x == pytest.approx(pose.x, abs=1e-9)
        assert msg.pose.position.y == pytest.approx(pose.y, abs=1e-9)
        heading = 2.0 * math.atan2(msg.pose.orientation.z, msg.pose.orientation.w)
        assert math.remainder(heading - pose.heading, math.tau) == pytest.approx(0.0, abs=1e-9)
    # The robot moved while the client watched: these are live poses, not one repeated.
    assert len({(m.pose.position.x, m.pose.position.y) for _, m in poses}) > 10


async def _watch_poses(port: int | None, *, want: int) -> list[tuple[int, Any]]:
    """Connect, read the server info and the advertisements, subscribe to the pose."""
    assert port is not None
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info = json.loads(await ws.recv())
        assert info["op"] == "serverInfo" and info["name"] == "nomad-learn"
        advertised: dict[str, dict[str, Any]] = {}
        while not {t.topic for t in topics.published(ground_truth=True)} <= set(advertised):
            message = json.loads(await ws.recv())
            if message["op"] == "advertise":
                advertised.update({c["topic"]: c for c in message["channels"]})
        for t in topics.published(ground_truth=True):
            assert advertised[t.topic]["schemaName"] == t.schema
        channel = advertised[topics.POSE.topic]
        schema = Schema(
            id=1,
            name=channel["schemaName"],
            encoding=channel["schemaEncoding"],
            data=base64.b64decode(channel["schema"]),
        )
        subscription = {"id": 7, "channelId": channel["id"]}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [subscription]}))
        poses: list[tuple[int, Any]] = []
        while len(poses) < want:
            frame = await ws.recv()
            if not isinstance(frame, bytes) or frame[0] != MESSAGE_DATA:
                continue
            subscription, log_ns = struct.unpack_from("<IQ", frame, 1)
            assert subscription == 7  # only what was subscribed to is sent
            poses.append((log_ns, decode(schema, channel["encoding"], frame[13:])))
        return poses


def test_a_view_beyond_loopback_is_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = tmp_path / "p.policy"
    policy.write_bytes(turning_policy(perception_model(), 0.0))
    evaluate = ["evaluate", "--policy", str(policy), "--minutes", "30"]
    assert main([*evaluate, "--foxglove", "0.0.0.0:8765"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--foxglove 0.0.0.0:8765" in err[0] and "--foxglove-remote" in err[0]
    with pytest.raises(SystemExit) as parsed:
        main([*evaluate, "--foxglove", "127.0.0.1:70000"])
    assert parsed.value.code == 2 and "expected HOST:PORT" in capsys.readouterr().err
    assert main([*evaluate, "--mcap", str(tmp_path)]) == 2
    assert "--mcap" in capsys.readouterr().err


def test_a_port_in_use_is_one_line_not_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = tmp_path / "p.policy"
    policy.write_bytes(turning_policy(perception_model(), 0.0))
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        argv = ["evaluate", "--policy", str(policy), "--foxglove", f"127.0.0.1:{port}"]
        assert main(argv) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and f"live view at 127.0.0.1:{port}" in err[0], err
