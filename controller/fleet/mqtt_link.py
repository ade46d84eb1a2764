"""The robot's MQTT link: status, telemetry, checkpoints and deployments.

:class:`RobotLink` is an async context manager that keeps a connection to the broker in a
background task. The control loop talks to it only through non-blocking calls
(:meth:`RobotLink.telemetry_sink`, :meth:`RobotLink.publish_checkpoint`) that put
msgpack bytes in bounded buffers; a slow or absent broker therefore costs the loop
nothing but dropped telemetry, which is counted.

Reconnection is a loop around ``async with aiomqtt.Client(...)``: every connection
publishes ``online`` (retained; the Will says ``lost``), re-subscribes to ``deploy``,
and flushes what was buffered while it was away. A clean exit publishes ``offline``.

Topics (``nomad/<robot-id>/...``): ``status`` (retained), ``telemetry`` (QoS 0),
``checkpoint`` (QoS 1, retained), ``deploy`` (QoS 1, in), ``deploy/result`` (QoS 1, out).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import re
import ssl
import uuid
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Self
from urllib.parse import urlsplit

import aiomqtt
import msgpack

from controller.fleet.deployment import DeploymentManager
from drivers.errors import NomadLearnError

log = logging.getLogger(__name__)

STATUS_ONLINE = "online"
STATUS_OFFLINE = "offline"
STATUS_LOST = "lost"
# MQTT topic levels may not contain wildcards or separators; a robot id becomes one level
# and the broker's ACL matches it against the username, so keep it plain.
ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


#: Deployments a robot holds received and not yet checked (each is up to the broker's
#: message size limit); a burst beyond it answers the oldest "busy" without reading it.
DEPLOY_INBOX = 16
#: The MQTT client's own bound on messages received and not yet taken in.
INCOMING_QUEUE = 1024
#: Deployment results held for publishing before answers to junk are dropped.
RESULTS_QUEUE = 256
#: Refusals of a payload that is no deployment (junk): their answers may be dropped.
UNSIGNED_CODES = frozenset({"malformed", "bad-signature"})


class MqttConfigError(NomadLearnError):
    """The MQTT settings are unusable (bad URL, credentials on the command line, ...)."""


def check_robot_id(robot_id: str) -> str:
    """Return ``robot_id`` if it can be one topic level, else raise MqttConfigError."""
    if not ROBOT_ID_RE.match(robot_id):
        raise MqttConfigError(
            f"robot id {robot_id!r} must be 1-64 letters, digits, '.', '_' or '-' "
            "(it is a topic level and the robot's broker username)"
        )
    return robot_id


@dataclass(frozen=True, slots=True)
class Topics:
    """The topics of one robot."""

    robot_id: str

    @property
    def base(self) -> str:
        """``nomad/<robot-id>``."""
        return f"nomad/{self.robot_id}"

    @property
    def status(self) -> str:
        """Retained online / offline / lost."""
        return f"{self.base}/status"

    @property
    def telemetry(self) -> str:
        """One message per tick, QoS 0."""
        return f"{self.base}/telemetry"

    @property
    def checkpoint(self) -> str:
        """The learner's latest policy file, retained."""
        return f"{self.base}/checkpoint"

    @property
    def deploy(self) -> str:
        """Signed envelopes from the operator."""
        return f"{self.base}/deploy"

    @property
    def deploy_result(self) -> str:
        """The robot's answers to deployments."""
        return f"{self.base}/deploy/result"


