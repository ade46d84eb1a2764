"""A robot of the fleet tests, as its own process: a real RobotLink publishing telemetry.

Run as ``python fleet_robot.py URL ROBOT_ID TASK``; it prints ``ready`` once connected and
publishes a tick every 50 ms until killed. Every fourth tick has a negative
reinforcement, so its clean share is 75 %. It refuses every deployment (with a result).
"""

from __future__ import annotations

import asyncio
import sys
from types import SimpleNamespace

import numpy as np

from controller.fleet.deployment import DeploymentManager, PolicyShape
from controller.fleet.mqtt_link import MqttSettings, RobotLink


async def robot(url: str, robot_id: str, task: str) -> None:
    manager = DeploymentManager(
        robot_id,
        {},
        expected=PolicyShape("perception", 1, (0.0,), task),
        current_version=3,
        refuse_reason="this test robot takes no deployments",
    )
    async with RobotLink(MqttSettings(url), robot_id, deployment=manager, task=task) as link:
        if not await link.wait_connected(10.0):
            raise SystemExit("no broker")
        print("ready", flush=True)
        tick = 0
        while True:
            link.telemetry_sink(
                SimpleNamespace(
                    tick=tick,
                    robot_time_s=0.3 * tick,
                    state=1,
                    action_deg_s=0.0,
                    reward=-1.0 if tick % 4 == 3 else 0.0,
                    stage="run",
                    sonar_m=np.ones(16),
                    bumped=False,
                    policy_id=f"policy-of-{robot_id}",
                    lateness_s=0.001,
                )
            )
            tick += 1
            await asyncio.sleep(0.05)


if __name__ == "__main__":
    asyncio.run(robot(sys.argv[1], sys.argv[2], sys.argv[3]))
