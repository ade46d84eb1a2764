"""``nomad-learn monitor``: watch one robot live, or sample it for N seconds as JSON."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import time
from typing import Any

import aiomqtt
from rich.console import Console
from rich.live import Live

from controller.fleet.monitor_view import MonitorState, render
from controller.fleet.mqtt_link import MqttSettings, Topics, check_robot_id, unpack
from drivers.errors import NomadLearnError


class MonitorError(NomadLearnError):
    """The monitor could not reach the broker."""


def register(subparsers: Any) -> None:
    """Add ``monitor``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "monitor",
        help="live view of a robot: status, tick rate, stage, reward, policy, deployments",
        description=(
            "Subscribe to nomad/<robot-id>/# and show it live (Ctrl-C to quit). With "
            "--seconds N or --once it prints one JSON summary instead. Broker credentials "
            "come from MQTT_USERNAME / MQTT_PASSWORD."
        ),
    )
    parser.add_argument("--robot-id", required=True, metavar="ID", help="the robot to watch")
    parser.add_argument(
        "--mqtt", required=True, metavar="URL", help="mqtt://host[:port] or mqtts://"
    )
    parser.add_argument(
        "--seconds",
        type=float,
        default=None,
        metavar="N",
        help="sample for N seconds, then print the summary and exit",
    )
    parser.add_argument(
        "--once",
        action="store_true",
        help="wait for the first telemetry message, print the summary, exit",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="--once: give up after S seconds without telemetry (default 10)",
    )
    parser.add_argument("--tls-ca", metavar="FILE", help="CA of the broker certificate (mqtts)")
    parser.add_argument("--tls-cert", metavar="FILE", help="client certificate (mqtts)")
    parser.add_argument("--tls-key", metavar="FILE", help="client certificate key (mqtts)")
    parser.set_defaults(func=handler)


def _decode(topic: str, topics: Topics, payload: Any) -> Any:
    if not isinstance(payload, bytes | bytearray):
        return None
    if topic == topics.checkpoint:
        return bytes(payload)  # a policy file: its size is what the view shows
    try:
        return unpack(bytes(payload))
    except Exception:
        return None


async def watch(
    settings: MqttSettings,
    state: MonitorState,
    *,
    until: Any,
    on_update: Any = None,
) -> None:
    """Feed ``state`` from the broker until ``until(state)`` is true or the task is cancelled.

    Reconnects with a short pause when the broker goes away.

    Raises:
        MonitorError: the first connection fails (bad URL, credentials, no broker).
    """
    topics = Topics(state.robot_id)
    first = True
    while True:
        try:
            async with settings.client() as client:
                first = False
                await client.subscribe(f"{topics.base}/#", qos=1)
                async for message in client.messages:
                    topic = str(message.topic)
                    state.on_message(topic, _decode(topic, topics, message.payload))
                    if on_update is not None:
                        on_update()
                    if until(state):
                        return
        except aiomqtt.MqttError as exc:
            if first:
                raise MonitorError(f"cannot reach the broker at {settings.url}: {exc}") from exc
            await asyncio.sleep(1.0)


async def _sample(settings: MqttSettings, state: MonitorState, args: argparse.Namespace) -> None:
    if args.once:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(
                watch(settings, state, until=lambda s: s.telemetry_count >= 1), args.timeout
            )
        return
    deadline = time.monotonic() + float(args.seconds)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(
            watch(settings, state, until=lambda s: False), max(0.0, deadline - time.monotonic())
        )


async def _live(settings: MqttSettings, state: MonitorState) -> None:
    console = Console()
    with Live(render(state), console=console, refresh_per_second=4) as live:
        refresh = asyncio.create_task(_refresh(live, state))
        try:
            await watch(settings, state, until=lambda s: False)
        finally:
            refresh.cancel()


async def _refresh(live: Live, state: MonitorState) -> None:
    while True:
        live.update(render(state))
        await asyncio.sleep(0.25)


def handler(args: argparse.Namespace) -> int:
    """Run the live view or the sampling mode."""
    robot_id = check_robot_id(args.robot_id)
    settings = MqttSettings.from_sources(
        args.mqtt, ca_file=args.tls_ca, cert_file=args.tls_cert, key_file=args.tls_key
    )
    state = MonitorState(robot_id)
    if args.seconds is None and not args.once:
        asyncio.run(_live(settings, state))
        return 0
    asyncio.run(_sample(settings, state, args))
    summary = state.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        Console(file=sys.stdout).print(render(state))
    if args.once and state.telemetry_count == 0:
        print(f"no telemetry from {robot_id} within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0
