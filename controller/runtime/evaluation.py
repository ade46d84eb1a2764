"""Scoring a learnt policy on the twin, through the control loop a robot runs.

``evaluate`` and every bench drive a policy here: the same :class:`ControlLoop` and
:class:`~controller.runtime.step.TickStep` as ``run`` (bumper stop, back-off, guard),
on the fast clock, scored by the task's own rules
(:class:`~controller.runtime.score.TaskScore`). ``run --driver sim --fast`` with the
same policy, map, seed and ticks reports the same figures.
"""

from __future__ import annotations

import statistics
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.names import Task
from controller.perception.check import FollowerPolicy
from controller.perception.model import default_perception
from controller.policy.file import PolicyFile, PolicyFileError
from controller.policy.greedy import GreedyPolicy
from controller.runtime.backoff import BackOffSettings
from controller.runtime.brain import Policy
from controller.runtime.guard import CollisionGuard, GuardSettings
from controller.runtime.loop import ControlLoop, TickRecord, Watcher
from controller.runtime.score import TaskScore
from controller.runtime.step import RobotStuckError, TickStep
from controller.runtime.training import drive, twin_noise
from controller.runtime.wall_search import WallSearch, WallSearchSettings
from controller.tasks import ACTIONS_DEG_S, DoorGeometry, TaskMonitor, followed_wall_side
from drivers.base import TICK_S, Pose
from sim.driver import SimDriver
from sim.maps import MapSpec, load_map

#: The competence bar of a policy in a room: a drive of this many robot-minutes with no
#: contact and at least :data:`BAR_CLEAN` of its ticks clean.
BAR_MINUTES = 10.0
BAR_CLEAN = 0.95


def meets_bar(drive: Mapping[str, Any]) -> bool:
    """A drive (:class:`EvalResult` as a dict) met the bar: no contact, clean enough."""
    return bool(drive["collisions"] == 0 and drive["fraction_ok"] >= BAR_CLEAN)


