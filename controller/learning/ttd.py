"""Truncated temporal differences, TTD(lambda, m): Table 1 of the paper (Cichosz, 1997).

The learner keeps the last ``m`` experiences ``(s, a, r, u)`` where ``u`` is
``max_a Q(s', a)`` of the successor at the time it was seen. Once ``m`` of them exist,
every tick computes the truncated TD(lambda) return of the oldest one, newest to oldest,

    z = u[newest];  for k = newest .. oldest:  z = r[k] + gamma * (lambda*z + (1-lambda)*u[k])

and moves ``Q(s_oldest, a_oldest)`` towards it by ``beta``. An episode that ends flushes
the buffer with progressively shorter returns. The loop above is unrolled into one dot
product with precomputed powers of ``gamma * lambda`` (same arithmetic, see
``truncated_return``), because it runs every tick of every run of the benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TTDSettings:
    """The constants of TTD(lambda, m), with the paper's names.

    Attributes:
        beta: learning rate (paper: 0.35).
        lambda_: TD(lambda) trace parameter (paper: 0.8).
        gamma: discount (paper: 0.95).
        m: number of experiences kept (paper: 30).
        temperature: Boltzmann exploration temperature over Q (ours: 0.05).
        failure_value: the value of the fictitious successor of a failure. Every
            reinforcement is 0 or -1, so 0 would be the most optimistic value there is
            and ending an episode would look no worse than carrying on; the default
            ``-1 / (1 - gamma)`` values a failure as "negative for ever" (ours).
        success_value: the value of the successor of a successful episode end
            (door crossed): nothing bad happens after it (ours: 0).
        q_init_low: Q starts uniform in ``[q_init_low, 0)`` (paper: random negative).
    """

    beta: float = 0.35
    lambda_: float = 0.8
    gamma: float = 0.95
    m: int = 30
    temperature: float = 0.05
    failure_value: float | None = None
    success_value: float = 0.0
    q_init_low: float = -1.0

    @property
    def terminal_failure_value(self) -> float:
        """The failure successor's value (``-1 / (1 - gamma)`` unless set)."""
        if self.failure_value is None:
            return -1.0 / (1.0 - self.gamma)
        return self.failure_value


def truncated_return(r: FloatArray, u: FloatArray, gamma: float, lambda_: float) -> float:
    """The TTD return of the oldest experience, by Table 1's loop.

    Args:
        r: reinforcements, oldest first.
        u: successor values ``max_a Q(s', a)``, oldest first.
        gamma: discount.
        lambda_: trace parameter.

    Returns:
        ``z`` after the loop over k from newest to oldest.
    """
    z = float(u[-1])
    for k in range(len(r) - 1, -1, -1):
        z = float(r[k]) + gamma * (lambda_ * z + (1.0 - lambda_) * float(u[k]))
    return z


