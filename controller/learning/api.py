"""What a control loop needs of an on-line learner: push-style, no I/O, no sleeping.

The loop calls :meth:`OnlineLearner.act` once per tick with the tick's observation and
gets either a turn rate (deg/s) for this tick or a :class:`Relocate`: "put the robot at
``pose`` before the next tick". The twin places the robot; a body that cannot place it
drives back along ``path``. The learner computes its own reinforcement from the
observation, so the same object learns inside the asyncio loop and in the synchronous
training runner.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from controller.learning.ga import GASettings
from controller.learning.markov import MarkovSettings
from controller.learning.ttd import TTDSettings
from controller.policy.file import PolicyFile
from controller.tasks import ACTIONS_DEG_S, TaskSettings, paper_actions, task_actions
from drivers.base import MAX_TURN_DEG_S, SONAR_MIN_M, SONAR_RING_RADIUS_M, Observation, Pose
from drivers.errors import NomadLearnError
from sim.twin import check_bumper_margin

#: Door traversal's learning twin: its bumpers close this far before the body touches
#: (``CycleSettings.contact_margin_m``; docs/experiments/door-frame.md).
DOOR_CONTACT_MARGIN_M = 0.04

#: Door traversal: a window that begins within the first 20 robot-minutes of a run must hold
#: twice as long (``CycleSettings.early_until_ticks``, ``early_converge_ticks``): a policy
#: that passes 2,000 ticks that early has often been lucky
#: (docs/experiments/door-frame.md, "A longer window for an early one").
DOOR_EARLY_UNTIL_TICKS = 4000
DOOR_EARLY_CONVERGE_TICKS = 4000

#: Wall following: an echo within 0.39 m of the robot's centre is a contact while learning
#: (``TaskSettings.near_miss_m``), so that a table learns to keep clear of a wall and not
#: only off it. The robot reports whole inches, so this is a sonar at its 6-inch floor
#: (0.152 m from the ring, 0.377 m from the centre) (docs/experiments/competence.md, "The
#: default").
WALL_NEAR_MISS_M = 0.39
#: Wall following: a convergence window must take a concave and a convex corner of at least
#: this many degrees (``CycleSettings.window_corners_deg``), so that a window round the
#: free-standing box alone does not count (docs/experiments/corner-window.md).
WALL_WINDOW_CORNERS_DEG = 70.0
#: Wall following: a close-ahead state the learner left fewer times than this, never pinned
#: and not passed by the convergence window, takes the follower's hardest left turn in a
#: policy file, and such a state a near miss is read in, the follower's turn there
#: (``LearnerSettings.reflex_visits``; docs/experiments/competence.md, "The close-ahead
#: reflex" and "The near-miss reflex").
WALL_REFLEX_VISITS = 10


class SettingsError(NomadLearnError):
    """A learner setting that cannot be used."""


class ActionsError(SettingsError):
    """A list of turn rates a learner cannot use."""


def check_actions(rates: object, what: str = "turn rates") -> tuple[float, ...]:
    """``rates`` as a tuple of deg/s, checked: at least two, finite, strictly increasing and
    within the robot's steering limit (+-60 deg/s); a policy's action index is a position
    in this list. Raises :class:`ActionsError` naming ``what``."""
    try:
        out = tuple(float(r) for r in rates)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ActionsError(f"{what}: expected a list of turn rates in deg/s") from None
    if len(out) < 2:
        raise ActionsError(f"{what}: a learner needs at least two")
    if not all(math.isfinite(r) and abs(r) <= MAX_TURN_DEG_S for r in out):
        raise ActionsError(f"{what}: each must lie within +-{MAX_TURN_DEG_S:g} deg/s")
    if any(b <= a for a, b in itertools.pairwise(out)):
        raise ActionsError(f"{what}: must be strictly increasing")
    return out


def check_contact_margin(value: object, what: str = "contact_margin_m") -> float:
    """A learning twin's bumper margin, as the twin takes it
    (:func:`sim.twin.check_bumper_margin`). Raises :class:`SettingsError` naming ``what``."""
    try:
        return check_bumper_margin(value)
    except ValueError as exc:
        raise SettingsError(f"{what}: {str(exc).removeprefix('bumper margin: ')}") from None


#: The nearest echo a sonar reports, from the robot's centre: a near-miss distance at or
#: below it could never be met, and one past a metre would fail a robot beside any wall.
NEAR_MISS_RANGE_M = (SONAR_RING_RADIUS_M + SONAR_MIN_M, 1.0)


def check_reflex_visits(value: int, what: str = "reflex_visits") -> int:
    """A reflex threshold (``LearnerSettings.reflex_visits``): 0 (off) or a
    number of visits. Raises :class:`SettingsError` naming ``what``."""
    if value < 0:
        raise SettingsError(f"{what} must be 0 (off) or a number of visits, got {value}")
    return value


def check_near_miss(value: object, what: str = "near_miss_m") -> float | None:
    """A near-miss distance (``TaskSettings.near_miss_m``): None (off) or metres from the
    robot's centre within :data:`NEAR_MISS_RANGE_M`. Raises :class:`SettingsError` naming
    ``what``."""
    if value is None:
        return None
    lo, hi = NEAR_MISS_RANGE_M
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (lo < value <= hi):
        raise SettingsError(
            f"{what}: a distance from the robot's centre above {lo:g} m (the nearest echo a "
            f"sonar reads) and at most {hi:g} m, got {value!r}"
        )
    return float(value)


def near_miss_or_off(value: object, what: str = "near_miss_m") -> float | None:
    """A near-miss distance a user sets (``--near-miss``, ``[learn.settings.task]``): 0
    turns it off, since wall following's default has one and a config file has no null to
    undo it with; anything else is :func:`check_near_miss`'s."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value == 0:
        return None
    return check_near_miss(value, what)


