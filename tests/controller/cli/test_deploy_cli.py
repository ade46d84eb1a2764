"""The operator's command against the real daemon: deploy, its exit codes, kill -9.

Everything runs as a user would run it: ``nomad-learn run`` as a subprocess on the twin,
``nomad-learn deploy`` as subprocesses, a real Mosquitto.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

from controller.fleet.mqtt_link import MqttSettings
from controller.fleet.signing import generate_keypair

from ..fakes import perception_model, turning_policy


def policy_file(path: Path, turn_deg_s: float) -> Path:
    """Write a valid policy that turns at ``turn_deg_s`` everywhere (seeded perception)."""
    path.write_bytes(turning_policy(perception_model(), turn_deg_s))
    return path


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MQTT_")}
    return subprocess.run(
        [sys.executable, "-m", "controller.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=30,
        env=env,
    )


async def test_deploy_command_exit_codes_against_the_daemon(
    mosquitto: Any, mqtt_recorder: Any, tmp_path: Path
) -> None:
    generate_keypair(tmp_path / "op")
    generate_keypair(tmp_path / "intruder")
    running = policy_file(tmp_path / "circle.policy", 60.0)
    other = policy_file(tmp_path / "other.policy", -60.0)
    settings = MqttSettings(mosquitto.url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MQTT_")}
    async with mqtt_recorder(settings, "nomad/r5/status") as rec:
        daemon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "controller.cli.main",
                "run",
                "--driver",
                "sim",
                "--map",
                "training",
                "--policy",
                str(running),
                "--mqtt",
                mosquitto.url,
                "--robot-id",
                "r5",
                "--trust",
                str(tmp_path / "op" / "deploy.pub"),
                # The policies alone: a circling policy beside a wall, its turns bent away
                # from it by the guard, can pass for a wall follower in the health window.
                "--no-guard",
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            await rec.wait_for(lambda r: r.values("nomad/r5/status") == ["online"], 15.0)
            base = ["deploy", "--policy", str(other), "--robot-id", "r5", "--mqtt", mosquitto.url]
            # Circling in the open is no wall following: the task's failure rule (five
            # negative reinforcements in a row) trips in the health window, the robot
            # puts its policy back and says why; deploy exits 1.
            # The forged one goes at the same time: it is refused on its signature alone.
            failed, forged = await asyncio.gather(
                asyncio.to_thread(
                    cli,
                    *base,
                    "--key",
                    str(tmp_path / "op" / "deploy.key"),
                    "--version",
                    "3",
                    "--wait-commit",
                ),
                asyncio.to_thread(
                    cli, *base, "--key", str(tmp_path / "intruder" / "deploy.key"), "--version", "9"
                ),
            )
            assert failed.returncode == 1, failed.stderr
            assert "accepted" in failed.stderr and "rolled_back" in failed.stderr
            assert "negative reinforcements" in failed.stderr
            assert forged.returncode == 1, forged.stderr
            assert "does not verify" in forged.stderr
            # kill -9: no goodbye from the daemon, the broker publishes its Will.
            daemon.send_signal(signal.SIGKILL)
            assert await asyncio.to_thread(daemon.wait, 15) == -signal.SIGKILL
            await rec.wait_for(lambda r: r.values("nomad/r5/status")[-1:] == ["lost"])
        finally:
            if daemon.poll() is None:
                daemon.kill()
                daemon.wait()
    # The operator is told at once that the robot is gone, not after the timeout.
    gone = await asyncio.to_thread(
        cli, *base, "--key", str(tmp_path / "op" / "deploy.key"), "--version", "4"
    )
    assert gone.returncode == 2 and "r5 is lost" in gone.stderr, gone.stderr
