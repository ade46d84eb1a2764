"""Compiled per-tick kernels: the sonar cones and the bumper ring.

They compute exactly what the vectorised numpy reference in :mod:`sim.sonar` computes
(the tests hold them to it), but as plain loops compiled by numba: at this problem size
(80 rays by a few dozen walls) numpy's per-call overhead, not arithmetic, sets the cost,
and one compiled call per tick is an order of magnitude cheaper than the ~30 array
operations of the vectorised form.

Wall table columns: ``ax, ay, ex, ey, 1/|e|, 1/|e|^2`` (start point, edge vector).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt

F = TypeVar("F", bound=Callable[..., Any])

_njit: Callable[..., Any] | None
try:
    from numba import njit as _njit
except ImportError:  # pragma: no cover - numba is a dependency; this keeps a broken
    _njit = None  # install working: the same loops run as plain Python, ~100x slower.

COMPILED = _njit is not None


def compiled(f: F) -> F:
    """Compile ``f`` with numba (cached on disk), or leave it as Python without numba."""
    if _njit is None:  # pragma: no cover
        return f
    return cast(F, _njit(cache=True, nogil=True)(f))


Array = npt.NDArray[np.float64]

_T_MIN = 1e-9
# A transducer pressed into a wall (the body may sink ~1 cm on impact) has its mount
# point just behind the surface: a wall crossing the ray up to this far behind the mount
# point touches the transducer and reads as range 0 (then the minimum), whatever the
# incidence, rather than letting the ray see through the wall.
_T_BACK = 0.02
_T_CORNER_MAX = 1.0 - 1e-7


@compiled
def cast_sonar(
    x: float,
    y: float,
    heading: float,
    walls: Array,
    corners: Array,
    axes: Array,
    rays: Array,
    mount: float,
    cos_specular: float,
    cos_half_cone: float,
    max_range: float,
    out: Array,
) -> None:  # pragma: no cover - compiled; checked against the numpy reference
    """Noise-free range of each sonar into ``out`` (``inf`` where no echo).

    ``axes`` (16, 2) and ``rays`` (16 * n, 2) are the unit directions of the sonar axes
    and of every ray at heading 0, sonar by sonar; they are rotated by ``heading`` here.
    """
    n_walls = walls.shape[0]
    n_sonars = axes.shape[0]
    per_cone = rays.shape[0] // n_sonars
    ch = math.cos(heading)
    sh = math.sin(heading)
    near = np.empty(n_walls, dtype=np.int64)
    for k in range(n_sonars):
        ca = axes[k, 0] * ch - axes[k, 1] * sh
        sa = axes[k, 0] * sh + axes[k, 1] * ch
        ox = x + mount * ca
        oy = y + mount * sa
        # Walls wholly to the right of the cone's rightmost ray, or wholly to the left of
        # its leftmost, cannot meet any of its rays (the cone spans less than 180 deg).
        # The apex of that test sits 2 * _T_BACK behind the mount point so that the cone
        # also holds each ray's stretch behind the mount point (see _T_BACK).
        cx0 = ox - 2.0 * _T_BACK * ca
        cy0 = oy - 2.0 * _T_BACK * sa
        j0 = k * per_cone
        j1 = j0 + per_cone - 1
        rx = rays[j0, 0] * ch - rays[j0, 1] * sh
        ry = rays[j0, 0] * sh + rays[j0, 1] * ch
        lx = rays[j1, 0] * ch - rays[j1, 1] * sh
        ly = rays[j1, 0] * sh + rays[j1, 1] * ch
        n_near = 0
        for w in range(n_walls):
            p1x = walls[w, 0] - cx0
            p1y = walls[w, 1] - cy0
            p2x = p1x + walls[w, 2]
            p2y = p1y + walls[w, 3]
            if rx * p1y - ry * p1x < 0.0 and rx * p2y - ry * p2x < 0.0:
                continue
            if lx * p1y - ly * p1x > 0.0 and lx * p2y - ly * p2x > 0.0:
                continue
            near[n_near] = w
            n_near += 1
        best = math.inf
        for j in range(j0, j1 + 1):
            dx = rays[j, 0] * ch - rays[j, 1] * sh
            dy = rays[j, 0] * sh + rays[j, 1] * ch
            t_first = math.inf
            echo = False
            for i in range(n_near):
                w = near[i]
                ex = walls[w, 2]
                ey = walls[w, 3]
                den = dx * ey - dy * ex
                if den == 0.0:
                    continue
                qx = walls[w, 0] - ox
                qy = walls[w, 1] - oy
                # Same tests as t = tn / den and u = un / den, with the divisions left
                # for the hits: compare numerators against den's sign and size.
                tn = qx * ey - qy * ex
                un = qx * dy - qy * dx
                if den < 0.0:
                    tn = -tn
                    un = -un
                    aden = -den
                else:
                    aden = den
                if un < 0.0 or un > aden or not tn > -_T_BACK * aden:
                    continue
                t = max(tn / aden, 0.0)
                if t > t_first:
                    continue
                spec = t == 0.0 or aden * walls[w, 4] >= cos_specular
                # Two walls met at the same point (a shared corner): echo if either does.
                echo = (echo or spec) if t == t_first else spec
                t_first = t
            if echo and t_first < best:
                best = t_first
        for c in range(corners.shape[0]):
            vx = corners[c, 0] - ox
            vy = corners[c, 1] - oy
            d = math.sqrt(vx * vx + vy * vy)
            if d > max_range or not d < best:
                continue
            if vx * ca + vy * sa < cos_half_cone * d:
                continue
            seen = True
            for w in range(n_walls):
                ex = walls[w, 2]
                ey = walls[w, 3]
                den = vx * ey - vy * ex
                if den == 0.0:
                    continue
                qx = walls[w, 0] - ox
                qy = walls[w, 1] - oy
                t = (qx * ey - qy * ex) / den
                if not (t > _T_MIN and t < _T_CORNER_MAX):
                    continue
                u = (qx * vy - qy * vx) / den
                if u >= 0.0 and u <= 1.0:
                    seen = False
                    break
            if seen:
                best = d
        out[k] = best


@compiled
def quantise(
    ranges: Array,
    normal: Array,
    uniform: Array,
    noise_fraction: float,
    dropout_p: float,
    inch: float,
    min_in: float,
    max_in: float,
    ceiling: float,
    out: Array,
) -> None:  # pragma: no cover - compiled; checked against the numpy reference
    """Noise, drop-outs, clamping and rounding to inches, as ``sonar.quantise_readings``."""
    for k in range(ranges.shape[0]):
        r = ranges[k] * (1.0 + noise_fraction * normal[k])
        if uniform[k] < dropout_p:
            r = math.inf
        r = min(r, ceiling)
        inches = np.rint(r * (1.0 / inch))
        out[k] = min(max(inches, min_in), max_in) * inch


@compiled
def contacts(
    x: float,
    y: float,
    heading: float,
    walls: Array,
    reach: float,
    n_switches: int,
    out: npt.NDArray[np.bool_],
) -> bool:  # pragma: no cover - compiled; checked against the numpy reference
    """Close the bumper switch facing each wall within ``reach``; True if any closed."""
    out[:] = False
    any_closed = False
    spacing = 2.0 * math.pi / n_switches
    reach2 = reach * reach
    for w in range(walls.shape[0]):
        ex = walls[w, 2]
        ey = walls[w, 3]
        px = x - walls[w, 0]
        py = y - walls[w, 1]
        s = (px * ex + py * ey) * walls[w, 5]
        s = min(max(s, 0.0), 1.0)
        qx = s * ex - px
        qy = s * ey - py
        if qx * qx + qy * qy < reach2:
            rel = math.atan2(qy, qx) - heading
            k = int(np.rint(rel / spacing)) % n_switches
            out[k] = True
            any_closed = True
    return any_closed


@compiled
def sense(
    x: float,
    y: float,
    heading: float,
    walls: Array,
    corners: Array,
    axes: Array,
    rays: Array,
    sonar_consts: Array,
    normal: Array,
    uniform: Array,
    reach: float,
    ranges: Array,
    sonar: Array,
    bumpers: npt.NDArray[np.bool_],
) -> bool:  # pragma: no cover - compiled; checked against the numpy reference
    """One tick's readings in one call: :func:`cast_sonar`, :func:`quantise`, :func:`contacts`.

    ``sonar_consts``: mount, cos_specular, cos_half_cone, max_range, noise_fraction,
    dropout_p, inch, min_in, max_in, ceiling.
    """
    c = sonar_consts
    cast_sonar(x, y, heading, walls, corners, axes, rays, c[0], c[1], c[2], c[3], ranges)
    quantise(ranges, normal, uniform, c[4], c[5], c[6], c[7], c[8], c[9], sonar)
    return contacts(x, y, heading, walls, reach, bumpers.shape[0], bumpers)