@dataclass(frozen=True, slots=True)
class MqttSettings:
    """Where the broker is and how to log in.

    Attributes:
        url: ``mqtt://host[:port]`` or ``mqtts://host[:port]`` (TLS). No credentials.
        username: broker user (a robot logs in as its robot id under the shipped ACL).
        password: broker password; from the config file or ``MQTT_PASSWORD``.
        ca_file: CA bundle that signed the broker's certificate (TLS; system CAs if None).
        cert_file: client certificate (TLS client authentication, optional).
        key_file: client certificate's key.
        keepalive_s: MQTT keepalive; the broker declares the robot lost after 1.5 times
            this without traffic when the network (not the process) dies.
        queue_size: telemetry messages buffered while the broker is slow or away.
        max_backoff_s: longest wait between reconnection attempts.
    """

    url: str
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    keepalive_s: int = 10
    queue_size: int = 1000
    max_backoff_s: float = 5.0

    def __post_init__(self) -> None:
        parts = urlsplit(self.url)
        if parts.scheme not in ("mqtt", "mqtts"):
            raise MqttConfigError(f"MQTT URL {self.url!r} must start with mqtt:// or mqtts://")
        if parts.username is not None or parts.password is not None:
            raise MqttConfigError(
                "put MQTT credentials in the config file ([mqtt] username/password) or in "
                "MQTT_USERNAME/MQTT_PASSWORD, not in the URL (command lines are visible to "
                "every user of the machine)"
            )
        if not parts.hostname:
            raise MqttConfigError(f"MQTT URL {self.url!r} names no host")
        try:
            _ = parts.port
        except ValueError as exc:
            raise MqttConfigError(f"MQTT URL {self.url!r} has a bad port") from exc
        if parts.path not in ("", "/"):
            raise MqttConfigError(f"MQTT URL {self.url!r} must not have a path")
        if self.queue_size < 1:
            raise MqttConfigError("mqtt queue_size must be at least 1")
        if (self.cert_file is None) != (self.key_file is None):
            raise MqttConfigError("TLS client authentication needs both cert and key")
        if (self.ca_file or self.cert_file) and not self.tls:
            raise MqttConfigError("TLS files are set but the URL is mqtt://; use mqtts://")

    @classmethod
    def from_sources(
        cls,
        url: str,
        *,
        username: str | None = None,
        password: str | None = None,
        ca_file: str | None = None,
        cert_file: str | None = None,
        key_file: str | None = None,
        env: Mapping[str, str] | None = None,
        **kwargs: Any,
    ) -> MqttSettings:
        """Build settings from a config file's values, the environment overriding them.

        ``MQTT_USERNAME`` and ``MQTT_PASSWORD`` win over ``username``/``password``.
        """
        env = os.environ if env is None else env
        return cls(
            url=url,
            username=env.get("MQTT_USERNAME") or username,
            password=env.get("MQTT_PASSWORD") or password,
            ca_file=ca_file,
            cert_file=cert_file,
            key_file=key_file,
            **kwargs,
        )

    @property
    def tls(self) -> bool:
        """True for ``mqtts://``."""
        return urlsplit(self.url).scheme == "mqtts"

    @property
    def host(self) -> str:
        """The broker's host name."""
        return urlsplit(self.url).hostname or ""

    @property
    def port(self) -> int:
        """The broker's port (1883, or 8883 with TLS, unless the URL gives one)."""
        return urlsplit(self.url).port or (8883 if self.tls else 1883)

    def client(
        self,
        *,
        identifier: str | None = None,
        will: aiomqtt.Will | None = None,
        max_incoming: int | None = None,
    ) -> aiomqtt.Client:
        """A new, unconnected aiomqtt client for these settings (call in a running loop).

        Args:
            identifier: MQTT client id (random if None).
            will: the Will the broker publishes if the connection dies.
            max_incoming: bound of the queue of received messages (None: unbounded).
        """
        tls_params = None
        if self.tls:
            tls_params = aiomqtt.TLSParameters(
                ca_certs=self.ca_file,
                certfile=self.cert_file,
                keyfile=self.key_file,
                cert_reqs=ssl.CERT_REQUIRED,
            )
        return aiomqtt.Client(
            self.host,
            self.port,
            username=self.username,
            password=self.password,
            identifier=identifier,
            will=will,
            keepalive=self.keepalive_s,
            tls_params=tls_params,
            timeout=5.0,
            max_queued_incoming_messages=max_incoming,
        )


