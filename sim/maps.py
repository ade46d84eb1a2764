"""Map files: walls as segments, start poses, an optional door.

A map is a JSON object (docs/architecture.md, "Map files")::

    {"name": "training",
     "walls": [[x1, y1, x2, y2], ...],
     "starts": [[x, y, heading_deg], ...],
     "door": {"a": [x, y], "b": [x, y]}}

Metres and degrees (counter-clockwise from +x). ``door`` is optional. Every problem in a
file is reported as a :class:`MapError` that names the field, so a user can fix it
without reading a traceback.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.base import ROBOT_RADIUS_M
from drivers.errors import NomadLearnError

BUILTIN_MAPS = ("training", "test", "corridor", "door", "room", "training-joined")

# A start closer than this to a wall would overlap the body (radius plus a hair, so a
# start pressed against a wall is refused rather than counted as a collision at t=0).
START_CLEARANCE_M = ROBOT_RADIUS_M + 0.01
_KEYS = ("name", "walls", "starts", "door")
# Coordinates beyond this are a unit mistake (millimetres?), not a building.
_MAX_ABS = 10_000.0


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

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the walls."""
        xs = self.walls[:, [0, 2]]
        ys = self.walls[:, [1, 3]]
        return (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))

    def to_dict(self) -> dict[str, Any]:
        """The map as the JSON object of a map file."""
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
    for key in data:
        if key not in _KEYS:
            raise MapError(f"{source}: unknown key {key!r} (allowed: {', '.join(_KEYS)})")
    for key in ("name", "walls", "starts"):
        if key not in data:
            raise MapError(f"{source}: missing key {key!r}")

    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise MapError(f"{source}: 'name' must be a non-empty string, got {_kind(name)}")

    raw_walls = data["walls"]
    if not isinstance(raw_walls, list) or not raw_walls:
        raise MapError(f"{source}: 'walls' must be a non-empty list of [x1, y1, x2, y2]")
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
    xmin, ymin = walls[:, [0, 2]].min(), walls[:, [1, 3]].min()
    xmax, ymax = walls[:, [0, 2]].max(), walls[:, [1, 3]].max()
    starts: list[tuple[float, float, float]] = []
    for i, s in enumerate(raw_starts):
        x, y, h = _numbers(s, 3, f"starts[{i}]", "[x, y, heading_deg]", source)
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
        starts.append((x, y, h))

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


def nearest_wall(walls: npt.NDArray[np.float64], x: float, y: float) -> tuple[float, int]:
    """Distance from a point to the nearest wall segment, and that wall's index."""
    ax, ay = walls[:, 0], walls[:, 1]
    ex, ey = walls[:, 2] - ax, walls[:, 3] - ay
    px, py = x - ax, y - ay
    s = np.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0.0, 1.0)
    d = np.hypot(px - s * ex, py - s * ey)
    j = int(np.argmin(d))
    return float(d[j]), j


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
