"""The robot's MQTT link against a real Mosquitto: status, telemetry, outages, the ACL."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace
from typing import Any

import aiomqtt
import numpy as np
import pytest

from controller.fleet.mqtt_link import (
    RESULTS_QUEUE,
    MqttConfigError,
    MqttSettings,
    RobotLink,
    pack,
    unpack,
)


def record(tick: int) -> SimpleNamespace:
    """A tick record shaped like the loop's TickRecord."""
    return SimpleNamespace(
        tick=tick,
        robot_time_s=0.3 * tick,
        state=tick % 7,
        action_deg_s=15.0,
        reward=-1.0 if tick % 10 == 0 else 0.0,
        stage="run",
        sonar_m=np.full(16, 1.5),
        bumped=False,
        policy_id="p-test",
        lateness_s=0.0005,
    )


def fast(url: str, **kw: Any) -> MqttSettings:
    """Settings with a short reconnection backoff, so outages in tests end quickly."""
    return MqttSettings(url, max_backoff_s=0.3, **kw)


async def test_status_online_then_offline_retained(
    mosquitto: Any, mqtt_recorder: Any, mqtt_retained: Any
) -> None:
    settings = fast(mosquitto.url)
    async with mqtt_recorder(settings) as rec:
        async with RobotLink(settings, "r1") as link:
            assert await link.wait_connected(5)
            await rec.wait_for(lambda r: r.values("nomad/r1/status") == ["online"])
            assert await mqtt_retained(settings, "nomad/r1/status") == "online"
        await rec.wait_for(lambda r: r.values("nomad/r1/status")[-1:] == ["offline"])
    assert await mqtt_retained(settings, "nomad/r1/status") == "offline"


async def test_telemetry_carries_each_tick(mosquitto: Any, mqtt_recorder: Any) -> None:
    settings = fast(mosquitto.url)
    async with (
        mqtt_recorder(settings, "nomad/r1/telemetry") as rec,
        RobotLink(settings, "r1") as link,
    ):
        assert await link.wait_connected(5)
        for tick in range(30):
            link.telemetry_sink(record(tick))
            await asyncio.sleep(0.005)
        await rec.wait_for(lambda r: len(r.messages) == 30)
    first = rec.messages[0].value
    assert set(first) >= {
        "tick",
        "robot_time_s",
        "state",
        "action_deg_s",
        "reward",
        "stage",
        "sonar_m",
        "policy_id",
    }
    assert [m.value["tick"] for m in rec.messages] == list(range(30))
    assert len(first["sonar_m"]) == 16 and first["policy_id"] == "p-test"


async def test_absent_broker_costs_the_sink_nothing_and_the_queue_is_bounded(
    mosquitto: Any, mqtt_recorder: Any
) -> None:
    mosquitto.kill()
    settings = fast(mosquitto.url, queue_size=20)
    async with RobotLink(settings, "r1") as link:
        worst = 0.0
        for tick in range(200):
            t0 = time.perf_counter()
            link.telemetry_sink(record(tick))
            worst = max(worst, time.perf_counter() - t0)
            await asyncio.sleep(0)
        # Far below any network timeout; what is left is the GIL, which the link's
        # connect attempts (run in a worker thread) hold for a switch interval or two.
        assert worst < 0.05, f"sink took {worst * 1000:.2f} ms with no broker"
        assert link.stats.telemetry_dropped == 180
        assert not link.connected
        mosquitto.start()
        async with mqtt_recorder(settings, "nomad/r1/telemetry") as rec:
            assert await link.wait_connected(5)
            link.telemetry_sink(record(200))
            await rec.wait_for(lambda r: any(m.value["tick"] == 200 for m in r.messages))
        # The newest ticks were kept while the broker was away (the oldest dropped).
        assert link.stats.telemetry_sent == 21


async def test_broker_restart_resumes_telemetry_and_status(
    mosquitto: Any, mqtt_recorder: Any, mqtt_retained: Any
) -> None:
    settings = fast(mosquitto.url)
    async with RobotLink(settings, "r1") as link:
        assert await link.wait_connected(5)
        mosquitto.restart()
        async with mqtt_recorder(settings, "nomad/r1/telemetry") as rec:
            assert await link.wait_connected(5)
            for tick in range(5):
                link.telemetry_sink(record(tick))
            await rec.wait_for(lambda r: len(r.messages) == 5)
        assert link.stats.connections == 2
        assert await mqtt_retained(settings, "nomad/r1/status") == "online"