def room_stats(drives: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A room's drives: how many meet the bar, and how the others fail it."""
    return {
        "drives": len(drives),
        "meeting_bar": sum(1 for d in drives if meets_bar(d)),
        "fraction_ok_mean": statistics.mean(d["fraction_ok"] for d in drives) if drives else None,
        "fraction_ok_min": min(d["fraction_ok"] for d in drives) if drives else None,
        "collisions_total": sum(d["collisions"] for d in drives),
        "runs_with_collision": sum(1 for d in drives if d["collisions"] > 0),
        "longest_negative_max": max((d.get("longest_negative", 0) for d in drives), default=0),
        "far_ticks_total": sum(d.get("far_ticks", 0) for d in drives),
        "negative_total": sum(d.get("negative_reinforcements", 0) for d in drives),
    }


def door_of(task: str, map_spec: MapSpec) -> DoorGeometry | None:
    """The door a task scores against in ``map_spec`` (None for wall following).

    Raises:
        PolicyFileError: a door-traversal policy in a map with no door.
    """
    if task != Task.DOOR_TRAVERSAL:
        return None
    if map_spec.door is None:
        raise PolicyFileError(f"map {map_spec.name!r} has no door for a door policy")
    return DoorGeometry(map_spec.door.a, map_spec.door.b)


def next_start(map_spec: MapSpec) -> Callable[[TaskScore], Pose]:
    """Where a policy's next episode starts after a crossed door: the map's starts in turn."""

    def restart(score: TaskScore) -> Pose:
        x, y, h = map_spec.starts[(score.failures + score.clean_run) % len(map_spec.starts)]
        return Pose.from_deg(x, y, h)

    return restart


def policy_guard(
    pf: PolicyFile, settings: GuardSettings | None, door: DoorGeometry | None = None
) -> CollisionGuard | None:
    """The collision guard for ``pf``: its own turn rates, its task's wall side, and for a
    door policy, turns in place towards the ``door``'s centre."""
    if settings is None:
        return None
    return CollisionGuard(
        pf.actions_deg_s,
        settings,
        wall_side=followed_wall_side(pf.task),
        face=door.centre if door is not None else None,
    )


def policy_search(pf: PolicyFile, settings: WallSearchSettings | None) -> WallSearch | None:
    """The lost-wall rule for ``pf``: wall-following policies only (None: off)."""
    if settings is None or followed_wall_side(pf.task) is None:
        return None
    return WallSearch(settings)


def policy_step(
    pf: PolicyFile,
    map_spec: MapSpec,
    *,
    start: Pose,
    can_place: bool,
    guard: GuardSettings | None,
    search: WallSearchSettings | None = None,
    backoff: bool = True,
) -> TickStep:
    """The tick's safety rules for driving ``pf`` in ``map_spec``, scored by its task.

    Args:
        pf: the policy.
        map_spec: the map (its door, for door traversal; its starts, after a success).
        start: where the drive starts (the score's first episode).
        can_place: the body can be placed (the twin): a crossed door restarts there.
        guard: the collision guard's settings (None: no guard).
        search: the lost-wall rule's settings (None: off; wall following only).
        backoff: back away from a contact that holds the robot (False: stay stopped).
    """
    score = TaskScore(TaskMonitor(pf.task, door_of(pf.task, map_spec)))
    score.reset(start)
    return TickStep(
        can_place=can_place,
        guard=policy_guard(pf, guard, score.monitor.door),
        search=policy_search(pf, search),
        backoff=BackOffSettings() if backoff else None,
        stuck_after_ticks=None,
        score=score,
        restart=next_start(map_spec) if pf.task == Task.DOOR_TRAVERSAL else None,
    )


@dataclass
class EvalResult:
    """A greedy policy driven in a map.

    Attributes:
        map: map name.
        ticks: ticks run.
        negative_reinforcements: ticks with a negative reinforcement.
        far_ticks: wall following: those of them with the wall on the right beyond the
            band or out of range (the rest are too near it, a near miss or a contact).
        failures: times the failure rule fired (the robot then carries on).
        collisions: contact onsets counted by the twin.
        fraction_ok: share of ticks without negative reinforcement.
        longest_run: longest stretch without a failure, ticks.
        longest_negative: longest stretch of negative ticks in a row (failures or not):
            how long the robot was lost at worst.
        policy_id: the policy's id.
        backoffs: times a contact held the robot and it was backed away from it.
        stuck_ticks: ticks left when the robot could not be backed free (boxed in, or
            several back-offs in a row left it held: the loop ends such a run); they
            count as negative.
        contacts: where the robot's centre was, ``(x, y)`` in metres, at each tick a
            bumper closed after a tick it was open: the places a policy meets walls.
        contact_states: for each contact, the policy's states in the ticks before it (up to
            :data:`APPROACH_TICKS`, oldest first): which of its table's states lead into
            walls (the policy file's ``learner_state`` says which were pinned or met).
        contact_learnt: for each contact, whether the state just before it is one the
            learner labelled learnt (the policy file's ``learnt``): False says the policy
            met the wall from a state it was never taught in, a place its training room
            did not show it (docs/experiments/competence.md, "Where contacts begin").
        learnt_ticks: ticks whose state, as the policy's perception read it, is labelled
            learnt (against ``ticks``: how much of the drive went through what it was
            taught).
        frame_contacts: in a map with a door, the contacts at its frame
            (:meth:`sim.maps.Door.frame_touched`); the rest are elsewhere (0 without a door).
        guarded: the collision guard checked every turn.
        guard_turns: ticks the guard replaced the policy's turn by the nearest clear one.
        guard_stops: ticks the guard stopped the robot and turned it in place.
        searches: times the lost-wall rule drove the robot on to find a wall.
        search_ticks: ticks it drove.
    """

    map: str
    ticks: int
    negative_reinforcements: int
    failures: int
    collisions: int
    fraction_ok: float
    longest_run: int
    policy_id: str
    longest_negative: int = 0
    far_ticks: int = 0
    backoffs: int = 0
    stuck_ticks: int = 0
    contacts: list[tuple[float, float]] = field(default_factory=list)
    contact_states: list[list[int]] = field(default_factory=list)
    contact_learnt: list[bool] = field(default_factory=list)
    learnt_ticks: int = 0
    frame_contacts: int = 0
    guarded: bool = False
    guard_turns: int = 0
    guard_stops: int = 0
    searches: int = 0
    search_ticks: int = 0


#: Ticks before a contact whose states :class:`EvalResult` lists.
APPROACH_TICKS = 5


class _ContactStates:
    """A sink keeping the policy's last states, and the list of them at each contact the
    drive's score counts (its rule for a contact's onset, not another); and the count of
    ticks whose state ``learnt`` labels learnt."""

    def __init__(self, score: TaskScore, learnt: npt.NDArray[np.bool_]) -> None:
        self.score = score
        self.learnt = learnt
        self.recent: deque[int] = deque(maxlen=APPROACH_TICKS)
        self.before: list[list[int]] = []
        self.learnt_ticks = 0

    def __call__(self, record: TickRecord) -> None:
        if record.state is not None:
            self.learnt_ticks += bool(self.learnt[record.state])
        if len(self.score.contacts) > len(self.before):
            self.before.append(list(self.recent))
        elif record.state is not None and not record.bumped:
            self.recent.append(int(record.state))


def twin_for_drive(
    map_spec: MapSpec, seed: int, *, noise: bool = True, bumper_margin_m: float = 0.0
) -> SimDriver:
    """The twin a policy is driven in with ``--seed``: ``evaluate`` and ``run`` alike.

    The start is the map's start ``seed % len(starts)``; the sonar noise has a stream
    of its own, apart from the learning runs' (:func:`twin_noise` of ``10_000 + seed``).
    ``bumper_margin_m`` is for ``run --learn`` alone: a drive that scores a policy feels
    the body's own contacts.
    """
    x, y, h = map_spec.starts[seed % len(map_spec.starts)]
    rng = twin_noise(10_000 + seed)
    return SimDriver(
        map_spec,
        start=Pose.from_deg(x, y, h),
        rng=rng,
        noise=noise,
        bumper_margin_m=bumper_margin_m,
    )


def evaluate_policy(
    pf: PolicyFile,
    map_spec: MapSpec,
    *,
    minutes: float = 10.0,
    seed: int = 0,
    record: list[tuple[float, float, float]] | None = None,
    hits: list[npt.NDArray[np.float64]] | None = None,
    backoff: bool = True,
    guard: GuardSettings | None = None,
    search: WallSearchSettings | None = None,
    watchers: Sequence[Watcher] = (),
    noise: bool = True,
    controller: Policy | None = None,
) -> EvalResult:
    """Drive ``pf``'s greedy policy for ``minutes`` of robot time and score it.

    The robot starts at the map's start ``seed % len(starts)`` and is never placed
    again but after a crossed door: a failure is counted and the policy carries on,
    as on a real floor. The drive goes through the control loop a robot runs: a
    bumper contact stops the robot, a contact that holds it is backed away from
    (``backoff=False`` leaves it where it is: the policy alone), and with ``guard``
    every turn passes the collision guard.

    Args:
        pf: the policy.
        map_spec: the map.
        minutes: robot time to drive.
        seed: the start and the sonar noise (:func:`twin_for_drive`).
        record: if given, the robot's pose ``(x, y, heading)`` after every tick.
        hits: if given, the sonar echo points after every tick (for plots).
        backoff: back away from a contact that holds the robot.
        guard: the collision guard's settings (None: the policy's turns as chosen).
        search: the lost-wall rule's settings (None: a lost policy drives on as it chose).
        watchers: sinks made for the drive's loop (the live view, a recording).
        noise: sonar noise and drop-outs (False: the exact geometry, quantised as the
            robot reports it; the seed then gives only the start).
        controller: what decides the turns instead of ``pf``'s greedy table (a
            hand-written controller set beside the tables it is projected to; ``pf``
            still gives the task, the turn rates and the policy id).
    """
    drv = twin_for_drive(map_spec, seed, noise=noise)
    x, y, h = map_spec.starts[seed % len(map_spec.starts)]
    step = policy_step(
        pf,
        map_spec,
        start=Pose.from_deg(x, y, h),
        can_place=True,
        guard=guard,
        search=search,
        backoff=backoff,
    )
    n = round(minutes * 60.0 / TICK_S)
    score = step.score
    assert score is not None
    approach = _ContactStates(score, pf.learnt)
    sinks: list[Callable[[TickRecord], None]] = [approach]
    if record is not None or hits is not None:

        def trace(_record: TickRecord) -> None:
            if record is not None:
                record.append(drv.twin.pose)
            if hits is not None:
                hits.append(drv.twin.last_sonar_hits().copy())

        sinks.append(trace)
    try:
        brain = GreedyPolicy(pf) if controller is None else controller
        stats = drive(drv, brain, max_ticks=n, sinks=sinks, step=step, watchers=watchers)
        stuck = 0
    except RobotStuckError:
        # The loop ends a run the robot cannot be freed from; the ticks it could not
        # drive count against the policy.
        stats = step.stats
        stuck = n - 1 - stats.ticks
        score.count_lost(stuck)
    score.finish()
    door = map_spec.door
    at_frame = (
        0
        if door is None
        else sum(door.frame_touched(map_spec.walls, x, y) for x, y in score.contacts)
    )
    return EvalResult(
        map=map_spec.name,
        ticks=n,
        negative_reinforcements=score.negative,
        failures=score.failures,
        collisions=int(drv.twin.collisions),
        fraction_ok=1.0 - score.negative / n,
        longest_run=score.longest_run,
        longest_negative=score.longest_negative,
        far_ticks=score.far,
        policy_id=pf.policy_id,
        backoffs=stats.backoffs,
        stuck_ticks=stuck,
        contacts=score.contacts,
        contact_states=approach.before,
        contact_learnt=[bool(b) and bool(pf.learnt[b[-1]]) for b in approach.before],
        learnt_ticks=approach.learnt_ticks,
        frame_contacts=at_frame,
        guarded=step.guard is not None,
        guard_turns=stats.guard_turns,
        guard_stops=stats.guard_stops,
        searches=0 if step.search is None else step.search.searches,
        search_ticks=0 if step.search is None else step.search.ticks,
    )


def room_drives(
    pf: PolicyFile,
    rooms: Sequence[str | MapSpec],
    drives: int,
    *,
    guard: GuardSettings | None = None,
    search: WallSearchSettings | None = None,
    controller: Policy | None = None,
) -> dict[str, dict[str, Any]]:
    """Drive ``pf`` ``drives`` times in each room, as a bench drives a converged policy:
    :data:`BAR_MINUTES` each, with seeds 0 to ``drives - 1`` (the start and the sonar
    noise), through :func:`evaluate_policy`; per room, :func:`room_stats`.

    ``search`` is the lost-wall rule a robot runs (None: off); ``guard`` the collision
    guard (None: the policy alone, as the bar is judged); ``controller`` drives instead
    of ``pf``'s table (:func:`evaluate_policy`).
    """
    out: dict[str, dict[str, Any]] = {}
    for room in rooms:
        spec = room if isinstance(room, MapSpec) else load_map(room)
        runs = [
            asdict(
                evaluate_policy(
                    pf,
                    spec,
                    minutes=BAR_MINUTES,
                    seed=k,
                    guard=guard,
                    search=search,
                    controller=controller,
                )
            )
            for k in range(drives)
        ]
        out[spec.name] = room_stats(runs)
    return out


def follower_drives(room: MapSpec, drives: int) -> dict[str, Any]:
    """The hand-written wall follower driven ``drives`` times in ``room`` as
    :func:`room_drives` drives a policy (alone, with the lost-wall search): how well a
    controller that follows walls by hand does there, the measure of whether the room is
    one the task's rules let a robot follow."""
    model = default_perception(Task.WALL_FOLLOWING)
    # The follower decides every turn; the table only gives the drive a task and rates.
    carrier = PolicyFile.of_table(
        model, Task.WALL_FOLLOWING, ACTIONS_DEG_S, np.zeros(model.n_states, dtype=np.int64)
    )
    drives_by_room = room_drives(
        carrier, [room], drives, search=WallSearchSettings(), controller=FollowerPolicy()
    )
    return drives_by_room[room.name]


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
    learner with ``window_segment_ticks`` does. The drives go through the control loop
    with the policy alone (no guard), as the learner's own greedy windows are.
    """
    clean: list[int] = []
    for k in range(windows):
        # A stream of its own, apart from the learning run's ([seed, 0x7E1]).
        rng = np.random.default_rng([seed, k, 0x5EED])
        pose = Pose.from_deg(*start)
        drv = SimDriver(map_spec, start=pose, rng=rng)
        window = _Window(map_spec, rng, ticks, segment_ticks)
        step = policy_step(pf, map_spec, start=pose, can_place=True, guard=None)
        step.restart = window.restart
        assert step.score is not None
        window.score = step.score
        drive(
            drv,
            GreedyPolicy(pf),
            step=step,
            stop_when=window.over,
            sinks=[window],
            on_tick_start=[window.segment] if segment_ticks > 0 else (),
        )
        clean.append(window.clean)
    return RedriveResult(
        windows=windows, passed=sum(1 for c in clean if c >= ticks), clean_ticks=clean
    )


class _Window:
    """One re-drive's window: ends at its first failure or after ``ticks`` clean ticks."""

    def __init__(
        self, map_spec: MapSpec, rng: np.random.Generator, ticks: int, segment_ticks: int
    ) -> None:
        self.map_spec = map_spec
        self.rng = rng
        self.ticks = ticks
        self.segment_ticks = segment_ticks
        self.score: TaskScore | None = None
        self.clean = 0
        self._failed = False
        self._moved_at = 0

    def restart(self, _score: TaskScore) -> Pose:
        """A crossed door or a segment's end: a random start of the map."""
        starts = self.map_spec.starts
        sx, sy, sh = starts[int(self.rng.integers(len(starts)))]
        return Pose.from_deg(sx, sy, sh)

    def __call__(self, record: TickRecord) -> None:
        """After a tick: count it clean, or end the window at a failure."""
        assert self.score is not None
        if self.score.failures:
            self._failed = True
        elif record.stage == "run" and record.action_deg_s is not None:
            self.clean += 1

    async def segment(self, loop: ControlLoop) -> None:
        """At a tick boundary: every ``segment_ticks`` clean ticks, a random start."""
        if self.clean == 0 or self.clean % self.segment_ticks or self.clean == self._moved_at:
            return
        assert self.score is not None
        self._moved_at = self.clean
        pose = self.restart(self.score)
        await loop.driver.place(pose)
        self.score.reset(pose)

    def over(self, _loop: object) -> bool:
        """The window failed, or held for its ticks."""
        return self._failed or self.clean >= self.ticks
