"""The Nomad 200 sonar ring: 16 cones cast against the map's walls.

Each of the 16 Polaroid transducers is modelled as a cone of ``SONAR_CONE_DEG`` sampled by
``RAYS_PER_CONE`` rays from its mounting point on the body. A ray returns an echo only if
the first wall it meets is struck closer to the normal than ``SPECULAR_LIMIT_DEG``; a
steeper wall reflects the pulse away (specular reflection) and the ray is lost, even when
a farther wall would have echoed. Wall end points (convex and concave corners, free
edges) echo from anywhere in the cone, as real corners and edges do; without that a
wall follower loses the wall at every convex corner. The reading is the nearest echo.

Noise, drop-outs, clamping and quantisation to whole inches are applied by
:func:`quantise_readings`, from a ``numpy.random.Generator``.

The per-tick path runs compiled kernels (:mod:`sim._kernels`); the vectorised numpy
functions here (one intersection of all rays with all walls) are their readable
reference, and the tests hold the two to each other.

Five rays suffice: the edge rays lie on the cone's edges, so whether a wall can echo at
all is decided exactly, and the nearest echoing ray is within 3.1 deg of the wall's
normal, which overstates the range by at most 0.15 %, well under the 1 % noise.

What is approximate, knowingly: the beam is a uniform 25 deg cone (no lobes, no
range-dependent sensitivity); specular loss is all-or-nothing at 22.5 deg; corners and
edges echo at full strength at any range up to the maximum; there is no multipath (a
lost pulse never returns by a second bounce), no cross-talk between transducers and no
echo from the floor; all 16 fire at the same instant at the end of the tick, where the
robot fires them in sequence while moving; walls are perfect, infinitely thin planes;
noise is independent from reading to reading.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from drivers.base import N_SONARS, SONAR_MAX_M, SONAR_MIN_M, SONAR_SPACING_DEG
from drivers.base import SONAR_RING_RADIUS_M as SONAR_MOUNT_M
from sim import _kernels

SONAR_CONE_DEG = 25.0
RAYS_PER_CONE = 5
SPECULAR_LIMIT_DEG = 22.5
INCH_M = 0.0254
NOISE_FRACTION = 0.01  # one standard deviation, relative to the range
DROPOUT_P = 0.002  # chance that a reading is lost (max range) in a tick

SONAR_ANGLES_RAD = np.radians(np.arange(N_SONARS) * SONAR_SPACING_DEG)
RAY_OFFSETS_RAD = np.radians(np.linspace(-SONAR_CONE_DEG / 2, SONAR_CONE_DEG / 2, RAYS_PER_CONE))

_COS_SPECULAR = math.cos(math.radians(SPECULAR_LIMIT_DEG))
_COS_HALF_CONE = math.cos(math.radians(SONAR_CONE_DEG / 2))
_T_MIN = 1e-9
_T_BACK = 0.02  # see sim._kernels: a wall touching a transducer reads range 0
# Sonar axes first, then every ray, so one cos and one sin call serve both.
_ALL_ANGLES = np.concatenate(
    [SONAR_ANGLES_RAD, (SONAR_ANGLES_RAD[:, None] + RAY_OFFSETS_RAD[None, :]).ravel()]
)
# Unit directions at heading 0 for the kernel: sonar axes, then each cone's rays.
_AXES = np.ascontiguousarray(np.stack([np.cos(SONAR_ANGLES_RAD), np.sin(SONAR_ANGLES_RAD)], 1))
_RAYS = np.ascontiguousarray(
    np.stack([np.cos(_ALL_ANGLES[N_SONARS:]), np.sin(_ALL_ANGLES[N_SONARS:])], axis=1)
)
_MIN_IN = round(SONAR_MIN_M / INCH_M)
_MAX_IN = math.floor(SONAR_MAX_M / INCH_M)
_CEILING_M = SONAR_MAX_M + 1.0  # any range beyond the module's; keeps inf out of rint

Array = npt.NDArray[np.float64]


def wall_table(walls: Array) -> Array:
    """Per-wall constants for the kernels: ``ax, ay, ex, ey, 1/|e|, 1/|e|^2``."""
    walls = np.asarray(walls, dtype=np.float64)
    ex = walls[:, 2] - walls[:, 0]
    ey = walls[:, 3] - walls[:, 1]
    len2 = ex * ex + ey * ey
    return np.ascontiguousarray(
        np.stack([walls[:, 0], walls[:, 1], ex, ey, 1.0 / np.sqrt(len2), 1.0 / len2], axis=1)
    )


def echo_points(walls: Array) -> Array:
    """The wall end points that echo from anywhere in a cone.

    Every distinct end point is a corner or a free edge, except where exactly two walls
    meet in a straight line (a wall drawn in two pieces): there is no corner there.

    Args:
        walls: (N, 4) segments.

    Returns:
        (C, 2) points.
    """
    ends: dict[tuple[float, float], list[tuple[float, float]]] = {}
    for x1, y1, x2, y2 in walls:
        for px, py, qx, qy in ((x1, y1, x2, y2), (x2, y2, x1, y1)):
            key = (round(float(px), 9), round(float(py), 9))
            n = math.hypot(qx - px, qy - py)
            ends.setdefault(key, []).append(((qx - px) / n, (qy - py) / n))
    points = []
    for key, dirs in ends.items():
        if len(dirs) == 2:
            (ax, ay), (bx, by) = dirs
            if ax * bx + ay * by < -0.9999 and abs(ax * by - ay * bx) < 1e-4:
                continue
        points.append(key)
    return np.array(points, dtype=np.float64).reshape(-1, 2)


class SonarCaster:
    """Noise-free sonar ranges for a fixed set of walls.

    Args:
        walls: (N, 4) segments ``x1, y1, x2, y2`` in metres.
    """

    def __init__(self, walls: Array) -> None:
        walls = np.asarray(walls, dtype=np.float64)
        self._ax = walls[:, 0].copy()
        self._ay = walls[:, 1].copy()
        self._ex = walls[:, 2] - walls[:, 0]
        self._ey = walls[:, 3] - walls[:, 1]
        self._inv_len = 1.0 / np.hypot(self._ex, self._ey)
        self._corners = np.ascontiguousarray(echo_points(walls))
        self._cx = self._corners[:, 0].copy()
        self._cy = self._corners[:, 1].copy()
        self.table = wall_table(walls)

    @property
    def corners(self) -> Array:
        """(C, 2) points that echo from anywhere inside a cone (contiguous, for kernels)."""
        return self._corners

    def ranges(self, x: float, y: float, heading: float, out: Array | None = None) -> Array:
        """Ranges of the 16 sonars from their mounting points, ``inf`` where no echo.

        Args:
            x: robot centre x, metres.
            y: robot centre y, metres.
            heading: robot heading, radians CCW from +x (sonar 0 points along it).
            out: (16,) array to fill instead of a new one.

        Returns:
            (16,) float64 ranges in metres, noise-free, not clamped.
        """
        if out is None:
            out = np.empty(N_SONARS)
        _kernels.cast_sonar(
            float(x),
            float(y),
            float(heading),
            self.table,
            self._corners,
            _AXES,
            _RAYS,
            SONAR_MOUNT_M,
            _COS_SPECULAR,
            _COS_HALF_CONE,
            SONAR_MAX_M,
            out,
        )
        return out

    def ranges_reference(self, x: float, y: float, heading: float) -> Array:
        """:meth:`ranges` as one vectorised numpy intersection of all rays with all walls.

        Args:
            x: robot centre x, metres.
            y: robot centre y, metres.
            heading: robot heading, radians CCW from +x (sonar 0 points along it).

        Returns:
            (16,) float64 ranges in metres, noise-free, not clamped.
        """
        ang = _ALL_ANGLES + heading
        c = np.cos(ang)
        s = np.sin(ang)
        cs, sn = c[:N_SONARS], s[:N_SONARS]
        dx = c[N_SONARS:].reshape(N_SONARS, RAYS_PER_CONE, 1)
        dy = s[N_SONARS:].reshape(N_SONARS, RAYS_PER_CONE, 1)
        ox = x + SONAR_MOUNT_M * cs
        oy = y + SONAR_MOUNT_M * sn
        ex, ey = self._ex, self._ey
        qx = self._ax - ox[:, None]  # (16, W): wall start relative to each transducer
        qy = self._ay - oy[:, None]
        # Ray o + t d meets wall a + u e where t = (q x e) / (d x e), u = (q x d) / (d x e).
        qe = (qx * ey - qy * ex)[:, None, :]
        den = dx * ey - dy * ex  # (16, 5, W)
        qd = qx[:, None, :] * dy - qy[:, None, :] * dx
        with np.errstate(divide="ignore", invalid="ignore"):
            t = qe / den
            u = qd / den
        hit = (t > -_T_BACK) & (u >= 0.0) & (u <= 1.0)
        t_any = np.where(hit, np.maximum(t, 0.0), np.inf)
        # |d x e| / |e| is the cosine of the incidence angle (d is a unit vector).
        echoes = (np.abs(den) * self._inv_len >= _COS_SPECULAR) | (t_any == 0.0)
        t_echo = np.where(echoes, t_any, np.inf)
        first = t_any.min(axis=2)
        first_echo = t_echo.min(axis=2)
        # A ray whose first wall is too steep is lost, whatever lies behind that wall.
        per_ray = np.where(first_echo <= first, first_echo, np.inf)
        out: Array = per_ray.min(axis=1)
        if self._cx.size:
            self._corner_echoes(out, ox, oy, cs, sn)
        return out

    def _corner_echoes(self, out: Array, ox: Array, oy: Array, cs: Array, sn: Array) -> None:
        vx = self._cx - ox[:, None]  # (16, C)
        vy = self._cy - oy[:, None]
        dist = np.hypot(vx, vy)
        along = vx * cs[:, None] + vy * sn[:, None]
        inside = (along >= _COS_HALF_CONE * dist) & (dist <= SONAR_MAX_M) & (dist < out[:, None])
        si, ci = np.nonzero(inside)
        if si.size == 0:
            return
        # Line of sight from each transducer to each candidate corner: blocked if any wall
        # crosses it strictly before the corner (the corner's own walls meet it at t = 1).
        kx = vx[si, ci][:, None]
        ky = vy[si, ci][:, None]
        qx = self._ax - ox[si][:, None]
        qy = self._ay - oy[si][:, None]
        ex, ey = self._ex, self._ey
        den = kx * ey - ky * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qx * ey - qy * ex) / den
            u = (qx * ky - qy * kx) / den
        blocked = ((t > _T_MIN) & (t < 1.0 - 1e-7) & (u >= 0.0) & (u <= 1.0)).any(axis=1)
        seen = ~blocked
        if seen.any():
            np.minimum.at(out, si[seen], dist[si[seen], ci[seen]])

    def first_hits(self, ox: Array, oy: Array, dx: Array, dy: Array) -> Array:
        """Distance along each ray to the first wall (any incidence), ``inf`` if none.

        A plain geometric cast (no sonar physics) for ground truth and tests.

        Args:
            ox: (R,) ray origins x.
            oy: (R,) ray origins y.
            dx: (R,) unit directions x.
            dy: (R,) unit directions y.
        """
        qx = self._ax - ox[:, None]
        qy = self._ay - oy[:, None]
        ex, ey = self._ex, self._ey
        den = dx[:, None] * ey - dy[:, None] * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qx * ey - qy * ex) / den
            u = (qx * dy[:, None] - qy * dx[:, None]) / den
        hit = (t > _T_MIN) & (u >= 0.0) & (u <= 1.0)
        out: Array = np.where(hit, t, np.inf).min(axis=1)
        return out


def quantise_readings(
    ranges_m: Array, rng: np.random.Generator | None, *, noise: bool = True
) -> Array:
    """Turn noise-free ranges into what the robot reports.

    About 1 % Gaussian noise and rare drop-outs (max range) from ``rng``, clamped to the
    module's range and rounded to whole inches, as the state packet carries them.

    Args:
        ranges_m: (16,) ranges, ``inf`` where no echo.
        rng: the generator for noise; required when ``noise`` is True.
        noise: False gives the exact, quantised geometry.
    """
    r = ranges_m
    if noise:
        if rng is None:
            raise ValueError("noise=True needs a numpy.random.Generator")
        r = r * (1.0 + NOISE_FRACTION * rng.standard_normal(r.shape[0]))
        r = np.where(rng.random(r.shape[0]) < DROPOUT_P, np.inf, r)
    inches = np.rint(np.minimum(r, _CEILING_M) * (1.0 / INCH_M))
    out: Array = np.clip(inches, _MIN_IN, _MAX_IN) * INCH_M
    return out


# The scalar constants of the sonar model, in the order ``_kernels.sense`` reads them.
SENSE_CONSTANTS = np.array(
    [
        SONAR_MOUNT_M,
        _COS_SPECULAR,
        _COS_HALF_CONE,
        SONAR_MAX_M,
        NOISE_FRACTION,
        DROPOUT_P,
        INCH_M,
        float(_MIN_IN),
        float(_MAX_IN),
        _CEILING_M,
    ]
)
RAY_TABLES = (_AXES, _RAYS)


def quantise_into(ranges_m: Array, normal: Array, uniform: Array, out: Array) -> None:
    """:func:`quantise_readings` with the random draws given (compiled, into ``out``).

    Args:
        ranges_m: (16,) noise-free ranges, ``inf`` where no echo.
        normal: (16,) standard normal draws (zeros for no noise).
        uniform: (16,) uniform [0, 1) draws (ones for no drop-outs).
        out: (16,) array for the readings.
    """
    _kernels.quantise(
        ranges_m,
        normal,
        uniform,
        NOISE_FRACTION,
        DROPOUT_P,
        INCH_M,
        float(_MIN_IN),
        float(_MAX_IN),
        _CEILING_M,
        out,
    )
