"""Signed deployments end to end: operator -> real Mosquitto -> RobotLink -> running loop.

The robot is a real ControlLoop on the twin at a 100 ms period (the checks are counted in
ticks, so a shorter period only makes them stricter), its MQTT link and deployment manager
wired as ``nomad-learn run`` wires them.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import math
import stat
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from controller.cli.commands.deploy import DeployError, deploy
from controller.fleet.deployment import DeploymentManager, PolicyShape, load_deployed_version
from controller.fleet.mqtt_link import MqttSettings, RobotLink
from controller.fleet.signing import (
    generate_keypair,
    load_private_key,
    load_trusted_keys,
    sign_policy,
)
from controller.perception.model import Perception
from controller.policy.file import policy_from_bytes
from controller.policy.greedy import GreedyPolicy
from controller.runtime.clock import RealClock
from controller.runtime.loop import ControlLoop, TickRecord
from drivers.base import Pose
from sim.driver import SimDriver

from ..fakes import perception_model, turning_policy

# 100 ms ticks (the robot's are 300 ms): at 50 ms, full runs on this machine have cost
# single ticks their deadline (104 and 134 ms late) beside the link's start and traffic.
# Prepared as `nomad-learn run` prepares the process (gc frozen, prompt GIL hand-over).
pytestmark = pytest.mark.usefixtures("realtime_process")

PERIOD_S = 0.1
# Open floor of the training map, facing the west wall 1 m away: driving straight bumps
# it within about 20 ticks, circling on the spot (0.37 m swept radius) touches nothing.
START = Pose(1.0, 3.0, math.pi)


@dataclass
class Robot:
    """A running robot and the operator's view of it."""

    loop: ControlLoop
    link: RobotLink
    manager: DeploymentManager
    operator: MqttSettings
    key: Any
    robot_id: str
    records: list[TickRecord] = field(default_factory=list)

    async def send(self, envelope: bytes, *, wait_commit: bool = False) -> dict[str, Any]:
        """Deploy through the operator's path (the deploy command's own function)."""
        return await deploy(
            self.operator, self.robot_id, envelope, timeout_s=5.0, wait_commit=wait_commit
        )

    def sign(self, policy_bytes: bytes, version: int, **kw: Any) -> bytes:
        """An envelope signed by the trusted operator key."""
        return sign_policy(
            self.key, robot_id=self.robot_id, version=version, policy=policy_bytes, **kw
        )

    def healthy(self) -> None:
        """The loop kept its period: no overrun, no missed tick, every tick recorded."""
        stats = self.loop.stats
        assert stats.overruns == 0 and stats.missed_ticks == 0, stats
        assert [r.tick for r in self.records] == list(range(len(self.records)))


@pytest.fixture
def model() -> Perception:
    return perception_model(12, seed=1)


@pytest.fixture
def keys(tmp_path: Path) -> dict[str, Path]:
    private, public = generate_keypair(tmp_path / "operator")
    other_private, _ = generate_keypair(tmp_path / "intruder")
    return {"private": private, "public": public, "intruder": other_private}


@contextlib.asynccontextmanager
async def running_robot(
    url: str,
    keys: dict[str, Path],
    model: Perception,
    *,
    health_ticks: int = 15,
    current_version: int = 0,
    persist_path: Path | None = None,
) -> AsyncIterator[Robot]:
    initial = policy_from_bytes(turning_policy(model, 60.0))
    manager = DeploymentManager(
        "r1",
        load_trusted_keys([keys["public"]]),
        expected=PolicyShape.of(initial),
        current_version=current_version,
        active_policy_id=initial.policy_id,
        health_ticks=health_ticks,
        persist_path=persist_path,
    )
    settings = MqttSettings(url, max_backoff_s=0.3)
    driver = SimDriver("training", seed=3, start=START)
    robot: Robot | None = None
    async with driver, RobotLink(settings, "r1", deployment=manager) as link:
        records: list[TickRecord] = []
        loop = ControlLoop(
            driver,
            RealClock(),
            GreedyPolicy(initial),
            sinks=[link.telemetry_sink, manager.sink, records.append],
            on_tick_start=[manager.on_tick_start],
            period_s=PERIOD_S,
        )
        manager.attach(loop)
        task = asyncio.create_task(loop.run())
        assert await link.wait_connected(5)
        robot = Robot(
            loop, link, manager, settings, load_private_key(keys["private"]), "r1", records
        )
        try:
            yield robot
        finally:
            loop.request_stop("test over")
            await asyncio.wait_for(task, 5)


