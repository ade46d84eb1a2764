"""A real Mosquitto broker for the MQTT tests, on a free loopback port.

``mosquitto`` gives an anonymous broker; ``secure_mosquitto`` one with a password file and
the shipped ACL (deploy/mosquitto/acl). Both can be killed and restarted on the same port
mid-test (``broker.kill()``, ``broker.start()``) to test reconnection. ``mqtt_recorder``
and ``mqtt_retained`` give tests a subscriber that records what the broker delivers.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import pwd
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import aiomqtt
import msgpack
import pytest

from controller.fleet.mqtt_link import MqttSettings

REPO = Path(__file__).resolve().parent.parent
SHIPPED_ACL = REPO / "deploy" / "mosquitto" / "acl"
INSTALL_HINT = (
    "the MQTT tests need the mosquitto broker: apt-get install mosquitto "
    "(scripts/test installs it), or set NOMAD_LEARN_MOSQUITTO to its path"
)

# Users of the secure broker: an operator and two robots (username = robot id).
SECURE_USERS = {"operator": "op-secret", "r1": "r1-secret", "r2": "r2-secret", "viewer": "v-secret"}


def find_mosquitto() -> str | None:
    """The broker binary: $NOMAD_LEARN_MOSQUITTO, PATH, or Debian's /usr/sbin."""
    env = os.environ.get("NOMAD_LEARN_MOSQUITTO")
    if env:
        return env if os.access(env, os.X_OK) else None
    return shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else None
    )


