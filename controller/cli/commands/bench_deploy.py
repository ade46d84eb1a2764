"""``nomad-learn bench deploy``: how fast a signed deployment reaches the running loop.

A robot as ``nomad-learn run`` builds it (the twin, the real-time :class:`ControlLoop`,
the :class:`RobotLink` and the :class:`DeploymentManager`) receives ``--count`` signed
deployments from an operator client through a real Mosquitto. Each arrives at a random
phase of the tick (seeded), so the figures cover the whole period:

- activation latency: from the envelope's arrival on the robot to the tick boundary at
  which the new policy runs, in ticks (1 = the very next tick) and in milliseconds, and
  the part of it spent verifying (signature, policy file, shape) in a worker thread;
- round trip: the operator's whole ``deploy`` (connect, subscribe, publish, ``accepted``);
- the loop meanwhile: tick lateness p50 / p99 / max, overruns, missed ticks;
- telemetry: ticks published against ticks received by a subscriber;
- with ``--compare-ticks N``: the loop's lateness over N ticks without any MQTT link and
  over N ticks with telemetry every tick, side by side.

Without ``--mqtt`` a private Mosquitto is started on a free loopback port.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from controller.cli import arguments
from controller.cli.commands.deploy import deploy
from controller.fleet.deployment import DeploymentManager, PolicyShape
from controller.fleet.mqtt_link import MqttSettings, RobotLink
from controller.fleet.signing import (
    generate_keypair,
    load_private_key,
    load_trusted_keys,
    sign_policy,
)
from controller.names import Task
from controller.perception.model import default_perception
from controller.policy.file import PolicyFile, policy_from_bytes, policy_to_bytes
from controller.policy.greedy import GreedyPolicy
from controller.runtime.clock import RealClock
from controller.runtime.loop import ControlLoop, TickRecord
from controller.tasks import ACTIONS_DEG_S
from drivers.base import Pose
from drivers.errors import NomadLearnError
from sim.driver import SimDriver


class BenchDeployError(NomadLearnError):
    """The benchmark could not run (no broker, no policy)."""


def register(subparsers: Any) -> None:
    """Add ``bench deploy``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "deploy",
        help="deployment latency (arrival to running) over MQTT into the real-time loop",
    )
    parser.add_argument("--count", type=int, default=60, metavar="N", help="deployments (60)")
    parser.add_argument(
        "--policy",
        type=Path,
        metavar="FILE",
        help="policy to deploy (default: one built on the shipped perception model)",
    )
    parser.add_argument(
        "--mqtt", metavar="URL", help="broker to use (default: a private Mosquitto on loopback)"
    )
    parser.add_argument(
        "--period-s", type=float, default=0.3, metavar="S", help="tick period (0.3)"
    )
    parser.add_argument(
        "--compare-ticks",
        type=int,
        default=0,
        metavar="N",
        help="first run N ticks without MQTT and N with telemetry only, to compare the "
        "loop's lateness (0: skip)",
    )
    parser.add_argument(
        "--seed", type=arguments.seed, default=0, metavar="N", help="seed of arrival phases"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=handler)


def find_mosquitto() -> str | None:
    """The broker binary: $NOMAD_LEARN_MOSQUITTO, PATH, or Debian's /usr/sbin."""
    env = os.environ.get("NOMAD_LEARN_MOSQUITTO")
    if env:
        return env if os.access(env, os.X_OK) else None
    found = shutil.which("mosquitto")
    if found:
        return found
    return "/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else None