class TTD:
    """A tabular Q-function learnt by TTD(lambda, m).

    Args:
        n_states: number of perception states.
        n_actions: number of turn rates.
        settings: the constants.
        rng: generator for the initial Q-values and Boltzmann choices.
    """

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        settings: TTDSettings,
        rng: np.random.Generator,
        q: FloatArray | None = None,
    ) -> None:
        self.settings = settings
        self.n_states = n_states
        self.n_actions = n_actions
        if q is None:
            low = settings.q_init_low
            q = rng.uniform(low, 0.0, size=(n_states, n_actions))
            # uniform() may return exactly `low`; [low, 0) must exclude 0, which it does.
        self.q: FloatArray = np.asarray(q, dtype=np.float64)
        m = settings.m
        self._s = np.zeros(m, dtype=np.int64)
        self._a = np.zeros(m, dtype=np.int64)
        self._r = np.zeros(m, dtype=np.float64)
        self._u = np.zeros(m, dtype=np.float64)
        self._len = 0
        c = settings.gamma * settings.lambda_
        # weights[j] multiplies experience j (0 = oldest) of a buffer of length L:
        # c**j for (r + gamma*(1-lambda)*u), plus c**(L-1)*gamma*lambda on the newest u.
        self._pow = c ** np.arange(m, dtype=np.float64)
        self.updates = 0

    @property
    def pending(self) -> int:
        """Experiences in the buffer, not yet used for an update."""
        return self._len

    def greedy(self, s: int) -> int:
        """The action with the highest Q in ``s``."""
        return int(np.argmax(self.q[s]))

    def greedy_policy(self) -> npt.NDArray[np.int64]:
        """The greedy action of every state."""
        return np.argmax(self.q, axis=1).astype(np.int64)

    def boltzmann(self, s: int, rng: np.random.Generator) -> int:
        """Sample an action with probability proportional to ``exp(Q / T)``."""
        row = self.q[s] / self.settings.temperature
        p = np.exp(row - row.max())
        p /= p.sum()
        return int(rng.choice(self.n_actions, p=p))

    def _return_of_oldest(self, length: int) -> float:
        g, lam = self.settings.gamma, self.settings.lambda_
        r = self._r[:length]
        u = self._u[:length]
        z = float(np.dot(self._pow[:length], r + g * (1.0 - lam) * u))
        return z + float(self._pow[length - 1]) * g * lam * float(u[length - 1])

    def _update_oldest(self, length: int) -> None:
        z = self._return_of_oldest(length)
        s, a = int(self._s[0]), int(self._a[0])
        self.q[s, a] += self.settings.beta * (z - self.q[s, a])
        self.updates += 1
        # Drop the oldest: the buffer is a sliding window.
        self._s[: length - 1] = self._s[1:length]
        self._a[: length - 1] = self._a[1:length]
        self._r[: length - 1] = self._r[1:length]
        self._u[: length - 1] = self._u[1:length]
        self._len = length - 1

    def observe(self, s: int, a: int, r: float, s_next: int) -> None:
        """Record one tick: action ``a`` in ``s`` gave ``r`` and led to ``s_next``.

        Updates the oldest pair once ``m`` experiences are held.
        """
        i = self._len
        self._s[i] = s
        self._a[i] = a
        self._r[i] = r
        self._u[i] = float(self.q[s_next].max())
        self._len = i + 1
        if self._len == self.settings.m:
            self._update_oldest(self._len)

    def end_episode(self, outcome: str, s_next: int | None = None) -> None:
        """Flush the buffer at the end of an episode.

        Args:
            outcome: ``"failure"`` (the fictitious successor gets
                ``settings.terminal_failure_value``), ``"success"`` (it gets
                ``settings.success_value``), or ``"cut"`` (a relocation or time limit:
                the successor keeps the bootstrapped ``max_a Q``).
            s_next: unused for failure/success; for ``"cut"``, the state the robot
                was in when the episode was cut, to refresh the newest ``u``.
        """
        if self._len == 0:
            return
        newest = self._len - 1
        if outcome == "failure":
            self._u[newest] = self.settings.terminal_failure_value
        elif outcome == "success":
            self._u[newest] = self.settings.success_value
        elif outcome == "cut":
            if s_next is not None:
                self._u[newest] = float(self.q[s_next].max())
        else:
            raise ValueError(f"unknown episode outcome {outcome!r}")
        while self._len > 0:
            self._update_oldest(self._len)

    def replay(
        self,
        states: list[int],
        actions: list[int],
        rewards: list[float],
        outcome: str,
        s_last: int | None,
    ) -> None:
        """Replay a recorded sequence off-line (no robot time), then flush.

        ``states[k]`` and ``actions[k]`` gave ``rewards[k]``; the successor of the last
        step is ``s_last`` (ignored for a failure, whose successor is fictitious).
        """
        self.end_episode("cut")
        n = len(actions)
        for k in range(n):
            nxt = states[k + 1] if k + 1 < len(states) else s_last
            if nxt is None:
                nxt = states[k]
            self.observe(states[k], actions[k], rewards[k], nxt)
        self.end_episode(outcome, s_last)

    # ----- run state (checkpoints) ------------------------------------------------------
    def buffer_state(self) -> dict[str, Any]:
        """The experiences not yet used for an update, and the update count (the Q table
        travels on its own)."""
        return {
            "s": self._s.copy(),
            "a": self._a.copy(),
            "r": self._r.copy(),
            "u": self._u.copy(),
            "len": self._len,
            "updates": self.updates,
        }

    def restore_buffer(
        self,
        s: npt.NDArray[np.int64],
        a: npt.NDArray[np.int64],
        r: FloatArray,
        u: FloatArray,
        length: int,
        updates: int,
    ) -> None:
        """Put back what :meth:`buffer_state` gave (arrays of ``m``, checked by the caller)."""
        self._s, self._a = s.astype(np.int64), a.astype(np.int64)
        self._r, self._u = r.astype(np.float64), u.astype(np.float64)
        self._len = int(length)
        self.updates = int(updates)