def pack(value: Any) -> bytes:
    """msgpack with binary type, as every payload on the wire."""
    return bytes(msgpack.packb(value, use_bin_type=True))


def unpack(data: bytes) -> Any:
    """Decode a payload from the wire (raises on garbage)."""
    return msgpack.unpackb(data, raw=False)


def telemetry_payload(
    record: Any,
    *,
    dropped: int = 0,
    task: str | None = None,
    policy_version: int | None = None,
) -> dict[str, Any]:
    """The telemetry map for one tick (the loop's ``TickRecord`` or anything shaped so).

    ``task`` and ``policy_version`` (the deployed version running, 0 for the file the
    robot started with) say what the robot is doing, for a fleet view that joins late.
    """
    sonar = getattr(record, "sonar_m", None)
    return {
        "tick": int(record.tick),
        "robot_time_s": float(record.robot_time_s),
        "state": None if record.state is None else int(record.state),
        "action_deg_s": None if record.action_deg_s is None else float(record.action_deg_s),
        "reward": None if record.reward is None else float(record.reward),
        "stage": None if record.stage is None else str(record.stage),
        "sonar_m": [] if sonar is None else [round(float(v), 4) for v in sonar],
        "bumped": bool(getattr(record, "bumped", False)),
        "policy_id": getattr(record, "policy_id", None),
        "lateness_s": float(getattr(record, "lateness_s", 0.0)),
        "events": [str(e) for e in getattr(record, "events", ())],
        "dropped": dropped,
        "task": task,
        "policy_version": policy_version,
    }


@dataclass
class LinkStats:
    """Counters a test, the monitor or a log line can read."""

    connections: int = 0
    connected: bool = False
    telemetry_enqueued: int = 0
    telemetry_sent: int = 0
    telemetry_dropped: int = 0
    sink_errors: int = 0
    checkpoints_sent: int = 0
    results_sent: int = 0
    deploy_messages: int = 0


