"""The robot's configuration: one TOML file, command-line flags over it, env over both.

```toml
[driver]            # kind = "sim" | "nomad200"; port, baud and the serial options
                    # (scout, watchdog_s, reply_timeout_s, bumper_angles_deg, observation,
                    # link_timeout_s)
[sim]               # map, seed, noise, place (the twin)
[robot]             # id (MQTT topics), policy (the policy file to run)
[mqtt]              # url, username, password, trust = [public key files], keepalive_s
[mqtt.tls]          # ca, cert, key
[learn]             # task, method, out, checkpoint_every_ticks, settings = {...}
```

Every key is checked: an unknown section or key, or a value of the wrong type, raises
one :class:`ConfigError` that names it (``robot.toml: [driver] baud must be an integer,
got 'fast'``). Relative paths are relative to the file. ``MQTT_USERNAME`` and
``MQTT_PASSWORD`` override the file; a password is never taken from the command line,
where every user of the machine can read it.
"""

from __future__ import annotations

import logging
import os
import stat
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from controller.names import ONLINE_METHODS, TASKS, Method
from drivers.errors import NomadLearnError

log = logging.getLogger(__name__)

DRIVER_KINDS = ("sim", "nomad200")


class ConfigError(NomadLearnError):
    """A config file or flag is unusable; the message names the key and what is wrong."""


@dataclass(frozen=True, slots=True)
class DriverConfig:
    """``[driver]``: which body, and how to reach it."""

    kind: str = "sim"
    port: str | None = None
    baud: int = 38400
    scout: bool = False
    watchdog_s: int = 2
    reply_timeout_s: float = 1.0
    bumper_angles_deg: tuple[float, ...] | None = None
    observation: str = "gs"
    link_timeout_s: float = 30.0


@dataclass(frozen=True, slots=True)
class SimConfig:
    """``[sim]``: the twin's map and randomness."""

    map: str = "training"
    seed: int = 0  # the same seed, the same run: learner and twin noise alike
    noise: bool = True
    # False: the twin cannot be teleported, as a real robot cannot; a learner's
    # relocations are driven (retrace) and contacts are backed away from.
    place: bool = True


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """``[robot]``: who the robot is and what it runs by default."""

    id: str = "nomad"
    policy: Path | None = None
    #: A policy's turns pass the sonar collision guard (:mod:`controller.runtime.guard`).
    guard: bool = True
    #: A wall-following policy that lost its wall is driven to find one
    #: (:mod:`controller.runtime.wall_search`).
    wall_search: bool = True


@dataclass(frozen=True, slots=True)
class TlsConfig:
    """``[mqtt.tls]``: certificate files."""

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None


@dataclass(frozen=True, slots=True)
class MqttConfig:
    """``[mqtt]``: the broker, the login, and the keys trusted to sign deployments."""

    url: str | None = None
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    trust: tuple[Path, ...] = ()
    keepalive_s: int = 10
    tls: TlsConfig = TlsConfig()


@dataclass(frozen=True, slots=True)
class LearnConfig:
    """``[learn]``: online learning."""

    task: str | None = None
    method: str = Method.RLGA
    out: Path = Path("runs")
    checkpoint_every_ticks: int = 500
    settings: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Config:
    """The whole configuration (defaults, then the file, then flags, then env)."""

    driver: DriverConfig = DriverConfig()
    sim: SimConfig = SimConfig()
    robot: RobotConfig = RobotConfig()
    mqtt: MqttConfig = MqttConfig()
    learn: LearnConfig = LearnConfig()
    source: str = "defaults"


# ---------------------------------------------------------------------- checking values

Check = Callable[[Any, str, Path], Any]


def _bad(where: str, what: str, value: Any) -> ConfigError:
    return ConfigError(f"{where} must be {what}, got {value!r}")


def _str(value: Any, where: str, base: Path) -> str:
    if not isinstance(value, str) or not value:
        raise _bad(where, "a non-empty string", value)
    return value


def _int(lo: int | None = None, hi: int | None = None) -> Check:
    def check(value: Any, where: str, base: Path) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _bad(where, "an integer", value)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise _bad(where, f"an integer in [{lo}, {hi}]", value)
        return value

    return check


def _watchdog(value: Any, where: str, base: Path) -> int:
    # conf_tm 0 would switch the robot's own watchdog off: nothing would stop it when
    # the controller dies mid-command.
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
        raise _bad(
            where,
            "whole seconds in [1, 255] (the robot's own watchdog, conf_tm, which stops it "
            "when commands stop coming; it cannot be switched off)",
            value,
        )
    return value