def free_port() -> int:
    """A TCP port nothing listens on now (the broker binds it right after)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture
def loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    return free_port()


@dataclass
class Broker:
    """One Mosquitto process on 127.0.0.1:port with a generated config."""

    binary: str
    workdir: Path
    port: int
    config_lines: list[str] = field(default_factory=list)
    process: subprocess.Popen[bytes] | None = None
    starts: int = 0
    tls_files: dict[str, Path] = field(default_factory=dict)
    raw_config: str | None = None  # a whole config file instead of the generated one
    tls_port: int | None = None

    @property
    def url(self) -> str:
        """``mqtt://127.0.0.1:<port>``."""
        return f"mqtt://127.0.0.1:{self.port}"

    @property
    def log_path(self) -> Path:
        """Where the broker logs (read it when a test fails)."""
        return self.workdir / "mosquitto.log"

    def start(self, timeout_s: float = 5.0) -> None:
        """Start the broker and wait until it accepts connections."""
        assert self.process is None, "broker already running"
        conf = self.workdir / "mosquitto.conf"
        # Started as root, mosquitto would switch to its own user, which cannot read this
        # test's private temporary directory.
        as_me = [f"user {pwd.getpwuid(os.getuid()).pw_name}"] if os.geteuid() == 0 else []
        logging_lines = [
            f"log_dest file {self.log_path}",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "log_type information",
        ]
        if self.raw_config is not None:
            conf.write_text("\n".join([*as_me, *logging_lines, self.raw_config]) + "\n")
        else:
            conf.write_text(
                "\n".join(
                    [
                        f"listener {self.port} 127.0.0.1",
                        "persistence false",
                        *as_me,
                        *logging_lines,
                        *self.config_lines,
                    ]
                )
                + "\n"
            )
        self.process = subprocess.Popen(
            [self.binary, "-c", str(conf)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        self.starts += 1
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                err = self.process.stderr.read().decode() if self.process.stderr else ""
                log = self.log_path.read_text() if self.log_path.exists() else ""
                self.process = None
                pytest.fail(f"mosquitto exited at start:\n{err}\n{log}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.02)
        self.kill()
        pytest.fail(f"mosquitto did not accept connections on port {self.port}")

    def kill(self) -> None:
        """SIGKILL the broker (no goodbye to clients) and reap it."""
        if self.process is None:
            return
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=5)
        if self.process.stderr:
            self.process.stderr.close()
        self.process = None

    def restart(self) -> None:
        """Kill and start again on the same port."""
        self.kill()
        self.start()


def _make_broker(tmp_path: Path, config_lines: list[str]) -> Broker:
    binary = find_mosquitto()
    if binary is None:
        pytest.fail(INSTALL_HINT)
    workdir = tmp_path / "broker"
    workdir.mkdir(exist_ok=True)
    return Broker(binary=binary, workdir=workdir, port=free_port(), config_lines=config_lines)


@pytest.fixture
def mosquitto(tmp_path: Path) -> Iterator[Broker]:
    """An anonymous Mosquitto on a free loopback port, killed after the test."""
    broker = _make_broker(tmp_path, ["allow_anonymous true"])
    broker.start()
    try:
        yield broker
    finally:
        broker.kill()


def _write_passwd(passwd: Path) -> None:
    passwd_tool = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
    if not os.access(passwd_tool, os.X_OK):
        pytest.fail("mosquitto_passwd is missing: " + INSTALL_HINT)
    for i, (user, password) in enumerate(SECURE_USERS.items()):
        # -b takes the password as an argument: fine for throwaway test users only.
        args = [passwd_tool, "-b", str(passwd), user, password]
        if i == 0:
            args.insert(1, "-c")
        subprocess.run(args, check=True, capture_output=True)
    passwd.chmod(0o600)


@pytest.fixture
def secure_mosquitto(tmp_path: Path) -> Iterator[Broker]:
    """Mosquitto with a password file (``SECURE_USERS``) and the shipped ACL."""
    broker = _make_broker(tmp_path, [])
    passwd = broker.workdir / "passwd"
    _write_passwd(passwd)
    acl = broker.workdir / "acl"
    shutil.copyfile(SHIPPED_ACL, acl)
    broker.config_lines = [
        "allow_anonymous false",
        f"password_file {passwd}",
        f"acl_file {acl}",
    ]
    broker.start()
    try:
        yield broker
    finally:
        broker.kill()


def _write_tls_files(directory: Path) -> dict[str, Path]:
    """A throwaway CA and a broker certificate for 127.0.0.1 (and localhost)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "nomad-learn test CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")]
            ),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    files = {
        "ca": directory / "ca.crt",
        "cert": directory / "broker.crt",
        "key": directory / "broker.key",
    }
    files["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    files["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    files["key"].write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.TraditionalOpenSSL,
            serialization.NoEncryption(),
        )
    )
    files["key"].chmod(0o600)
    return files


@pytest.fixture
def tls_mosquitto(tmp_path: Path) -> Iterator[Broker]:
    """Mosquitto with a TLS listener (``broker.tls_files["ca"]`` signed its certificate)."""
    broker = _make_broker(tmp_path, [])
    files = _write_tls_files(broker.workdir)
    broker.config_lines = [
        "allow_anonymous true",
        f"cafile {files['ca']}",
        f"certfile {files['cert']}",
        f"keyfile {files['key']}",
        "tls_version tlsv1.2",
    ]
    broker.tls_files = files
    broker.start()
    try:
        yield broker
    finally:
        broker.kill()


@pytest.fixture
def shipped_mosquitto(tmp_path: Path) -> Iterator[Broker]:
    """Mosquitto running deploy/mosquitto/mosquitto.conf itself, paths and ports moved.

    ``port`` is the plain loopback listener, ``tls_port`` the TLS one; users and
    passwords are ``SECURE_USERS``.
    """
    broker = _make_broker(tmp_path, [])
    work = broker.workdir
    _write_passwd(work / "passwd")
    files = _write_tls_files(work)
    broker.tls_files = files
    broker.tls_port = free_port()
    (work / "persist").mkdir()
    text = (REPO / "deploy" / "mosquitto" / "mosquitto.conf").read_text()
    for old, new in {
        "/etc/mosquitto/nomad-learn.passwd": str(work / "passwd"),
        "/etc/mosquitto/nomad-learn.acl": str(SHIPPED_ACL),
        "/var/lib/mosquitto/": f"{work / 'persist'}/",
        "/etc/mosquitto/certs/broker.crt": str(files["cert"]),
        "/etc/mosquitto/certs/broker.key": str(files["key"]),
        "/etc/mosquitto/certs/ca.crt": str(files["ca"]),
        "listener 1883 127.0.0.1": f"listener {broker.port} 127.0.0.1",
        "listener 8883": f"listener {broker.tls_port} 127.0.0.1",
    }.items():
        assert old in text, f"deploy/mosquitto/mosquitto.conf no longer has {old!r}"
        text = text.replace(old, new)
    broker.raw_config = text
    broker.start()
    try:
        yield broker
    finally:
        broker.kill()


# -- a subscriber for assertions ------------------------------------------------------


@dataclass
class Received:
    """One message as the subscriber saw it."""

    topic: str
    payload: bytes
    retain: bool
    at: float

    @property
    def value(self) -> Any:
        """The decoded msgpack payload (None if it is not msgpack)."""
        try:
            return msgpack.unpackb(self.payload, raw=False)
        except Exception:
            return None


@dataclass
class Recorder:
    """Subscribes to ``topic`` and keeps every message, reconnecting if the broker restarts."""

    settings: MqttSettings
    topic: str = "nomad/#"
    messages: list[Received] = field(default_factory=list)
    _task: asyncio.Task[None] | None = None
    _ready: asyncio.Event = field(default_factory=asyncio.Event)

    async def __aenter__(self) -> Self:
        self._task = asyncio.create_task(self._run())
        await asyncio.wait_for(self._ready.wait(), 5)
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task

    async def _run(self) -> None:
        while True:
            try:
                async with self.settings.client() as client:
                    await client.subscribe(self.topic, qos=1)
                    self._ready.set()
                    async for m in client.messages:
                        payload = m.payload if isinstance(m.payload, bytes) else b""
                        self.messages.append(
                            Received(str(m.topic), payload, bool(m.retain), time.monotonic())
                        )
            except aiomqtt.MqttError:
                await asyncio.sleep(0.1)

    def on(self, topic: str) -> list[Received]:
        """Messages on exactly ``topic``."""
        return [m for m in self.messages if m.topic == topic]

    def values(self, topic: str) -> list[Any]:
        """Decoded payloads on ``topic``."""
        return [m.value for m in self.on(topic)]

    async def wait_for(self, predicate: Callable[[Recorder], bool], timeout_s: float = 5.0) -> None:
        """Wait until ``predicate(self)`` holds; fail the test with what was seen if not."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self):
            if time.monotonic() > deadline:
                seen = [(m.topic, str(m.value)[:60]) for m in self.messages[-10:]]
                raise AssertionError(f"timed out after {timeout_s} s; last messages: {seen}")
            await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def recording(settings: MqttSettings, topic: str = "nomad/#") -> AsyncIterator[Recorder]:
    """``async with recording(settings) as rec:`` a running :class:`Recorder`."""
    async with Recorder(settings, topic) as rec:
        yield rec


async def retained(settings: MqttSettings, topic: str, timeout_s: float = 2.0) -> Any:
    """The retained value on ``topic`` as a new subscriber gets it (None if none)."""
    async with settings.client() as client:
        await client.subscribe(topic, qos=1)
        try:
            async with asyncio.timeout(timeout_s):
                async for m in client.messages:
                    if m.retain and isinstance(m.payload, bytes):
                        return msgpack.unpackb(m.payload, raw=False)
        except TimeoutError:
            return None
    return None


@pytest.fixture
def mqtt_recorder() -> Callable[..., Any]:
    """``async with mqtt_recorder(settings, topic) as rec:`` records deliveries on topic."""
    return recording


@pytest.fixture
def mqtt_retained() -> Callable[..., Any]:
    """``await mqtt_retained(settings, topic)``: the retained value a new subscriber gets."""
    return retained
