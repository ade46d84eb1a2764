"""Rooms drawn at random: an outline with recesses, bumps, fins and cut corners, and
free-standing boxes, as map objects (:mod:`sim.maps`).

A room is a rectangle whose sides carry up to two features each (a recess into the wall,
a bump out of it, a thin fin) and whose corners may be cut at 45 deg; up to two boxes
stand on the floor, one in four of them turned 45 deg, each with free floor all round it.
Its starts sit beside the walls, the wall on the robot's right at the distance the
wall-following band is centred on, one on every side long enough to hold one.

What is drawn is geometry only: whether a room is one the task's rules let a robot follow
(a recess too narrow to cross without leaving the band is not) is for the caller to check
(``nomad-learn sim rooms`` drives the hand-written follower in each). The sizes are ours:
the spread of an office or a lab, not those of any built-in map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from sim.maps import MapSpec, nearest_wall, parse_map, winding_number

Point = tuple[float, float]
Polygon = list[Point]

#: A start's distance from its wall: the middle of the wall-following band (0.35-0.75 m).
START_OFFSET_M = 0.55
# No other wall nearer a start than this.
_START_FREE_M = 0.42
# Coordinates are written to the millimetre.
_DECIMALS = 3


@dataclass(frozen=True)
class RoomShape:
    """The ranges rooms are drawn from (metres).

    Attributes:
        width_m, depth_m: the rectangle's sides.
        features_per_side: at most this many features on a side.
        recess_width_m, recess_depth_m: a recess into the wall.
        bump_width_m, bump_depth_m: a bump out of the wall into the room.
        fin_width_m, fin_depth_m: a thin fin standing out of the wall.
        feature_gap_m: wall between two features, and between a feature and a corner.
        cut_corner: chance a corner is cut at 45 deg; cut_m: the cut along each side.
        boxes: at most this many free-standing boxes; box_side_m: their sides.
        box_clearance_m: free floor between a box and any other wall.
    """

    width_m: tuple[float, float] = (5.0, 10.0)
    depth_m: tuple[float, float] = (4.0, 7.0)
    features_per_side: int = 2
    recess_width_m: tuple[float, float] = (0.6, 1.8)
    recess_depth_m: tuple[float, float] = (0.3, 1.0)
    bump_width_m: tuple[float, float] = (0.3, 1.5)
    bump_depth_m: tuple[float, float] = (0.2, 0.8)
    fin_width_m: tuple[float, float] = (0.05, 0.12)
    fin_depth_m: tuple[float, float] = (0.3, 1.0)
    feature_gap_m: float = 0.9
    cut_corner: float = 0.3
    cut_m: tuple[float, float] = (0.5, 1.5)
    boxes: int = 2
    box_side_m: tuple[float, float] = (0.3, 1.4)
    box_clearance_m: float = 1.3


# The kinds of side feature and how often each is drawn.
_FEATURES = ("recess", "bump", "fin")
_FEATURE_P = (0.45, 0.35, 0.2)


def _uniform(rng: np.random.Generator, span: tuple[float, float]) -> float:
    return float(rng.uniform(span[0], span[1]))


def _outline(rng: np.random.Generator, shape: RoomShape) -> Polygon:
    """The room's outline, counter-clockwise (the floor on the left of every wall)."""
    w, d = _uniform(rng, shape.width_m), _uniform(rng, shape.depth_m)
    corners = [(0.0, 0.0), (w, 0.0), (w, d), (0.0, d)]
    cuts = [_uniform(rng, shape.cut_m) if rng.random() < shape.cut_corner else 0.0 for _ in corners]
    pts: Polygon = []
    for i, a in enumerate(corners):
        b = corners[(i + 1) % 4]
        length = math.dist(a, b)
        ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length

        def at(t: float, off: float = 0.0, a: Point = a, ux: float = ux, uy: float = uy) -> Point:
            # ``t`` along the side, ``off`` into the room (its normal is (-uy, ux)).
            return (a[0] + ux * t - uy * off, a[1] + uy * t + ux * off)

        pts.append(at(cuts[i]))
        t, end = cuts[i] + shape.feature_gap_m, length - cuts[(i + 1) % 4] - shape.feature_gap_m
        for _ in range(int(rng.integers(0, shape.features_per_side + 1))):
            kind = _FEATURES[int(rng.choice(len(_FEATURES), p=_FEATURE_P))]
            if kind == "recess":
                width, off = (
                    _uniform(rng, shape.recess_width_m),
                    -_uniform(rng, shape.recess_depth_m),
                )
            elif kind == "bump":
                width, off = _uniform(rng, shape.bump_width_m), _uniform(rng, shape.bump_depth_m)
            else:
                width, off = _uniform(rng, shape.fin_width_m), _uniform(rng, shape.fin_depth_m)
            start = t + float(rng.uniform(0.0, 1.5))
            if start + width > end:
                break
            pts += [at(start), at(start, off), at(start + width, off), at(start + width)]
            t = start + width + shape.feature_gap_m
        pts.append(at(length - cuts[(i + 1) % 4]))
    out: Polygon = []
    for p in pts:  # a corner not cut is both the end of one side and the start of the next
        if not out or math.dist(p, out[-1]) > 1e-9:
            out.append(p)
    if math.dist(out[0], out[-1]) <= 1e-9:
        out.pop()
    return out


