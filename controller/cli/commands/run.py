"""``nomad-learn run``: drive a body (twin or Nomad 200) with a policy, or learn online.

This is also the on-robot daemon (``deploy/nomad-learn.service`` runs it). Settings come
from ``--config`` (TOML, see :mod:`controller.cli.config`), flags override them, and
``MQTT_USERNAME`` / ``MQTT_PASSWORD`` override the broker login. SIGTERM and SIGINT end
the run cleanly: the loop commands stop, the driver stops and closes, the last checkpoint
is written, the MQTT link says "offline", and the exit code is 0 (SIGTERM) or 130
(SIGINT). Any other failure (a lost serial line that does not come back, a bad policy
file) exits non-zero after the same stop, so that systemd restarts the daemon.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import signal
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from controller.cli import arguments, logs
from controller.cli.bodies import make_driver
from controller.cli.commands import SUMMARIES
from controller.cli.config import Config, ConfigError, describe, resolve
from controller.cli.observe_flags import add_observe_flags, check_observe_args, observe_session
from controller.fleet.deployment import DeploymentManager, PolicyShape, load_deployed_version
from controller.fleet.mqtt_link import MqttSettings, RobotLink
from controller.fleet.signing import load_trusted_keys
from controller.learning.api import (
    LearnerSettings,
    check_actions,
    check_contact_margin,
    check_progress,
    check_reflex_visits,
    default_settings,
    near_miss_or_off,
)
from controller.learning.methods import make_learner
from controller.names import ONLINE_METHODS, TASKS, Task
from controller.policy.file import CHECKPOINT, PolicyFile, load_policy, policy_to_bytes, save_policy
from controller.policy.greedy import GreedyPolicy
from controller.runtime.clock import Clock, FastClock, RealClock
from controller.runtime.evaluation import door_of, policy_guard, policy_step
from controller.runtime.guard import CollisionGuard, GuardSettings
from controller.runtime.loop import (
    CheckpointWriter,
    ControlLoop,
    LoopStats,
    TickRecord,
    freeze_startup_objects,
    prefer_the_loop_thread,
)
from controller.runtime.step import TickStep
from controller.runtime.wall_search import WallSearchSettings
from drivers.base import Driver, Pose
from sim.driver import SimDriver
from sim.maps import load_map

log = logging.getLogger("controller.run")


def register(subparsers: Any) -> None:
    """Add ``run`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "run",
        help=SUMMARIES["run"],
        description=(
            "Run the 300 ms control loop on a body. Settings come from --config (TOML), "
            "flags override them; MQTT_USERNAME / MQTT_PASSWORD override the broker login "
            "(there is no password flag: command lines are visible to every user)."
        ),
    )
    parser.add_argument("--config", metavar="FILE", help="robot config (TOML)")
    parser.add_argument("--driver", choices=("sim", "nomad200"), help="which body to drive")
    parser.add_argument("--port", metavar="DEV", help="serial device of the Nomad 200")
    parser.add_argument("--baud", type=int, metavar="B", help="serial baud rate")
    parser.add_argument("--map", metavar="M", help="map: a built-in name or a JSON path")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--policy", metavar="FILE", help="run this policy file")
    what.add_argument("--learn", action="store_true", help="learn online (needs --task)")
    parser.add_argument("--task", choices=TASKS)
    parser.add_argument("--method", choices=ONLINE_METHODS, help="learning method")
    parser.add_argument("--out", metavar="DIR", help=f"--learn writes DIR/{CHECKPOINT}")
    parser.add_argument(
        "--fresh",
        action="store_true",
        help="--learn: start over even if DIR holds a checkpoint (default: resume from it)",
    )
    parser.add_argument(
        "--ticks", type=arguments.positive_int, metavar="N", help="end after N ticks"
    )
    parser.add_argument("--fast", action="store_true", help="no sleeping between ticks (twin)")
    parser.add_argument(
        "--no-place",
        dest="no_place",
        action="store_true",
        help="twin: it cannot be teleported, like a real robot ([sim] place = false); "
        "relocations are driven back by odometry",
    )
    parser.add_argument(
        "--no-guard",
        dest="no_guard",
        action="store_true",
        help="command a policy's turns as chosen, without the sonar collision guard "
        "([robot] guard = false)",
    )
    parser.add_argument(
        "--no-search",
        dest="no_search",
        action="store_true",
        help="let a wall-following policy that lost its wall drive on as it chose, without "
        "the search that finds one again ([robot] wall_search = false)",
    )
    parser.add_argument("--mqtt", metavar="URL", help="broker, e.g. mqtts://host:8883")
    parser.add_argument("--robot-id", metavar="ID", help="robot id used in MQTT topics")
    parser.add_argument(
        "--trust",
        metavar="FILE",
        nargs="+",
        action="extend",
        help="public keys trusted to sign deployments (repeatable)",
    )
    parser.add_argument(
        "--seed", type=arguments.seed, metavar="N", help="seed of every random choice"
    )
    parser.add_argument(
        "--record",
        metavar="FILE",
        help="twin: write every command the body received (turn deg/s, null = stop) as JSON",
    )
    add_observe_flags(parser)
    parser.add_argument("--json", action="store_true", help="print a summary as one JSON object")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Run the loop as configured; returns the exit code."""

    logs.configure(verbose=bool(getattr(args, "verbose", False)))
    config = config_from_args(args)
    check_run_args(config, args)
    summary = asyncio.run(_main(config, args))
    if args.json:
        print(json.dumps(summary))
    signal_name = summary.get("signal")
    return 130 if signal_name == "SIGINT" else 0


def config_from_args(args: argparse.Namespace) -> Config:
    """The effective config: ``--config`` file, then the flags, then the environment."""
    flags = {
        name: getattr(args, name, None)
        for name in (
            "driver",
            "port",
            "baud",
            "map",
            "seed",
            "robot_id",
            "policy",
            "task",
            "method",
            "out",
            "mqtt",
            "trust",
            "no_place",
            "no_guard",
            "no_search",
        )
    }
    return resolve(args.config, flags)


def check_run_args(config: Config, args: argparse.Namespace) -> None:
    """Refuse contradictory runs with one clear message."""
    if args.fast and config.driver.kind != "sim":
        raise ConfigError("--fast is for the twin only: a real robot lives in real time")
    if args.record and config.driver.kind != "sim":
        raise ConfigError("--record is for the twin only")
    if args.record:
        # Before the run: its record must not be lost to a path that cannot be written.
        arguments.check_output_file(args.record, "--record")
    check_observe_args(args)
    if args.learn:
        if config.learn.task is None:
            raise ConfigError("--learn needs a task: --task or [learn] task")
    elif config.robot.policy is None:
        raise ConfigError("nothing to run: give --policy FILE ([robot] policy) or --learn")


# ------------------------------------------------------------------------------ the run


async def _main(config: Config, args: argparse.Namespace) -> dict[str, Any]:

    log.info(
        "starting: %s on %s (config: %s)",
        "learning " + str(config.learn.task) if args.learn else f"policy {config.robot.policy}",
        config.driver.kind if config.driver.kind == "sim" else f"Nomad 200 at {config.driver.port}",
        config.source,
        extra={"event": "start", "config": json.dumps(describe(config))},
    )
    current = asyncio.current_task()
    assert current is not None
    received: list[str] = []
    _install_signal_handlers(current, received)

    clock: Clock = FastClock() if args.fast else RealClock()
    learn_settings = (
        learner_settings(config.learn.settings, str(config.learn.task)) if args.learn else None
    )
    margin = learn_settings.cycle.contact_margin_m if learn_settings is not None else 0.0
    if margin and config.driver.kind != "sim":
        log.info(
            "contact_margin_m %.3f is the twin's: a robot learns with its own bumpers",
            margin,
            extra={"event": "contact_margin_not_applied", "margin_m": margin},
        )
    driver = make_driver(config, bumper_margin_m=margin)
    if args.record and isinstance(driver, SimDriver):
        driver.record = True
    sinks: list[Callable[[TickRecord], None]] = []
    hooks: list[Any] = []
    brain, learner, checkpoints = _make_brain(config, args, learn_settings)
    if checkpoints is not None:
        sinks.append(checkpoints)
    progress = ProgressLog(learner, every_ticks=2000 if args.fast else 100)
    sinks.append(progress)

    stop_when = None
    if learner is not None:

        def stop_when(_loop: ControlLoop) -> bool:
            return bool(learner.converged or learner.capped)

    started = time.perf_counter()
    loop: ControlLoop | None = None
    stats: LoopStats | None = None
    try:
        async with contextlib.AsyncExitStack() as stack:
            # ------------------------------------------------ MQTT: telemetry, checkpoints
            link = None
            deployment = None
            if config.mqtt.url:
                tls = config.mqtt.tls
                settings = MqttSettings.from_sources(
                    config.mqtt.url,
                    username=config.mqtt.username,
                    password=config.mqtt.password,
                    ca_file=None if tls.ca is None else str(tls.ca),
                    cert_file=None if tls.cert is None else str(tls.cert),
                    key_file=None if tls.key is None else str(tls.key),
                    keepalive_s=config.mqtt.keepalive_s,
                )
                # ---- deployments: begin (signed policies swapped in at a tick boundary)
                deployment = _make_deployment(config, brain, learner)
                # ---- deployments: end
                link = RobotLink(
                    settings,
                    config.robot.id,
                    deployment=deployment,
                    task=_task_of(config, brain),
                )
                await stack.enter_async_context(link)
                # Before the link goes: a committed policy still being written to disk
                # is finished, so a restart runs it.
                stack.push_async_callback(deployment.wait_persisted)
                sinks.append(link.telemetry_sink)
                if checkpoints is not None:
                    checkpoints.set_publisher(link.publish_checkpoint)
            if checkpoints is not None:
                # After the driver has closed, before the link goes: the last checkpoint
                # is written and published.
                stack.push_async_callback(checkpoints.flush)
            # ------------------------------------------------ the live view, the recording
            # SIGTERM stays this command's own (it stops the robot first); the session
            # is closed after the body, whatever ended the run.
            session = observe_session(
                args,
                _map_spec(config),
                _task_of(config, brain),
                robot_time=config.driver.kind == "sim",
                ground_truth=driver.capabilities.ground_truth,
                exit_on_sigterm=False,
            )
            if session is not None:
                stack.enter_context(session)
            # ------------------------------------------------ the body, then the loop
            # Entered last so it exits first: the robot is stopped and its port closed
            # before anything else is torn down.
            await stack.enter_async_context(driver)
            loop = ControlLoop(
                driver,
                clock,
                brain,
                sinks=sinks,
                on_tick_start=hooks,
                max_ticks=args.ticks,
                stop_when=stop_when,
                link_timeout_s=config.driver.link_timeout_s,
                step=_make_step(config, driver, brain),
            )
            if session is not None:
                loop.sinks.append(session.watch(loop))
            if deployment is not None:
                deployment.attach(loop)
                # The loop keeps its own copies of the lists it was given.
                loop.on_tick_start.append(deployment.on_tick_start)
                loop.sinks.append(deployment.sink)
            if not args.fast:
                prefer_the_loop_thread()
            freeze_startup_objects()
            try:
                stats = await loop.run()
            except asyncio.CancelledError:
                if not received:
                    raise
                # A signal asked us to end: the loop has stopped the robot; now let the
                # exit stack stop and close the driver and say goodbye on MQTT.
                current.uncancel()
                stats = loop.stats
                stats.end_reason = f"{received[0]} received"
                log.info(
                    "%s received: the robot is stopped, shutting down",
                    received[0],
                    extra={"event": "signal", "signal": received[0]},
                )
    except asyncio.CancelledError:
        # A signal that came before or after the loop ran (while connecting, say).
        if not received:
            raise
        current.uncancel()
    finally:
        _remove_signal_handlers()
    if args.record:
        _write_record(Path(args.record), driver)
    wall_s = time.perf_counter() - started
    if stats is None:
        stats = LoopStats(end_reason=f"{received[0]} before the loop started")
    summary = _summary(config, args, stats, learner, checkpoints, wall_s, received)
    if learner is None and loop is not None and loop.step.score is not None:
        score = loop.step.score
        summary["negative_reinforcements"] = score.negative
        summary["failures"] = score.failures
        summary["contacts"] = score.contacts
    log.info(
        "run over: %d ticks in %.1f s (%s)",
        stats.ticks,
        wall_s,
        stats.end_reason,
        extra={"event": "end", **{k: v for k, v in summary.items() if k != "config"}},
    )
    return summary


def _make_brain(
    config: Config, args: argparse.Namespace, settings: LearnerSettings | None
) -> tuple[Any, Any, Any]:
    """The policy or learner to run (a learner with ``settings``, from ``[learn.settings]``),
    and the learner's checkpoint writer."""

    map_spec = _map_spec(config)
    if args.learn:
        assert settings is not None
        task = str(config.learn.task)
        out = Path(config.learn.out)
        path = out / CHECKPOINT
        resume = None
        if path.exists() and not args.fresh:
            resume = load_policy(path, expect_task=task)
            log.info(
                "resuming from the checkpoint %s (use --fresh to start over)",
                path,
                extra={"event": "resume", "path": str(path)},
            )
        seed = config.sim.seed
        learner = make_learner(
            task,
            config.learn.method,
            seed,
            map_spec,
            settings,
            resume=resume,
        )
        writer = CheckpointWriter(
            learner,
            path,
            save=save_policy,
            encode=policy_to_bytes,
            every_ticks=config.learn.checkpoint_every_ticks,
        )
        return learner, learner, writer

    assert config.robot.policy is not None
    pf = load_policy(config.robot.policy)
    log.info(
        "running policy %s (%s, %d states) from %s",
        pf.policy_id,
        pf.task,
        pf.n_states,
        config.robot.policy,
        extra={"event": "policy", "policy_id": pf.policy_id},
    )
    return GreedyPolicy(pf), None, None


def _make_step(config: Config, driver: Driver, brain: Any) -> TickStep:
    """The tick's safety rules: a policy's scored by its task and guarded, as evaluate's."""
    if not isinstance(brain, GreedyPolicy):
        return TickStep(can_place=driver.capabilities.place)
    start = driver.start if isinstance(driver, SimDriver) else Pose(0.0, 0.0, 0.0)
    return policy_step(
        brain.policy_file,
        _map_spec(config),
        start=start,
        can_place=driver.capabilities.place,
        guard=GuardSettings() if config.robot.guard else None,
        search=WallSearchSettings() if config.robot.wall_search else None,
    )


def run_guard(config: Config, pf: PolicyFile) -> CollisionGuard | None:
    """The collision guard ``run`` gives the policy ``pf`` (None with ``[robot] guard = false``),
    as :func:`_make_step` does: for a door policy, turning in place towards the map's door."""
    door = door_of(pf.task, _map_spec(config))
    return policy_guard(pf, GuardSettings() if config.robot.guard else None, door)


def _task_of(config: Config, brain: Any) -> str:
    """The task driven: the learner's, or the running policy file's."""
    if isinstance(brain, GreedyPolicy):
        return str(brain.policy_file.task)
    return str(config.learn.task)


def _map_spec(config: Config) -> Any:
    return load_map(config.sim.map)


def _make_deployment(config: Config, brain: Any, learner: Any) -> Any:
    """The deployment manager for ``nomad/<id>/deploy``, or None (no deployments)."""
    # ---- deployments: the robot checks every envelope against the keys of
    # ``--trust`` / ``[mqtt] trust``; with none, each deployment is rejected and says so.

    trusted = load_trusted_keys(tuple(config.mqtt.trust))
    if learner is not None:
        return DeploymentManager(
            config.robot.id,
            trusted,
            expected=PolicyShape.of(learner.checkpoint()),
            refuse_reason=(
                "this robot is learning (run --learn); deployments go to a robot "
                "running a policy (run --policy)"
            ),
        )
    assert config.robot.policy is not None and isinstance(brain, GreedyPolicy)
    # The file the brain was loaded from, read once at start-up.
    running = brain.policy_file
    # A committed deployment replaces the policy file, so a restart runs it; the version
    # recorded beside it keeps older envelopes refused across restarts.
    version = load_deployed_version(Path(config.robot.policy))
    log.info(
        "accepting deployments newer than version %d signed by %d trusted key(s)",
        version,
        len(trusted),
        extra={"event": "deploy_trust", "keys": ",".join(sorted(trusted)), "version": version},
    )
    return DeploymentManager(
        config.robot.id,
        trusted,
        expected=PolicyShape.of(running),
        current_version=version,
        active_policy_id=running.policy_id,
        persist_path=Path(config.robot.policy),
    )


def learner_settings(
    overrides: Mapping[str, Any], task: str = Task.WALL_FOLLOWING
) -> LearnerSettings:
    """``[learn.settings]`` applied over the task's default settings, every key checked.

    Example: ``[learn.settings.cycle] max_robot_s = 3600.0``.
    """

    settings = _override(default_settings(task), overrides, "[learn.settings]")
    check_actions(settings.actions_deg_s, "[learn.settings] actions_deg_s")
    check_progress(settings.cycle.progress_m, "[learn.settings.cycle] progress_m")
    check_contact_margin(settings.cycle.contact_margin_m, "[learn.settings.cycle] contact_margin_m")
    check_reflex_visits(settings.reflex_visits, "[learn.settings] reflex_visits")
    near_miss = near_miss_or_off(settings.task.near_miss_m, "[learn.settings.task] near_miss_m")
    return dataclasses.replace(
        settings, task=dataclasses.replace(settings.task, near_miss_m=near_miss)
    )


def _override(obj: Any, overrides: Mapping[str, Any], where: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in known:
            raise ConfigError(
                f"{where} has an unknown key {key!r} (known: {', '.join(sorted(known))})"
            )
        current = getattr(obj, key)
        name = f"{where[:-1]}.{key}]"
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            if not isinstance(value, dict):
                raise ConfigError(f"{name} must be a table")
            changes[key] = _override(current, value, name)
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where} {key} must be true or false, got {value!r}")
            changes[key] = value
        elif isinstance(current, (int, float)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where} {key} must be a number, got {value!r}")
            if isinstance(current, int) and not isinstance(value, int):
                raise ConfigError(f"{where} {key} must be an integer, got {value!r}")
            changes[key] = type(current)(value)
        elif isinstance(current, tuple):
            if not isinstance(value, list):
                raise ConfigError(f"{where} {key} must be a list, got {value!r}")
            changes[key] = tuple(value)
        elif isinstance(current, str):
            if not isinstance(value, str):
                raise ConfigError(f"{where} {key} must be a string, got {value!r}")
            changes[key] = value
        elif current is None and "float" in str(known[key].type):
            # A rule that is off by default (None) and on at a distance or an angle: a
            # number turns it on. TOML has no null, so a config leaves it off by omission.
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where} {key} must be a number, got {value!r}")
            changes[key] = float(value)
        else:
            raise ConfigError(f"{where} {key} cannot be set from a config file")
    return dataclasses.replace(obj, **changes)


class ProgressLog:
    """Every ``every_ticks`` ticks, one line that says how the run is going."""

    def __init__(self, learner: Any, every_ticks: int) -> None:
        self.learner = learner
        self.every_ticks = every_ticks
        self.bumps = 0
        self.negative = 0

    def __call__(self, record: TickRecord) -> None:
        """Sink entry point."""
        self.bumps += record.bumped
        self.negative += (record.reward or 0.0) < 0
        if (record.tick + 1) % self.every_ticks:
            return
        minutes = (record.tick + 1) * 0.3 / 60
        if self.learner is not None:
            s = self.learner.status
            log.info(
                "learning: %.1f robot-min, stage %s, generation %d, population %d, "
                "%d ticks since the last failure%s",
                s.robot_time_s / 60,
                s.stage,
                s.generation,
                s.population,
                s.clean_run,
                ", converged" if s.converged else "",
                extra={"event": "progress", "tick": record.tick},
            )
        else:
            log.info(
                "running: %.1f robot-min, %d negative reinforcements and %d bumper ticks so "
                "far, tick started %.1f ms late",
                minutes,
                self.negative,
                self.bumps,
                record.lateness_s * 1000,
                extra={"event": "progress", "tick": record.tick},
            )


def _summary(
    config: Config,
    args: argparse.Namespace,
    stats: LoopStats,
    learner: Any,
    checkpoints: Any,
    wall_s: float,
    received: list[str],
) -> dict[str, Any]:
    summary: dict[str, Any] = {
        "driver": config.driver.kind,
        "clock": "fast" if args.fast else "real",
        "ticks": stats.ticks,
        "robot_time_s": round(stats.ticks * 0.3, 3),
        "wall_s": round(wall_s, 3),
        "ticks_per_s": round(stats.ticks / wall_s, 1) if wall_s > 0 else None,
        "overruns": stats.overruns,
        "missed_ticks": stats.missed_ticks,
        "bumper_stops": stats.bumper_stops,
        "guard_turns": stats.guard_turns,
        "guard_stops": stats.guard_stops,
        "relocations": stats.relocations,
        "retrace_ticks": stats.retrace_ticks,
        "backoffs": stats.backoffs,
        "backoff_ticks": stats.backoff_ticks,
        "max_lateness_ms": round(stats.max_lateness_s * 1000, 3),
        "end_reason": stats.end_reason,
        "signal": received[0] if received else None,
    }
    if learner is not None:
        s = learner.status
        summary.update(
            task=config.learn.task,
            method=config.learn.method,
            converged=bool(s.converged),
            learning_robot_time_s=float(s.robot_time_s),
            generation=int(s.generation),
            checkpoint=str(checkpoints.path) if checkpoints is not None else None,
            checkpoints_written=checkpoints.written if checkpoints is not None else 0,
        )
    return summary


def _write_record(path: Path, driver: Driver) -> None:
    commands = getattr(driver, "commands", None)
    if commands is None:
        raise ConfigError("--record: this body does not record its commands")
    path.write_text(json.dumps([None if c is None else float(c) for c in commands]))


# ------------------------------------------------------------------------------ signals

_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _install_signal_handlers(task: asyncio.Task[Any], received: list[str]) -> None:
    loop = asyncio.get_running_loop()

    def on_signal(sig: signal.Signals) -> None:
        if received:
            log.warning(
                "%s received while already shutting down; still stopping cleanly",
                sig.name,
                extra={"event": "signal", "signal": sig.name},
            )
            return
        received.append(sig.name)
        log.info(
            "%s received: stopping the robot",
            sig.name,
            extra={"event": "signal", "signal": sig.name},
        )
        task.cancel()

    for sig in _SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, on_signal, sig)


def _remove_signal_handlers() -> None:
    loop = asyncio.get_running_loop()
    for sig in _SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.remove_signal_handler(sig)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(1)