@contextlib.contextmanager
def private_broker() -> Iterator[str]:
    """A throwaway anonymous Mosquitto on 127.0.0.1; yields its URL."""
    binary = find_mosquitto()
    if binary is None:
        raise BenchDeployError(
            "bench deploy needs a broker: apt-get install mosquitto, or pass --mqtt URL"
        )
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    with tempfile.TemporaryDirectory(prefix="nomad-bench-") as tmp:
        conf = Path(tmp) / "mosquitto.conf"
        lines = [f"listener {port} 127.0.0.1", "allow_anonymous true", "persistence false"]
        if os.geteuid() == 0:
            import pwd

            lines.append(f"user {pwd.getpwuid(os.getuid()).pw_name}")
        conf.write_text("\n".join(lines) + "\n")
        proc = subprocess.Popen(
            [binary, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            deadline = time.monotonic() + 5
            while True:
                try:
                    with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                        break
                except OSError:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise BenchDeployError("the private Mosquitto did not start") from None
                    time.sleep(0.02)
            yield f"mqtt://127.0.0.1:{port}"
        finally:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=5)
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _default_policy() -> bytes:
    """A policy on the shipped perception that circles in every state (safe on open floor)."""

    actions = tuple(float(a) for a in ACTIONS_DEG_S)
    pf = PolicyFile.constant(
        default_perception(),
        Task.WALL_FOLLOWING,
        actions,
        int(np.argmax(actions)),
        provenance={"method": "bench-deploy"},
    )
    return policy_to_bytes(pf)


def _stats_ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    arr = np.asarray(values)
    return {
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
        "max": round(float(arr.max()), 3),
    }


@contextlib.asynccontextmanager
async def _telemetry_counter(settings: Any, topic: str) -> AsyncIterator[list[int]]:
    import aiomqtt

    seen: list[int] = []
    ready = asyncio.Event()

    async def run() -> None:
        async with settings.client() as client:
            await client.subscribe(topic, qos=0)
            ready.set()
            async for _ in client.messages:
                seen.append(1)

    task = asyncio.create_task(run())
    try:
        await asyncio.wait_for(ready.wait(), 5)
        yield seen
    except (aiomqtt.MqttError, TimeoutError) as exc:
        raise BenchDeployError(f"cannot subscribe to telemetry: {exc}") from exc
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task


async def lateness_with_and_without_telemetry(
    url: str, policy_bytes: bytes, *, ticks: int, period_s: float, seed: int
) -> dict[str, Any]:
    """Tick lateness of the same loop with no MQTT link, then with telemetry every tick."""

    pf = policy_from_bytes(policy_bytes)
    start = Pose(2.0, 3.0, math.pi)
    out: dict[str, Any] = {"ticks": ticks}
    for name in ("without_mqtt", "with_telemetry"):
        records: list[TickRecord] = []
        async with contextlib.AsyncExitStack() as stack:
            sinks: list[Any] = [records.append]
            if name == "with_telemetry":
                link = await stack.enter_async_context(RobotLink(MqttSettings(url), "bench"))
                if not await link.wait_connected(5):
                    raise BenchDeployError(f"cannot reach the broker at {url}")
                sinks.insert(0, link.telemetry_sink)
            driver = await stack.enter_async_context(SimDriver("training", seed=seed, start=start))
            loop = ControlLoop(
                driver,
                RealClock(),
                GreedyPolicy(pf),
                sinks=sinks,
                max_ticks=ticks,
                period_s=period_s,
            )
            stats = await loop.run()
        print(f"{name}: {stats.ticks} ticks", file=sys.stderr)
        out[name] = {
            "lateness_ms": _stats_ms([r.lateness_s * 1000 for r in records]),
            "overruns": stats.overruns,
            "missed_ticks": stats.missed_ticks,
        }
    return out


async def bench_deploy(
    url: str, policy_bytes: bytes, *, count: int, period_s: float, seed: int
) -> dict[str, Any]:
    """Run the benchmark against the broker at ``url``; returns the figures."""

    rng = np.random.default_rng(seed)
    pf = policy_from_bytes(policy_bytes)
    robot_id = "bench"
    with tempfile.TemporaryDirectory(prefix="nomad-bench-keys-") as tmp:
        private, public = generate_keypair(Path(tmp))
        key = load_private_key(private)
        trusted = load_trusted_keys([public])
    manager = DeploymentManager(robot_id, trusted, expected=PolicyShape.of(pf), health_ticks=1)
    settings = MqttSettings(url)
    records: list[TickRecord] = []
    round_trips_ms: list[float] = []
    outcomes: dict[str, int] = {}
    # Open floor of the training map: a circling policy never meets a wall there.
    start = Pose(2.0, 3.0, math.pi)
    async with (
        SimDriver("training", seed=seed, start=start) as driver,
        RobotLink(settings, robot_id, deployment=manager) as link,
        _telemetry_counter(settings, f"nomad/{robot_id}/telemetry") as telemetry,
    ):
        if not await link.wait_connected(5):
            raise BenchDeployError(f"the robot side cannot reach the broker at {url}")
        loop = ControlLoop(
            driver,
            RealClock(),
            GreedyPolicy(pf),
            sinks=[link.telemetry_sink, manager.sink, records.append],
            on_tick_start=[manager.on_tick_start],
            period_s=period_s,
        )
        manager.attach(loop)
        task = asyncio.create_task(loop.run())
        try:
            for i in range(count):
                # A random phase within the tick, so arrivals sample the whole period.
                await asyncio.sleep(float(rng.uniform(0.0, period_s)))
                envelope = sign_policy(key, robot_id=robot_id, version=i + 1, policy=policy_bytes)
                t0 = time.perf_counter()
                answer = await deploy(
                    settings, robot_id, envelope, timeout_s=10.0, wait_commit=False
                )
                round_trips_ms.append((time.perf_counter() - t0) * 1000)
                outcomes[answer["status"]] = outcomes.get(answer["status"], 0) + 1
                # Wait for the one-tick health window so the next one is not "busy".
                while manager.busy:
                    await asyncio.sleep(period_s / 10)
                print(f"deployment {i + 1}/{count}: {answer['status']}", file=sys.stderr)
        finally:
            loop.request_stop("benchmark over")
            stats = await task
        await asyncio.sleep(0.5)  # let the last telemetry arrive
        received = len(telemetry)
    lat = manager.latencies
    ticks = [x.ticks for x in lat]
    lateness_ms = [r.lateness_s * 1000 for r in records]
    return {
        "count": count,
        "period_s": period_s,
        "policy_bytes": len(policy_bytes),
        "policy_states": pf.n_states,
        "outcomes": outcomes,
        "activation_ticks": {
            # Whole ticks: the percentile is a tick count some deployment actually took.
            "p50": int(np.percentile(ticks, 50, method="higher")) if ticks else None,
            "p99": int(np.percentile(ticks, 99, method="higher")) if ticks else None,
            "max": max(ticks) if ticks else None,
            "within_2": sum(1 for t in ticks if t <= 2),
        },
        "activation_ms": _stats_ms([x.ms for x in lat]),
        "verify_ms": _stats_ms([x.verify_ms for x in lat]),
        "round_trip_ms": _stats_ms(round_trips_ms),
        "loop": {
            "ticks": stats.ticks,
            "overruns": stats.overruns,
            "missed_ticks": stats.missed_ticks,
            "lateness_ms": _stats_ms(lateness_ms),
        },
        "telemetry": {
            "published": link.stats.telemetry_sent,
            "dropped": link.stats.telemetry_dropped,
            "received": received,
        },
    }


def handler(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    if args.count < 1:
        raise BenchDeployError("--count must be at least 1")
    if not args.period_s > 0:
        raise BenchDeployError("--period-s must be positive")
    if args.policy is not None:
        try:
            policy_bytes = args.policy.read_bytes()
        except OSError as exc:
            raise BenchDeployError(f"cannot read {args.policy}: {exc.strerror}") from exc
    else:
        policy_bytes = _default_policy()
    if args.compare_ticks < 0:
        raise BenchDeployError("--compare-ticks must be >= 0")

    async def both(url: str) -> dict[str, Any]:
        result = await bench_deploy(
            url, policy_bytes, count=args.count, period_s=args.period_s, seed=args.seed
        )
        if args.compare_ticks:
            result["lateness_comparison"] = await lateness_with_and_without_telemetry(
                url,
                policy_bytes,
                ticks=args.compare_ticks,
                period_s=args.period_s,
                seed=args.seed,
            )
        return result

    if args.mqtt:
        result = asyncio.run(both(args.mqtt))
    else:
        with private_broker() as url:
            result = asyncio.run(both(url))
    if args.json:
        print(json.dumps(result))
    else:
        a, ms, rt, lp = (
            result["activation_ticks"],
            result["activation_ms"],
            result["round_trip_ms"],
            result["loop"],
        )
        print(
            f"{result['count']} deployments, {result['period_s'] * 1000:.0f} ms ticks: "
            f"active after p50 {a['p50']:.0f} / p99 {a['p99']:.0f} / max {a['max']} tick(s), "
            f"{a['within_2']}/{result['count']} within 2; arrival to running p50 {ms['p50']} "
            f"p99 {ms['p99']} ms; operator round trip p99 {rt['p99']} ms; loop lateness p99 "
            f"{lp['lateness_ms']['p99']} ms, {lp['overruns']} overruns, {lp['missed_ticks']} "
            f"missed; telemetry {result['telemetry']['received']}/{lp['ticks']} ticks received"
        )
        cmp = result.get("lateness_comparison")
        if cmp:
            print(
                f"lateness p99 over {cmp['ticks']} ticks: without MQTT "
                f"{cmp['without_mqtt']['lateness_ms']['p99']} ms, with telemetry every tick "
                f"{cmp['with_telemetry']['lateness_ms']['p99']} ms"
            )
    return 0
