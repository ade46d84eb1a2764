"""What the on-line learners share: states, reinforcement, TTD, robot time, checkpoints.

A learner sees one observation per call of ``act``. The observation is the result of
the previous decision, so each call first scores it (reinforcement and failure rule),
feeds ``(s, a, r, s')`` to TTD and the transition counts, then decides. An episode ends
on a failure (or a success, or a cut) and the learner answers with a
:class:`~controller.learning.api.Relocate`; the next call brings the observation taken
at the new pose.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.learning.api import (
    Decision,
    LearnerSettings,
    LearnerStatus,
    Relocate,
    check_actions,
    settings_to_dict,
)
from controller.learning.corners import CORNER_WAIT_TICKS, MOVE_EVERY_TICKS, CornerCertificate
from controller.learning.markov import TransitionCounts
from controller.learning.snapshot import (
    StateReader,
    floats_out,
    ints_out,
    mask_out,
    pose_out,
    poses_out,
)
from controller.learning.ttd import TTD
from controller.names import Task
from controller.perception.close_ahead import reflex_action
from controller.perception.model import Perception, default_perception
from controller.perception.near_miss import near_miss_turns
from controller.policy.file import PolicyFile, PolicyFileError, decode_array, encode_array
from controller.tasks import DoorGeometry, EpisodeState, Outcome, TaskMonitor
from drivers.base import N_SONARS, TICK_S, Observation, Pose
from sim.maps import MapSpec
from sim.rng_state import rng_state_in, rng_state_out

#: The stages a learner's run state may be in.
STAGES = ("greedy", "explore", "ttd", "trial")
#: The second word of the perception-noise generator's seed (the first is the run's).
NOISE_STREAM = 0x5E0


@dataclass(frozen=True)
class FailureRecord:
    """One failure: when (robot time) and after how many ticks of its episode.

    Attributes:
        robot_time_s: robot time at the failure.
        run_ticks: ticks the episode lasted.
        greedy: the greedy policy was driving (not a chromosome or exploration).
    """

    robot_time_s: float
    run_ticks: int
    greedy: bool


def _episode_out(e: EpisodeState | None) -> dict[str, Any] | None:
    """An episode state as a run state holds it (None stays None)."""
    if e is None:
        return None
    return {"streak": e.streak, "crossed": e.crossed, "side": e.side, "searching": e.searching}


def _episodes_out(records: list[EpisodeState | None]) -> dict[str, Any] | None:
    """An episode's per-observation monitor states (None: not all recorded)."""
    known = [e for e in records if e is not None]
    if len(known) < len(records):
        return None
    return {
        "streak": ints_out([e.streak for e in known]),
        "crossed": ints_out([int(e.crossed) for e in known]),
        "side": floats_out([e.side for e in known]),
        "searching": ints_out([int(e.searching) for e in known]),
    }