def _edges(poly: Polygon) -> list[tuple[Point, Point]]:
    return [(poly[i], poly[(i + 1) % len(poly)]) for i in range(len(poly))]


def _segment_gap(a: Point, b: Point, c: Point, d: Point) -> float:
    """The distance between segments ab and cd (0 where they cross)."""

    def side(p: Point, q: Point, r: Point) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    if side(a, b, c) * side(a, b, d) < 0 and side(c, d, a) * side(c, d, b) < 0:
        return 0.0
    ab, cd = np.array([[*a, *b]]), np.array([[*c, *d]])
    return min(
        nearest_wall(cd, *a)[0],
        nearest_wall(cd, *b)[0],
        nearest_wall(ab, *c)[0],
        nearest_wall(ab, *d)[0],
    )


def _crosses_itself(poly: Polygon) -> bool:
    """Whether two walls of the outline that do not share an end meet."""
    edges = _edges(poly)
    n = len(edges)
    return any(
        _segment_gap(*edges[i], *edges[j]) < 1e-9
        for i in range(n)
        for j in range(i + 2, n)
        if not (i == 0 and j == n - 1)
    )


def _boxes(rng: np.random.Generator, outline: Polygon, shape: RoomShape) -> list[Polygon]:
    """Free-standing boxes, counter-clockwise, each ``box_clearance_m`` from every other wall
    (a box that finds no such place in 50 draws is left out)."""
    xs, ys = [p[0] for p in outline], [p[1] for p in outline]
    placed: list[Polygon] = []
    for _ in range(int(rng.integers(0, shape.boxes + 1))):
        for _try in range(50):
            w, h = _uniform(rng, shape.box_side_m), _uniform(rng, shape.box_side_m)
            cx = float(rng.uniform(min(xs), max(xs)))
            cy = float(rng.uniform(min(ys), max(ys)))
            turn = math.radians(45.0) if rng.random() < 0.25 else 0.0
            c, s = math.cos(turn), math.sin(turn)
            half = ((-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2))
            box = [(cx + c * x - s * y, cy + s * x + c * y) for x, y in half]
            if winding_number(np.asarray(outline), cx, cy) == 0:
                continue
            others = _edges(outline) + [e for b in placed for e in _edges(b)]
            gap = min(_segment_gap(*e, *o) for e in _edges(box) for o in others)
            if gap >= shape.box_clearance_m:
                placed.append(box)
                break
    return placed


def _starts(
    loops: list[tuple[Polygon, float]], walls: npt.NDArray[np.float64]
) -> list[tuple[float, float, float]]:
    """One start beside the middle of every wall long enough, the wall on the right.

    ``loops`` holds each polygon and the shortest wall that gets a start. The outline is
    walked counter-clockwise (the floor on the left: a robot driving along a wall with
    the floor on its left has the wall on its right), a box clockwise.
    """
    out = []
    for poly, shortest in loops:
        for a, b in _edges(poly):
            length = math.dist(a, b)
            if length < shortest:
                continue
            ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
            x = (a[0] + b[0]) / 2 - uy * START_OFFSET_M
            y = (a[1] + b[1]) / 2 + ux * START_OFFSET_M
            # Its own wall is START_OFFSET_M away; a feature or a box nearer than this
            # would put the start in a corner or a recess rather than beside a wall.
            if nearest_wall(walls, x, y)[0] < _START_FREE_M:
                continue
            out.append((x, y, math.degrees(math.atan2(uy, ux))))
    return out


def random_room(
    rng: np.random.Generator, name: str, shape: RoomShape = RoomShape()
) -> dict[str, Any]:
    """One room as a map object (``{"name", "walls", "starts"}``), drawn from ``rng``."""
    outline = _outline(rng, shape)
    # Features stand back from the corners, but two fins deeper than that gap at one corner
    # could meet: such an outline (none in thousands of draws) is drawn again.
    while _crosses_itself(outline):
        outline = _outline(rng, shape)
    boxes = _boxes(rng, outline, shape)
    segments = _edges(outline) + [e for box in boxes for e in _edges(box)]
    walls = np.array([[*a, *b] for a, b in segments], dtype=np.float64)
    # A box is walked clockwise: its faces, seen from the floor, with it on the right.
    loops = [(outline, 1.6)] + [(box[::-1], 0.6) for box in boxes]
    starts = _starts(loops, walls)
    return {
        "name": name,
        "walls": [[round(float(v), _DECIMALS) for v in w] for w in walls],
        "starts": [
            [round(x, _DECIMALS), round(y, _DECIMALS), round(h % 360.0, 1)] for x, y, h in starts
        ],
    }


def random_world(name: str, rooms: list[dict[str, Any]]) -> tuple[dict[str, Any], MapSpec]:
    """A world file's object of ``rooms`` (map objects) and the world it makes, checked as
    any map file is (:func:`sim.maps.parse_map`)."""
    data = {"name": name, "rooms": rooms}
    return data, parse_map(data, name)


__all__ = ["START_OFFSET_M", "RoomShape", "random_room", "random_world"]
