"""Q-biased genetic operators: learnt states never change, the greedy is always kept."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.learning import ga


def _q(rng: np.random.Generator, n: int = 12, a: int = 9) -> np.ndarray:
    return rng.uniform(-1, 0, size=(n, a))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), qbias=st.booleans())
def test_mutation_never_changes_non_mutable_states(seed: int, qbias: bool) -> None:
    rng = np.random.default_rng(seed)
    q = _q(rng)
    chrom = rng.integers(0, 9, size=12)
    mutable = rng.random(12) < 0.5
    s = ga.GASettings(q_bias=qbias, p_floor=0.3)
    out = ga.mutate(chrom, q, mutable, rng, s, at_least_one=True)
    assert np.array_equal(out[~mutable], chrom[~mutable])
    pop = ga.next_population([chrom, out], [3.0, 5.0], np.argmax(q, 1), q, mutable, 6, rng, s)
    for c in pop:
        assert np.array_equal(c[~mutable], np.argmax(q, 1)[~mutable])


def test_more_better_actions_mutate_more_often() -> None:
    rng = np.random.default_rng(0)
    q = np.tile(np.linspace(-0.9, -0.1, 9), (3, 1))  # action 8 best, 0 worst
    chrom = np.array([0, 7, 8])  # 8, 1 and 0 actions beat the current one
    mutable = np.ones(3, dtype=bool)
    s = ga.GASettings(p_max=0.5, p_floor=0.05)
    changed = np.zeros(3)
    for _ in range(4000):
        changed += ga.mutate(chrom, q, mutable, rng, s) != chrom
    rate = changed / 4000
    assert rate[0] == pytest.approx(0.5, abs=0.03)
    assert rate[1] == pytest.approx(0.5 / 8, abs=0.02)
    assert rate[2] == pytest.approx(0.05, abs=0.015)  # the floor
    assert rate[0] > rate[1]


def test_mutation_moves_to_better_actions() -> None:
    rng = np.random.default_rng(1)
    q = np.tile(np.linspace(-0.9, -0.1, 9), (1, 1))
    chrom = np.array([4])
    for _ in range(200):
        out = ga.mutate(chrom, q, np.ones(1, dtype=bool), rng)
        assert out[0] >= 4


def test_greedy_chromosome_always_in_population() -> None:
    rng = np.random.default_rng(2)
    q = _q(rng)
    greedy = np.argmax(q, axis=1)
    mutable = np.ones(12, dtype=bool)
    pop = ga.initial_population(greedy, q, mutable, 5, rng)
    assert len(pop) == 5 and np.array_equal(pop[0], greedy)
    assert all(not np.array_equal(c, greedy) for c in pop[1:])
    for _ in range(20):
        fit = rng.uniform(0, 200, size=len(pop)).tolist()
        n = ga.population_size(max(fit))
        pop = ga.next_population(pop, fit, greedy, q, mutable, n, rng)
        assert len(pop) == n and np.array_equal(pop[0], greedy)


@pytest.mark.parametrize(
    ("best", "size"), [(0, 20), (10, 19), (100, 10), (170, 3), (200, 3), (190, 3)]
)
def test_population_size(best: float, size: int) -> None:
    assert ga.population_size(best) == size


def test_crossover_takes_only_mutable_genes_from_second_parent() -> None:
    rng = np.random.default_rng(4)
    a = np.zeros(50, dtype=np.int64)
    b = np.ones(50, dtype=np.int64)
    mutable = np.arange(50) < 25
    c = ga.uniform_crossover(a, b, mutable, rng)
    assert c[25:].sum() == 0 and 0 < c[:25].sum() < 25