class LearnerBase:
    """Shared machinery of the RL + GA learner and the TTD baseline.

    Args:
        task: task name.
        method: method name (recorded in checkpoints).
        seed: seed of the learner's generator.
        map_spec: training map: start poses and door.
        settings: named settings.
        perception: state model (default: the shipped one).
        resume: checkpoint to continue from.
    """

    def __init__(
        self,
        task: str,
        method: str,
        seed: int,
        map_spec: MapSpec,
        settings: LearnerSettings,
        *,
        perception: Perception | None = None,
        resume: PolicyFile | None = None,
    ) -> None:
        self.task = task
        self.method = method
        self.seed = seed
        self.map_spec = map_spec
        self.settings = settings
        self.rng = np.random.default_rng(seed)
        # A stream of its own, so that the setting off leaves every other draw as it was.
        self.noise_rng = np.random.default_rng([seed, NOISE_STREAM])
        self.perception = perception or default_perception(task)
        self.n_states = self.perception.n_states
        self.actions = check_actions(settings.actions_deg_s, "settings.actions_deg_s")
        self.n_actions = len(self.actions)
        self.ttd = TTD(self.n_states, self.n_actions, settings.ttd, self.rng)
        self.counts = TransitionCounts(self.n_states)
        self.learnt = np.zeros(self.n_states, dtype=bool)
        self.active = np.zeros(self.n_states, dtype=bool)
        door = None
        if task == Task.DOOR_TRAVERSAL and map_spec.door is not None:
            door = DoorGeometry(tuple(map_spec.door.a), tuple(map_spec.door.b))  # type: ignore[arg-type]
        self.monitor = TaskMonitor(task, door, settings.task)
        self.corners = CornerCertificate(
            settings.cycle.window_corners_deg if task == Task.WALL_FOLLOWING else 0.0
        )
        if not map_spec.starts:
            raise PolicyFileError(f"map {map_spec.name!r} has no start poses")
        self.ticks = 0
        self.retrace_ticks = 0
        self.generation = 0
        self.converged = False
        self.learning_time_s: float | None = None
        self.failures: list[FailureRecord] = []
        self.stage = "greedy"
        self.population_n = 0
        self.clean_run = 0
        self.last_state = -1
        self.last_reward = 0.0
        # The current episode: one entry per observation.
        self.ep_poses: list[Pose] = []
        # The episode's last scan as the perception saw it, for a model that reads its
        # states from the lesser of two (``Perception.min2``; None: not kept).
        self.previous_scan: npt.NDArray[np.float64] | None = None
        self.ep_states: list[int] = []
        self.ep_rewards: list[float] = []
        self.ep_actions: list[int] = []
        # The task monitor's episode state before each observation was scored (None:
        # not recorded, in an episode resumed from a checkpoint that did not hold it).
        self.ep_monitor: list[EpisodeState | None] = []
        self.prev: tuple[int, int] | None = None
        self.pending_pose: Pose | None = None
        # The episode state the next episode starts in, when it starts at a pose of the
        # episode just ended (None: a fresh episode).
        self.pending_episode: EpisodeState | None = None
        #: Where the current greedy window began, and, once converged, where the
        #: convergence window began (so the policy can be driven from there again).
        self.window_pose: Pose | None = None
        self.converged_from: Pose | None = None
        # What a run reports of the RL+GA cycle (a method without one leaves them at 0):
        # local problems met and solved, and the genes generations could mutate, offered
        # and kept by the steady vector, summed over generations; and how often a solution
        # gave a state another action than the solution that pinned it before (a later fix
        # undoing an earlier one where one state stands for both places).
        self.local_problems = 0
        self.solved_problems = 0
        self.repins = 0
        # Robot ticks spent driving chromosomes, and of those the greedy chromosome's:
        # where a run's robot time goes besides the greedy stage.
        self.explore_ticks = 0
        self.greedy_explore_ticks = 0
        self.gene_masks = 0
        self.candidate_genes = 0
        self.kept_genes = 0
        # The states the greedy window under way has driven through, and when it began: at
        # convergence, the states the convergence window passed with their turn, which the
        # reflex leaves as they are (policy_table).
        self.window_met = np.zeros(self.n_states, dtype=bool)
        self.window_met_start_s: float | None = None
        # The follower's turn in the states a near miss ends learning in (-1: not one), for
        # the reflex (policy_table); read here, before any tick, because it drives the
        # follower on the twin for about 2 s.
        self.near_miss_turns = (
            near_miss_turns(self.perception, settings.task.near_miss_m, self.actions)
            if task == Task.WALL_FOLLOWING and settings.reflex_visits > 0
            else np.full(self.n_states, -1, dtype=np.int64)
        )
        if resume is not None:
            self._restore(resume)

    # ----- time -------------------------------------------------------------------------
    @property
    def robot_time_s(self) -> float:
        """Robot time so far: control ticks and retrace ticks at 300 ms."""
        return (self.ticks + self.retrace_ticks) * TICK_S

    def window_ticks(self, window_start_s: float) -> int:
        """The clean ticks a greedy window begun at robot time ``window_start_s`` must
        hold to converge (:meth:`CycleSettings.window_ticks`)."""
        return self.settings.cycle.window_ticks(round(window_start_s / TICK_S))

    @property
    def capped(self) -> bool:
        """The run has used its robot-time budget without converging."""
        return not self.converged and self.robot_time_s >= self.settings.cycle.max_robot_s

    def note_retrace_ticks(self, n: int) -> None:
        """Count ``n`` ticks spent driving back to a start pose as robot time."""
        self.retrace_ticks += int(n)

    @property
    def status(self) -> LearnerStatus:
        """Progress so far."""
        return LearnerStatus(
            stage="converged" if self.converged else self.stage,
            robot_time_s=self.robot_time_s,
            ticks=self.ticks,
            population=self.population_n,
            clean_run=self.clean_run,
            converged=self.converged,
            state=self.last_state,
            reward=self.last_reward,
            generation=self.generation,
        )

    # ----- episodes ---------------------------------------------------------------------
    def random_start(self) -> Pose:
        """A start pose of the training map, chosen by the learner's generator."""
        x, y, h = self.map_spec.starts[int(self.rng.integers(len(self.map_spec.starts)))]
        return Pose(x, y, math.radians(h))

    def relocate(self, pose: Pose, from_index: int | None = None) -> Relocate:
        """End the episode here and ask for the robot at ``pose``.

        ``from_index`` is where ``pose`` lies in this episode's record, so a body that
        cannot place can drive back along the recorded path; the next episode then goes
        on from the task's episode state there (a local problem that starts past the door
        line starts with the door crossed, as it was), not from a fresh one.
        """
        path: tuple[Pose, ...] = ()
        self.pending_episode = None
        if from_index is not None:
            path = tuple(self.ep_poses[from_index:])
            self.pending_episode = self.ep_monitor[from_index]
        self.pending_pose = pose
        self.prev = None
        self.ep_poses, self.ep_states, self.ep_rewards, self.ep_actions = [], [], [], []
        self.ep_monitor = []
        return Relocate(pose=pose, path=path)

    def perceive(self, obs: Observation) -> tuple[int, Outcome]:
        """Score ``obs``, learn from the last move, and record it in the episode."""
        if not self.ep_poses:
            self.monitor.reset(self.pending_pose or obs.pose)
            if self.pending_episode is not None:
                self.monitor.restore_episode(*self.pending_episode)
                self.pending_episode = None
        self.ep_monitor.append(self.monitor.episode_state())
        scan = self._perceived(obs.sonar_m)
        if self.perception.min2:
            # An episode's first scan is read as it is: the one before was elsewhere.
            previous = self.previous_scan if self.ep_poses else None
            self.previous_scan = np.array(scan, dtype=np.float64)
            scan = self.perception.steadied(self.previous_scan, previous)
        s = self.perception.state(scan)
        out = self.monitor.step(obs)
        if self.prev is not None:
            ps, pa = self.prev
            self.counts.add(ps, s)
            self.ttd.observe(ps, pa, out.reward, s)
        self.ep_poses.append(obs.pose)
        self.ep_states.append(s)
        self.ep_rewards.append(out.reward)
        self.last_state = s
        self.last_reward = out.reward
        return s, out

    def _perceived(self, sonar_m: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """The ranges the perception sees: as sensed, or with ``perception_noise``."""
        sigma = self.settings.cycle.perception_noise
        if sigma <= 0.0:
            return sonar_m
        return sonar_m * (1.0 + sigma * self.noise_rng.standard_normal(sonar_m.shape[0]))

    def command(self, s: int, a: int) -> float:
        """Commit action ``a`` in state ``s`` for this tick."""
        self.prev = (s, a)
        self.ep_actions.append(a)
        self.ticks += 1
        return self.actions[a]

    def end_failure(self, greedy: bool) -> None:
        """Flush TTD with the failure's fictitious successor and record the failure."""
        self.ttd.end_episode("failure")
        self.failures.append(FailureRecord(self.robot_time_s, len(self.ep_actions), greedy))

    def end_success(self) -> None:
        """Flush TTD after a successful episode end (door crossed)."""
        self.ttd.end_episode("success")

    def end_cut(self, s: int) -> None:
        """Flush TTD for an episode cut short (time limit, relocation) in state ``s``."""
        self.ttd.end_episode("cut", s)

    def window_holds(self, window_start_s: float) -> bool:
        """The greedy window begun at ``window_start_s`` converges now: it has its ticks
        (:meth:`window_ticks`) and both corners, or has gone on
        :data:`~controller.learning.corners.CORNER_WAIT_TICKS` clean ticks past them
        without the corner it lacks."""
        needed = self.window_ticks(window_start_s)
        if self.clean_run < needed:
            return False
        return self.corners.certified or self.clean_run >= needed + CORNER_WAIT_TICKS

    def window_moves_now(self, s: int, window_start_s: float) -> Relocate | None:
        """Put the greedy window begun at ``window_start_s`` at a random start, every
        ``window_segment_ticks`` clean ticks, or every 500 once a window that must take
        both corners has its ticks (:meth:`window_ticks`) without them (see
        :class:`~controller.learning.api.CycleSettings`); None otherwise."""
        if self.converged or self.clean_run == 0:
            return None
        n = self.settings.cycle.window_segment_ticks
        beyond = self.clean_run - self.window_ticks(window_start_s)
        segment = n > 0 and self.clean_run % n == 0
        corners = not self.corners.certified and beyond >= 0 and beyond % MOVE_EVERY_TICKS == 0
        if not (segment or corners):
            return None
        if not self.ep_actions:
            return None  # the first tick after the move: the segment has not begun
        # The move is not a failure: the episode is cut and the window goes on.
        self.end_cut(s)
        self.corners.moved()
        return self.relocate(self.random_start())

    def note_window_state(self, s: int, window_start_s: float) -> None:
        """Record that the greedy window begun at ``window_start_s`` drove through ``s``
        (a new window starts a new record)."""
        if self.window_met_start_s != window_start_s:
            self.window_met_start_s = window_start_s
            self.window_met[:] = False
        self.window_met[s] = True

    def mark_converged(self, window_start_s: float) -> None:
        """Record convergence: the clean window began at ``window_start_s``."""
        if not self.converged:
            self.converged = True
            self.learning_time_s = window_start_s
            self.converged_from = self.window_pose

    def act(self, obs: Observation) -> Decision:  # pragma: no cover - overridden
        """Learn from ``obs`` and decide this tick."""
        raise NotImplementedError

    # ----- checkpoints ------------------------------------------------------------------
    def greedy_table(self) -> npt.NDArray[np.int64]:
        """The greedy action of every state."""
        return self.ttd.greedy_policy()

    def pinned_states(self) -> npt.NDArray[np.bool_]:
        """The states a solved problem gave an action (none for a method without pins)."""
        return np.zeros(self.n_states, dtype=bool)

    def policy_table(self) -> npt.NDArray[np.int64]:
        """The greedy table a policy file carries.

        A state the robot never met still holds the random Q-values it started with,
        which mean nothing; it takes the greedy action of the nearest met state (the
        units of the map are ordered, so a near unit stands for a similar scan).

        With ``reflex_visits``, a state the robot left fewer times than that, that no
        solved problem pinned and that the greedy window under way (at convergence, the
        convergence window) did not pass, takes the hand-written follower's turn there
        instead, if it is one of two kinds. With something close ahead, the follower's
        hardest left (:func:`~controller.perception.close_ahead.reflex_action`). With a
        near miss read in it, the follower's most frequent turn there
        (:func:`~controller.perception.near_miss.near_miss_turns`). Learning rarely or
        never meets such a state, because a failure ends the episode before the robot is
        that close. A policy meets them in rooms with features its training room lacks,
        after a turn that went wrong, and the nearest met state's turn there is a guess
        that drives into the wall as often as not (docs/experiments/competence.md, "The
        close-ahead reflex" and "The near-miss reflex").
        """
        table = self.greedy_table().copy()
        c = self.counts.counts
        left = c.sum(axis=1)
        met = (left > 0) | (c.sum(axis=0) > 0)
        if self.settings.fill_unmet and met.any() and not met.all():
            table = table[self.perception.nearest_within(met)]
        untaught = (left < self.settings.reflex_visits) & ~self.pinned_states() & ~self.window_met
        table[untaught & self.perception.close_ahead_states()] = reflex_action(self.actions)
        near = untaught & (self.near_miss_turns >= 0)
        table[near] = self.near_miss_turns[near]
        return table

    def checkpoint(self) -> PolicyFile:
        """A snapshot of what has been learnt (no I/O)."""
        state = {
            "ticks": self.ticks,
            "retrace_ticks": self.retrace_ticks,
            "generation": self.generation,
            "counts": encode_array(self.counts.counts),
            "rng": rng_state_out(self.rng.bit_generator.state),
            "noise_rng": rng_state_out(self.noise_rng.bit_generator.state),
            "failures": [[f.robot_time_s, f.run_ticks, f.greedy] for f in self.failures],
            "converged": self.converged,
            "learning_time_s": self.learning_time_s,
        }
        return PolicyFile(
            task=self.task,
            actions_deg_s=self.actions,
            q=self.ttd.q.copy(),
            greedy=self.policy_table(),
            active=self.active.copy(),
            learnt=self.learnt.copy(),
            perception=self.perception.params,
            perception_hash=self.perception.content_hash,
            provenance={
                "seed": self.seed,
                "method": self.method,
                "map": self.map_spec.name,
                # What a resumed run needs to go on as this one would have.
                "max_robot_s": self.settings.cycle.max_robot_s,
                "settings": settings_to_dict(self.settings),
                "map_spec": self.map_spec.to_dict(),
                "ticks": self.ticks,
                "robot_time_s": self.robot_time_s,
                "converged": self.converged,
                "learning_time_s": self.learning_time_s,
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            },
            learner_state=state,
        )

    def _restore(self, pf: PolicyFile) -> None:
        if pf.perception_hash != self.perception.content_hash:
            raise PolicyFileError(
                f"checkpoint perception {pf.perception_hash} differs from this model "
                f"{self.perception.content_hash}"
            )
        if pf.task != self.task:
            raise PolicyFileError(f"checkpoint is for {pf.task!r}, not {self.task!r}")
        if tuple(pf.actions_deg_s) != self.actions:
            raise PolicyFileError(
                f"checkpoint turn rates {list(pf.actions_deg_s)} differ from this run's "
                f"{list(self.actions)}"
            )
        if pf.q.shape != self.ttd.q.shape:
            raise PolicyFileError("checkpoint Q table has the wrong shape")
        st = pf.learner_state
        if st is None:
            raise PolicyFileError("the file holds no learner state; it cannot be resumed")
        try:
            self.ttd.q = pf.q.copy()
            self.learnt = pf.learnt.copy()
            self.active = pf.active.copy()
            self.ticks = int(st["ticks"])
            self.retrace_ticks = int(st["retrace_ticks"])
            self.generation = int(st["generation"])
            counts = decode_array(st["counts"], "learner_state.counts", "<f8", 2)
            if counts.shape != (self.n_states, self.n_states):
                raise PolicyFileError("learner_state.counts has the wrong shape")
            self.counts = TransitionCounts(self.n_states, counts)
            rng_state_in(self.rng, st["rng"])
            # A checkpoint from before perception noise has no stream of it: a fresh one.
            if "noise_rng" in st:
                rng_state_in(self.noise_rng, st["noise_rng"])
            self.failures = [FailureRecord(float(t), int(n), bool(g)) for t, n, g in st["failures"]]
            self.converged = bool(st["converged"])
            lt = st["learning_time_s"]
            self.learning_time_s = None if lt is None else float(lt)
        except (KeyError, TypeError, ValueError) as exc:
            raise PolicyFileError(f"learner_state is incomplete or malformed ({exc})") from None

    # ----- run state: the episode in progress, for an exact resume ----------------------
    def _restore_episode_records(
        self, r: StateReader
    ) -> tuple[EpisodeState | None, list[EpisodeState | None]]:
        """The pending episode state and the episode's per-observation monitor states."""
        n = len(self.ep_poses)
        if r.raw.get("ep_monitor") is None:
            # A checkpoint from before these records: an episode started at one of its
            # poses begins fresh, as that run's would have.
            return None, [None] * n
        m = r.map("ep_monitor")
        streak = m.ints("streak", 0, 1 << 31, n)
        crossed = m.ints("crossed", 0, 2, n)
        side = m.floats("side", n)
        searching = m.ints("searching", 0, 2, n)
        records: list[EpisodeState | None] = [
            EpisodeState(k, bool(c), float(sd), bool(se))
            for k, c, sd, se in zip(streak, crossed, side, searching, strict=True)
        ]
        pending = None
        if r.raw.get("pending_episode") is not None:
            p = r.map("pending_episode")
            pending = EpisodeState(
                p.integer("streak"), p.flag("crossed"), p.number("side"), p.flag("searching")
            )
        return pending, records

    def run_state(self) -> dict[str, Any]:
        """What the next tick reads that earlier ticks wrote, beyond :meth:`checkpoint`'s
        learnt state: the episode so far, the TTD buffer, the task monitor, the stage.

        With :meth:`checkpoint` (taken at the same tick boundary), a learner built from
        it and given :meth:`restore_run_state` decides every later tick as this one would.
        """
        streak, crossed, side, searching = self.monitor.episode_state()
        buf = self.ttd.buffer_state()
        return {
            "stage": self.stage,
            "population_n": self.population_n,
            "clean_run": self.clean_run,
            "last_state": self.last_state,
            "last_reward": self.last_reward,
            "ep_poses": poses_out(self.ep_poses),
            "ep_states": ints_out(self.ep_states),
            "ep_rewards": floats_out(self.ep_rewards),
            "ep_actions": ints_out(self.ep_actions),
            "previous_scan": None if self.previous_scan is None else floats_out(self.previous_scan),
            # The move the next observation scores: (state, action), or none after a
            # relocation.
            "prev_state": None if self.prev is None else self.prev[0],
            "prev_action": None if self.prev is None else self.prev[1],
            "pending_pose": pose_out(self.pending_pose),
            "pending_episode": _episode_out(self.pending_episode),
            "ep_monitor": _episodes_out(self.ep_monitor),
            "window_pose": pose_out(self.window_pose),
            "converged_from": pose_out(self.converged_from),
            "corners": self.corners.state(),
            "window_met": mask_out(self.window_met),
            "window_met_start_s": self.window_met_start_s,
            "monitor": {
                "streak": streak,
                "crossed": crossed,
                "side": side,
                "searching": searching,
            },
            "ttd": {
                "s": ints_out(buf["s"]),
                "a": ints_out(buf["a"]),
                "r": floats_out(buf["r"]),
                "u": floats_out(buf["u"]),
                "len": buf["len"],
                "updates": buf["updates"],
            },
        }

    def restore_run_state(self, raw: object) -> None:
        """Put back what :meth:`run_state` gave, after a restore from the checkpoint.

        Raises:
            PolicyFileError: ``raw`` is not a run state of this learner.
        """
        r = StateReader(raw, "run_state.learner")
        n, n_act = self.n_states, self.n_actions
        self.stage = r.text("stage", STAGES)
        self.population_n = r.integer("population_n")
        self.clean_run = r.integer("clean_run")
        self.last_state = r.integer("last_state", -1, n)
        self.last_reward = r.number("last_reward")
        self.ep_poses = r.poses("ep_poses")
        self.ep_states = r.ints("ep_states", 0, n)
        self.ep_rewards = [float(v) for v in r.floats("ep_rewards")]
        self.ep_actions = r.ints("ep_actions", 0, n_act)
        # Absent from the run states of learners that never kept it.
        kept = r.raw.get("previous_scan")
        self.previous_scan = None if kept is None else r.floats("previous_scan", N_SONARS)
        # Between ticks every observation of the episode has had its move.
        lengths = {
            len(self.ep_poses),
            len(self.ep_states),
            len(self.ep_rewards),
            len(self.ep_actions),
        }
        if len(lengths) != 1:
            raise PolicyFileError("run_state.learner: the episode's records differ in length")
        ps, pa = r.opt_integer("prev_state", 0, n), r.opt_integer("prev_action", 0, n_act)
        if (ps is None) != (pa is None):
            raise PolicyFileError("run_state.learner: a previous state without its action")
        self.prev = None if ps is None or pa is None else (ps, pa)
        self.pending_pose = r.opt_pose("pending_pose")
        self.window_pose = r.opt_pose("window_pose")
        self.converged_from = r.opt_pose("converged_from")
        # A checkpoint from before the corner rule has no record of it: a fresh one.
        if isinstance(raw, dict) and "corners" in raw:
            self.corners.restore(raw["corners"])
        # One from before the window's record has none: the next window starts one.
        if isinstance(raw, dict) and "window_met" in raw:
            self.window_met = r.mask("window_met", n)
            start = raw.get("window_met_start_s")
            self.window_met_start_s = None if start is None else r.number("window_met_start_s")
        mon = r.map("monitor")
        self.monitor.restore_episode(
            mon.integer("streak"), mon.flag("crossed"), mon.number("side"), mon.flag("searching")
        )
        self.pending_episode, self.ep_monitor = self._restore_episode_records(r)
        t = r.map("ttd")
        m = self.settings.ttd.m
        self.ttd.restore_buffer(
            t.int_array("s", 0, n, m),
            t.int_array("a", 0, n_act, m),
            t.floats("r", m),
            t.floats("u", m),
            t.integer("len", 0, m),
            t.integer("updates"),
        )