def _float(lo: float, hi: float) -> Check:
    def check(value: Any, where: str, base: Path) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _bad(where, "a number", value)
        if not lo <= value <= hi:
            raise _bad(where, f"a number in [{lo}, {hi}]", value)
        return float(value)

    return check


def _bool(value: Any, where: str, base: Path) -> bool:
    if not isinstance(value, bool):
        raise _bad(where, "true or false", value)
    return value


def _choice(options: tuple[str, ...]) -> Check:
    def check(value: Any, where: str, base: Path) -> str:
        if value not in options:
            raise _bad(where, "one of " + ", ".join(repr(o) for o in options), value)
        return str(value)

    return check


def _path(value: Any, where: str, base: Path) -> Path:
    p = Path(_str(value, where, base)).expanduser()
    return p if p.is_absolute() else base / p


def _paths(value: Any, where: str, base: Path) -> tuple[Path, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list):
        raise _bad(where, "a list of file paths", value)
    return tuple(_path(v, f"{where}[{i}]", base) for i, v in enumerate(value))


def _angles(value: Any, where: str, base: Path) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != 20:
        raise _bad(where, "a list of 20 angles in degrees (one per bumper switch)", value)
    return tuple(_float(-360.0, 360.0)(v, f"{where}[{i}]", base) for i, v in enumerate(value))


def _table(value: Any, where: str, base: Path) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _bad(where, "a table", value)
    return dict(value)


_SECTIONS: dict[str, tuple[type[Any], dict[str, Check]]] = {
    "driver": (
        DriverConfig,
        {
            "kind": _choice(DRIVER_KINDS),
            "port": _str,
            "baud": _int(300, 1_000_000),
            "scout": _bool,
            "watchdog_s": _watchdog,
            "reply_timeout_s": _float(0.01, 60.0),
            "bumper_angles_deg": _angles,
            "observation": _choice(("gs", "vm-reply")),
            "link_timeout_s": _float(1.0, 86400.0),
        },
    ),
    "sim": (
        SimConfig,
        {"map": _str, "seed": _int(0, 2**63 - 1), "noise": _bool, "place": _bool},
    ),
    "robot": (
        RobotConfig,
        {"id": _str, "policy": _path, "guard": _bool, "wall_search": _bool},
    ),
    "mqtt": (
        MqttConfig,
        {
            "url": _str,
            "username": _str,
            "password": _str,
            "trust": _paths,
            "keepalive_s": _int(1, 3600),
        },
    ),
    "learn": (
        LearnConfig,
        {
            "task": _choice(TASKS),
            "method": _choice(ONLINE_METHODS),
            "out": _path,
            "checkpoint_every_ticks": _int(1, 10**9),
            "settings": _table,
        },
    ),
}
_TLS_KEYS: dict[str, Check] = {"ca": _path, "cert": _path, "key": _path}


def _section(
    cls: type[Any], checks: Mapping[str, Check], data: Any, name: str, base: Path, src: str
) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: [{name}] must be a table")
    values: dict[str, Any] = {}
    for key, value in data.items():
        if name == "mqtt" and key == "tls":
            values["tls"] = _section(TlsConfig, _TLS_KEYS, value, "mqtt.tls", base, src)
            continue
        if key not in checks:
            known = ", ".join(sorted([*checks, *(["tls"] if name == "mqtt" else [])]))
            raise ConfigError(f"{src}: [{name}] has an unknown key {key!r} (known: {known})")
        values[key] = checks[key](value, f"{src}: [{name}] {key}", base)
    return cls(**values)


