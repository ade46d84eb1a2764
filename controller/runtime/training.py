"""The synchronous training runner: a learner driving the twin as fast as it computes.

``train``, ``evaluate`` and ``bench learning`` all go through :func:`run_learning` and
:func:`evaluate_policy`, so every figure comes from the code path a user runs. The
learner is the same push-style object the asyncio control loop drives; here the twin's
synchronous driver methods replace the awaits, and a ``Relocate`` is a placement.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.learning.api import (
    LearnerSettings,
    Relocate,
    SettingsError,
    check_progress,
    default_settings,
    parse_actions,
)
from controller.learning.base import LearnerBase
from controller.learning.methods import make_learner
from controller.names import Task
from controller.perception.model import Perception
from controller.policy.file import PolicyFile, PolicyFileError, load_policy, save_policy
from controller.policy.greedy import GreedyPolicy
from controller.runtime.backoff import BackOff, BackOffSettings, Outcome
from controller.runtime.guard import CollisionGuard, GuardSettings
from controller.tasks import DoorGeometry, TaskMonitor, followed_wall_side
from drivers.base import TICK_S, Pose
from sim.driver import SimDriver
from sim.maps import MapSpec, load_map
from sim.plot import plot_run

CHECKPOINT = "checkpoint.msgpack"
POLICY = "policy.msgpack"


def default_map(task: str) -> str:
    """The training map of a task."""
    return "door" if task == Task.DOOR_TRAVERSAL else "training"


def default_test_map(task: str) -> str:
    """The map a task's policies are tested in."""
    return "door" if task == Task.DOOR_TRAVERSAL else "test"


@dataclass
class RunResult:
    """One learning run.

    Attributes:
        task: task name.
        method: method name.
        seed: seed.
        converged: the convergence criterion was met before the cap.
        learning_time_s: robot time before the convergence window began (None if not).
        detected_time_s: ``learning_time_s`` plus the window (600 s).
        ticks: control ticks run.
        robot_time_s: robot time used.
        generations: GA generations.
        wall_s: wall-clock seconds.
        policy: path of the written policy file, if any.
        failures: (robot time, ticks of the episode) of each greedy-policy failure.
        window_start: pose (x m, y m, heading deg) where the convergence window began.
    """

    task: str
    method: str
    seed: int
    converged: bool
    learning_time_s: float | None
    detected_time_s: float | None
    ticks: int
    robot_time_s: float
    generations: int
    wall_s: float
    policy: str | None = None
    local_problems: int = 0
    solved_problems: int = 0
    failures: list[tuple[float, int]] = field(default_factory=list)
    policy_file: PolicyFile | None = None
    window_start: tuple[float, float, float] | None = None


def _twin_seed(seed: int) -> np.random.Generator:
    # The twin's noise has its own stream so that learner and world do not interact
    # through one generator.
    return np.random.default_rng([seed, 0x7E1])