def check_progress(value: object, what: str = "progress_m") -> float | None:
    """A progress distance: None (off) or metres above 0. Raises :class:`SettingsError`
    naming ``what``."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SettingsError(f"{what}: expected a distance in metres, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise SettingsError(f"{what}: must be a distance in metres above 0, got {value!r}")
    return float(value)


def parse_actions(text: str) -> tuple[float, ...]:
    """Turn rates from a comma list of deg/s (``"-40,-20,0,20,40"``), checked as
    :func:`check_actions` does."""
    return check_actions(text.split(","), f"turn rates {text!r}")


@dataclass(frozen=True)
class Relocate:
    """Put the robot at ``pose`` before the next tick.

    Attributes:
        pose: start of the next episode (odometry frame).
        path: odometry poses recorded from ``pose`` to here, oldest first, for a body
            that cannot place: drive it back along them.
    """

    pose: Pose
    path: tuple[Pose, ...] = ()


Decision = float | Relocate


@dataclass(frozen=True)
class LearnerStatus:
    """A learner's progress, for progress lines, telemetry and checkpoints.

    Attributes:
        stage: ``greedy`` (looking for a start / convergence), ``explore`` (GA),
            ``ttd`` (baseline learning), ``trial`` (baseline greedy trial), ``converged``.
        robot_time_s: robot time spent (ticks x 300 ms, retracing included).
        ticks: control ticks.
        population: chromosomes in the current population (0 outside the GA).
        clean_run: ticks since the last failure under the greedy policy.
        converged: the convergence criterion has been met.
        state: perception state of the last observation.
        reward: last reinforcement.
        generation: GA generations so far.
    """

    stage: str
    robot_time_s: float
    ticks: int
    population: int
    clean_run: int
    converged: bool
    state: int
    reward: float
    generation: int


@runtime_checkable
class OnlineLearner(Protocol):
    """A learner the control loop can drive tick by tick."""

    def act(self, obs: Observation) -> Decision:
        """Learn from ``obs`` (the result of the last decision) and decide this tick."""
        ...

    @property
    def status(self) -> LearnerStatus:
        """Progress so far."""
        ...

    def checkpoint(self) -> PolicyFile:
        """A snapshot of what has been learnt (cheap, no I/O)."""
        ...

    def note_retrace_ticks(self, n: int) -> None:
        """Count ``n`` ticks spent driving back to a start as robot time."""
        ...


@dataclass(frozen=True)
class CycleSettings:
    """Constants of the RL + GA cycle and of convergence (ours unless noted).

    Attributes:
        converge_ticks: greedy ticks without a failure that mean converged
            (paper: 10 minutes = 2000 ticks).
        k_back: the new starting position is this many ticks before the first
            negative reinforcement of the failure.
        k_learnt: states of the last ``k_learnt`` ticks before a failure stay mutable;
            those of the proper part before them are learnt (paper's K).
        clean_before_start: the starting position must follow at least this many
            ticks with no negative reinforcement (the robot still has the wall).
        replays: off-line replays of the best chromosome through TTD.
        max_generations: generations per local problem before giving up on it. A
            problem still unsolved after three rarely yields to more: the robot time
            goes further coming at it again from another start (development seeds
            0-11, shipped perception: wall following 45.2 min mean with 3 against
            49.2 with 5; door traversal 12/12 converged, 48.0 min, against 11/12 and
            70.6 min counting the capped run at 150).
        progress_m: a chromosome failing at least this far from the local problem's
            failure point (and later) has solved it: its failure becomes the next local
            problem at once (None: only ``max_fitness`` ticks solve a problem). 0.5 m
            for wall following (:func:`default_settings`), with ``adopt_at_progress``.
        unpin_from_start: a local problem frees the pinned actions of the states met
            from its starting position on (else: of its last K ticks).
        given_up_radius_m: a failure this close to one given up on before starts
            ``k_back`` ticks further back per earlier give-up.
        trial_every: TTD baseline: a greedy trial every this many learning ticks.
        max_robot_s: cap of a run; a capped run has not converged.
        imprint: after a solved local problem, the greedy policy takes the solving
            chromosome's action in every state it met (until that state is part of a
            new local problem); without it the greedy policy is argmax Q alone.
        extend_pins: the greedy policy gives a state no solution pinned the pinned action
            of the nearest pinned state (by the perception's unit weights: a near unit
            stands for a similar scan) instead of its argmax Q, which for a state met
            little is its random initial values. On by default for wall following only
            (:func:`default_settings`).
        window_segment_ticks: 0 (the paper's window: one stretch of greedy driving),
            or put the robot at a random start of the map every this many clean ticks
            of a greedy window, so that the window must hold in several places of the
            map and not on one loop. Only a body that can be placed (the twin) moves; a
            robot drives on from where it is.
        adopt_at_progress: a chromosome that has got ``progress_m`` past the local
            problem's failure point (and driven longer than the greedy policy did) has
            solved it at once: it becomes the greedy policy, and the greedy stage and its
            window start there, with no relocation. Without it the chromosome drives on
            until it fails (its failure is the next local problem) or reaches
            ``max_fitness`` ticks, after which the greedy policy drives again from the
            problem's start. On by default for wall following only
            (:func:`default_settings`).
        window_corners_deg: wall following: 0 (any window of ``converge_ticks`` clean
            ticks converges), or a window converges only once it has also taken a left
            and a right turn of this many degrees within 30 ticks, a concave and a convex
            corner, and moves to a random start every 500 clean ticks until it has
            (:mod:`controller.learning.corners`; ours).
        perception_noise: while learning, the sonar ranges the learner's perception turns
            into states are multiplied by ``1 + perception_noise * N(0, 1)``, drawn afresh
            each tick and sonar from a generator of their own; the reinforcement reads the
            ranges as sensed (0: off). On the twin and on a robot alike, a policy so learnt
            has met the states its own readings' noise can put it in (ours).
        local_genes: a chromosome's genes are the states of its local problem (the
            failure's last ticks and the states first met while exploring it), those the
            steady vector keeps and not learnt (ours). False: every state the steady
            vector keeps and not learnt, the paper's chromosome read literally, where the
            steady vector is what keeps the search small.
        contact_margin_m: learning on the twin, its bumpers close this far before the
            body touches a wall, so that a near miss is a contact: a failure for the
            learner, and for the convergence window. The policies learnt keep that
            clearance; their drives are scored with the body's own bumpers. 0.04 m for
            door traversal (:func:`default_settings`), 0 for wall following (both
            measured: docs/experiments/door-frame.md, "A learning twin whose bumpers close
            early"). A robot's bumpers are the robot's: learning on one, the margin is not
            applied (ours).
        early_until_ticks: a greedy window that begins before this many ticks of the run
            have passed must hold ``early_converge_ticks`` clean ticks, not
            ``converge_ticks``, to converge (0: every window is ``converge_ticks``, the
            paper's). A run's first windows come from a policy that has met few failures,
            and a policy that fails one door episode in thirty still passes 2,000 ticks a
            third of the time. 4,000 ticks for windows begun in the first 20 robot-minutes
            for door traversal (:func:`default_settings`; ours, measured:
            docs/experiments/door-frame.md).
        early_converge_ticks: the clean ticks an early window must hold.
        reuse_greedy_drive: a local problem's first generation takes the greedy
            chromosome's fitness, run and failure from the greedy stage's own drive from the
            starting position, which has just been made, instead of placing the robot
            there and driving the greedy policy again; the other chromosomes drive as
            before. In the paper's reading every chromosome is driven (False). On by
            default for wall following only (:func:`default_settings`; ours, measured:
            docs/experiments/greedy-drive-reuse.md).
    """

    converge_ticks: int = 2000
    k_back: int = 10
    k_learnt: int = 20
    clean_before_start: int = 3
    replays: int = 10
    max_generations: int = 3
    given_up_radius_m: float = 0.5
    unpin_from_start: bool = True
    progress_m: float | None = 2.0
    trial_every: int = 200
    max_robot_s: float = 300.0 * 60.0
    imprint: bool = True
    extend_pins: bool = False
    window_segment_ticks: int = 0
    adopt_at_progress: bool = False
    local_genes: bool = True
    window_corners_deg: float = 0.0
    perception_noise: float = 0.0
    contact_margin_m: float = 0.0
    early_until_ticks: int = 0
    early_converge_ticks: int = 4000
    reuse_greedy_drive: bool = False

    def window_ticks(self, window_start_tick: int) -> int:
        """The clean ticks a greedy window begun at ``window_start_tick`` must hold."""
        if window_start_tick < self.early_until_ticks:
            return max(self.converge_ticks, self.early_converge_ticks)
        return self.converge_ticks


@dataclass(frozen=True)
class LearnerSettings:
    """Every named setting of a learning run, grouped by part.

    Attributes:
        ttd: TTD(lambda, m) constants.
        ga: genetic operators.
        markov: steady-vector estimate.
        task: reinforcement and failure rule.
        cycle: RL + GA cycle and convergence.
        use_markov: restrict the genes to the steady vector's support.
        use_ga: run the GA exploration stage (False: greedy stage and TTD only).
        fill_unmet: a policy file gives states never met the action of the nearest
            met state instead of the argmax of their initial random Q-values.
        reflex_visits: a policy file gives a state that the learner left fewer times
            than this, that no solved problem pinned and that the convergence window did
            not pass, the hand-written follower's turn, if something is close ahead in it
            (a model with ``close_ahead``: the hardest left,
            :func:`~controller.perception.close_ahead.reflex_action`) or, in wall
            following, a near miss is read in it (``task.near_miss_m``:
            :func:`~controller.perception.near_miss.near_miss_turns`); 0: off.
        actions_deg_s: the turn rates the learner chooses from (here the paper reading's
            nine, -40 to +40 deg/s, which a record without them was learnt with; the
            tasks' own, :func:`default_settings`: nine within +-60 for wall following,
            three for door traversal).
    """

    ttd: TTDSettings = field(default_factory=TTDSettings)
    ga: GASettings = field(default_factory=GASettings)
    markov: MarkovSettings = field(default_factory=MarkovSettings)
    task: TaskSettings = field(default_factory=TaskSettings)
    cycle: CycleSettings = field(default_factory=CycleSettings)
    use_markov: bool = True
    use_ga: bool = True
    fill_unmet: bool = True
    reflex_visits: int = 0
    actions_deg_s: tuple[float, ...] = ACTIONS_DEG_S


def default_settings(task: str) -> LearnerSettings:
    """A task's default settings: docs/method.md's, and for wall following extended pins
    (``CycleSettings.extend_pins``), a solution adopted 0.5 m past its problem
    (``adopt_at_progress``, ``progress_m``), the greedy chromosome's first evaluation taken
    from the greedy drive that met the problem (``reuse_greedy_drive``), a near miss
    counted a contact (:data:`WALL_NEAR_MISS_M`), a window that must take both kinds of
    corner (:data:`WALL_WINDOW_CORNERS_DEG`) and the reflex (close ahead, near miss) in the
    states learning left untaught (:data:`WALL_REFLEX_VISITS`), which door traversal does
    not take;
    for door traversal a learning twin whose bumpers close 4 cm before the body touches
    (``contact_margin_m``) and a window begun in a run's first 20 minutes twice as long
    (``early_until_ticks``), which wall following does not take, and the task's own turn
    rates (:func:`controller.tasks.task_actions`; all measured: docs/experiments/)."""
    s = dataclasses.replace(LearnerSettings(), actions_deg_s=task_actions(task))
    if task == "wall-following":
        cycle = dataclasses.replace(
            s.cycle,
            extend_pins=True,
            adopt_at_progress=True,
            progress_m=0.5,
            window_corners_deg=WALL_WINDOW_CORNERS_DEG,
            reuse_greedy_drive=True,
        )
        rule = dataclasses.replace(s.task, near_miss_m=WALL_NEAR_MISS_M)
        s = dataclasses.replace(s, cycle=cycle, task=rule, reflex_visits=WALL_REFLEX_VISITS)
    if task == "door-traversal":
        cycle = dataclasses.replace(
            s.cycle,
            contact_margin_m=DOOR_CONTACT_MARGIN_M,
            early_until_ticks=DOOR_EARLY_UNTIL_TICKS,
            early_converge_ticks=DOOR_EARLY_CONVERGE_TICKS,
        )
        s = dataclasses.replace(s, cycle=cycle)
    return s


def paper_settings(task: str) -> LearnerSettings:
    """The paper's method read literally, wherever a setting of ours has a reading of the
    paper beside it: the greedy policy is argmax Q (no pinned solutions, so none extended),
    a local problem is solved only by a chromosome lasting ``max_fitness`` ticks, a
    chromosome holds every state the steady vector keeps, the window is one stretch, and a
    contact is the body's own (``contact_margin_m`` 0, as in :class:`LearnerSettings`).
    No near miss and no corner window; where the paper is silent the earlier choices stay
    (docs/method.md): nine turn rates within +-40 deg/s for wall following
    (:func:`controller.tasks.paper_actions`)."""
    s = dataclasses.replace(LearnerSettings(), actions_deg_s=paper_actions(task))
    cycle = dataclasses.replace(
        s.cycle,
        imprint=False,
        extend_pins=False,
        adopt_at_progress=False,
        progress_m=None,
        local_genes=False,
        window_segment_ticks=0,
    )
    return dataclasses.replace(s, cycle=cycle)


def settings_to_dict(settings: LearnerSettings) -> dict[str, Any]:
    """Every named setting as plain values (a checkpoint's record of its run)."""
    return dataclasses.asdict(settings)


def settings_from_dict(raw: object, where: str = "settings") -> LearnerSettings:
    """The settings :func:`settings_to_dict` gave, each value checked against the kind of
    its default; a setting the record lacks (it predates it) keeps its default.

    Raises:
        SettingsError: an unknown name, or a value of the wrong kind.
    """
    settings: LearnerSettings = _fields_from(LearnerSettings(), raw, where)
    check_contact_margin(settings.cycle.contact_margin_m, f"{where}.cycle.contact_margin_m")
    check_near_miss(settings.task.near_miss_m, f"{where}.task.near_miss_m")
    check_reflex_visits(settings.reflex_visits, f"{where}.reflex_visits")
    return settings


def _fields_from(default: Any, raw: object, where: str) -> Any:
    if not isinstance(raw, dict):
        raise SettingsError(f"{where} is not a table of settings")
    # Field types are strings here (postponed annotations): "float | None" may be None.
    optional = {f.name: "None" in str(f.type) for f in dataclasses.fields(default)}
    for key in raw:
        if key not in optional:
            raise SettingsError(f"{where}: unknown setting {key!r}")
    values = {
        name: None
        if raw[name] is None and may_be_none
        else _value_from(getattr(default, name), raw[name], f"{where}.{name}")
        for name, may_be_none in optional.items()
        if name in raw
    }
    return dataclasses.replace(default, **values)


def _value_from(default: Any, raw: Any, where: str) -> Any:
    if dataclasses.is_dataclass(default):
        return _fields_from(default, raw, where)
    if isinstance(default, bool):
        if not isinstance(raw, bool):
            raise SettingsError(f"{where} must be true or false")
        return raw
    if isinstance(default, tuple):
        if not isinstance(raw, list | tuple) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in raw
        ):
            raise SettingsError(f"{where} must be a list of numbers")
        return tuple(float(v) for v in raw)
    if isinstance(default, int) and not isinstance(raw, bool) and isinstance(raw, int):
        return raw
    if (
        (isinstance(default, float) or default is None)
        and isinstance(raw, int | float)
        and not isinstance(raw, bool)
    ):
        if not math.isfinite(raw):
            raise SettingsError(f"{where} must be a finite number")
        return float(raw)
    raise SettingsError(f"{where}: {raw!r} is not a value of this setting")
