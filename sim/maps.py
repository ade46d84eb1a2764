"""Map files: walls as segments, start poses, an optional door.

A map is a JSON object (docs/architecture.md, "Map files")::

    {"name": "training",
     "walls": [[x1, y1, x2, y2], ...],
     "starts": [[x, y, heading_deg], ...],
     "door": {"a": [x, y], "b": [x, y]}}

or a world of several rooms, each a built-in map's name or a map object of its own::

    {"name": "rooms", "rooms": ["training", {"name": "hall", "walls": ..., "starts": ...}]}

A world's rooms are laid out side by side along +x, far enough apart that no sonar sees
from one into the next (:data:`ROOM_GAP_M`): one twin, one wall set, and a start in any
room, so a learner's relocations (a new start, a window segment) move it between rooms.
Each room is checked as a map of its own; a world has no door.

Metres and degrees (counter-clockwise from +x). ``door`` is optional. Every problem in a
file is reported as a :class:`MapError` that names the field, so a user can fix it
without reading a traceback. The file's size, the number of walls and starts, and the
headings are bounded, and a start may not stand inside an obstacle: a closed loop of walls
other than the map's outline.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.base import ROBOT_RADIUS_M, SONAR_MAX_M
from drivers.errors import NomadLearnError

BUILTIN_MAPS = (
    "training",
    "test",
    "corridor",
    "door",
    "room",
    "training-joined",
    "training-rooms",
)

# A start closer than this to a wall would overlap the body (radius plus a hair, so a
# start pressed against a wall is refused rather than counted as a collision at t=0).
START_CLEARANCE_M = ROBOT_RADIUS_M + 0.01
_KEYS = ("name", "walls", "starts", "door")
_WORLD_KEYS = ("name", "rooms")
#: Free floor between a world's rooms: more than a sonar's reach, so no echo crosses.
ROOM_GAP_M = SONAR_MAX_M + 1.0
# A world of more rooms than this is a wrong file (each is a whole room to check).
MAX_ROOMS = 32
# Coordinates beyond this are a unit mistake (millimetres?), not a building.
_MAX_ABS = 10_000.0
# A building's map is a few kilobytes and a few hundred walls; far more is a wrong file, and
# the bounds keep the obstacle check (quadratic in the walls) and the twin's per-tick cost sane.
MAX_FILE_BYTES = 4 * 1024 * 1024
MAX_WALLS = 4096
MAX_STARTS = 1024
# A heading is taken in either convention (0..360 or -180..180) and more than one turn is a
# mistake; headings are normalised to 0 <= h < 360, which leaves the built-ins' unchanged.
_MAX_HEADING_DEG = 360.0
# Wall ends closer than this are one point (a loop of walls closes).
_JOIN_M = 1e-6
# Where walls meet or cross, counted pair by pair. A building has a few per wall; a file of
# thousands of walls criss-crossing would make the obstacle check take minutes.
MAX_MEETINGS = 50_000
#: A contact is at a door's frame when the wall point the robot touches lies this near a
#: post: the jamb's depth (0.1 m in ``door``) and half as much again, so that the jamb's far
#: corner counts and the dividing wall's face beyond the jamb does not.
FRAME_M = 0.15


class MapError(NomadLearnError):
    """A map name or file that cannot be used; the message names the field."""


@dataclass(frozen=True, slots=True)
class Door:
    """The two door-frame posts, metres."""

    a: tuple[float, float]
    b: tuple[float, float]

    @property
    def centre(self) -> tuple[float, float]:
        """Midpoint between the posts."""
        return ((self.a[0] + self.b[0]) / 2.0, (self.a[1] + self.b[1]) / 2.0)

    @property
    def width_m(self) -> float:
        """Distance between the posts."""
        return math.dist(self.a, self.b)

    def frame_touched(self, walls: npt.NDArray[np.float64], x: float, y: float) -> bool:
        """Whether a robot touching a wall with its centre at ``(x, y)`` touches the frame:
        the wall point nearest its centre lies within :data:`FRAME_M` of a post."""
        px, py = nearest_wall_point(walls, x, y)
        return min(math.dist((px, py), self.a), math.dist((px, py), self.b)) <= FRAME_M


@dataclass(frozen=True, eq=False, slots=True)
class MapSpec:
    """A validated map.

    Attributes:
        name: the map's name.
        walls: (N, 4) float64 read-only array of segments ``x1, y1, x2, y2`` in metres.
        starts: start poses ``(x, y, heading_deg)``.
        door: the door posts, or None for maps without a door.
    """

    name: str
    walls: npt.NDArray[np.float64]
    starts: tuple[tuple[float, float, float], ...]
    door: Door | None = None
    #: A world's rooms as they were checked, before they were laid side by side.
    rooms: tuple[MapSpec, ...] = ()

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the walls."""
        xs = self.walls[:, [0, 2]]
        ys = self.walls[:, [1, 3]]
        return (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))

    def to_dict(self) -> dict[str, Any]:
        """The map as the JSON object of a map file (a world's, for a world)."""
        if self.rooms:
            return {"name": self.name, "rooms": [room.to_dict() for room in self.rooms]}
        out: dict[str, Any] = {
            "name": self.name,
            "walls": [[float(v) for v in w] for w in self.walls],
            "starts": [list(s) for s in self.starts],
        }
        if self.door is not None:
            out["door"] = {"a": list(self.door.a), "b": list(self.door.b)}
        return out