def run_learning(
    task: str,
    method: str,
    seed: int,
    *,
    map_name: str | None = None,
    max_minutes: float = 300.0,
    settings: LearnerSettings | None = None,
    perception: Perception | None = None,
    out_dir: str | Path | None = None,
    resume: PolicyFile | None = None,
    progress: Callable[[LearnerBase], None] | None = None,
    progress_every_s: float = 60.0,
    checkpoint_every_s: float = 60.0,
    stop_after_ticks: int | None = None,
    keep_policy: bool = False,
) -> RunResult:
    """Learn ``task`` with ``method`` on the twin until convergence or the cap.

    Args:
        task: task name.
        method: method name.
        seed: seed of the run (learner and twin).
        map_name: training map (default: the task's).
        max_minutes: robot-time cap.
        settings: named settings (defaults: METHOD.md).
        perception: state model (default: the shipped one).
        out_dir: where checkpoints and the final policy go (None: nowhere).
        resume: a checkpoint to continue from.
        progress: called with the learner every ``progress_every_s`` of robot time.
        progress_every_s: progress period in robot time.
        checkpoint_every_s: checkpoint period in robot time (and at stage boundaries).
        stop_after_ticks: stop early (tests of resume).
        keep_policy: put the final policy in ``RunResult.policy_file``.
    """
    import dataclasses

    spec = load_map(map_name or default_map(task))
    base = settings or default_settings(task)
    base = dataclasses.replace(
        base, cycle=dataclasses.replace(base.cycle, max_robot_s=max_minutes * 60.0)
    )
    learner = make_learner(task, method, seed, spec, base, perception=perception, resume=resume)
    assert isinstance(learner, LearnerBase)
    drv = SimDriver(spec, rng=_twin_seed(seed + (learner.ticks if resume else 0)))
    drv.place_sync(learner.random_start())
    out = Path(out_dir) if out_dir is not None else None
    t0 = time.perf_counter()
    last_ckpt = learner.robot_time_s
    last_progress = learner.robot_time_s
    stage_key = (learner.stage, learner.generation)
    ticks_here = 0
    while not learner.converged and not learner.capped:
        obs = drv.observe_sync()
        decision = learner.act(obs)
        if isinstance(decision, Relocate):
            drv.place_sync(decision.pose)
        else:
            drv.command_sync(decision)
            ticks_here += 1
            # The twin keeps every command for tests; a long run needs none of them.
            if len(drv.commands) > 10_000:
                drv.commands.clear()
        key = (learner.stage, learner.generation)
        if out is not None and (
            key != stage_key or learner.robot_time_s - last_ckpt >= checkpoint_every_s
        ):
            save_policy(out / CHECKPOINT, learner.checkpoint())
            last_ckpt = learner.robot_time_s
        stage_key = key
        if progress is not None and learner.robot_time_s - last_progress >= progress_every_s:
            progress(learner)
            last_progress = learner.robot_time_s
        if stop_after_ticks is not None and ticks_here >= stop_after_ticks:
            break
    wall = time.perf_counter() - t0
    policy_path = None
    if out is not None:
        pf = learner.checkpoint()
        save_policy(out / CHECKPOINT, pf)
        if learner.converged or stop_after_ticks is None:
            save_policy(out / POLICY, pf)
            policy_path = str(out / POLICY)
    lt = learner.learning_time_s if learner.converged else None
    return RunResult(
        task=task,
        method=method,
        seed=seed,
        converged=learner.converged,
        learning_time_s=lt,
        detected_time_s=None if lt is None else lt + base.cycle.converge_ticks * TICK_S,
        ticks=learner.ticks,
        robot_time_s=learner.robot_time_s,
        generations=learner.generation,
        wall_s=wall,
        policy=policy_path,
        local_problems=int(getattr(learner, "local_problems", 0)),
        solved_problems=int(getattr(learner, "solved_problems", 0)),
        failures=[(f.robot_time_s, f.run_ticks) for f in learner.failures if f.greedy],
        policy_file=learner.checkpoint() if keep_policy else None,
        window_start=_pose_tuple(learner.converged_from) if learner.converged else None,
    )


def _pose_tuple(pose: Pose | None) -> tuple[float, float, float] | None:
    if pose is None:
        return None
    return (pose.x, pose.y, float(np.degrees(pose.heading)))


def _door_for(pf: PolicyFile, map_spec: MapSpec) -> DoorGeometry | None:
    """The door a policy's task scores against in ``map_spec`` (None for wall following)."""
    if pf.task != Task.DOOR_TRAVERSAL:
        return None
    if map_spec.door is None:
        raise PolicyFileError(f"map {map_spec.name!r} has no door for a door policy")
    return DoorGeometry(map_spec.door.a, map_spec.door.b)


@dataclass
class RedriveResult:
    """A converged policy driven again from where its convergence window began.

    Attributes:
        windows: re-drives run, each with its own sonar-noise stream.
        passed: re-drives that ran ``ticks`` ticks without a failure.
        clean_ticks: ticks before the first failure of each re-drive (at most ``ticks``).
    """

    windows: int
    passed: int
    clean_ticks: list[int]


def learner_settings_from_flags(
    args: argparse.Namespace, actions: tuple[float, ...] | None
) -> LearnerSettings:
    """The task's default settings with what the flags ``train`` and ``bench learning``
    share (:func:`controller.cli.commands.learner_flags.add_learner_flags`) ask; ``actions``
    are the turn rates already parsed (or a checkpoint's)."""
    base = default_settings(args.task)
    cycle: dict[str, Any] = {}
    if args.extend_pins is not None:
        cycle["extend_pins"] = bool(args.extend_pins)
    if args.adopt_at_progress is not None:
        cycle["adopt_at_progress"] = bool(args.adopt_at_progress)
    if args.progress is not None:
        cycle["progress_m"] = check_progress(args.progress, "--progress")
    if args.window_segment:
        if args.window_segment < 0:
            raise SettingsError("--window-segment must be 0 (off) or a number of ticks")
        cycle["window_segment_ticks"] = int(args.window_segment)
    if cycle:
        base = dataclasses.replace(base, cycle=dataclasses.replace(base.cycle, **cycle))
    if actions is not None:
        base = dataclasses.replace(base, actions_deg_s=actions)
    return base


