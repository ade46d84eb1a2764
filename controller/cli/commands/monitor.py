"""``nomad-learn monitor``: watch one robot or the whole fleet live, or sample for N seconds.

With ``--robot-id`` it follows ``nomad/<id>/#``; without, every robot on the broker
(``nomad/+/status``, ``telemetry``, ``deploy/result``), one row a robot.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import aiomqtt
from rich.console import Console
from rich.live import Live

from controller.cli.commands import SUMMARIES
from controller.fleet.fleet_view import FLEET_TOPICS, FleetState, render_fleet
from controller.fleet.monitor_view import MonitorState, render
from controller.fleet.mqtt_link import MqttSettings, check_robot_id, unpack
from drivers.errors import NomadLearnError


class MonitorError(NomadLearnError):
    """The monitor could not reach the broker."""


def register(subparsers: Any) -> None:
    """Add ``monitor``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "monitor",
        help=SUMMARIES["monitor"],
        description=(
            "Subscribe to nomad/<robot-id>/# (or, without --robot-id, every robot's status, "
            "telemetry and deployment results) and show it live (Ctrl-C to quit). With "
            "--seconds N or --once it prints one summary instead. Broker credentials come "
            "from MQTT_USERNAME / MQTT_PASSWORD."
        ),
    )
    parser.add_argument(
        "--robot-id", default=None, metavar="ID", help="the robot to watch (default: every robot)"
    )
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


class Folding(Protocol):
    """A view's state: it folds each decoded message in."""

    def on_message(self, topic: str, value: Any) -> None:
        """Fold one message (``value`` None: undecodable)."""
        ...


def _decode(topic: str, payload: Any) -> Any:
    if not isinstance(payload, bytes | bytearray):
        return None
    if topic.endswith("/checkpoint"):
        return bytes(payload)  # a policy file: its size is what the view shows
    try:
        return unpack(bytes(payload))
    except Exception:
        return None


def subscriptions(robot_id: str | None) -> tuple[str, ...]:
    """What the monitor subscribes to: one robot's every topic, or the fleet's."""
    return FLEET_TOPICS if robot_id is None else (f"nomad/{robot_id}/#",)


async def watch(
    settings: MqttSettings,
    state: Folding,
    *,
    topics: Sequence[str],
    until: Callable[[Any], bool],
    on_update: Any = None,
) -> None:
    """Feed ``state`` from the broker until ``until(state)`` is true or the task is cancelled.

    Reconnects with a short pause when the broker goes away.

    Raises:
        MonitorError: the first connection fails (bad URL, credentials, no broker).
    """
    first = True
    while True:
        try:
            async with settings.client() as client:
                first = False
                for topic_filter in topics:
                    await client.subscribe(topic_filter, qos=1)
                async for message in client.messages:
                    topic = str(message.topic)
                    state.on_message(topic, _decode(topic, message.payload))
                    if on_update is not None:
                        on_update()
                    if until(state):
                        return
        except aiomqtt.MqttError as exc:
            if first:
                raise MonitorError(f"cannot reach the broker at {settings.url}: {exc}") from exc
            await asyncio.sleep(1.0)


def _seen_telemetry(state: Any) -> bool:
    if isinstance(state, FleetState):
        return any(row.telemetry_count for row in state.robots.values())
    return bool(state.telemetry_count >= 1)


async def _sample(
    settings: MqttSettings, state: Folding, topics: Sequence[str], args: argparse.Namespace
) -> None:
    if args.once:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(
                watch(settings, state, topics=topics, until=_seen_telemetry), args.timeout
            )
        return
    deadline = time.monotonic() + float(args.seconds)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(
            watch(settings, state, topics=topics, until=lambda s: False),
            max(0.0, deadline - time.monotonic()),
        )


async def _live(
    settings: MqttSettings, state: Folding, topics: Sequence[str], draw: Callable[[], Any]
) -> None:
    console = Console()
    with Live(draw(), console=console, refresh_per_second=4) as live:
        refresh = asyncio.create_task(_refresh(live, draw))
        try:
            await watch(settings, state, topics=topics, until=lambda s: False)
        finally:
            refresh.cancel()


async def _refresh(live: Live, draw: Callable[[], Any]) -> None:
    while True:
        live.update(draw())
        await asyncio.sleep(0.25)


def handler(args: argparse.Namespace) -> int:
    """Run the live view or the sampling mode."""
    robot_id = None if args.robot_id is None else check_robot_id(args.robot_id)
    settings = MqttSettings.from_sources(
        args.mqtt, ca_file=args.tls_ca, cert_file=args.tls_cert, key_file=args.tls_key
    )
    topics = subscriptions(robot_id)
    if robot_id is None:
        return _fleet(settings, topics, args)
    state = MonitorState(robot_id)
    if args.seconds is None and not args.once:
        asyncio.run(_live(settings, state, topics, lambda: render(state)))
        return 0
    asyncio.run(_sample(settings, state, topics, args))
    summary = state.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        Console(file=sys.stdout).print(render(state))
    if args.once and state.telemetry_count == 0:
        print(f"no telemetry from {robot_id} within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0


def _fleet(settings: MqttSettings, topics: Sequence[str], args: argparse.Namespace) -> int:
    """Every robot on the broker: live, or sampled into one table (``--json``: as JSON)."""
    state = FleetState()
    if args.seconds is None and not args.once:
        asyncio.run(_live(settings, state, topics, lambda: render_fleet(state)))
        return 0
    asyncio.run(_sample(settings, state, topics, args))
    if args.json:
        print(json.dumps({"robots": state.rows()}))
    else:
        Console(file=sys.stdout).print(render_fleet(state))
    if args.once and not _seen_telemetry(state):
        print(f"no telemetry from any robot within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0
