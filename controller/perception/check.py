"""The perception gate: can the states hold a wall follower at all?

A hand-written sonar wall follower drives a wandering robot in the training map (the
follower's action, with random disturbances so that the scans cover recoveries too);
each scan is labelled with the follower's own choice. The most frequent label per state
is the *projected tabular policy*; its action purity (the share of scans whose label is
their state's most frequent one) says how much of the follower the states can express,
and running the table in ``training`` and ``test`` says whether that is enough: a state
space whose best table cannot run 2000 ticks without a failure cannot converge by the
paper's criterion, whatever the learner.

Door traversal has a gate of its own: the door scans' wanderer steers at the door centre
by odometry, a controller no sonar state sees; projected onto the door states and driven
through door episodes from the map's starts, it says how well a table over those states
can cross at all, as failures per 100 episodes, against which a learnt door policy's
table (``--policy``) is measured the same way.

The same wandering scans fit the perception maps (``nomad-learn perception fit``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.names import Task
from controller.perception.close_ahead import close_ahead, reflex_action
from controller.perception.model import (
    SONAR_GROUPS,
    Perception,
    fit_perception,
)
from controller.tasks import (
    ACTIONS_DEG_S,
    DoorGeometry,
    TaskMonitor,
    TaskSettings,
    default_map,
    right_wall_distance_m,
)
from drivers.base import SONAR_RING_RADIUS_M, Observation, Pose
from sim.driver import SimDriver
from sim.maps import MapError, MapSpec, load_map

#: The room the hand-written follower drives in for the gate, the fits and the reflex's
#: near-miss states: ``training``, the room the shipped states and reflex were measured
#: over, whatever room a task is learnt in.
FOLLOWER_MAP = "training"

# The follower's constants: the best of a grid over gains, target and turning distances
# at the learner's nine turn rates, judged by the competence bar in `test`, `corridor` and
# `room` (docs/experiments/competence.md#what-stops-a-policy-in-test).
FOLLOW_GAIN = 5.0  # rad/s per metre of distance error
ALIGN_GAIN = 4.0  # rad/s per metre of back-right minus front-right range
GAP_FAR_SIDE_M = 1.1  # the wall left the band but sonar 13 or 14 sees one within this ...
GAP_TURN_DEG_S = -10.0  # ... so turn right no faster than this: a recess, to cross
TARGET_M = 0.55
BAND_FAR_M = TaskSettings().band_m[1]  # beyond this the wall is out of the task's band
DOOR_STEER_GAIN = 2.0  # deg/s of turn per degree of bearing to the door centre


def hand_follower_deg_s(sonar_m: npt.NDArray[np.float64]) -> float:
    """A proportional right-wall follower on the sonar distance estimate (deg/s).

    Where the wall on the right falls away but its far side is in sight ahead-right (a
    recess, a door's jamb), it crosses rather than turning in as at a convex corner.
    """
    s = sonar_m
    if close_ahead(s):
        return ACTIONS_DEG_S[reflex_action(ACTIONS_DEG_S)]
    d = right_wall_distance_m(s)
    w = math.degrees(-FOLLOW_GAIN * (d - TARGET_M) + ALIGN_GAIN * (s[11] - s[13]))
    if d > BAND_FAR_M and min(s[13], s[14]) + SONAR_RING_RADIUS_M < GAP_FAR_SIDE_M:
        w = max(w, GAP_TURN_DEG_S)
    return float(np.clip(w, min(ACTIONS_DEG_S), max(ACTIONS_DEG_S)))


class FollowerPolicy:
    """The hand-written follower as a policy a drive can run, at the nearest of the
    learner's turn rates (as its projection is), beside the tables projected from it."""

    policy_id = "hand-follower"
    last_state: int | None = None

    def decide(self, obs: Observation) -> float:
        """The follower's turn for this observation, at the nearest turn rate."""
        return ACTIONS_DEG_S[nearest_action(hand_follower_deg_s(obs.sonar_m))]


def door_steering_deg_s(pose: Pose, door: DoorGeometry, crossed: bool) -> float:
    """Steer at the door centre by odometry, and straight on once the door is crossed
    (deg/s): the door scans' wanderer, and the controller the door gate projects."""
    cx, cy = door.centre
    target = math.atan2(cy - pose.y, cx - pose.x) if not crossed else pose.heading
    err = (target - pose.heading + math.pi) % (2 * math.pi) - math.pi
    turn = DOOR_STEER_GAIN * math.degrees(err)
    return float(np.clip(turn, min(ACTIONS_DEG_S), max(ACTIONS_DEG_S)))


def nearest_action(turn_deg_s: float) -> int:
    """Index of the turn rate closest to ``turn_deg_s``."""
    return int(np.argmin([abs(a - turn_deg_s) for a in ACTIONS_DEG_S]))


class _Disturbance:
    """Now and then a random turn held for 2 to 7 ticks (``disturb`` / 4 a tick to start one),
    so that the scans also show the robot too close, too far and askew."""

    def __init__(self, rng: np.random.Generator, disturb: float) -> None:
        self.rng = rng
        self.disturb = disturb
        self.hold = 0
        self.held = 0.0

    def turn(self) -> float | None:
        """The held turn for this tick, or None when the driver steers itself."""
        if self.hold == 0 and self.rng.random() < self.disturb / 4:
            self.hold = int(self.rng.integers(2, 8))
            self.held = float(self.rng.choice(ACTIONS_DEG_S))
        if self.hold > 0:
            self.hold -= 1
            return self.held
        return None


def gather_scans(
    map_spec: str | MapSpec, n: int, seed: int, *, disturb: float = 0.25
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Scans of a wandering robot and the follower's action for each.

    The follower drives, but with probability ``disturb`` a tick a random turn is held
    for a few ticks, so the robot also sees itself too close, too far and askew.
    """
    rng = np.random.default_rng(seed)
    drv = SimDriver(map_spec, rng=np.random.default_rng(seed + 1))
    spec = drv.map_spec
    mon = TaskMonitor(Task.WALL_FOLLOWING)
    scans = np.zeros((n, 16))
    labels = np.zeros(n, dtype=np.int64)
    disturbance = _Disturbance(rng, disturb)
    for i in range(n):
        obs = drv.observe_sync()
        out = mon.step(obs)
        scans[i] = obs.sonar_m
        labels[i] = nearest_action(hand_follower_deg_s(obs.sonar_m))
        if out.failed or obs.bumped:
            x, y, h = spec.starts[int(rng.integers(len(spec.starts)))]
            drv.place_sync(Pose.from_deg(x, y, h + float(rng.uniform(-20, 20))))
            mon.reset()
            continue
        held = disturbance.turn()
        drv.command_sync(ACTIONS_DEG_S[labels[i]] if held is None else held)
    return scans, labels


def _door_map() -> tuple[MapSpec, DoorGeometry]:
    spec = load_map(default_map(Task.DOOR_TRAVERSAL))
    assert spec.door is not None
    return spec, DoorGeometry(spec.door.a, spec.door.b)


def gather_door_scans(
    n: int, seed: int, *, disturb: float = 0.25
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Scans of a robot heading for the door of the ``door`` map, with disturbances, and
    for each the door steering's action (:func:`door_steering_deg_s`, nearest turn rate).

    The wanderer steers at the door centre by odometry (what a door-traversal episode
    sees), holding a random turn now and then; every episode starts from a map start
    with some jitter and ends past the door or on a failure.
    """
    rng = np.random.default_rng(seed)
    spec, door = _door_map()
    drv = SimDriver(spec, rng=np.random.default_rng(seed + 1))
    mon = TaskMonitor(Task.DOOR_TRAVERSAL, door)
    scans = np.zeros((n, 16))
    labels = np.zeros(n, dtype=np.int64)
    disturbance = _Disturbance(rng, disturb)

    def restart() -> None:
        x, y, h = spec.starts[int(rng.integers(len(spec.starts)))]
        pose = Pose.from_deg(
            x + float(rng.uniform(-0.2, 0.2)),
            y + float(rng.uniform(-0.2, 0.2)),
            h + float(rng.uniform(-25, 25)),
        )
        drv.place_sync(pose)
        mon.reset(pose)

    restart()
    for i in range(n):
        obs = drv.observe_sync()
        out = mon.step(obs)
        scans[i] = obs.sonar_m
        steer = door_steering_deg_s(obs.pose, door, mon.crossed)
        labels[i] = nearest_action(steer)
        if out.failed or out.succeeded:
            restart()
            continue
        held = disturbance.turn()
        # The wanderer steers at the rate itself, not the nearest turn rate: the scans
        # a fit sees stay those of every earlier fit with the same seed.
        drv.command_sync(steer if held is None else held)
    return scans, labels


def label_counts(
    perception: Perception, scans: npt.NDArray[np.float64], labels: npt.NDArray[np.int64]
) -> npt.NDArray[np.float64]:
    """How many scans of each state ``(n_states, actions)`` carry each label."""
    counts = np.zeros((perception.n_states, len(ACTIONS_DEG_S)))
    np.add.at(counts, (perception.states(scans), labels), 1.0)
    return counts


def project(
    perception: Perception, scans: npt.NDArray[np.float64], labels: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], float, int]:
    """The most frequent label per state, the action purity, and states used."""
    n_a = len(ACTIONS_DEG_S)
    counts = label_counts(perception, scans, labels)
    table = np.argmax(counts, axis=1).astype(np.int64)
    unseen = counts.sum(axis=1) == 0
    table[unseen] = n_a // 2  # straight ahead where the follower never was
    purity = float(counts.max(axis=1).sum() / max(1, len(labels)))
    return table, purity, int((~unseen).sum())


#: A controller by its turn rate (deg/s) for an observation: a projected table, or the
#: greedy policy a robot runs (``controller.policy.greedy.GreedyPolicy.decide``).
Turn = Callable[[Observation], float]


def projected_turn(perception: Perception, table: npt.NDArray[np.int64]) -> Turn:
    """The turn rate of a projected table (indices into the default turn rates)."""

    previous: npt.NDArray[np.float64] | None = None

    def turn(obs: Observation) -> float:
        nonlocal previous
        scan = np.asarray(obs.sonar_m, dtype=np.float64)
        state = perception.state(perception.steadied(scan, previous))
        previous = scan.copy()  # the observation's array may be the driver's own
        return float(ACTIONS_DEG_S[int(table[state])])

    return turn


@dataclass
class TableRun:
    """How a tabular policy drove in one map."""

    ticks: int
    failures: int
    longest_run: int
    failures_per_1000_ticks: float
    negative_fraction: float
    collisions: int


def run_table(turn: Turn, map_name: str, ticks: int, seed: int) -> TableRun:
    """Drive a controller; after a failure start again from a map start."""
    rng = np.random.default_rng(seed)
    drv = SimDriver(map_name, rng=np.random.default_rng(seed + 7))
    spec = drv.map_spec
    mon = TaskMonitor(Task.WALL_FOLLOWING)
    run = longest = failures = neg = 0
    for _ in range(ticks):
        obs = drv.observe_sync()
        out = mon.step(obs)
        neg += out.reward < 0
        if out.failed:
            failures += 1
            longest = max(longest, run)
            run = 0
            x, y, h = spec.starts[int(rng.integers(len(spec.starts)))]
            drv.place_sync(Pose.from_deg(x, y, h))
            mon.reset()
            continue
        run += 1
        drv.command_sync(turn(obs))
    longest = max(longest, run)
    return TableRun(
        ticks=ticks,
        failures=failures,
        longest_run=longest,
        failures_per_1000_ticks=1000.0 * failures / ticks,
        negative_fraction=neg / ticks,
        collisions=int(drv.twin.collisions),
    )


@dataclass
class DoorRun:
    """How a controller crossed the door in door episodes from the map's starts.

    Attributes:
        ticks: ticks driven.
        crossings: episodes ended by a success (the door crossed and left behind).
        failures: episodes ended by the failure rule.
        failures_per_100_episodes: failures per hundred ended episodes.
        longest_run: most ticks in a row without a failure.
        collisions: contact onsets.
        negative_fraction: share of ticks with a negative reinforcement.
    """

    ticks: int
    crossings: int
    failures: int
    failures_per_100_episodes: float
    longest_run: int
    collisions: int
    negative_fraction: float


def run_door(choose: Callable[[Observation, bool], float], ticks: int, seed: int) -> DoorRun:
    """Drive door episodes with ``choose(observation, crossed) -> deg/s``.

    Each episode starts at the next of the ``door`` map's starts, beginning with start
    ``seed``, and ends at a success or a failure: a policy's evaluation restarts the
    same way after a success, and here a failure restarts it too, so that every episode
    counts alike.
    """
    spec, door = _door_map()
    drv = SimDriver(spec, rng=np.random.default_rng(seed + 7))
    mon = TaskMonitor(Task.DOOR_TRAVERSAL, door)
    episode = seed

    def restart() -> None:
        nonlocal episode
        x, y, h = spec.starts[episode % len(spec.starts)]
        episode += 1
        pose = Pose.from_deg(x, y, h)
        drv.place_sync(pose)
        mon.reset(pose)

    restart()
    crossings = failures = neg = run = longest = 0
    for _ in range(ticks):
        obs = drv.observe_sync()
        out = mon.step(obs)
        neg += out.reward < 0
        if out.failed or out.succeeded:
            crossings += out.succeeded
            failures += out.failed
            longest = max(longest, run)
            run = 0 if out.failed else run + 1
            restart()
            continue
        run += 1
        drv.command_sync(choose(obs, mon.crossed))
    longest = max(longest, run)
    return DoorRun(
        ticks=ticks,
        crossings=crossings,
        failures=failures,
        failures_per_100_episodes=100.0 * failures / max(1, crossings + failures),
        longest_run=longest,
        collisions=int(drv.twin.collisions),
        negative_fraction=neg / ticks,
    )


def _gate_header(perception: Perception, purity: float, used: int) -> dict[str, Any]:
    return {
        "n_states": perception.n_states,
        "states_used": used,
        "purity": purity,
        "perception_hash": perception.content_hash,
        "layers": perception.layers,
        "nearest_of": perception.nearest_of,
    }


def gate(
    perception: Perception,
    ticks: int,
    seed: int,
    policy: Turn | None = None,
    scans_map: str | MapSpec | None = None,
) -> tuple[dict[str, Any], npt.NDArray[np.int64]]:
    """Wall following: purity and projected-table runs in ``training`` and ``test``
    (and, with ``policy``, its runs beside them); and the projected table itself.

    The follower's scans, whose labels make the projection, are gathered in
    ``scans_map`` (None: the task's training map): a model fitted in another world is
    projected from that world's scans.
    """
    if scans_map is None:
        scans_map = FOLLOWER_MAP
    spec = scans_map if isinstance(scans_map, MapSpec) else load_map(scans_map)
    scans, labels = gather_scans(spec, max(ticks * 3, 10_000), seed)
    table, purity, used = project(perception, scans, labels)
    projected = projected_turn(perception, table)
    maps = {m: asdict(run_table(projected, m, ticks, seed)) for m in (FOLLOWER_MAP, "test")}
    out = _gate_header(perception, purity, used) | {
        "task": Task.WALL_FOLLOWING,
        "scans_map": spec.name,
        "maps": maps,
        "training": maps["training"],
        "test": maps["test"],
        "passes": all(v["longest_run"] >= 2000 for v in maps.values()) if ticks >= 2000 else None,
    }
    if policy is not None:
        out["policy"] = {
            "maps": {m: asdict(run_table(policy, m, ticks, seed)) for m in (FOLLOWER_MAP, "test")}
        }
    return out, table


def door_gate(
    perception: Perception, ticks: int, seed: int, policy: Turn | None = None
) -> tuple[dict[str, Any], npt.NDArray[np.int64]]:
    """Door traversal: the door steering itself (at the nearest turn rates), its table
    projected onto the states, and with ``policy`` that controller, each driven ``ticks``
    ticks of door episodes (:func:`run_door`); and the projected table itself."""
    _, door = _door_map()
    scans, labels = gather_door_scans(max(ticks * 3, 30_000), seed)
    table, purity, used = project(perception, scans, labels)
    projected = projected_turn(perception, table)

    def steering(obs: Observation, crossed: bool) -> float:
        return ACTIONS_DEG_S[nearest_action(door_steering_deg_s(obs.pose, door, crossed))]

    runs = {
        "steering": run_door(steering, ticks, seed),
        "table": run_door(lambda obs, crossed: projected(obs), ticks, seed),
    }
    if policy is not None:
        runs["policy"] = run_door(lambda obs, crossed: policy(obs), ticks, seed)
    result = _gate_header(perception, purity, used) | {
        "task": Task.DOOR_TRAVERSAL,
        "runs": {name: asdict(run) for name, run in runs.items()},
        "passes": runs["table"].longest_run >= 2000 if ticks >= 2000 else None,
    }
    return result, table


def fit_command(args: argparse.Namespace) -> int:
    """``nomad-learn perception fit``."""
    t0 = time.perf_counter()
    map_name = "door" if args.task == Task.DOOR_TRAVERSAL else (args.map or FOLLOWER_MAP)
    if args.task == Task.DOOR_TRAVERSAL:
        if args.map is not None:
            # The door scans come from the door scenario's own start poses, not from a map.
            print("nomad-learn: --map is for wall following only", file=sys.stderr)
            return 2
        scans, _ = gather_door_scans(int(args.ticks), int(args.seed), disturb=float(args.disturb))
    else:
        try:
            spec = load_map(map_name)
        except MapError as exc:
            print(f"nomad-learn: {exc}", file=sys.stderr)
            return 2
        scans, _ = gather_scans(spec, int(args.ticks), int(args.seed), disturb=float(args.disturb))
    n = int(args.l1_units)
    model = fit_perception(
        scans,
        np.random.default_rng(args.seed),
        layers=int(args.layers),
        l1_shape=(n, n),
        groups=SONAR_GROUPS[args.groups],
        n_states=args.state_grid[0] * args.state_grid[1],
        l2_shape=args.state_grid,
        nearest=int(args.nearest_of),
        max_m=float(args.max_range),
    )
    # Options of how the states are read, not of the fit: the maps are the same either way.
    if args.close_ahead:
        model = model.with_close_ahead()
    if args.min2:
        model = model.with_min2()
    model.save(Path(args.out))
    out = {
        "out": str(args.out),
        "perception_hash": model.content_hash,
        "layers": model.layers,
        "nearest_of": model.nearest_of,
        "max_m": model.max_m,
        "scans": len(scans),
        "map": map_name,
        "wall_s": time.perf_counter() - t0,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"wrote {args.out} ({model.content_hash}, {len(scans)} scans)", file=sys.stderr)
    return 0