def redrive_policy(
    pf: PolicyFile,
    map_spec: MapSpec,
    start: tuple[float, float, float],
    *,
    windows: int = 10,
    ticks: int = 2000,
    seed: int = 0,
    segment_ticks: int = 0,
) -> RedriveResult:
    """Drive ``pf``'s greedy policy ``windows`` times from ``start`` with fresh noise.

    The convergence criterion is one window of ``ticks`` failure-free greedy ticks, and
    the only thing that differs between two drives of one policy from one pose is the
    sonar noise (about 1 %). How often the converged policy passes that window again
    tells a policy that holds from one whose window was a lucky draw. A crossed door
    puts the robot at a start pose, as the learner does, and the window goes on; with
    ``segment_ticks`` the robot is put at a random start every that many ticks, as a
    learner with ``window_segment_ticks`` does.
    """
    policy = GreedyPolicy(pf)
    door = _door_for(pf, map_spec)
    clean: list[int] = []
    for k in range(windows):
        # A stream of its own, apart from the learning run's ([seed, 0x7E1]).
        rng = np.random.default_rng([seed, k, 0x5EED])
        pose = Pose.from_deg(*start)
        drv = SimDriver(map_spec, start=pose, rng=rng)
        mon = TaskMonitor(pf.task, door)
        mon.reset(pose)
        n = 0
        moved = False
        while True:
            # The learner's own test: the observation after the last tick of the
            # window must not fail either.
            obs = drv.observe_sync()
            out = mon.step(obs)
            if out.failed or n >= ticks:
                break
            segment_ends = segment_ticks > 0 and n > 0 and n % segment_ticks == 0
            if out.succeeded or (segment_ends and not moved):
                sx, sy, sh = map_spec.starts[int(rng.integers(len(map_spec.starts)))]
                drv.place_sync(Pose.from_deg(sx, sy, sh))
                mon.reset(Pose.from_deg(sx, sy, sh))
                moved = True
                continue
            moved = False
            n += 1
            drv.command_sync(policy.decide(obs))
        clean.append(n)
    return RedriveResult(
        windows=windows, passed=sum(1 for c in clean if c >= ticks), clean_ticks=clean
    )


@dataclass
class EvalResult:
    """A greedy policy driven in a map.

    Attributes:
        map: map name.
        ticks: ticks run.
        negative_reinforcements: ticks with a negative reinforcement.
        failures: times the failure rule fired (the robot then carries on).
        collisions: contact onsets counted by the twin.
        fraction_ok: share of ticks without negative reinforcement.
        longest_run: longest stretch without a failure, ticks.
        backoffs: times a contact held the robot and it was backed away from it, as
            the control loop does on a deployed robot.
        stuck_ticks: ticks left when the robot could not be backed free (boxed in, or
            several back-offs in a row left it held: the loop ends such a run); they
            count as negative.
        contacts: where the robot's centre was, ``(x, y)`` in metres, at each tick a
            bumper closed after a tick it was open: the places a policy meets walls.
        guarded: the collision guard (:mod:`controller.runtime.guard`) checked every turn.
        guard_bent: ticks the guard replaced the policy's turn by the nearest clear one.
        guard_spun: ticks the guard stopped the robot and turned it in place.
    """

    map: str
    ticks: int
    negative_reinforcements: int
    failures: int
    collisions: int
    fraction_ok: float
    longest_run: int
    policy_id: str
    backoffs: int = 0
    stuck_ticks: int = 0
    contacts: list[tuple[float, float]] = field(default_factory=list)
    guarded: bool = False
    guard_bent: int = 0
    guard_spun: int = 0


