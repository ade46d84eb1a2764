"""Random rooms: valid maps, starts beside a wall on the right, boxes with floor round them,
and the same room for the same seed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.maps import MAX_ROOMS, MapError, load_map, nearest_wall, obstacle_loops, parse_map
from sim.random_rooms import START_OFFSET_M, RoomShape, random_room, random_world


def _segments_meet(
    a: tuple[float, float], b: tuple[float, float], c: tuple[float, float], d: tuple[float, float]
) -> bool:
    def side(p: tuple[float, float], q: tuple[float, float], r: tuple[float, float]) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def on(p: tuple[float, float], q: tuple[float, float], r: tuple[float, float]) -> bool:
        walls = np.array([[*q, *r]])
        return nearest_wall(walls, p[0], p[1])[0] < 1e-9

    if side(a, b, c) * side(a, b, d) < 0 and side(c, d, a) * side(c, d, b) < 0:
        return True
    return on(a, c, d) or on(b, c, d) or on(c, a, b) or on(d, a, b)


def _rooms(seed: int, n: int) -> list[dict[str, object]]:
    rng = np.random.default_rng(seed)
    return [random_room(rng, f"r{i}") for i in range(n)]


def test_every_start_has_its_wall_on_the_right_at_the_band_centre() -> None:
    for room in _rooms(0, 30):
        spec = parse_map(room)
        assert spec.starts, room["name"]
        for x, y, h in spec.starts:
            d, _ = nearest_wall(spec.walls, x, y)
            assert d >= 0.42
            # The point START_OFFSET_M to the robot's right lies on a wall.
            right = math.radians(h - 90.0)
            px = x + START_OFFSET_M * math.cos(right)
            py = y + START_OFFSET_M * math.sin(right)
            assert nearest_wall(spec.walls, px, py)[0] < 1e-3, (room["name"], x, y, h)


def test_boxes_stand_clear_of_every_other_wall() -> None:
    shape = RoomShape()
    boxes = 0
    for room in _rooms(1, 40):
        spec = parse_map(room)
        loops = obstacle_loops(spec.walls)
        boxes += len(loops)
        for loop in loops:
            corners = np.asarray(loop.xy)
            own = np.array(loop.walls)
            others = np.delete(spec.walls, own, axis=0)
            # Between a convex box and straight walls the least distance is at a corner of one.
            gaps = [nearest_wall(others, float(cx), float(cy))[0] for cx, cy in corners]
            ends = np.concatenate([others[:, :2], others[:, 2:]])
            box_walls = spec.walls[own]
            gaps += [nearest_wall(box_walls, float(ex), float(ey))[0] for ex, ey in ends]
            assert min(gaps) >= shape.box_clearance_m - 1e-3, room["name"]
    assert boxes >= 10  # the draw does put boxes on the floor


def test_a_seed_draws_the_same_rooms_and_another_seed_others() -> None:
    assert _rooms(5, 3) == _rooms(5, 3)
    assert _rooms(5, 3) != _rooms(6, 3)


@settings(max_examples=60, deadline=None)
@given(st.integers(min_value=0, max_value=2**32 - 1))
def test_any_seed_draws_a_room_the_map_checks_accept(seed: int) -> None:
    room = random_room(np.random.default_rng(seed), "r")
    spec = parse_map(room)
    xmin, ymin, xmax, ymax = spec.bounds
    # A room is its rectangle and the recesses that reach out of it.
    shape = RoomShape()
    out = 2 * shape.recess_depth_m[1] + 1e-9
    assert xmax - xmin <= shape.width_m[1] + out
    assert ymax - ymin <= shape.depth_m[1] + out
    assert spec.starts
    # No two walls meet but at a shared end (a box stands clear of the outline).
    walls = spec.walls
    for i, (ax, ay, bx, by) in enumerate(walls):
        for j in range(i + 1, len(walls)):
            cx, cy, dx, dy = walls[j]
            shared = {(ax, ay), (bx, by)} & {(cx, cy), (dx, dy)}
            if not shared:
                assert not _segments_meet((ax, ay), (bx, by), (cx, cy), (dx, dy))


def test_a_world_of_rooms_loads_as_a_map_file(tmp_path: Path) -> None:
    rooms = _rooms(2, 4)
    data, world = random_world("w", rooms)
    assert [r.name for r in world.rooms] == [r["name"] for r in rooms]
    assert len(world.starts) == sum(len(r["starts"]) for r in rooms)  # type: ignore[arg-type]
    path = tmp_path / "w.json"
    path.write_text(json.dumps(data))
    assert load_map(path).walls.shape == world.walls.shape
    with pytest.raises(MapError, match="more than"):
        random_world("big", _rooms(3, MAX_ROOMS + 1))