def load_map(name_or_path: str | Path) -> MapSpec:
    """Load a built-in map by name, or a map file by path.

    Args:
        name_or_path: one of :data:`BUILTIN_MAPS`, or the path of a JSON map file.

    Returns:
        The validated map.

    Raises:
        MapError: unknown name, unreadable file, invalid JSON, or an invalid field.
    """
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_MAPS:
        text = (resources.files("sim") / "maps" / f"{name_or_path}.json").read_text("utf-8")
        return parse_map(_parse_json(text, f"built-in map {name_or_path!r}"), name_or_path)
    path = Path(name_or_path)
    if not path.is_file():
        if isinstance(name_or_path, str) and path.suffix == "" and "/" not in name_or_path:
            raise MapError(
                f"unknown map {name_or_path!r}: give one of {', '.join(BUILTIN_MAPS)} "
                "or the path of a JSON map file"
            )
        if path.exists():
            raise MapError(f"map path {str(path)!r} is not a file")
        raise MapError(f"map file {str(path)!r} does not exist")
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise MapError(
                f"map file {str(path)!r} is {size} bytes, more than {MAX_FILE_BYTES}: "
                "not a map file"
            )
        text = path.read_text("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"cannot read map file {str(path)!r}: {exc}") from exc
    return parse_map(_parse_json(text, str(path)), str(path))


def parse_map(data: object, source: str = "map") -> MapSpec:
    """Validate a decoded map object (as from ``json.load``) and build a :class:`MapSpec`.

    Args:
        data: the decoded JSON value.
        source: where it came from, for messages.

    Raises:
        MapError: naming the first field that is wrong.
    """
    if not isinstance(data, dict):
        raise MapError(f"{source}: a map must be a JSON object, got {_kind(data)}")
    if "rooms" in data:
        return _parse_world(data, source)
    for key in data:
        if key not in _KEYS:
            raise MapError(f"{source}: unknown key {key!r} (allowed: {', '.join(_KEYS)})")
    for key in ("name", "walls", "starts"):
        if key not in data:
            raise MapError(f"{source}: missing key {key!r}")

    name = _name(data["name"], source)

    raw_walls = data["walls"]
    if not isinstance(raw_walls, list) or not raw_walls:
        raise MapError(f"{source}: 'walls' must be a non-empty list of [x1, y1, x2, y2]")
    if len(raw_walls) > MAX_WALLS:
        raise MapError(f"{source}: 'walls' has {len(raw_walls)} segments, more than {MAX_WALLS}")
    walls = np.array(
        [
            _numbers(w, 4, f"walls[{i}]", "[x1, y1, x2, y2]", source)
            for i, w in enumerate(raw_walls)
        ],
        dtype=np.float64,
    )
    for i, (x1, y1, x2, y2) in enumerate(walls):
        if math.hypot(x2 - x1, y2 - y1) < 1e-6:
            raise MapError(f"{source}: walls[{i}] has zero length (both ends at ({x1}, {y1}))")
    walls.setflags(write=False)

    raw_starts = data["starts"]
    if not isinstance(raw_starts, list) or not raw_starts:
        raise MapError(f"{source}: 'starts' must be a non-empty list of [x, y, heading_deg]")
    if len(raw_starts) > MAX_STARTS:
        raise MapError(f"{source}: 'starts' has {len(raw_starts)} poses, more than {MAX_STARTS}")
    xmin, ymin = walls[:, [0, 2]].min(), walls[:, [1, 3]].min()
    xmax, ymax = walls[:, [0, 2]].max(), walls[:, [1, 3]].max()
    starts: list[tuple[float, float, float]] = []
    obstacles: list[_Loop] | None = None
    for i, s in enumerate(raw_starts):
        x, y, h = _numbers(s, 3, f"starts[{i}]", "[x, y, heading_deg]", source)
        if not -_MAX_HEADING_DEG <= h <= _MAX_HEADING_DEG:
            raise MapError(
                f"{source}: starts[{i}][2] = {h} is not a heading: give degrees, "
                f"-{_MAX_HEADING_DEG:.0f}..{_MAX_HEADING_DEG:.0f}"
            )
        if not (xmin < x < xmax and ymin < y < ymax):
            raise MapError(
                f"{source}: starts[{i}] at ({x}, {y}) is outside the walls' bounds "
                f"x {xmin}..{xmax}, y {ymin}..{ymax}"
            )
        d, j = nearest_wall(walls, x, y)
        if d < START_CLEARANCE_M:
            raise MapError(
                f"{source}: starts[{i}] at ({x}, {y}) is {d:.3f} m from walls[{j}]: the robot "
                f"(radius {ROBOT_RADIUS_M} m) would be inside the wall; move it at least "
                f"{START_CLEARANCE_M:.3f} m away"
            )
        if obstacles is None:
            try:
                obstacles = obstacle_loops(walls)
            except MapError as exc:
                raise MapError(f"{source}: {exc}") from None
        for loop in obstacles:
            if loop.encloses(x, y):
                raise MapError(
                    f"{source}: starts[{i}] at ({x}, {y}) is inside the closed loop of "
                    f"{loop.describe()}: an obstacle, not floor"
                )
        starts.append((x, y, _normalise_heading(h)))

    door = None
    if "door" in data and data["door"] is not None:
        door = _door(data["door"], source)
        for post, (px, py) in (("a", door.a), ("b", door.b)):
            if not (xmin <= px <= xmax and ymin <= py <= ymax):
                raise MapError(
                    f"{source}: door.{post} at ({px}, {py}) is outside the walls' bounds "
                    f"x {xmin}..{xmax}, y {ymin}..{ymax}"
                )
    return MapSpec(name=name, walls=walls, starts=tuple(starts), door=door)


def _name(name: object, source: str) -> str:
    if not isinstance(name, str) or not name.strip():
        raise MapError(f"{source}: 'name' must be a non-empty string, got {_kind(name)}")
    return name


def _parse_world(data: dict[str, Any], source: str) -> MapSpec:
    """A world: its rooms checked one by one, then laid out side by side along +x."""
    for key in data:
        if key not in _WORLD_KEYS:
            raise MapError(
                f"{source}: unknown key {key!r} in a world (allowed: {', '.join(_WORLD_KEYS)})"
            )
    name = _name(data.get("name"), source)
    raw_rooms = data["rooms"]
    if not isinstance(raw_rooms, list) or not raw_rooms:
        raise MapError(f"{source}: 'rooms' must be a non-empty list of map names or map objects")
    if len(raw_rooms) > MAX_ROOMS:
        raise MapError(f"{source}: 'rooms' has {len(raw_rooms)} rooms, more than {MAX_ROOMS}")
    rooms: list[MapSpec] = []
    for i, raw in enumerate(raw_rooms):
        where = f"{source}: rooms[{i}]"
        if isinstance(raw, str):
            if raw not in BUILTIN_MAPS:
                raise MapError(
                    f"{where}: {raw!r} is not a built-in map ({', '.join(BUILTIN_MAPS)}); "
                    "give other rooms as map objects"
                )
            room = load_map(raw)
        elif isinstance(raw, dict):
            if "rooms" in raw:
                raise MapError(f"{where}: a room cannot be a world itself")
            room = parse_map(raw, where)
        else:
            raise MapError(f"{where}: a room is a built-in map's name or a map object")
        if room.door is not None:
            raise MapError(f"{where}: a world's rooms have no door (door traversal uses one map)")
        rooms.append(room)
    walls: list[npt.NDArray[np.float64]] = []
    starts: list[tuple[float, float, float]] = []
    x_next = 0.0
    for room in rooms:
        xmin, _, xmax, _ = room.bounds
        dx = x_next - xmin
        shifted = room.walls.copy()
        shifted[:, [0, 2]] += dx
        walls.append(shifted)
        starts.extend((x + dx, y, h) for x, y, h in room.starts)
        x_next = xmax + dx + ROOM_GAP_M
    all_walls = np.concatenate(walls)
    if len(all_walls) > MAX_WALLS:
        raise MapError(f"{source}: the rooms have {len(all_walls)} walls, more than {MAX_WALLS}")
    if len(starts) > MAX_STARTS:
        raise MapError(f"{source}: the rooms have {len(starts)} starts, more than {MAX_STARTS}")
    all_walls.setflags(write=False)
    return MapSpec(name=name, walls=all_walls, starts=tuple(starts), door=None, rooms=tuple(rooms))


def _wall_feet(
    walls: npt.NDArray[np.float64], x: float, y: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """For every wall segment, the point of it nearest ``(x, y)`` and its distance."""
    ax, ay = walls[:, 0], walls[:, 1]
    ex, ey = walls[:, 2] - ax, walls[:, 3] - ay
    s = np.clip(((x - ax) * ex + (y - ay) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
    fx, fy = ax + s * ex, ay + s * ey
    return fx, fy, np.hypot(x - fx, y - fy)


def nearest_wall(walls: npt.NDArray[np.float64], x: float, y: float) -> tuple[float, int]:
    """Distance from a point to the nearest wall segment, and that wall's index."""
    _, _, d = _wall_feet(walls, x, y)
    j = int(np.argmin(d))
    return float(d[j]), j


def nearest_wall_point(walls: npt.NDArray[np.float64], x: float, y: float) -> tuple[float, float]:
    """The point of the walls nearest ``(x, y)``."""
    fx, fy, d = _wall_feet(walls, x, y)
    j = int(np.argmin(d))
    return float(fx[j]), float(fy[j])


def _normalise_heading(h: float) -> float:
    out = h % 360.0
    # A tiny negative heading rounds up to 360 itself under the modulo.
    return 0.0 if out >= 360.0 else out


@dataclass(frozen=True, slots=True)
class _Loop:
    """The outer boundary of one connected group of walls, as a closed walk."""

    xy: npt.NDArray[np.float64]  # (K, 2) the walk's points, the last joined to the first
    walls: tuple[int, ...]  # indices of the walls in the group

    def encloses(self, x: float, y: float) -> bool:
        """Whether the point is inside the walk (non-zero winding number)."""
        return winding_number(self.xy, x, y) != 0

    def describe(self) -> str:
        """The group's walls for a message: ``walls[4], walls[5], ...`` (six at most)."""
        shown = ", ".join(f"walls[{j}]" for j in self.walls[:6])
        return shown + (f" and {len(self.walls) - 6} more" if len(self.walls) > 6 else "")


def winding_number(xy: npt.NDArray[np.float64], x: float, y: float) -> int:
    """How many times the closed walk through the points ``xy`` (K, 2) winds round ``(x,
    y)``: 0 outside it."""
    ax, ay = xy[:, 0], xy[:, 1]
    bx, by = np.roll(ax, -1), np.roll(ay, -1)
    side = (bx - ax) * (y - ay) - (x - ax) * (by - ay)
    up = (ay <= y) & (by > y) & (side > 0)
    down = (ay > y) & (by <= y) & (side < 0)
    return int(up.sum() - down.sum())


def _split_points(walls: npt.NDArray[np.float64]) -> list[list[tuple[float, float]]]:
    """Each wall's points, in order along it: its ends and where other walls meet it."""
    n = len(walls)
    a, b = walls[:, :2], walls[:, 2:]
    r = b - a
    cuts: list[dict[float, tuple[float, float]]] = [{0.0: (a[i, 0], a[i, 1])} for i in range(n)]
    for i in range(n):
        cuts[i][1.0] = (b[i, 0], b[i, 1])
    eps = 1e-9
    meetings = 0
    # Rows in blocks: all pairs at once would need gigabytes for the largest maps.
    for lo in range(0, n, 256):
        hi = min(n, lo + 256)
        p, rp = a[lo:hi, None, :], r[lo:hi, None, :]
        q, sq = a[None, :, :], r[None, :, :]
        denom = rp[..., 0] * sq[..., 1] - rp[..., 1] * sq[..., 0]
        qp = q - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qp[..., 0] * sq[..., 1] - qp[..., 1] * sq[..., 0]) / denom
            u = (qp[..., 0] * rp[..., 1] - qp[..., 1] * rp[..., 0]) / denom
        hit = (np.abs(denom) > eps) & (t > -eps) & (t < 1 + eps) & (u > -eps) & (u < 1 + eps)
        meetings += int(np.count_nonzero(hit))
        if meetings > MAX_MEETINGS:
            raise MapError(f"'walls' meet or cross at more than {MAX_MEETINGS} points")
        for ii, j in zip(*np.nonzero(hit), strict=True):
            i = lo + int(ii)
            ti, uj = float(t[ii, j]), float(u[ii, j])
            # The same point for both walls, an exact end where the meeting is at an end,
            # so the two walls share a node.
            if abs(uj) < 1e-9 or abs(uj - 1) < 1e-9:
                pt = cuts[int(j)][round(uj)]
            elif abs(ti) < 1e-9 or abs(ti - 1) < 1e-9:
                pt = cuts[i][round(ti)]
            else:
                pt = (float(a[i, 0] + ti * r[i, 0]), float(a[i, 1] + ti * r[i, 1]))
            if 1e-9 < ti < 1 - 1e-9:
                cuts[i][ti] = pt
    return [[cuts[i][k] for k in sorted(cuts[i])] for i in range(n)]


def obstacle_loops(walls: npt.NDArray[np.float64]) -> list[_Loop]:
    """The closed loops of walls that are obstacles: every group's but the outline's.

    Walls that touch (at an end, where one's end lies on another, or where they cross) form
    a group; a group's outer boundary is the walk around it keeping it on the right. A point
    with a non-zero winding number about that walk is enclosed by the group. The outline is
    the group whose boundary encloses every other wall; every other group that encloses
    anything is an obstacle, and a start inside one would be shut in a solid block (or a
    room without a door) rather than on the floor.

    Args:
        walls: (N, 4) segments.

    Returns:
        The obstacle groups' outer boundaries (groups of walls without a loop enclose
        nothing and are left out).

    Raises:
        MapError: the walls meet or cross at more than :data:`MAX_MEETINGS` points.
    """
    node_of: dict[tuple[int, int], int] = {}
    coords: list[tuple[float, float]] = []
    neighbours: list[set[int]] = []
    edge_wall: dict[tuple[int, int], int] = {}

    def node(pt: tuple[float, float]) -> int:
        key = (round(pt[0] / _JOIN_M), round(pt[1] / _JOIN_M))
        k = node_of.get(key)
        if k is None:
            k = node_of[key] = len(coords)
            coords.append((float(pt[0]), float(pt[1])))
            neighbours.append(set())
        return k

    for i, pts in enumerate(_split_points(walls)):
        ids = [node(pt) for pt in pts]
        for u, v in itertools.pairwise(ids):
            if u != v:
                neighbours[u].add(v)
                neighbours[v].add(u)
                edge_wall.setdefault((min(u, v), max(u, v)), i)
    xy = np.array(coords, dtype=np.float64)
    # Neighbours counter-clockwise by angle: the face walk turns by this order.
    ring = [sorted(nb, key=functools.partial(_angle, xy, u)) for u, nb in enumerate(neighbours)]
    group = [-1] * len(coords)
    groups: list[list[int]] = []
    for start in range(len(coords)):
        if group[start] >= 0:
            continue
        members, todo = [], [start]
        group[start] = len(groups)
        while todo:
            u = todo.pop()
            members.append(u)
            for v in ring[u]:
                if group[v] < 0:
                    group[v] = len(groups)
                    todo.append(v)
        groups.append(members)
    boundaries = [_outer_walk(xy, ring, members, edge_wall) for members in groups]
    closed = [k for k, loop in enumerate(boundaries) if abs(_area(loop.xy)) > 0]
    # One node of each group stands for it: groups do not touch, so one inside is all inside.
    outline = [
        k
        for k in closed
        if all(
            g == k or boundaries[k].encloses(*xy[members[0]]) for g, members in enumerate(groups)
        )
    ]
    return [boundaries[k] for k in closed if k not in outline]


def _outer_walk(
    xy: npt.NDArray[np.float64],
    ring: list[list[int]],
    members: list[int],
    edge_wall: dict[tuple[int, int], int],
) -> _Loop:
    """The walk around one group of walls' outside, and the walls in the group."""
    ids = sorted({edge_wall[(min(a, b), max(a, b))] for a in members for b in ring[a]})
    # The leftmost node (lowest first) is on the group's outer boundary; leaving it along
    # the edge first counter-clockwise from straight down walks that boundary with the
    # outside on the right.
    u0 = min(members, key=lambda k: (xy[k, 0], xy[k, 1]))
    if not ring[u0]:
        return _Loop(xy=xy[[u0]], walls=tuple(ids))
    v0 = min(ring[u0], key=lambda v: (_angle(xy, u0, v) + math.pi / 2) % (2 * math.pi))
    walk, u, v = [u0], u0, v0
    # Each half-edge is walked at most once before the walk closes.
    for _ in range(2 * len(edge_wall) + 2):
        nb = ring[v]
        # The next edge is the one just counter-clockwise of the way back.
        u, v = v, nb[(nb.index(u) + 1) % len(nb)]
        if (u, v) == (u0, v0):
            break
        walk.append(u)
    return _Loop(xy=xy[walk], walls=tuple(ids))


def _angle(xy: npt.NDArray[np.float64], u: int, v: int) -> float:
    return math.atan2(xy[v, 1] - xy[u, 1], xy[v, 0] - xy[u, 0])


def _area(xy: npt.NDArray[np.float64]) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return float(0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _door(raw: object, source: str) -> Door:
    if not isinstance(raw, dict):
        raise MapError(f'{source}: \'door\' must be an object {{"a": [x, y], "b": [x, y]}}')
    for key in raw:
        if key not in ("a", "b"):
            raise MapError(f"{source}: door: unknown key {key!r} (allowed: a, b)")
    for key in ("a", "b"):
        if key not in raw:
            raise MapError(f"{source}: door: missing post {key!r}")
    a = _numbers(raw["a"], 2, "door.a", "[x, y]", source)
    b = _numbers(raw["b"], 2, "door.b", "[x, y]", source)
    width = math.dist(a, b)
    if width < 2 * ROBOT_RADIUS_M:
        raise MapError(
            f"{source}: door posts a={list(a)} and b={list(b)} are {width:.3f} m apart: "
            f"the robot ({2 * ROBOT_RADIUS_M} m wide) cannot pass"
        )
    return Door(a=(a[0], a[1]), b=(b[0], b[1]))


def _numbers(raw: object, n: int, field: str, shape: str, source: str) -> tuple[float, ...]:
    if not isinstance(raw, list) or len(raw) != n:
        got = f"{len(raw)} items" if isinstance(raw, list) else _kind(raw)
        raise MapError(f"{source}: {field} must be {shape}, got {got}")
    out = []
    for k, v in enumerate(raw):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MapError(f"{source}: {field}[{k}] must be a number, got {_kind(v)}")
        if isinstance(v, int) and v.bit_length() > 1023:
            # Too large for a float: isfinite below would raise OverflowError.
            raise MapError(f"{source}: {field}[{k}] is a number of {len(str(abs(v)))} digits")
        if not math.isfinite(v):
            raise MapError(f"{source}: {field}[{k}] must be a finite number, got {v}")
        if abs(v) > _MAX_ABS and "heading" not in shape:
            raise MapError(
                f"{source}: {field}[{k}] = {float(v)} is beyond {_MAX_ABS:.0f} m: give metres"
            )
        out.append(float(v))
    return tuple(out)


def _parse_json(text: str, source: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapError(
            f"{source}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from exc
    except RecursionError:
        # The decoder recurses once per level: lists nested deeper than the stack.
        raise MapError(f"{source}: nested too deeply to be a map") from None
    except ValueError as exc:  # an integer of more digits than Python converts
        raise MapError(f"{source}: not valid JSON: {exc}") from None


def _kind(v: object) -> str:
    if v is None:
        return "null"
    return {
        bool: "a boolean",
        str: "a string",
        int: "a number",
        float: "a number",
        list: "a list",
        dict: "an object",
    }.get(type(v), type(v).__name__)