def evaluate_policy(
    pf: PolicyFile,
    map_spec: MapSpec,
    *,
    minutes: float = 10.0,
    seed: int = 0,
    record: list[tuple[float, float, float]] | None = None,
    hits: list[Any] | None = None,
    backoff: bool = True,
    guard: GuardSettings | None = None,
) -> EvalResult:
    """Drive ``pf``'s greedy policy for ``minutes`` of robot time and score it.

    The robot starts at the map's start ``seed % len(starts)`` and is never placed
    again: a failure is counted and the policy carries on, as on a real floor. A
    contact that holds the robot (closed on two ticks in a row) is backed away from
    as the control loop does (:mod:`controller.runtime.backoff`): the task drives forward
    only, so without it a robot against a wall would stay there for the rest of the
    run, which no deployed robot does. Back-off ticks are scored like any other;
    ``backoff=False`` leaves a held robot where it is (the policy alone). With
    ``guard``, every turn the policy chooses passes the collision guard first, as it
    does in a control loop configured with one.
    """
    policy = GreedyPolicy(pf)
    guarding = (
        CollisionGuard(pf.actions_deg_s, guard, wall_side=followed_wall_side(pf.task))
        if guard is not None
        else None
    )
    x, y, h = map_spec.starts[seed % len(map_spec.starts)]
    drv = SimDriver(map_spec, start=Pose.from_deg(x, y, h), rng=_twin_seed(10_000 + seed))
    door = _door_for(pf, map_spec)
    mon = TaskMonitor(pf.task, door)
    mon.reset(Pose.from_deg(x, y, h))
    n = round(minutes * 60.0 / TICK_S)
    neg = failures = run = longest = 0
    backoff_on = backoff
    backoff_settings = BackOffSettings()
    backing: BackOff | None = None
    attempts = backoffs = stuck = 0
    prev_bumped = False
    # Kept apart from ``prev_bumped``, which a back-off that leaves the robot held sets.
    was_bumped = False
    contacts: list[tuple[float, float]] = []
    for i in range(n):
        obs = drv.observe_sync()
        if obs.bumped and not was_bumped:
            contacts.append((round(obs.pose.x, 3), round(obs.pose.y, 3)))
        was_bumped = obs.bumped
        out = mon.step(obs)
        neg += out.reward < 0
        if record is not None:
            record.append((obs.pose.x, obs.pose.y, obs.pose.heading))
        if hits is not None:
            hits.append(drv.twin.last_sonar_hits().copy())
        if out.failed:
            failures += 1
            longest = max(longest, run)
            run = 0
            mon.streak = 0
        else:
            run += 1
        if out.succeeded and pf.task == Task.DOOR_TRAVERSAL:
            # A crossed door: the next traversal starts from another start pose.
            sx, sy, sh = map_spec.starts[(failures + run) % len(map_spec.starts)]
            drv.place_sync(Pose.from_deg(sx, sy, sh))
            mon.reset(Pose.from_deg(sx, sy, sh))
            if guarding is not None:
                guarding.reset()
            prev_bumped = was_bumped = False
            backing = None
            continue
        held = obs.bumped and prev_bumped
        prev_bumped = obs.bumped
        if backoff_on and backing is None and held:
            if BackOff.boxed_in(obs) or attempts >= backoff_settings.max_attempts:
                stuck = n - 1 - i
                break
            backing = BackOff(obs, backoff_settings)
            attempts += 1
            backoffs += 1
        if backing is not None:
            motion = backing.step(obs)
            if motion is not None:
                drv.command_sync(motion[0], speed_m_s=motion[1])
                continue
            if backing.outcome is Outcome.FREE:
                attempts = 0
            else:
                # Still held or blocked: a contact still there next tick starts
                # another back-off.
                prev_bumped = True
                drv.stop_sync()
                backing = None
                continue
            backing = None
        if obs.bumped and backoff_on:
            # The loop's safety rule: a closed bumper stops the robot in the same tick.
            drv.stop_sync()
            continue
        if guarding is None:
            drv.command_sync(policy.decide(obs))
        else:
            turn, speed = guarding.check(obs, policy.decide(obs))
            drv.command_sync(turn, speed_m_s=speed)
    longest = max(longest, run)
    neg += stuck
    return EvalResult(
        map=map_spec.name,
        ticks=n,
        negative_reinforcements=int(neg),
        failures=failures,
        collisions=int(drv.twin.collisions),
        fraction_ok=1.0 - neg / n,
        longest_run=longest,
        policy_id=pf.policy_id,
        backoffs=backoffs,
        stuck_ticks=stuck,
        contacts=contacts,
        guarded=guarding is not None,
        guard_bent=0 if guarding is None else guarding.bent,
        guard_spun=0 if guarding is None else guarding.spun,
    )


