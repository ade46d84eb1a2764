"""``nomad-learn deploy``: sign a policy, send it to one robot, report its answer."""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import aiomqtt

from controller.cli.commands import SUMMARIES
from controller.fleet.mqtt_link import (
    STATUS_LOST,
    STATUS_OFFLINE,
    MqttSettings,
    Topics,
    check_robot_id,
    pack,
    unpack,
)
from controller.fleet.signing import load_private_key, sign_policy
from controller.policy.file import PolicyFileError, policy_from_bytes
from drivers.errors import NomadLearnError

# Exit codes: 0 accepted (or committed with --wait-commit), 1 refused by the robot
# (rejected, rolled back), 2 anything else (no answer, bad input) via NomadLearnError.
EXIT_REFUSED = 1
FINAL_STATUSES = ("committed", "rolled_back", "rejected")


class DeployError(NomadLearnError):
    """The deployment could not be delivered or got no answer."""


def register(subparsers: Any) -> None:
    """Add ``deploy``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "deploy",
        help=SUMMARIES["deploy"],
        description=(
            "Sign FILE with the operator key and publish it on nomad/<robot-id>/deploy. "
            "Exit 0 when the robot runs it (accepted; with --wait-commit: committed after "
            "its health window), 1 when it refuses or rolls back, 2 when nothing answers. "
            "Broker credentials come from MQTT_USERNAME / MQTT_PASSWORD."
        ),
    )
    parser.add_argument(
        "--policy", required=True, type=Path, metavar="FILE", help="policy file to deploy"
    )
    parser.add_argument("--robot-id", required=True, metavar="ID", help="the robot to run it")
    parser.add_argument(
        "--mqtt", required=True, metavar="URL", help="mqtt://host[:port] or mqtts://"
    )
    parser.add_argument("--key", required=True, type=Path, metavar="KEY", help="DIR/deploy.key")
    parser.add_argument(
        "--version",
        type=int,
        default=None,
        metavar="N",
        help="deployment version; must be newer than the robot's (default: Unix time)",
    )
    parser.add_argument(
        "--rollback", action="store_true", help="allow a version older than the robot's"
    )
    parser.add_argument(
        "--wait-commit",
        action="store_true",
        help="wait for the health window: exit 0 only when committed",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds to wait for each answer (default 10)",
    )
    parser.add_argument("--tls-ca", metavar="FILE", help="CA of the broker certificate (mqtts)")
    parser.add_argument("--tls-cert", metavar="FILE", help="client certificate (mqtts)")
    parser.add_argument("--tls-key", metavar="FILE", help="client certificate key (mqtts)")
    parser.add_argument("--json", action="store_true", help="print the final answer as JSON")
    parser.set_defaults(func=handler)


def _check_policy(data: bytes, path: Path) -> str | None:
    """Refuse a file that is not a policy before it goes anywhere; return its id."""

    try:
        pf = policy_from_bytes(data)
    except PolicyFileError as exc:
        raise DeployError(f"{path} is not a valid policy file: {exc}") from exc
    return str(pf.policy_id)


async def deploy(
    settings: MqttSettings,
    robot_id: str,
    envelope: bytes,
    *,
    timeout_s: float,
    wait_commit: bool,
    log: Any = None,
) -> dict[str, Any]:
    """Publish ``envelope`` and return the robot's final answer for it.

    Answers are matched by the sha256 of the envelope, which the robot echoes even when it
    cannot trust a single byte of it (garbage, wrong key).

    Raises:
        DeployError: no broker, the robot is not online, or no answer within the timeout.
    """
    topics = Topics(robot_id)
    digest = hashlib.sha256(envelope).hexdigest()
    answers: list[dict[str, Any]] = []
    sent_at = time.monotonic()
    try:
        async with settings.client(identifier=f"nomad-deploy-{digest[:12]}") as client:
            await client.subscribe(topics.deploy_result, qos=1)
            await client.subscribe(topics.status, qos=1)
            await client.publish(topics.deploy, envelope, qos=1)
            sent_at = time.monotonic()
            deadline = sent_at + timeout_s
            messages = aiter(client.messages)
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                try:
                    message = await asyncio.wait_for(anext(messages), remaining)
                except TimeoutError:
                    break
                payload = message.payload
                try:
                    value = unpack(bytes(payload)) if isinstance(payload, bytes) else None
                except Exception:
                    continue
                if message.topic.matches(topics.status):
                    if value in (STATUS_LOST, STATUS_OFFLINE):
                        raise DeployError(
                            f"robot {robot_id} is {value} (its status on the broker); "
                            "the deployment was not delivered"
                        )
                    continue
                if not isinstance(value, dict) or value.get("envelope_sha256") != digest:
                    continue
                value["elapsed_s"] = round(time.monotonic() - sent_at, 4)
                answers.append(value)
                if log is not None:
                    log(f"{robot_id}: {value.get('status')}: {value.get('reason')}")
                status = value.get("status")
                if status in FINAL_STATUSES or (status == "accepted" and not wait_commit):
                    return value
                # Accepted and waiting for the health window: as long as the robot says
                # the window lasts, plus the timeout.
                window_s = value.get("health_window_s")
                window_s = float(window_s) if isinstance(window_s, int | float) else 0.0
                deadline = time.monotonic() + window_s + timeout_s
    except aiomqtt.MqttError as exc:
        raise DeployError(f"cannot reach the broker at {settings.url}: {exc}") from exc
    what = "outcome of the health window" if answers else "answer"
    raise DeployError(
        f"no {what} from robot {robot_id} within {timeout_s:g} s "
        "(is it running with --mqtt and --trust, and online?)"
    )


def handler(args: argparse.Namespace) -> int:
    """Sign, publish, wait, and turn the robot's answer into an exit code."""
    robot_id = check_robot_id(args.robot_id)
    settings = MqttSettings.from_sources(
        args.mqtt, ca_file=args.tls_ca, cert_file=args.tls_cert, key_file=args.tls_key
    )
    try:
        data = args.policy.read_bytes()
    except OSError as exc:
        raise DeployError(f"cannot read policy {args.policy}: {exc.strerror}") from exc
    policy_id = _check_policy(data, args.policy)
    key = load_private_key(args.key)
    version = args.version if args.version is not None else int(time.time())
    envelope = sign_policy(
        key, robot_id=robot_id, version=version, policy=data, rollback=args.rollback
    )
    print(
        f"deploying policy {policy_id} as version {version} to {robot_id} via {settings.url}",
        file=sys.stderr,
    )
    answer = asyncio.run(
        deploy(
            settings,
            robot_id,
            envelope,
            timeout_s=args.timeout,
            wait_commit=args.wait_commit,
            log=lambda line: print(line, file=sys.stderr),
        )
    )
    if args.json:
        print(json.dumps({"robot_id": robot_id, "policy_id": policy_id, **answer}))
    status = answer.get("status")
    ok = status == "committed" or (status == "accepted" and not args.wait_commit)
    return 0 if ok else EXIT_REFUSED


__all__ = ["DeployError", "deploy", "pack", "register"]
