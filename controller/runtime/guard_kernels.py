"""Compiled per-tick kernels of the collision guard (:mod:`controller.runtime.guard`).

The guard's check is a few hundred point-to-arc distances over the echoes of the last
couple of dozen ticks: at that size numpy's per-call overhead, not arithmetic, sets the
cost (the vectorised form spends some forty array operations a tick), and no kept
library does this check (the least distance from a handful of unicycle arcs to
remembered sonar cone points, with the guard's own rule for "clear"). So it is written
as plain loops, compiled by numba as :mod:`sim._kernels` is, over a preallocated ring of
echoes instead of fresh arrays every tick.

Every float operation is the one the vectorised form does, in the same order (sums of
two squares, one rotation each way, no fused multiply-add: numba does not contract
without ``fastmath``), so the guard decides bit for bit what the plain numpy
formulation of its rule decides (the tests hold the two to each other). Two rewrites
are exact, not approximate: the least distance is taken as the square root of the least
squared distance (the square root is correctly rounded, hence monotonic), and a turn's
scan stops once its arc is certainly blocked (the least gap only falls as points are
added). The tick's trigonometry (the heading's cosine and sine, the odometer's
``hypot``) is left to Python's ``math``, and the cones' directions are tabulated once by
numpy: compiled ``cos`` and ``hypot`` need not round the same way.

The ring of remembered echoes: ``world`` ``(slots, points, 2)`` world-frame points,
``heard`` the odometer reading of each slot, ``counts`` its number of points, and
``ring`` ``[next slot, slots filled]``; slots are written in turn, the oldest
overwritten, so the filled ones, oldest first, end at the one before ``next slot``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

# One compile rule for every kernel of the project (cached on disk; plain Python
# without numba), not a copy of it.
from sim._kernels import compiled

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: :func:`decide`: the chosen turn's arc is clear.
CHOSEN = -1
#: :func:`decide`: no forward arc is clear.
BLOCKED = -2


@compiled
def echo_points(
    sonar: Array,
    max_range: float,
    floor: float,
    mounts: Array,
    cone_cos: Array,
    cone_sin: Array,
    out: Array,
) -> int:  # pragma: no cover - compiled; checked against the numpy reference
    """Robot-frame points of the readings below ``max_range`` into ``out``; returns how many.

    ``mounts`` ``(16, 2)``: the transducers on the rim; ``cone_cos`` / ``cone_sin``
    ``(16, 5)``: the directions across each cone. A reading at or below ``floor`` stands
    for range 0 (the rim). Sonar by sonar, edge to edge across each cone.
    """
    n = 0
    for k in range(sonar.shape[0]):
        r = sonar[k]
        if not r < max_range:
            continue
        if r <= floor:
            # "Within the blanking distance": as near as the rim, for all the guard knows.
            r = 0.0
        for j in range(cone_cos.shape[1]):
            out[n, 0] = mounts[k, 0] + r * cone_cos[k, j]
            out[n, 1] = mounts[k, 1] + r * cone_sin[k, j]
            n += 1
    return n


@compiled
def remember(
    sonar: Array,
    x: float,
    y: float,
    c: float,
    s: float,
    odometer_m: float,
    since_m: float,
    max_range: float,
    floor: float,
    mounts: Array,
    cone_cos: Array,
    cone_sin: Array,
    world: Array,
    heard: Array,
    counts: IntArray,
    ring: IntArray,
    out: Array,
) -> int:  # pragma: no cover - compiled; checked against the numpy reference
    """Store this tick's echoes, then write every kept echo, robot frame, into ``out``.

    The robot is at ``(x, y)`` facing ``(c, s)`` (cosine and sine of its heading). A slot
    is kept if it was heard at ``since_m`` on the odometer or later; this tick's always
    is (also when the odometer is not a number and no comparison holds). Oldest first.

    Returns:
        The number of points written.
    """
    slots = world.shape[0]
    slot = ring[0]
    here = world[slot]
    n_here = echo_points(sonar, max_range, floor, mounts, cone_cos, cone_sin, here)
    for p in range(n_here):
        hx = here[p, 0]
        hy = here[p, 1]
        here[p, 0] = x + c * hx - s * hy
        here[p, 1] = y + s * hx + c * hy
    heard[slot] = odometer_m
    counts[slot] = n_here
    ring[0] = (slot + 1) % slots
    filled = min(ring[1] + 1, slots)
    ring[1] = filled
    n = 0
    for age in range(filled - 1, -1, -1):
        w = (slot - age) % slots
        if age > 0 and not heard[w] >= since_m:
            continue
        for p in range(counts[w]):
            dx = world[w, p, 0] - x
            dy = world[w, p, 1] - y
            out[n, 0] = c * dx + s * dy
            out[n, 1] = -s * dx + c * dy
            n += 1
    return n


@compiled
def arc_gap(
    arcs: Array,
    turn: int,
    points: Array,
    n: int,
    radius: float,
    margin: float,
    now: float,
) -> float:  # pragma: no cover - compiled; checked against the numpy reference
    """Least gap between the body along arc ``turn`` and ``points[:n]``, metres.

    The scan stops at the first arc position after which the gap is neither above
    ``margin`` nor at least ``now``: more points can only lower it, so the arc is
    blocked whatever the rest hold. ``margin=-inf`` scans everything.
    """
    least = math.inf
    for k in range(arcs.shape[1]):
        ax = arcs[turn, k, 0]
        ay = arcs[turn, k, 1]
        for p in range(n):
            dx = ax - points[p, 0]
            dy = ay - points[p, 1]
            d2 = dx * dx + dy * dy
            if d2 < least or d2 != d2:  # a NaN stays the least, as in numpy's min
                least = d2
        gap = math.sqrt(least) - radius
        if not (gap > margin or gap >= now):
            return gap
    return math.sqrt(least) - radius


@compiled
def arc_gaps(
    arcs: Array, points: Array, radius: float, out: Array
) -> None:  # pragma: no cover - compiled; checked against the numpy reference
    """Least gap along each arc to any of ``points`` into ``out``, metres (every point seen)."""
    for t in range(arcs.shape[0]):
        out[t] = arc_gap(arcs, t, points, points.shape[0], radius, -math.inf, math.inf)


@compiled
def nearest_turn(
    turns: Array, turn: float, allowed: npt.NDArray[np.bool_]
) -> int:  # pragma: no cover - compiled; checked against the numpy reference
    """Index of the allowed turn rate nearest ``turn`` (the first of equals; -1: none).

    As ``numpy.argmin`` of ``abs(turns - turn)``: a NaN distance counts as the least.
    """
    best = -1
    best_d = 0.0
    for t in range(turns.shape[0]):
        if not allowed[t]:
            continue
        d = abs(turns[t] - turn)
        if best < 0 or d < best_d or (d != d and best_d == best_d):
            best = t
            best_d = d
    return best


@compiled
def decide(
    turns: Array,
    arcs: Array,
    turn: float,
    margin: float,
    near2: float,
    radius: float,
    points: Array,
    n: int,
    clear: npt.NDArray[np.bool_],
) -> tuple[int, bool]:  # pragma: no cover - compiled; checked against the numpy reference
    """The guard's choice for the policy's ``turn`` among ``points[:n]`` (robot frame).

    Points farther than ``sqrt(near2)`` from the centre are dropped first (compacting
    ``points`` in place). An arc is clear when its gap stays above ``margin`` or never
    falls below the nearest point's gap ``now``. ``clear`` is scratch, one per turn.

    Returns:
        ``(pick, nearest_right)``: :data:`CHOSEN` when the chosen turn's arc is clear,
        else the index of the nearest clear turn, else :data:`BLOCKED`;
        ``nearest_right``: the nearest point is on the right (or on the axis, y = 0).
    """
    m = 0
    nearest = 0
    least = math.inf
    for p in range(n):
        px = points[p, 0]
        py = points[p, 1]
        d2 = px * px + py * py
        if d2 <= near2:
            points[m, 0] = px
            points[m, 1] = py
            if m == 0 or d2 < least:
                least = d2
                nearest = m
            m += 1
    now = math.sqrt(least) - radius if m > 0 else math.inf
    clear[:] = True
    chosen = nearest_turn(turns, turn, clear)
    gap = arc_gap(arcs, chosen, points, m, radius, margin, now)
    if gap > margin or gap >= now:
        return CHOSEN, False
    # Only now are the other arcs wanted (a few ticks in a hundred).
    for t in range(turns.shape[0]):
        if t == chosen:
            clear[t] = False
            continue
        gap = arc_gap(arcs, t, points, m, radius, margin, now)
        clear[t] = gap > margin or gap >= now
    pick = nearest_turn(turns, turn, clear)
    if pick >= 0:
        return pick, False
    return BLOCKED, bool(points[nearest, 1] <= 0.0)