def _progress_line(learner: LearnerBase) -> None:
    st = learner.status
    m, s = divmod(int(st.robot_time_s), 60)
    print(
        f"[{learner.method} seed {learner.seed}] robot {m:3d} min {s:02d} s  "
        f"stage {st.stage:8s} population {st.population:2d}  clean run {st.clean_run:5d}  "
        f"generation {st.generation}",
        file=sys.stderr,
        flush=True,
    )


def train_command(args: argparse.Namespace) -> int:
    """``nomad-learn train``."""
    resume = None
    out_dir = args.out
    if args.resume:
        ckpt = Path(args.resume) / CHECKPOINT
        resume = load_policy(ckpt, expect_task=args.task)
        prov = resume.provenance
        if prov.get("method") != args.method:
            raise PolicyFileError(
                f"{ckpt}: checkpoint of method {prov.get('method')!r}, not {args.method!r}"
            )
        out_dir = out_dir or args.resume
    if out_dir is None:
        out_dir = f"runs/{args.task}-{args.method}-{args.seed}"
    seed = int(resume.provenance.get("seed", args.seed)) if resume else int(args.seed)
    perception = None
    if resume is not None:
        # A checkpoint carries the model its state numbers belong to.
        perception = Perception.from_params(resume.perception)
        if args.perception and Perception.load(args.perception).content_hash != (
            perception.content_hash
        ):
            raise PolicyFileError(
                f"{args.perception} is not the perception model the checkpoint was learnt with "
                f"({resume.perception_hash})"
            )
    elif args.perception:
        perception = Perception.load(args.perception)
    actions = parse_actions(args.actions) if args.actions else None
    if resume is not None:
        # A checkpoint's action indices belong to its own turn rates.
        kept = tuple(float(a) for a in resume.actions_deg_s)
        if actions is not None and actions != kept:
            raise PolicyFileError(
                f"--actions {args.actions} differ from the checkpoint's turn rates {list(kept)}"
            )
        actions = kept
    settings = learner_settings_from_flags(args, actions)
    result = run_learning(
        args.task,
        args.method,
        seed,
        map_name=args.map,
        max_minutes=float(args.max_minutes),
        settings=settings,
        out_dir=out_dir,
        resume=resume,
        perception=perception,
        progress=None if args.quiet else _progress_line,
    )
    summary = asdict(result)
    summary.pop("failures")
    summary.pop("policy_file")
    if args.json:
        print(json.dumps(summary))
    else:
        state = "converged" if result.converged else "did not converge"
        lt = result.learning_time_s
        extra = f" after {lt / 60:.1f} robot-minutes" if lt is not None else ""
        print(f"{args.task} {args.method} seed {seed}: {state}{extra}; policy {result.policy}")
    return 0


def evaluate_command(args: argparse.Namespace) -> int:
    """``nomad-learn evaluate``."""
    pf = load_policy(args.policy)
    spec = load_map(args.map or default_test_map(pf.task))
    poses: list[tuple[float, float, float]] = []
    hits: list[Any] = []
    res = evaluate_policy(
        pf,
        spec,
        minutes=float(args.minutes),
        seed=int(args.seed),
        record=poses if args.plot else None,
        hits=hits if args.plot else None,
        guard=GuardSettings() if args.guard else None,
    )
    if args.plot:

        plot_run(
            spec,
            poses,
            hits[::3],
            args.plot,
            contacts=res.contacts,
            title=f"{pf.task} policy {pf.policy_id} in {spec.name}: "
            f"{100 * res.fraction_ok:.1f} % clean, {res.collisions} collisions",
        )
    if args.json:
        print(json.dumps(asdict(res)))
    else:
        print(
            f"{spec.name}: {res.ticks} ticks, {100 * res.fraction_ok:.1f} % clean, "
            f"{res.failures} failures, {res.collisions} collisions, "
            f"longest run {res.longest_run}"
            + (
                f"; the guard bent {res.guard_bent} turns and turned in place on "
                f"{res.guard_spun} ticks"
                if res.guarded
                else ""
            )
        )
        if res.contacts:
            shown = ", ".join(f"({x:.2f}, {y:.2f})" for x, y in res.contacts[:10])
            more = f" and {len(res.contacts) - 10} more" if len(res.contacts) > 10 else ""
            print(f"contacts at (x, y) m: {shown}{more}")
    return 0


__all__ = [
    "EvalResult",
    "RunResult",

    "evaluate_policy",
    "run_learning",
]