async def test_checkpoint_is_retained(mosquitto: Any, mqtt_retained: Any) -> None:
    settings = fast(mosquitto.url)
    async with RobotLink(settings, "r1") as link:
        link.publish_checkpoint(pack({"policy": 1}))
        link.publish_checkpoint(pack({"policy": 2}))  # the newer one wins
        assert await link.wait_connected(5)
        for _ in range(100):
            if link.stats.checkpoints_sent:
                break
            await asyncio.sleep(0.02)
    assert await mqtt_retained(settings, "nomad/r1/checkpoint") == {"policy": 2}


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("mqtt://user:pw@localhost", "not in the URL"),
        ("http://localhost", "mqtt:// or mqtts://"),
        ("mqtt://", "no host"),
        ("mqtt://localhost:99999", "bad port"),
    ],
)
def test_bad_urls_are_refused(url: str, match: str) -> None:
    with pytest.raises(MqttConfigError, match=match):
        MqttSettings(url)


def test_environment_overrides_config_credentials() -> None:
    s = MqttSettings.from_sources(
        "mqtt://h", username="cfg", password="cfgpw", env={"MQTT_PASSWORD": "envpw"}
    )
    assert (s.username, s.password) == ("cfg", "envpw")
    assert "envpw" not in repr(s)


async def test_acl_robot_speaks_only_for_itself(secure_mosquitto: Any, mqtt_recorder: Any) -> None:
    url = secure_mosquitto.url
    operator = fast(url, username="operator", password="op-secret")
    r1 = fast(url, username="r1", password="r1-secret")
    async with mqtt_recorder(operator) as rec, RobotLink(r1, "r1") as link:
        assert await link.wait_connected(5)
        link.telemetry_sink(record(1))
        async with r1.client() as raw:
            # A robot may not speak for another robot nor deploy to anyone.
            await raw.publish("nomad/r2/telemetry", pack({"tick": 99}), qos=1)
            await raw.publish("nomad/r2/status", pack("online"), qos=1)
            await raw.publish("nomad/r1/deploy", b"self-deploy", qos=1)
        async with operator.client() as op:
            await op.publish("nomad/r1/deploy", b"operator-deploy", qos=1)
            # Nor can the operator forge a robot's telemetry.
            await op.publish("nomad/r1/telemetry", pack({"tick": 77}), qos=1)
        await rec.wait_for(lambda r: len(r.on("nomad/r1/deploy")) >= 1)
        await rec.wait_for(lambda r: len(r.on("nomad/r1/telemetry")) >= 1)
        await asyncio.sleep(0.2)  # a denied message, had it passed, would be here by now
    assert [m.payload for m in rec.on("nomad/r1/deploy")] == [b"operator-deploy"]
    assert rec.on("nomad/r2/telemetry") == [] and rec.on("nomad/r2/status") == []
    assert [m.value["tick"] for m in rec.on("nomad/r1/telemetry")] == [1]


async def test_acl_refuses_anonymous_and_wrong_password(secure_mosquitto: Any) -> None:
    for settings in (
        fast(secure_mosquitto.url),
        fast(secure_mosquitto.url, username="r1", password="wrong"),
    ):
        with pytest.raises(aiomqtt.MqttError):
            async with settings.client():
                pass


async def test_robot_link_logs_in_with_environment_credentials(
    secure_mosquitto: Any, monkeypatch: pytest.MonkeyPatch, mqtt_retained: Any
) -> None:
    monkeypatch.setenv("MQTT_USERNAME", "r2")
    monkeypatch.setenv("MQTT_PASSWORD", "r2-secret")
    settings = MqttSettings.from_sources(secure_mosquitto.url)
    async with RobotLink(settings, "r2") as link:
        assert await link.wait_connected(5)
    viewer = fast(secure_mosquitto.url, username="viewer", password="v-secret")
    assert await mqtt_retained(viewer, "nomad/r2/status") == "offline"


async def test_mqtts_with_the_broker_ca(tls_mosquitto: Any, mqtt_retained: Any) -> None:
    url = f"mqtts://127.0.0.1:{tls_mosquitto.port}"
    settings = fast(url, ca_file=str(tls_mosquitto.tls_files["ca"]))
    async with RobotLink(settings, "r1") as link:
        assert await link.wait_connected(5)
        assert await mqtt_retained(settings, "nomad/r1/status") == "online"
    # Without the CA the broker's certificate is not trusted: no connection at all.
    with pytest.raises(aiomqtt.MqttError):
        async with fast(url).client():
            pass


async def test_the_shipped_broker_config_serves_robots_on_both_listeners(
    shipped_mosquitto: Any, mqtt_recorder: Any
) -> None:
    broker = shipped_mosquitto
    plain = fast(broker.url, username="operator", password="op-secret")
    tls = fast(
        f"mqtts://127.0.0.1:{broker.tls_port}",
        username="r1",
        password="r1-secret",
        ca_file=str(broker.tls_files["ca"]),
    )
    async with mqtt_recorder(plain, "nomad/#") as rec:
        async with RobotLink(tls, "r1") as link:
            assert await link.wait_connected(5)
            link.telemetry_sink(record(3))
            await rec.wait_for(lambda r: len(r.on("nomad/r1/telemetry")) == 1)
        with pytest.raises(aiomqtt.MqttError):  # anonymous is refused there too
            async with fast(broker.url).client():
                pass