async def test_each_bad_deployment_is_rejected_with_its_own_reason(
    mosquitto: Any, keys: dict[str, Path], model: Perception
) -> None:
    intruder = load_private_key(keys["intruder"])
    good = turning_policy(model, 0.0)
    other_perception = turning_policy(perception_model(12, seed=2), 0.0)
    other_actions = turning_policy(model, 0.0, actions=(-40.0, 0.0, 40.0))
    async with running_robot(mosquitto.url, keys, model, current_version=10) as robot:
        brain = robot.loop.brain
        cases = {
            "malformed": b"\x00garbage\xff" * 50,
            "bad-signature": sign_policy(intruder, robot_id="r1", version=11, policy=good),
            "wrong-robot": sign_policy(robot.key, robot_id="r2", version=11, policy=good),
            "stale-version": robot.sign(good, 9),
            "invalid-policy": robot.sign(b"not a policy file", 11),
            "wrong-shape": robot.sign(other_perception, 11),
            "wrong-task": robot.sign(turning_policy(model, 0.0, task="door-traversal"), 11),
        }
        reasons = {}
        for code, envelope in cases.items():
            answer = await robot.send(envelope)
            assert answer["status"] == "rejected", answer
            assert answer["code"] == code, answer
            reasons[code] = answer["reason"]
        answer = await robot.send(robot.sign(other_actions, 11))
        assert (answer["code"], answer["status"]) == ("wrong-shape", "rejected")
        assert "deg/s" in answer["reason"]
        assert len(set(reasons.values())) == len(reasons)  # each says what was wrong
        await asyncio.sleep(5 * PERIOD_S)
        assert robot.loop.brain is brain
        assert robot.manager.current_version == 10
        robot.healthy()


async def test_deployment_runs_within_two_ticks_and_commits(
    mosquitto: Any, keys: dict[str, Path], model: Perception, mqtt_recorder: Any
) -> None:
    new = turning_policy(model, -60.0)  # circling the other way: just as safe
    async with (
        running_robot(mosquitto.url, keys, model, health_ticks=15) as robot,
        mqtt_recorder(robot.operator, "nomad/r1/telemetry") as rec,
    ):
        old_id = robot.records[-1].policy_id if robot.records else None
        answer = await robot.send(robot.sign(new, 1), wait_commit=True)
        assert answer["status"] == "committed", answer
        accepted = next(r for r in robot.manager.results if r["status"] == "accepted")
        assert 1 <= accepted["latency_ticks"] <= 2, accepted
        assert robot.manager.current_version == 1
        new_id = accepted["policy_id"]
        assert new_id != old_id
        # The telemetry names the running policy: the new one, from the swap on.
        await rec.wait_for(lambda r: any(m.value["policy_id"] == new_id for m in r.messages))
        robot.healthy()


async def test_failing_deployment_is_rolled_back(
    mosquitto: Any, keys: dict[str, Path], model: Perception
) -> None:
    straight = turning_policy(model, 0.0)  # drives into the wall ahead
    async with running_robot(mosquitto.url, keys, model, health_ticks=200) as robot:
        before = robot.loop.brain
        answer = await robot.send(robot.sign(straight, 1), wait_commit=True)
        assert answer["status"] == "rolled_back", answer
        assert "bumper" in answer["reason"]
        await asyncio.sleep(3 * PERIOD_S)
        assert robot.loop.brain is before
        assert robot.manager.current_version == 0
        # The version that failed may be sent again once fixed; a newer one is accepted.
        answer = await robot.send(robot.sign(turning_policy(model, -60.0), 2))
        assert answer["status"] == "accepted", answer


async def test_rollback_to_an_older_version_only_when_asked(
    mosquitto: Any, keys: dict[str, Path], model: Perception
) -> None:
    async with running_robot(mosquitto.url, keys, model, health_ticks=3) as robot:
        newer = await robot.send(robot.sign(turning_policy(model, -60.0), 5), wait_commit=True)
        assert newer["status"] == "committed"
        older = turning_policy(model, 60.0)
        assert (await robot.send(robot.sign(older, 4)))["code"] == "stale-version"
        answer = await robot.send(robot.sign(older, 4, rollback=True), wait_commit=True)
        assert answer["status"] == "committed", answer
        assert robot.manager.current_version == 4


async def test_second_deployment_during_health_window_is_busy(
    mosquitto: Any, keys: dict[str, Path], model: Perception
) -> None:
    async with running_robot(mosquitto.url, keys, model, health_ticks=1000) as robot:
        first = await robot.send(robot.sign(turning_policy(model, -60.0), 1))
        assert first["status"] == "accepted"
        answer = await robot.send(robot.sign(turning_policy(model, 30.0), 2))
        assert answer["code"] == "busy" and "health window" in answer["reason"]


async def test_deploy_reports_a_robot_that_is_not_there(
    mosquitto: Any, keys: dict[str, Path], model: Perception
) -> None:
    settings = MqttSettings(mosquitto.url)
    envelope = sign_policy(
        load_private_key(keys["private"]),
        robot_id="ghost",
        version=1,
        policy=turning_policy(model, 0.0),
    )
    with pytest.raises(DeployError, match="no answer"):
        await deploy(settings, "ghost", envelope, timeout_s=0.5, wait_commit=False)
    # A robot whose last word was its Will: refused at once, not after the timeout.
    async with settings.client() as client:
        await client.publish("nomad/ghost/status", msgpack.packb("lost"), qos=1, retain=True)
    with pytest.raises(DeployError, match="is lost"):
        await deploy(settings, "ghost", envelope, timeout_s=5.0, wait_commit=False)


