"""``nomad-learn monitor``: the figures it derives, and its JSON mode against a real broker."""

from __future__ import annotations

import argparse
import asyncio
import json
import threading
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
from rich.console import Console

from controller.cli.commands.monitor import handler
from controller.fleet.monitor_view import MonitorState, render
from controller.fleet.mqtt_link import MqttSettings, RobotLink


class Ticks:
    """A clock a test moves by hand."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def telemetry(tick: int, reward: float = 0.0, policy: str = "p1") -> dict[str, Any]:
    return {
        "tick": tick,
        "robot_time_s": 0.3 * tick,
        "state": 4,
        "action_deg_s": -30.0,
        "reward": reward,
        "stage": "run",
        "sonar_m": [1.0] * 16,
        "policy_id": policy,
        "lateness_s": 0.002,
        "dropped": 0,
    }


def test_state_derives_rates_gaps_and_results() -> None:
    clock = Ticks()
    state = MonitorState("r1", clock=clock)
    state.on_message("nomad/r1/status", "online")
    for tick in (*range(10), 12):  # ticks 10 and 11 never arrived
        clock.t = 0.3 * tick
        state.on_message("nomad/r1/telemetry", telemetry(tick, reward=-1.0 if tick < 3 else 0.0))
    state.on_message("nomad/r1/telemetry", {**telemetry(13), "events": ["bumper_stop"]})
    state.on_message("nomad/r1/deploy/result", {"status": "rejected", "reason": "x", "version": 3})
    state.on_message("nomad/r1/telemetry", b"garbage")
    state.on_message("nomad/r2/telemetry", telemetry(99))  # another robot: ignored
    s = state.summary()
    assert s["status"] == "online" and s["tick"] == 13 and s["missed_ticks"] == 2
    assert s["tick_rate_hz"] == pytest.approx(11 / 3.6, rel=1e-3)
    assert s["negative_rate"] == pytest.approx(3 / 12, rel=1e-3)
    assert s["safety_events"] == {"bumper_stop": 1}
    assert s["deploy_results"][0]["status"] == "rejected"
    assert s["undecodable_messages"] == 1
    console = Console(width=100, record=True)
    console.print(render(state))
    text = console.export_text()
    assert "online" in text and "rejected" in text and "p1" in text


def _publish_in_background(url: str, stop: threading.Event) -> threading.Thread:
    """A robot publishing telemetry at 20 Hz on its own event loop."""

    async def robot() -> None:
        async with RobotLink(MqttSettings(url), "r1") as link:
            tick = 0
            while not stop.is_set():
                link.telemetry_sink(
                    SimpleNamespace(
                        tick=tick,
                        robot_time_s=0.3 * tick,
                        state=1,
                        action_deg_s=0.0,
                        reward=0.0,
                        stage="run",
                        sonar_m=np.ones(16),
                        bumped=False,
                        policy_id="p-live",
                        lateness_s=0.001,
                    )
                )
                tick += 1
                await asyncio.sleep(0.05)

    thread = threading.Thread(target=lambda: asyncio.run(robot()), daemon=True)
    thread.start()
    return thread


def test_monitor_seconds_json_against_a_live_robot(
    mosquitto: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    stop = threading.Event()
    thread = _publish_in_background(mosquitto.url, stop)
    try:
        args = argparse.Namespace(
            robot_id="r1",
            mqtt=mosquitto.url,
            seconds=1.0,
            once=False,
            json=True,
            timeout=5.0,
            tls_ca=None,
            tls_cert=None,
            tls_key=None,
        )
        assert handler(args) == 0
    finally:
        stop.set()
        thread.join(5)
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "online" and out["policy_id"] == "p-live"
    assert out["telemetry_messages"] >= 10
    assert 10 < out["tick_rate_hz"] < 30  # published at 20 Hz


def test_monitor_once_without_a_robot_says_so(
    mosquitto: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    args = argparse.Namespace(
        robot_id="nobody",
        mqtt=mosquitto.url,
        seconds=None,
        once=True,
        json=True,
        timeout=0.3,
        tls_ca=None,
        tls_cert=None,
        tls_key=None,
    )
    assert handler(args) == 1
    assert "no telemetry from nobody" in capsys.readouterr().err


def test_checkpoint_payload_is_counted_not_decoded() -> None:
    state = MonitorState("r1")
    state.on_message("nomad/r1/checkpoint", msgpack.packb({"format": "nomad-learn/policy"}))
    assert state.summary()["checkpoints"] == 1