ROBOT_PROCESS = """
import asyncio, sys
from controller.fleet.mqtt_link import MqttSettings, RobotLink

async def main():
    settings = MqttSettings.from_sources(sys.argv[1], ca_file=sys.argv[2])
    async with RobotLink(settings, "r2") as link:
        await link.wait_connected(5)
        print("up", flush=True)
        await asyncio.Event().wait()

asyncio.run(main())
"""


async def test_will_passes_the_acl_when_a_robot_process_is_killed(
    shipped_mosquitto: Any, mqtt_recorder: Any
) -> None:
    broker = shipped_mosquitto
    viewer = fast(broker.url, username="viewer", password="v-secret")
    env = {**os.environ, "MQTT_USERNAME": "r2", "MQTT_PASSWORD": "r2-secret"}
    url = f"mqtts://127.0.0.1:{broker.tls_port}"
    async with mqtt_recorder(viewer, "nomad/r2/status") as rec:
        proc = subprocess.Popen(
            [sys.executable, "-c", ROBOT_PROCESS, url, str(broker.tls_files["ca"])],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        try:
            assert proc.stdout is not None
            line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 10)
            assert line.strip() == b"up", proc.stderr.read() if proc.stderr else b""
            await rec.wait_for(lambda r: r.values("nomad/r2/status") == ["online"])
            proc.send_signal(signal.SIGKILL)
            await asyncio.to_thread(proc.wait, 5)
            await rec.wait_for(lambda r: r.values("nomad/r2/status")[-1:] == ["lost"])
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            for stream in (proc.stdout, proc.stderr):
                if stream:
                    stream.close()


async def test_the_shipped_broker_keeps_a_retained_message_through_a_crash(
    shipped_mosquitto: Any, mqtt_retained: Any
) -> None:
    # A robot's checkpoint, then the broker SIGKILLed (no chance to save on the way out):
    # the restarted broker must still hand it to a new subscriber.
    broker = shipped_mosquitto
    robot = fast(broker.url, username="r1", password="r1-secret")
    viewer = fast(broker.url, username="viewer", password="v-secret")
    db = broker.workdir / "persist" / "mosquitto.db"
    async with robot.client() as client:
        await client.publish("nomad/r1/checkpoint", pack({"seq": 41}), qos=1, retain=True)
        acked_ns = time.time_ns()
    # Promptly means within a couple of seconds; the default (every 30 minutes) never gets here.
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not (db.exists() and db.stat().st_mtime_ns >= acked_ns):
        await asyncio.sleep(0.05)
    broker.kill()
    broker.start()
    assert await mqtt_retained(viewer, "nomad/r1/checkpoint") == {"seq": 41}


async def test_acl_a_denied_subscription_is_granted_but_delivers_nothing(
    secure_mosquitto: Any,
) -> None:
    # What the shipped ACL does with a robot that subscribes to another robot's deploy
    # topic: the broker grants the subscription and never delivers on it.
    url = secure_mosquitto.url
    r1 = fast(url, username="r1", password="r1-secret")
    operator = fast(url, username="operator", password="op-secret")
    async with r1.client() as robot:
        granted = await robot.subscribe("nomad/r2/deploy", qos=1)
        async with operator.client() as op:
            await op.publish("nomad/r2/deploy", b"for r2 only", qos=1)
        delivered: list[bytes] = []

        async def drain() -> None:
            async for message in robot.messages:
                delivered.append(bytes(message.payload))  # type: ignore[arg-type]

        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(drain(), 0.5)
    # The SUBACK grants what was asked (a client cannot tell it was denied from it) ...
    assert [int(code.value) for code in granted] == [1]  # type: ignore[union-attr]
    # ... and the broker filters on delivery: nothing on the denied topic ever arrives.
    assert delivered == []


def test_a_flood_of_junk_answers_never_pushes_out_a_real_deployment_answer() -> None:
    link = RobotLink(MqttSettings("mqtt://127.0.0.1:1"), "r1")
    real = {"status": "rejected", "code": "busy", "version": None, "envelope_sha256": "real"}
    link.publish_result({"status": "rejected", "code": "malformed", "version": None})
    link.publish_result(real)
    for k in range(RESULTS_QUEUE * 3):
        link.publish_result({"status": "rejected", "code": "malformed", "n": k})
    pending = [unpack(payload) for payload, _junk in link._results]
    assert len(pending) == RESULTS_QUEUE  # bounded by dropping the oldest junk
    assert real in pending
