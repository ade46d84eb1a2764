"""The RL + GA + dynamic states learner: the paper's three-stage cycle.

a) **Looking for a new starting position** (``greedy``): the greedy policy of Q drives
   while TTD keeps learning. ``converge_ticks`` ticks without a failure is convergence
   (``early_converge_ticks`` for a window begun in the run's first ``early_until_ticks``).
   On a failure, the pose ``k_back`` ticks before the first negative reinforcement of
   the failure (moved back until the robot had ``clean_before_start`` clean ticks, so it
   still had the wall) becomes the starting position; if the greedy policy ran ``M``
   proper ticks, the states of the first ``M - K`` are labelled learnt, except those that
   also occur in the last ``K`` ticks.
b) **Exploration** (``explore``): each chromosome, the first always the greedy policy,
   drives from the starting position until its first failure or ``max_fitness`` ticks;
   fitness is the ticks it lasted (with ``reuse_greedy_drive``, the greedy chromosome's
   first run is the greedy stage's drive that met the problem). All experience feeds TTD;
   the best chromosome's sequence is then replayed off-line ``replays`` times. A
   chromosome that lasts ``max_fitness`` ticks solves the local problem: back to a).
c) **New population**: tournament selection, uniform crossover and Q-biased mutation
   over the mutable genes (active states of the local problem, not learnt), population
   resized by ``clip(round(20 (1 - best/200)), 3, 20)``. After ``max_generations``
   generations the local problem is given up and a) resumes from the starting position.

The active states are the support of the steady vector of the transition chain
(``controller.learning.markov``), recomputed at the start of every exploration stage.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from controller.learning import ga
from controller.learning.api import Decision, LearnerSettings
from controller.learning.base import LearnerBase
from controller.learning.snapshot import (
    StateReader,
    floats_out,
    ints_out,
    mask_out,
    pose_out,
    poses_out,
)
from controller.perception.model import Perception
from controller.policy.file import PolicyFile, PolicyFileError
from drivers.base import Observation, Pose
from sim.maps import MapSpec

IntArray = npt.NDArray[np.int64]
UNSET = -1  # a gene the chromosome does not carry yet


class RLGALearner(LearnerBase):
    """Reinforcement learning (TTD) + genetic algorithm + dynamic states."""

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
        super().__init__(
            task, method, seed, map_spec, settings, perception=perception, resume=resume
        )
        self.start_pose: Pose | None = None
        if resume is not None and resume.learner_state and "pinned" in resume.learner_state:
            self.pinned = np.asarray(resume.learner_state["pinned"], dtype=np.int64)
        else:
            self.pinned = np.full(self.n_states, -1, dtype=np.int64)
        #: The action each state's latest pin gave it, kept when a new problem frees the
        #: pin (-1: never pinned): what ``repins`` compares a new solution with.
        self.last_pin = self.pinned.copy()
        self.window_start_s = self.robot_time_s
        self.focus = np.zeros(self.n_states, dtype=bool)
        self.mutable = np.zeros(self.n_states, dtype=bool)
        self.population: list[IntArray] = []
        self.fitness: list[float] = []
        self.sequences: list[tuple[list[int], list[int], list[float], str, int | None]] = []
        self.frontiers: list[npt.NDArray[np.bool_]] = []
        self.chrom_index = 0
        self.given_up: list[Pose] = []
        self.fail_pose: Pose | None = None
        self._problem_ticks = 0
        self.met_before = np.zeros(self.n_states, dtype=bool)
        self.problem_generations = 0
        self._first = True
        self._near_key = b""
        self._near: IntArray = np.arange(self.n_states, dtype=np.int64)

    # ----- stage a: greedy ------------------------------------------------------------
    def _nearest_pinned(self) -> IntArray | None:
        """With ``extend_pins``, the nearest pinned state of every state (None: no pins)."""
        if not self.settings.cycle.extend_pins or not (self.pinned >= 0).any():
            return None
        key = self.pinned.tobytes()
        if self._near_key != key:
            self._near_key = key
            self._near = self.perception.nearest_within(self.pinned >= 0)
        return self._near

    def _greedy_action(self, s: int) -> int:
        a = int(self.pinned[s])
        if a >= 0:
            return a
        near = self._nearest_pinned()
        return int(self.pinned[near[s]]) if near is not None else int(np.argmax(self.ttd.q[s]))

    def pinned_states(self) -> npt.NDArray[np.bool_]:
        """The states a solved problem pinned."""
        return self.pinned >= 0

    def greedy_table(self) -> IntArray:
        """The greedy policy: pinned actions where a solved problem left one, else argmax Q
        (with ``extend_pins``: the nearest pinned state's action)."""
        near = self._nearest_pinned()
        rest = self.ttd.greedy_policy() if near is None else self.pinned[near]
        return np.where(self.pinned >= 0, self.pinned, rest).astype(np.int64)

    def _start_greedy(self, pose: Pose, from_index: int | None = None) -> Decision:
        self.stage = "greedy"
        self.population_n = 0
        self.clean_run = 0
        self.window_start_s = self.robot_time_s
        self.window_pose = pose
        return self.relocate(pose, from_index)

    def _on_greedy_failure(self, greedy: bool = True) -> Decision:
        cyc = self.settings.cycle
        self.end_failure(greedy=greedy)
        rewards = self.ep_rewards
        n_obs = len(rewards)
        streak = self.monitor.streak
        first_neg = max(0, n_obs - max(1, streak))
        m_proper = first_neg
        k = cyc.k_learnt
        tail = set(self.ep_states[max(0, m_proper - k) :])
        head = set(self.ep_states[: max(0, m_proper - k)])
        for st in head:
            self.learnt[st] = True
        for st in tail:
            self.learnt[st] = False
        # The new starting position: k_back ticks before the first negative tick, moved
        # back until the robot had some clean ticks there (it still had the wall).
        # A problem given up on before, near here, gets a start further back each time.
        fail_pose = self.ep_poses[-1]
        near = sum(
            1
            for p in self.given_up
            if (p.x - fail_pose.x) ** 2 + (p.y - fail_pose.y) ** 2 < cyc.given_up_radius_m**2
        )
        i = max(0, first_neg - cyc.k_back * (1 + near))
        need = cyc.clean_before_start
        while i > 0 and any(r < 0 for r in rewards[max(0, i - need) : i + 1]):
            i -= 1
        start = self.ep_poses[i]
        # The states the chromosomes will drive through are open to the search again;
        # those before the start keep any pinned action, as they stand for other places
        # too and no chromosome will try them here.
        unpin = self.ep_states[i:] if cyc.unpin_from_start else list(tail)
        self.pinned[unpin] = -1
        self.local_problems += 1
        if not self.settings.use_ga:
            return self._start_greedy(start, i)
        self.start_pose = start
        self.fail_pose = fail_pose
        self._problem_ticks = n_obs - 1 - i
        self.met_before = self.counts.counts.sum(axis=1) > 0
        self.focus = np.zeros(self.n_states, dtype=bool)
        self.focus[list(tail)] = True
        # The first population is sized by the greedy policy's ticks from the start.
        greedy_fitness = float(n_obs - 1 - i)
        self.problem_generations = 0
        self._new_generation_masks()
        size = ga.population_size(greedy_fitness, self.settings.ga)
        self.population = ga.initial_population(
            self.greedy_table(), self.ttd.q, self.mutable, size, self.rng, self.settings.ga
        )
        for c in self.population[1:]:
            # Genes outside the local problem are left unset: met again, they take the
            # greedy action; met for the first time, a Q-biased draw (see below).
            c[~self.mutable] = UNSET
        if not cyc.reuse_greedy_drive:
            return self._begin_exploration(from_index=i)
        # The greedy chromosome has just been driven from the starting position: the
        # greedy stage's drive is its run, ending in the failure that opened the problem.
        # Driving it again there would spend robot time (a fifth of a run's, measured) to
        # learn its fitness a second time; the first chromosome driven is a mutant.
        run = (
            list(self.ep_states[i:]),
            list(self.ep_actions[i:]),
            list(self.ep_rewards[i + 1 :]),
            "failure",
            None,
        )
        decision = self._begin_exploration(from_index=i)
        self.fitness = [greedy_fitness]
        self.sequences = [run]
        self.frontiers = [self.focus.copy()]
        self.chrom_index = 1
        return decision

    # ----- stage b: exploration -------------------------------------------------------
    def _new_generation_masks(self) -> None:
        if self.settings.use_markov:
            self.active = self.counts.active(self.settings.markov)
        else:
            self.active = np.ones(self.n_states, dtype=bool)
        local = self.focus if self.settings.cycle.local_genes else True
        candidates = local & ~self.learnt
        self.mutable = candidates & self.active
        # What the steady vector does to the search: genes offered and genes kept.
        self.gene_masks += 1
        self.candidate_genes += int(candidates.sum())
        self.kept_genes += int(self.mutable.sum())

    def _begin_exploration(self, from_index: int | None = None) -> Decision:
        self.stage = "explore"
        self.population_n = len(self.population)
        self.fitness = []
        self.frontiers = []
        self.sequences = []
        self.chrom_index = 0
        assert self.start_pose is not None
        return self.relocate(self.start_pose, from_index)

    def _chromosome_action(self, s: int) -> int:
        chrom = self.population[self.chrom_index]
        if self.chrom_index == 0 or self.learnt[s]:
            # The greedy chromosome, and every chromosome in a learnt state, does what
            # the greedy policy does now; the gene records it.
            chrom[s] = self._greedy_action(s)
        elif chrom[s] == UNSET:
            if self.met_before[s] or not self.settings.ga.q_bias_new_genes:
                chrom[s] = self._greedy_action(s)
            else:
                # A state first met by this chromosome gets its own gene, drawn in
                # proportion to exp(Q / T): with the greedy action there, every
                # chromosome would act alike beyond the known part and fail alike.
                chrom[s] = ga.draw_action(self.ttd.q[s], self.rng, self.settings.ga)
        return int(chrom[s])

    def _got_past_problem(self) -> bool:
        # A chromosome that fails well beyond the local problem's failure point has
        # solved that problem and met the next one (the greedy chromosome only drives
        # again what the greedy stage just drove).
        d = self.settings.cycle.progress_m
        if d is None or self.fail_pose is None or self.chrom_index == 0:
            return False
        p = self.ep_poses[-1]
        far = (p.x - self.fail_pose.x) ** 2 + (p.y - self.fail_pose.y) ** 2 >= d * d
        return far and len(self.ep_actions) > self._problem_ticks

    def _move_on(self) -> Decision:
        # The chromosome becomes the greedy policy where it ran properly, its run is
        # replayed like a best chromosome's, and its failure is the next local problem,
        # found without driving the greedy policy back there.
        self.generation += 1
        self.solved_problems += 1
        states = list(self.ep_states)
        actions = list(self.ep_actions)
        rewards = list(self.ep_rewards[1:])
        streak = max(1, self.monitor.streak)
        keep = max(0, len(states) - streak - self.settings.cycle.k_learnt)
        if self.settings.cycle.imprint:
            self._imprint(states[:keep], actions[:keep])
        self.stage = "greedy"
        self.window_start_s = self.robot_time_s
        decision = self._on_greedy_failure(greedy=False)
        for _ in range(self.settings.cycle.replays):
            self.ttd.replay(states, actions, rewards, "failure", None)
        return decision

    def _adopt_here(self, s: int, pose: Pose) -> Decision:
        # The chromosome is past the problem: it becomes the greedy policy, which drives
        # on from here, its window starting now. Letting the chromosome run on to its
        # failure or to max_fitness, and then driving the greedy policy again from the
        # problem's start, spends robot time on ground the greedy stage covers anyway
        # (and on a robot, a retrace back to the start).
        self.generation += 1
        self.solved_problems += 1
        states = list(self.ep_states)
        actions = list(self.ep_actions)
        rewards = list(self.ep_rewards[1:])
        if self.settings.cycle.imprint:
            self._imprint(states[: len(actions)], actions)
        for _ in range(self.settings.cycle.replays):
            self.ttd.replay(states[: len(actions)], actions, rewards, "cut", s)
        self.stage = "greedy"
        self.population_n = 0
        self.window_start_s = self.robot_time_s
        self.window_pose = pose
        self.clean_run = 1  # this tick is the window's first
        return self.command(s, self._greedy_action(s))

    def _focus_on_failure(self) -> None:
        # Where a chromosome fails is part of the local problem too: the states of its
        # last K ticks become genes, learnt or not (one state stands for many places),
        # and they are the genes its children mutate.
        streak = max(1, self.monitor.streak)
        first_neg = max(0, len(self.ep_states) - streak)
        tail = self.ep_states[max(0, first_neg - self.settings.cycle.k_learnt) :]
        self.focus[tail] = True
        self.learnt[tail] = False
        frontier = np.zeros(self.n_states, dtype=bool)
        frontier[tail] = True
        self.frontiers[-1] = frontier

    def _end_chromosome(self, fitness: float, outcome: str, s_last: int | None) -> Decision:
        self.fitness.append(fitness)
        if len(self.frontiers) < len(self.fitness):
            self.frontiers.append(np.zeros(self.n_states, dtype=bool))
        self.sequences.append(
            (
                list(self.ep_states),
                list(self.ep_actions),
                list(self.ep_rewards[1:]),
                outcome,
                s_last,
            )
        )
        self.chrom_index += 1
        # A chromosome that solves the local problem ends the generation: evaluating
        # the rest would spend robot time on a problem that is already solved.
        solved = fitness >= self.settings.ga.max_fitness
        if not solved and self.chrom_index < len(self.population):
            assert self.start_pose is not None
            return self.relocate(self.start_pose, 0)
        return self._after_generation()

    def _after_generation(self) -> Decision:
        gs = self.settings.ga
        self.generation += 1
        self.problem_generations += 1
        best = int(np.argmax(self.fitness))
        self._lastfit = [int(f) for f in self.fitness]
        states, actions, rewards, outcome, s_last = self.sequences[best]
        for _ in range(self.settings.cycle.replays):
            self.ttd.replay(states, actions, rewards, outcome, s_last)
        solved = self.fitness[best] >= gs.max_fitness
        assert self.start_pose is not None
        if solved or self.problem_generations >= self.settings.cycle.max_generations:
            if solved:
                self.solved_problems += 1
            if self.settings.cycle.imprint and solved:
                self._imprint(states[: len(actions)], actions)
            if solved:
                return self._start_greedy(self.start_pose, 0)
            # Given up: remember where, and come at it from elsewhere.
            if self.fail_pose is not None:
                self.given_up.append(self.fail_pose)
            return self._start_greedy(self.random_start())
        # Stage c: the next population.
        self._new_generation_masks()
        size = ga.population_size(self.fitness[best], gs)
        greedy = self.greedy_table()
        for c in self.population:
            hole = self.mutable & (c == UNSET)
            c[hole] = greedy[hole]
        self.population = ga.next_population(
            self.population,
            self.fitness,
            self.greedy_table(),
            self.ttd.q,
            self.mutable,
            size,
            self.rng,
            gs,
            locked=self.learnt,
            focus=self.frontiers,
        )
        return self._begin_exploration(0)

    def _imprint(self, states: list[int], actions: list[int]) -> None:
        # The greedy policy takes the solving chromosome's action in every state it
        # met. Q alone would not keep it: an action never tried still holds its random
        # initial value in [-1, 0), above the value of any real policy under these
        # reinforcements, so argmax Q would leave a solution as soon as it is found.
        for s, a in zip(states, actions, strict=True):
            if self.last_pin[s] >= 0 and self.last_pin[s] != a:
                self.repins += 1
            self.pinned[s] = self.last_pin[s] = a

    def checkpoint(self) -> PolicyFile:
        """A snapshot of what has been learnt (no I/O)."""
        pf = super().checkpoint()
        assert pf.learner_state is not None
        pf.learner_state["pinned"] = [int(a) for a in self.pinned]
        return pf

    # ----- run state (exact resume) ---------------------------------------------------
    def run_state(self) -> dict[str, Any]:
        """The base run state and the cycle's: the local problem, the population and the
        chromosome driving, the sequences and failures met so far in this generation."""
        state = super().run_state()
        state["rlga"] = {
            "start_pose": pose_out(self.start_pose),
            "window_start_s": self.window_start_s,
            "focus": mask_out(self.focus),
            "mutable": mask_out(self.mutable),
            "met_before": mask_out(self.met_before),
            "population": [ints_out(c) for c in self.population],
            "fitness": floats_out(self.fitness),
            "frontiers": [mask_out(f) for f in self.frontiers],
            "sequences": [
                {
                    "states": ints_out(states),
                    "actions": ints_out(actions),
                    "rewards": floats_out(rewards),
                    "outcome": outcome,
                    "s_last": s_last,
                }
                for states, actions, rewards, outcome, s_last in self.sequences
            ],
            "chrom_index": self.chrom_index,
            "given_up": poses_out(self.given_up),
            "fail_pose": pose_out(self.fail_pose),
            "problem_ticks": self._problem_ticks,
            "problem_generations": self.problem_generations,
            "local_problems": self.local_problems,
            "solved_problems": self.solved_problems,
            "last_pin": ints_out(self.last_pin),
            "repins": self.repins,
            "explore_ticks": self.explore_ticks,
            "greedy_explore_ticks": self.greedy_explore_ticks,
            "gene_masks": self.gene_masks,
            "candidate_genes": self.candidate_genes,
            "kept_genes": self.kept_genes,
            "first": self._first,
        }
        return state

    def restore_run_state(self, raw: object) -> None:
        """Put back what :meth:`run_state` gave.

        Raises:
            PolicyFileError: ``raw`` is not a run state of this learner.
        """
        super().restore_run_state(raw)
        r = StateReader(raw, "run_state.learner").map("rlga")
        n, n_act = self.n_states, self.n_actions
        self.start_pose = r.opt_pose("start_pose")
        self.window_start_s = r.number("window_start_s")
        self.focus = r.mask("focus", n)
        self.mutable = r.mask("mutable", n)
        self.met_before = r.mask("met_before", n)
        self.population = r.int_arrays("population", UNSET, n_act, n)
        self.fitness = [float(f) for f in r.floats("fitness")]
        self.frontiers = r.masks("frontiers", n)
        self.sequences = []
        for seq in r.maps("sequences"):
            states, actions = seq.ints("states", 0, n), seq.ints("actions", 0, n_act)
            rewards = [float(v) for v in seq.floats("rewards")]
            # A chromosome's run: every observation but its last had a move.
            if not len(states) == len(actions) + 1 == len(rewards) + 1:
                raise PolicyFileError(f"{seq.where}: its records differ in length")
            outcome = seq.text("outcome", ("failure", "success", "cut"))
            self.sequences.append(
                (states, actions, rewards, outcome, seq.opt_integer("s_last", 0, n))
            )
        self.chrom_index = r.integer("chrom_index")
        self.given_up = r.poses("given_up")
        self.fail_pose = r.opt_pose("fail_pose")
        self._problem_ticks = r.integer("problem_ticks", -1)
        self.problem_generations = r.integer("problem_generations")
        self.local_problems = r.integer("local_problems")
        self.solved_problems = r.integer("solved_problems")
        # A run state written before pins were counted: what is pinned now is all it knows.
        if "last_pin" in r.raw:
            self.last_pin = r.int_array("last_pin", -1, n_act, n)
            self.repins = r.integer("repins")
        else:
            self.last_pin, self.repins = self.pinned.copy(), 0
        # Nor before exploring ticks were: counted from here on.
        self.explore_ticks = r.integer("explore_ticks") if "explore_ticks" in r.raw else 0
        self.greedy_explore_ticks = (
            r.integer("greedy_explore_ticks") if "greedy_explore_ticks" in r.raw else 0
        )
        self.gene_masks = r.integer("gene_masks")
        self.candidate_genes = r.integer("candidate_genes")
        self.kept_genes = r.integer("kept_genes")
        self._first = r.flag("first")
        if self.stage == "explore" and not (
            self.start_pose is not None
            and self.chrom_index < len(self.population)
            and len(self.fitness) == len(self.sequences) == self.chrom_index
            and len(self.frontiers) >= self.chrom_index
        ):
            raise PolicyFileError("run_state.learner.rlga: exploring without a chromosome")

    # ----- the tick -------------------------------------------------------------------
    def act(self, obs: Observation) -> Decision:
        """Learn from ``obs`` and decide this tick (a turn rate or a relocation)."""
        if self._first:
            self._first = False
            self.window_start_s = self.robot_time_s
            self.pending_pose = self.window_pose = obs.pose
        s, out = self.perceive(obs)
        if self.stage == "greedy":
            if out.failed:
                return self._on_greedy_failure()
            if out.succeeded:
                self.end_success()
                return self.relocate(self.random_start())
            self.corners.step(self.window_start_s, obs.pose.heading)
            if not self.converged and self.window_holds(self.window_start_s):
                self.mark_converged(self.window_start_s)
            moved = self.window_moves_now(s, self.window_start_s)
            if moved is not None:
                return moved
            self.clean_run += 1
            self.note_window_state(s, self.window_start_s)
            return self.command(s, self._greedy_action(s))
        # explore
        if out.failed:
            fitness = float(len(self.ep_actions))
            if self._got_past_problem():
                return self._move_on()
            self.frontiers.append(np.zeros(self.n_states, dtype=bool))
            self._focus_on_failure()
            self.end_failure(greedy=False)
            return self._end_chromosome(fitness, "failure", None)
        if out.succeeded:
            self.end_success()
            return self._end_chromosome(float(self.settings.ga.max_fitness), "success", None)
        if self.settings.cycle.adopt_at_progress and self._got_past_problem():
            return self._adopt_here(s, obs.pose)
        if len(self.ep_actions) >= self.settings.ga.max_fitness:
            self.end_cut(s)
            return self._end_chromosome(float(len(self.ep_actions)), "cut", s)
        if not self.focus[s] and not self.met_before[s]:
            # A state first met while exploring joins the local problem's genes.
            self.focus[s] = True
        self.explore_ticks += 1
        if self.chrom_index == 0:
            self.greedy_explore_ticks += 1
        return self.command(s, self._chromosome_action(s))