def parse_config(text: str, *, source: str = "<config>", base: Path | None = None) -> Config:
    """Parse and check a TOML config; ``base`` is where relative paths start."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    base = base or Path.cwd()
    parts: dict[str, Any] = {}
    for name, value in data.items():
        if name not in _SECTIONS:
            known = ", ".join(f"[{s}]" for s in _SECTIONS)
            raise ConfigError(f"{source}: unknown section [{name}] (known: {known})")
        cls, checks = _SECTIONS[name]
        parts[name] = _section(cls, checks, value, name, base, source)
    return Config(**parts, source=source)


def load_config(path: str | Path | None) -> Config:
    """Read a config file (None: the defaults). The environment is applied by :func:`resolve`."""
    if path is None:
        return Config()
    p = Path(path).expanduser()
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {p} cannot be read: {exc}") from None
    config = parse_config(text, source=str(p), base=p.resolve().parent)
    if config.mqtt.password is not None and _others_can_read(p):
        log.warning(
            "%s holds the broker password and other users can read it; chmod 600 it",
            p,
            extra={"event": "config_permissions"},
        )
    return config


def _others_can_read(p: Path) -> bool:
    try:
        return bool(p.stat().st_mode & (stat.S_IRGRP | stat.S_IROTH))
    except OSError:
        return False


def apply_flags(config: Config, flags: Mapping[str, Any]) -> Config:
    """Override the config with command-line flags (a None flag leaves the value alone).

    Recognised flags: driver, port, baud, map, seed, no_place, robot_id, policy, task,
    method, out, mqtt, trust, no_guard, no_search. There is deliberately no password flag.
    """
    base = Path.cwd()
    cli = "command line"

    def given(name: str) -> Any:
        return flags.get(name)

    driver = config.driver
    if given("driver") is not None:
        driver = replace(driver, kind=_choice(DRIVER_KINDS)(given("driver"), "--driver", base))
    if given("port") is not None:
        driver = replace(driver, port=_str(given("port"), "--port", base))
    if given("baud") is not None:
        driver = replace(driver, baud=_int(300, 1_000_000)(given("baud"), "--baud", base))
    sim = config.sim
    if given("map") is not None:
        sim = replace(sim, map=_str(given("map"), "--map", base))
    if given("seed") is not None:
        sim = replace(sim, seed=_int(0, 2**63 - 1)(given("seed"), "--seed", base))
    if given("no_place"):
        sim = replace(sim, place=False)
    robot = config.robot
    if given("robot_id") is not None:
        robot = replace(robot, id=_str(given("robot_id"), "--robot-id", base))
    if given("policy") is not None:
        robot = replace(robot, policy=_path(given("policy"), "--policy", base))
    if given("no_guard"):
        robot = replace(robot, guard=False)
    if given("no_search"):
        robot = replace(robot, wall_search=False)
    learn = config.learn
    if given("task") is not None:
        learn = replace(learn, task=_choice(TASKS)(given("task"), "--task", base))
    if given("method") is not None:
        learn = replace(learn, method=_choice(ONLINE_METHODS)(given("method"), "--method", base))
    if given("out") is not None:
        learn = replace(learn, out=_path(given("out"), "--out", base))
    mqtt = config.mqtt
    if given("mqtt") is not None:
        url = _str(given("mqtt"), "--mqtt", base)
        if "@" in url.split("//", 1)[-1].split("/", 1)[0]:
            raise ConfigError(
                "--mqtt: put no user or password in the URL (command lines are visible to "
                "every user); use [mqtt] username/password in the config file or "
                "MQTT_USERNAME/MQTT_PASSWORD"
            )
        mqtt = replace(mqtt, url=url)
    if given("trust"):
        mqtt = replace(mqtt, trust=_paths(list(given("trust")), "--trust", base))
    source = (
        config.source
        if not any(v is not None for v in flags.values())
        else (f"{config.source} + {cli}")
    )
    return replace(
        config, driver=driver, sim=sim, robot=robot, learn=learn, mqtt=mqtt, source=source
    )


def apply_env(config: Config, env: Mapping[str, str] | None = None) -> Config:
    """``MQTT_USERNAME`` / ``MQTT_PASSWORD`` override the file's broker login."""
    env = os.environ if env is None else env
    mqtt = config.mqtt
    if env.get("MQTT_USERNAME"):
        mqtt = replace(mqtt, username=env["MQTT_USERNAME"])
    if env.get("MQTT_PASSWORD"):
        mqtt = replace(mqtt, password=env["MQTT_PASSWORD"])
    return replace(config, mqtt=mqtt)


def resolve(
    path: str | Path | None,
    flags: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> Config:
    """The effective config: file, then flags, then the MQTT login from the environment."""
    return apply_env(apply_flags(load_config(path), flags or {}), env)


def describe(config: Config) -> dict[str, Any]:
    """The config as a plain dict for logs, the password masked."""
    out: dict[str, Any] = {"source": config.source}
    for section in ("driver", "sim", "robot", "mqtt", "learn"):
        obj = getattr(config, section)
        values: dict[str, Any] = {}
        for f in fields(obj):
            v = getattr(obj, f.name)
            if f.name == "password" and v is not None:
                v = "***"
            elif isinstance(v, TlsConfig):
                v = {
                    k.name: None if getattr(v, k.name) is None else str(getattr(v, k.name))
                    for k in fields(v)
                }
            elif isinstance(v, Path):
                v = str(v)
            elif isinstance(v, tuple):
                v = [str(x) if isinstance(x, Path) else x for x in v]
            values[f.name] = v
        out[section] = values
    return out