async def test_committed_policy_survives_a_restart(
    mosquitto: Any, keys: dict[str, Path], model: Perception, tmp_path: Path
) -> None:
    path = tmp_path / "robot.policy"
    path.write_bytes(turning_policy(model, 60.0))
    # The operator made it private (it may hold a learner's state): the commit keeps it so.
    path.chmod(0o600)
    new = turning_policy(model, -60.0)
    async with running_robot(
        mosquitto.url, keys, model, health_ticks=3, persist_path=path
    ) as robot:
        answer = await robot.send(robot.sign(new, 7), wait_commit=True)
        assert answer["status"] == "committed" and "saved to" in answer["reason"], answer
    # The file the robot starts from is now the committed policy, and version 7 is on
    # record: after a restart an envelope of version 7 or older is still refused.
    assert path.read_bytes() == new
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_deployed_version(path) == 7
    async with running_robot(
        mosquitto.url, keys, model, current_version=load_deployed_version(path)
    ) as robot:
        answer = await robot.send(robot.sign(turning_policy(model, 30.0), 7))
        assert answer["code"] == "stale-version", answer


async def test_a_flood_of_garbage_leaves_the_loop_on_time_and_deployments_working(
    mosquitto: Any, keys: dict[str, Path], model: Perception
) -> None:
    async def flood(operator: MqttSettings) -> None:
        rng = np.random.default_rng(7)
        async with operator.client() as op:
            for _ in range(300):
                junk = rng.bytes(int(rng.integers(0, 4000)))
                await op.publish("nomad/r1/deploy", junk, qos=0)

    async with running_robot(mosquitto.url, keys, model) as robot:
        # The flood comes from elsewhere (its own thread and event loop): what is measured
        # is the robot's handling of it, not the cost of sending it on the robot's loop.
        await asyncio.to_thread(asyncio.run, flood(robot.operator))
        # The robot rejects what it can take in and drops the rest unread (its incoming
        # queue is bounded); once the flood has passed, deployments work as before.
        seen = -1
        while robot.manager.counters.received != seen:
            seen = robot.manager.counters.received
            await asyncio.sleep(0.2)
        answer = await robot.send(robot.sign(turning_policy(model, -60.0), 1))
        assert answer["status"] == "accepted", answer
        assert robot.manager.counters.by_code.get("malformed", 0) > 0
        robot.healthy()


async def test_deployments_reach_the_robot_after_a_broker_restart(
    mosquitto: Any, keys: dict[str, Path], model: Perception
) -> None:
    async with running_robot(mosquitto.url, keys, model) as robot:
        await asyncio.to_thread(mosquitto.restart)
        for _ in range(200):  # the link reconnects with backoff and subscribes again
            if robot.link.stats.connections == 2 and robot.link.connected:
                break
            await asyncio.sleep(0.05)
        assert robot.link.connected, robot.link.stats
        answer = await robot.send(robot.sign(turning_policy(model, -60.0), 1))
        assert answer["status"] == "accepted", answer
        robot.healthy()


async def test_a_deployment_caught_in_a_burst_is_answered(
    mosquitto: Any, keys: dict[str, Path], model: Perception, mqtt_recorder: Any
) -> None:
    # 300 messages in one burst with a real deployment in the middle and one at the end:
    # the robot takes them all in, answers the ones a full inbox pushes out "busy" without
    # reading them, and checks the rest, so every real deployment gets an answer.
    async with running_robot(mosquitto.url, keys, model) as robot:
        middle = robot.sign(turning_policy(model, -60.0), 1)
        last = robot.sign(turning_policy(model, -60.0), 2)

        async def burst(operator: MqttSettings) -> None:
            rng = np.random.default_rng(3)
            async with operator.client() as op:
                for k in range(300):
                    junk = rng.bytes(int(rng.integers(0, 4000)))
                    payload = middle if k == 150 else last if k == 299 else junk
                    await op.publish("nomad/r1/deploy", payload, qos=1)

        async with mqtt_recorder(robot.operator, "nomad/r1/deploy/result") as rec:
            await asyncio.to_thread(asyncio.run, burst(robot.operator))
            digests = {hashlib.sha256(e).hexdigest() for e in (middle, last)}

            def answered() -> set[str]:
                return {v.get("envelope_sha256") for v in rec.values("nomad/r1/deploy/result")}

            await rec.wait_for(lambda _r: digests <= answered(), timeout_s=30)
        # Nothing was dropped unread by the client's own queue: every message reached the
        # robot and was checked or answered busy (the flood test holds the loop's timing).
        assert robot.link.stats.deploy_messages == 300
        assert robot.manager.counters.received == 300
        assert robot.manager.counters.by_code.get("busy", 0) > 0
