"""The MQTT link beside a running control loop: the loop never waits on the network.

A real ControlLoop on the twin with a real-time clock and a real Mosquitto. (kill -9 of
the real daemon is in test_deploy_cli.py.)
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest

from controller.fleet.mqtt_link import MqttSettings, RobotLink
from controller.policy.file import policy_from_bytes
from controller.policy.greedy import GreedyPolicy
from controller.runtime.clock import RealClock
from controller.runtime.loop import ControlLoop, LoopStats, TickRecord
from drivers.base import Pose
from sim.driver import SimDriver

from ..fakes import perception_model, turning_policy

# Prepared as `nomad-learn run` prepares the process (gc frozen, prompt GIL hand-over).
pytestmark = pytest.mark.usefixtures("realtime_process")

PERIOD_S = 0.05
START = Pose(2.0, 3.0, math.pi)  # open floor of the training map


def circling_policy(seed: int = 1) -> bytes:
    """A valid policy file that turns at 60 deg/s in every state (never meets a wall)."""
    return turning_policy(perception_model(seed=seed), 60.0)


async def run_loop(
    ticks: int, sinks: list[Any], during: Any = None, period_s: float = PERIOD_S
) -> tuple[LoopStats, list[TickRecord]]:
    """Run the loop on the twin for ``ticks``; ``during(records)`` runs beside it."""
    records: list[TickRecord] = []
    brain = GreedyPolicy(policy_from_bytes(circling_policy()))
    async with SimDriver("training", seed=5, start=START) as driver:
        loop = ControlLoop(
            driver,
            RealClock(),
            brain,
            sinks=[*sinks, records.append],
            max_ticks=ticks,
            period_s=period_s,
        )
        task = asyncio.create_task(loop.run())
        if during is not None:
            await during(records)
        stats = await task
    return stats, records


def p99(values: list[float]) -> float:
    return float(np.percentile(np.asarray(values), 99))


async def test_telemetry_at_full_tick_rate_keeps_the_loop_on_time(
    mosquitto: Any, mqtt_recorder: Any
) -> None:
    settings = MqttSettings(mosquitto.url)
    ticks = 40
    async with mqtt_recorder(settings, "nomad/r1/telemetry") as rec:
        async with RobotLink(settings, "r1") as link:
            assert await link.wait_connected(5)
            stats, records = await run_loop(ticks, [link.telemetry_sink])
        await rec.wait_for(lambda r: len(r.messages) == ticks)
    assert [m.value["tick"] for m in rec.messages] == list(range(ticks))
    assert link.stats.telemetry_dropped == 0
    assert stats.overruns == 0 and stats.missed_ticks == 0
    lateness = [r.lateness_s for r in records]
    assert p99(lateness) < 0.5 * PERIOD_S, f"p99 lateness {p99(lateness) * 1000:.1f} ms"
    # Telemetry names the running policy and carries the sonar scan.
    last = rec.messages[-1].value
    assert last["policy_id"] == records[-1].policy_id and len(last["sonar_m"]) == 16


async def test_broker_killed_and_restarted_mid_run(mosquitto: Any, mqtt_recorder: Any) -> None:
    settings = MqttSettings(mosquitto.url, max_backoff_s=0.2)
    ticks = 40
    async with (
        RobotLink(settings, "r1") as link,
        mqtt_recorder(settings, "nomad/r1/telemetry") as rec,
    ):
        assert await link.wait_connected(5)

        async def outage(records: list[TickRecord]) -> None:
            while len(records) < 8:
                await asyncio.sleep(PERIOD_S / 2)
            await asyncio.to_thread(mosquitto.kill)
            killed_at = len(records)
            while len(records) < killed_at + 12:  # 1.2 s of ticks with no broker
                await asyncio.sleep(PERIOD_S / 2)
            assert not link.connected
            await asyncio.to_thread(mosquitto.start)

        # 100 ms ticks (the robot's are 300 ms): the broker is restarted from this test's
        # own process, which late in a full run once cost a 50 ms tick its deadline (86 ms
        # late at the restart); the link connects in an executor thread, off the loop.
        stats, records = await run_loop(
            ticks, [link.telemetry_sink], during=outage, period_s=2 * PERIOD_S
        )
        await rec.wait_for(lambda r: any(m.value["tick"] == ticks - 1 for m in r.messages))
    assert stats.overruns == 0 and stats.missed_ticks == 0 and stats.sink_errors == 0
    assert [r.tick for r in records] == list(range(ticks))
    assert link.stats.connections == 2
    received = [m.value["tick"] for m in rec.messages]
    assert received[:8] == list(range(8))
    assert received[-1] == ticks - 1  # telemetry resumed to the last tick
