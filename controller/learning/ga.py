"""The genetic operators of the RL + GA cycle, biased by the Q-values.

A chromosome is a full table ``pi[s]`` of action indices. Only *mutable* genes (the
active states of the local problem that are not labelled learnt) may differ between
chromosomes; every other gene holds the greedy action, so selection, crossover and
mutation can never change a learnt state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class GASettings:
    """Constants of the genetic search (ours where the paper is silent).

    Attributes:
        p_max: mutation probability of a gene whose every other action looks better.
        p_floor: mutation probability of every mutable gene, however good it looks:
            with zero for genes that hold the greedy action the search freezes.
        mutation_temperature: a mutated gene takes action ``b`` with probability
            proportional to ``exp(Q(s, b) / T)``.
        tournament: tournament size of selection.
        max_fitness: ticks that solve a local problem.
        pop_min: smallest population (paper: 3).
        pop_max: largest population (paper: 20).
        q_bias: False draws mutations uniformly (the ``no-qbias`` ablation).
        q_bias_new_genes: a chromosome meeting a state for the first time draws its
            gene in proportion to ``exp(Q / T)`` (else: the greedy action).
    """

    p_max: float = 0.5
    p_floor: float = 0.5
    mutation_temperature: float = 1.0
    tournament: int = 2
    max_fitness: int = 200
    pop_min: int = 3
    pop_max: int = 20
    q_bias: bool = True
    q_bias_new_genes: bool = True


def population_size(best_fitness: float, settings: GASettings = GASettings()) -> int:
    """``clip(round(pop_max * (1 - best / max_fitness)), pop_min, pop_max)``."""
    n = round(settings.pop_max * (1.0 - best_fitness / settings.max_fitness))
    return int(np.clip(n, settings.pop_min, settings.pop_max))


def mutation_probabilities(
    chrom: IntArray, q: FloatArray, mutable: BoolArray, settings: GASettings
) -> FloatArray:
    """Per-state mutation probability ``max(p_floor, p_max * n_better / (|A| - 1))``.

    ``n_better(s)`` counts actions whose Q beats ``Q(s, chrom[s])``. Non-mutable states
    get probability 0.
    """
    n_actions = q.shape[1]
    current = q[np.arange(q.shape[0]), chrom]
    n_better = (q > current[:, None]).sum(axis=1)
    if settings.q_bias:
        p = settings.p_max * n_better / (n_actions - 1)
        p = np.maximum(p, settings.p_floor)
    else:
        # Without the bias every mutable gene mutates at the mean biased rate.
        p = np.full(q.shape[0], max(settings.p_floor, settings.p_max / 2.0))
    return np.where(mutable, p, 0.0)


def mutate(
    chrom: IntArray,
    q: FloatArray,
    mutable: BoolArray,
    rng: np.random.Generator,
    settings: GASettings = GASettings(),
    *,
    at_least_one: bool = False,
) -> IntArray:
    """Q-biased mutation of one chromosome (a new array is returned).

    A mutated gene takes one of the actions that beat its current one, chosen with
    probability proportional to ``exp(Q / T)``; a gene with no better action (only
    its floor probability lets it mutate) takes any other action the same way.
    Without ``q_bias`` the new action is uniform among the others. With
    ``at_least_one`` a chromosome that drew no mutation gets one, in a gene chosen
    in proportion to its probability (a copy of its parent would waste an evaluation).
    """
    out = chrom.copy()
    p = mutation_probabilities(chrom, q, mutable, settings)
    hit = np.flatnonzero(rng.random(len(chrom)) < p)
    if at_least_one and hit.size == 0 and p.sum() > 0:
        hit = np.array([rng.choice(len(chrom), p=p / p.sum())])
    n_actions = q.shape[1]
    for s in hit:
        cur = int(chrom[s])
        row = q[s]
        if settings.q_bias:
            cand = np.flatnonzero(row > row[cur])
            if cand.size == 0:
                cand = np.array([b for b in range(n_actions) if b != cur])
            w = row[cand] / settings.mutation_temperature
            w = np.exp(w - w.max())
            out[s] = int(rng.choice(cand, p=w / w.sum()))
        else:
            cand = np.array([b for b in range(n_actions) if b != cur])
            out[s] = int(rng.choice(cand))
    return out


def draw_action(
    row: FloatArray, rng: np.random.Generator, settings: GASettings = GASettings()
) -> int:
    """An action drawn with probability proportional to ``exp(Q / T)`` (uniform without
    ``q_bias``)."""
    if not settings.q_bias:
        return int(rng.integers(len(row)))
    w = row / settings.mutation_temperature
    w = np.exp(w - w.max())
    return int(rng.choice(len(row), p=w / w.sum()))


def tournament_select(fitness: npt.ArrayLike, rng: np.random.Generator, size: int = 2) -> int:
    """Index of the fittest of ``size`` chromosomes drawn with replacement."""
    f = np.asarray(fitness, dtype=np.float64)
    idx = rng.integers(0, len(f), size=size)
    return int(idx[np.argmax(f[idx])])


def uniform_crossover(
    a: IntArray, b: IntArray, mutable: BoolArray, rng: np.random.Generator
) -> IntArray:
    """Each mutable gene from ``a`` or ``b`` with equal chance; the rest from ``a``."""
    take_b = mutable & (rng.random(len(a)) < 0.5)
    return np.where(take_b, b, a).astype(np.int64)


def next_population(
    population: list[IntArray],
    fitness: list[float],
    greedy: IntArray,
    q: FloatArray,
    mutable: BoolArray,
    size: int,
    rng: np.random.Generator,
    settings: GASettings = GASettings(),
    *,
    locked: BoolArray | None = None,
    focus: list[BoolArray] | None = None,
) -> list[IntArray]:
    """Breed the next population.

    The first chromosome is always the current greedy policy and the second the best
    of the last evaluation (elitism); the rest come from tournament selection, uniform
    crossover and Q-biased mutation of the ``mutable`` genes. Genes in ``locked`` (the
    learnt states) always hold the greedy action; other genes a chromosome keeps.

    Args:
        population: evaluated chromosomes.
        fitness: their fitness (ticks before failure).
        greedy: ``argmax_a Q(s, a)`` for every state.
        q: the Q table.
        mutable: genes crossover and mutation may change.
        size: chromosomes to return (>= 1).
        rng: generator.
        settings: GA constants.
        locked: genes tied to the greedy action (default: all genes not mutable).
        focus: per evaluated chromosome, the genes worth changing in its children
            (where it failed); a child mutates ``mutable & focus[first parent]``.
    """
    lock = ~mutable if locked is None else locked & ~mutable

    def fixed(c: IntArray) -> IntArray:
        return np.where(lock, greedy, c).astype(np.int64)

    out: list[IntArray] = [greedy.astype(np.int64).copy()]
    best = population[int(np.argmax(fitness))]
    if size > 1 and not np.array_equal(fixed(best), out[0]):
        out.append(fixed(best))
    while len(out) < size:
        ia = tournament_select(fitness, rng, settings.tournament)
        ib = tournament_select(fitness, rng, settings.tournament)
        child = uniform_crossover(fixed(population[ia]), fixed(population[ib]), mutable, rng)
        where = mutable if focus is None else mutable & focus[ia]
        if not where.any():
            where = mutable
        child = mutate(child, q, where, rng, settings, at_least_one=True)
        out.append(child)
    return out


def initial_population(
    greedy: IntArray,
    q: FloatArray,
    mutable: BoolArray,
    size: int,
    rng: np.random.Generator,
    settings: GASettings = GASettings(),
) -> list[IntArray]:
    """The greedy policy plus ``size - 1`` Q-biased mutants of it."""
    g = greedy.astype(np.int64).copy()
    out = [g]
    while len(out) < size:
        out.append(mutate(g, q, mutable, rng, settings, at_least_one=True))
    return out
