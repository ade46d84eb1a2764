"""``nomad-learn monitor`` without ``--robot-id``: the fleet, against a real Mosquitto.

Three robots publish through real RobotLinks, each its own process; one is killed with
SIGKILL, so the broker publishes its Will ("lost"); the monitor, run as a user runs it,
shows one row a robot.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from controller.fleet.fleet_view import FleetState, render_fleet
from controller.fleet.mqtt_link import MqttSettings

ROBOT = Path(__file__).with_name("fleet_robot.py")
NOMAD_LEARN = [sys.executable, "-m", "controller.cli.main"]


def _start_robot(url: str, robot_id: str, task: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, str(ROBOT), url, robot_id, task],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # blocks until the link is up (or the process died)
    assert line.strip() == "ready", proc.stderr.read() if proc.stderr else line
    return proc


async def _until_lost(settings: MqttSettings, robot_id: str, mqtt_retained: Any) -> None:
    for _ in range(50):
        if await mqtt_retained(settings, f"nomad/{robot_id}/status", 0.2) == "lost":
            return
        await asyncio.sleep(0.1)
    raise AssertionError(f"{robot_id}'s Will never came")


def _deploy_junk_meanwhile(settings: MqttSettings, stop: threading.Event) -> threading.Thread:
    """Send r1 junk deployments while the monitor samples (each gets a result)."""

    async def send() -> None:
        async with settings.client() as client:
            for _ in range(20):
                if stop.is_set():
                    return
                await client.publish("nomad/r1/deploy", b"not an envelope", qos=1)
                await asyncio.sleep(0.25)

    thread = threading.Thread(target=lambda: asyncio.run(send()), daemon=True)
    thread.start()
    return thread


def test_the_fleet_one_row_a_robot_with_the_killed_one_lost(
    mosquitto: Any, mqtt_retained: Any
) -> None:
    settings = MqttSettings(mosquitto.url)
    robots = {
        "r1": _start_robot(mosquitto.url, "r1", "wall-following"),
        "r2": _start_robot(mosquitto.url, "r2", "door-traversal"),
        "r3": _start_robot(mosquitto.url, "r3", "wall-following"),
    }
    stop = threading.Event()
    try:
        robots["r3"].send_signal(signal.SIGKILL)
        robots["r3"].wait(10)
        asyncio.run(_until_lost(settings, "r3", mqtt_retained))
        sender = _deploy_junk_meanwhile(settings, stop)
        monitor = subprocess.run(
            [*NOMAD_LEARN, "monitor", "--mqtt", mosquitto.url, "--seconds", "4", "--json"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        stop.set()
        sender.join(10)
    finally:
        stop.set()
        for proc in robots.values():
            proc.kill()
            proc.wait(10)
    assert monitor.returncode == 0, monitor.stderr
    rows = {row["robot_id"]: row for row in json.loads(monitor.stdout)["robots"]}
    assert set(rows) == {"r1", "r2", "r3"}
    assert rows["r3"]["status"] == "lost" and rows["r3"]["lost"] is True
    assert rows["r3"]["ticks_per_s"] is None  # killed before the monitor looked
    for rid, task in (("r1", "wall-following"), ("r2", "door-traversal")):
        row = rows[rid]
        assert row["status"] == "online" and row["lost"] is False
        assert row["task"] == task and row["stage"] == "run"
        assert row["policy_id"] == f"policy-of-{rid}" and row["policy_version"] == 3
        assert 5 < row["ticks_per_s"] < 40  # published at 20 Hz
        assert row["clean_share_1min"] == pytest.approx(0.75, abs=0.1)  # 1 tick in 4 negative
    assert rows["r1"]["last_deploy_result"] == "rejected"
    assert rows["r1"]["last_deploy_reason"]
    assert rows["r2"]["last_deploy_result"] is None


def test_fleet_state_keeps_the_last_deployment_and_the_minute_window() -> None:
    now = [0.0]
    state = FleetState(clock=lambda: now[0])
    state.on_message("nomad/a/status", "online")
    for tick in range(300):  # 90 s at 300 ms: the first 30 s fall out of the minute
        now[0] = 0.3 * tick
        reward = -1.0 if tick < 100 else 0.0
        state.on_message("nomad/a/telemetry", {"tick": tick, "reward": reward, "task": "t"})
    state.on_message("nomad/a/deploy/result", {"status": "committed", "version": 7})
    state.on_message("nomad/a/telemetry", b"junk")
    state.on_message("nomad/b/status", "lost")
    state.on_message("elsewhere/a/status", "online")  # not a robot's topic
    a, b = state.rows()
    assert a["robot_id"] == "a" and b["robot_id"] == "b" and b["lost"] is True
    # The last minute, 29.7 s to 89.7 s: ticks 99..299, of which only tick 99 is negative;
    # the 99 before it have fallen out.
    assert a["clean_share_1min"] == pytest.approx(200 / 201, abs=1e-4)  # rounded to 4 places
    assert a["ticks_per_s"] == pytest.approx(1 / 0.3, rel=1e-3)
    assert (a["last_deploy_version"], a["last_deploy_result"]) == (7, "committed")
    assert state.garbage == 1
    console = Console(width=160, record=True)
    console.print(render_fleet(state))
    text = console.export_text()
    assert "committed" in text and "lost" in text and "2 robot(s)" in text
