"""The dynamic state representation: a Markov chain estimated from the robot's own moves.

Transitions ``s -> s'`` are counted over all robot experience and row-normalised; the
chain is made regular with a small restart, and its steady vector (the long-run chance
of finding the robot in each state) found by power iteration. Only states with a
non-negligible entry take part in the genetic search.

The restart goes to the states the robot has met, not to all states: with a uniform
restart over every state, a never-met state (whose row is a self-loop) would keep the
restart mass it receives and end with an entry of exactly ``1 / n_states``, so every
unmet state would look active.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class MarkovSettings:
    """Constants of the steady-vector estimate (ours).

    Attributes:
        restart: probability of a uniform restart among met states each step.
        tol: power iteration stops when the L1 change is below this.
        threshold: states with a steady-vector entry above this are active.
        max_iter: bound on power iterations.
    """

    restart: float = 0.01
    tol: float = 1e-9
    threshold: float = 1e-4
    max_iter: int = 10_000


def steady_vector(
    counts: npt.NDArray[np.float64],
    settings: MarkovSettings = MarkovSettings(),
) -> npt.NDArray[np.float64]:
    """The steady vector of the chain estimated from transition counts.

    Args:
        counts: ``(n, n)`` transition counts, ``counts[s, s']``.
        settings: restart, tolerance, iteration bound.

    Returns:
        A probability vector of length ``n``; zero for states never met.
    """
    counts = np.asarray(counts, dtype=np.float64)
    n = counts.shape[0]
    met = (counts.sum(axis=1) > 0) | (counts.sum(axis=0) > 0)
    n_met = int(met.sum())
    if n_met == 0:
        return np.zeros(n)
    restart_row = np.where(met, 1.0 / n_met, 0.0)
    row_sums = counts.sum(axis=1, keepdims=True)
    p = np.divide(counts, row_sums, out=np.zeros_like(counts), where=row_sums > 0)
    # A met state with no recorded successor (the last one seen) restarts.
    no_data = row_sums[:, 0] == 0
    p[no_data] = restart_row
    eps = settings.restart
    pi = restart_row.copy()
    for _ in range(settings.max_iter):
        nxt = (1.0 - eps) * (pi @ p) + eps * restart_row
        nxt /= nxt.sum()
        if float(np.abs(nxt - pi).sum()) < settings.tol:
            return nxt
        pi = nxt
    return pi


class TransitionCounts:
    """Counts of state transitions over all robot experience.

    Args:
        n_states: number of perception states.
    """

    def __init__(self, n_states: int, counts: npt.NDArray[np.float64] | None = None) -> None:
        self.n_states = n_states
        self.counts = (
            np.zeros((n_states, n_states)) if counts is None else np.asarray(counts, float)
        )

    def add(self, s: int, s_next: int) -> None:
        """Count one move from ``s`` to ``s_next``."""
        self.counts[s, s_next] += 1.0

    def active(self, settings: MarkovSettings = MarkovSettings()) -> npt.NDArray[np.bool_]:
        """States whose steady-vector entry exceeds ``settings.threshold``."""
        return steady_vector(self.counts, settings) > settings.threshold