class RobotLink:
    """A robot's connection to the broker, run in the background.

    Args:
        settings: broker URL and credentials.
        robot_id: this robot's id (topic level ``nomad/<robot-id>``).
        deployment: receives ``deploy`` payloads and publishes its results through
            this link; None for a robot that accepts no deployments.
        task: the task the robot drives, carried in its telemetry.

    Use as ``async with RobotLink(...) as link:``; pass ``link.telemetry_sink`` to the
    control loop's sinks.
    """

    def __init__(
        self,
        settings: MqttSettings,
        robot_id: str,
        *,
        deployment: DeploymentManager | None = None,
        task: str | None = None,
    ) -> None:
        self.settings = settings
        self.task = task
        self.robot_id = check_robot_id(robot_id)
        self.topics = Topics(robot_id)
        self.deployment = deployment
        self.stats = LinkStats()
        self._telemetry: deque[bytes] = deque()
        # Deployment results not yet published: (payload, junk whose answer may be dropped).
        self._results: deque[tuple[bytes, bool]] = deque()
        # Deployments received and not yet checked (see _receive).
        self._inbox: deque[bytes] = deque()
        self._inbox_wake = asyncio.Event()
        self._checkpoint: bytes | None = None
        self._wake = asyncio.Event()
        self._stopping = asyncio.Event()
        self._connected_event = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        # A fresh client id per process: two processes claiming one robot id must not
        # keep kicking each other off the broker (session takeover).
        self._identifier = f"nomad-{robot_id}-{uuid.uuid4().hex[:8]}"
        if deployment is not None:
            deployment.set_result_publisher(self.publish_result)

    # -- the loop side: synchronous, never blocks, never raises ---------------------------

    def telemetry_sink(self, record: Any) -> None:
        """Queue one tick's telemetry; drops the oldest when the buffer is full."""
        try:
            deployment = self.deployment
            payload = pack(
                telemetry_payload(
                    record,
                    dropped=self.stats.telemetry_dropped,
                    task=self.task,
                    policy_version=None if deployment is None else deployment.current_version,
                )
            )
        except Exception:  # a sink must never take the loop down
            self.stats.sink_errors += 1
            log.exception("telemetry record could not be encoded")
            return
        if len(self._telemetry) >= self.settings.queue_size:
            self._telemetry.popleft()
            self.stats.telemetry_dropped += 1
        self._telemetry.append(payload)
        self.stats.telemetry_enqueued += 1
        self._wake.set()

    def publish_checkpoint(self, policy_bytes: bytes) -> None:
        """Publish a policy file retained on ``checkpoint``; a newer one replaces it unsent."""
        self._checkpoint = bytes(policy_bytes)
        self._wake.set()

    def publish_result(self, result: Mapping[str, Any]) -> None:
        """Queue a deployment result for ``deploy/result`` (QoS 1).

        The queue is bounded by dropping, when it is full, the oldest answer to a payload
        that is not a deployment at all (malformed, or signed by no trusted key): a flood of
        junk must not push out an answer an operator waits for, which is never dropped.
        """
        if len(self._results) >= RESULTS_QUEUE:
            # Not the first: it may be on its way to the broker (see _flush).
            for k in range(1, len(self._results)):
                if self._results[k][1]:
                    del self._results[k]
                    break
        junk = result.get("code") in UNSIGNED_CODES
        self._results.append((pack(dict(result)), junk))
        self._wake.set()

    @property
    def connected(self) -> bool:
        """True while a broker session is up."""
        return self.stats.connected

    async def wait_connected(self, timeout_s: float) -> bool:
        """Wait until a session is up; False on timeout."""
        try:
            await asyncio.wait_for(self._connected_event.wait(), timeout_s)
        except TimeoutError:
            return False
        return True

    # -- lifecycle --------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        self._task = asyncio.create_task(self._run(), name=f"mqtt-link-{self.robot_id}")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stopping.set()
        self._wake.set()
        if self._task is None:
            return
        try:
            # Long enough to publish "offline" and flush, short enough not to hang a stop.
            await asyncio.wait_for(asyncio.shield(self._task), timeout=3.0)
        except TimeoutError:
            log.warning("MQTT link did not close in time; dropping the connection")
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        except Exception:
            log.exception("MQTT link ended with an error")

    async def _run(self) -> None:
        backoff_s = 0.2
        failures = 0
        while not self._stopping.is_set():
            try:
                await self._session()
                backoff_s = 0.2
                failures = 0
            except aiomqtt.MqttError as exc:
                failures += 1
                # One warning per outage, not one per attempt.
                level = logging.WARNING if failures == 1 else logging.DEBUG
                log.log(level, "MQTT broker %s unavailable (%s); retrying", self.settings.url, exc)
            except Exception:
                # Anything else is a fault in this process, not the network's; the robot
                # still needs its link, so say so loudly and start a new session.
                failures += 1
                log.exception("MQTT session failed; starting a new one")
            finally:
                self.stats.connected = False
                self._connected_event.clear()
            if self._stopping.is_set():
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stopping.wait(), timeout=backoff_s)
            backoff_s = min(backoff_s * 2, self.settings.max_backoff_s)

    async def _session(self) -> None:
        will = aiomqtt.Will(self.topics.status, pack(STATUS_LOST), qos=1, retain=True)
        # The client's queue only has to hold what one read of the socket brings in a
        # burst (_receive empties it into the inbox at once): a read holds many small
        # messages but few large ones, so this bound costs little memory, and a burst
        # of small ones is taken in whole rather than dropped unanswered.
        client = self.settings.client(
            identifier=self._identifier, will=will, max_incoming=INCOMING_QUEUE
        )
        async with client:
            await client.publish(self.topics.status, pack(STATUS_ONLINE), qos=1, retain=True)
            if self.deployment is not None:
                await client.subscribe(self.topics.deploy, qos=1)
            self.stats.connections += 1
            self.stats.connected = True
            self._connected_event.set()
            log.info("MQTT connected to %s as %s", self.settings.url, self.robot_id)
            tasks = [
                asyncio.create_task(self._receive(client)),
                asyncio.create_task(self._check_deployments()),
                asyncio.create_task(self._send(client, self.stats.connections)),
                asyncio.create_task(self._stopping.wait()),
            ]
            try:
                done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for task in tasks:
                    task.cancel()
                # Bounded: on Python 3.11 a cancellation that lands as an aiomqtt call
                # completes can be swallowed by asyncio.wait_for; the send loop then ends
                # on its own at the stop flag, and nothing here waits on it for ever.
                await asyncio.wait(tasks, timeout=1.0)
            for task in done:
                if not task.cancelled() and task.exception() is not None:
                    raise task.exception()  # type: ignore[misc]
            # Clean exit: flush what is queued, then say goodbye so the Will is not sent.
            with contextlib.suppress(aiomqtt.MqttError, TimeoutError):
                await asyncio.wait_for(self._flush(client), timeout=1.5)
            with contextlib.suppress(aiomqtt.MqttError):
                await client.publish(
                    self.topics.status, pack(STATUS_OFFLINE), qos=1, retain=True, timeout=1.0
                )

    async def _receive(self, client: aiomqtt.Client) -> None:
        # Iterating the messages also detects a lost connection: it raises MqttError.
        # Messages are taken in as fast as they come and checked one by one elsewhere
        # (_check_deployments): awaiting a check here would let the client's own bounded
        # queue overflow in a burst and drop deployments unanswered. The inbox keeps the
        # newest DEPLOY_INBOX; an older one pushed out is answered "busy" unread.
        async for message in client.messages:
            if not message.topic.matches(self.topics.deploy) or self.deployment is None:
                continue
            self.stats.deploy_messages += 1
            payload = message.payload
            data = bytes(payload) if isinstance(payload, bytes | bytearray) else b""
            if len(self._inbox) >= DEPLOY_INBOX:
                self.deployment.refuse_unread(
                    self._inbox.popleft(),
                    f"more than {DEPLOY_INBOX} deployments arrived faster than they can be "
                    "checked; this one was not read: send it again",
                )
            self._inbox.append(data)
            self._inbox_wake.set()

    async def _check_deployments(self) -> None:
        """Hand the inbox's deployments, oldest first, to the deployment manager."""
        assert self.deployment is not None or not self._inbox
        while True:
            await self._inbox_wake.wait()
            self._inbox_wake.clear()
            while self._inbox and self.deployment is not None:
                data = self._inbox.popleft()
                try:
                    await self.deployment.submit(data)
                except Exception:  # a bug in handling one message must not end the session
                    log.exception("deployment message could not be handled")

    async def _send(self, client: aiomqtt.Client, session: int) -> None:
        while True:
            await self._wake.wait()
            # Ends a sender whose cancellation was lost (see _session); the final flush
            # of a clean exit is _session's.
            if self._stopping.is_set() or session != self.stats.connections:
                return
            self._wake.clear()
            await self._flush(client)

    async def _flush(self, client: aiomqtt.Client) -> None:
        while self._results:
            payload, _droppable = self._results[0]
            await client.publish(self.topics.deploy_result, payload, qos=1, timeout=5.0)
            self._results.popleft()
            self.stats.results_sent += 1
        checkpoint = self._checkpoint
        if checkpoint is not None:
            await client.publish(
                self.topics.checkpoint, checkpoint, qos=1, retain=True, timeout=5.0
            )
            self.stats.checkpoints_sent += 1
            if self._checkpoint is checkpoint:
                self._checkpoint = None
        while self._telemetry:
            # Pop first: if the publish fails the tick is lost, which is counted below.
            payload = self._telemetry.popleft()
            try:
                await client.publish(self.topics.telemetry, payload, qos=0)
            except aiomqtt.MqttError:
                self.stats.telemetry_dropped += 1
                raise
            self.stats.telemetry_sent += 1
