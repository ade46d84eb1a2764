"""Map files: the built-ins load, and every malformed field gets its own clear error."""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import ROBOT_RADIUS_M, SONAR_MAX_M
from drivers.errors import NomadLearnError
from sim.maps import (
    BUILTIN_MAPS,
    MAX_FILE_BYTES,
    MAX_ROOMS,
    MAX_WALLS,
    ROOM_GAP_M,
    MapError,
    load_map,
    nearest_wall,
    nearest_wall_point,
    obstacle_loops,
    parse_map,
)

GOOD: dict[str, Any] = {
    "name": "box",
    "walls": [[0, 0, 4, 0], [4, 0, 4, 3], [4, 3, 0, 3], [0, 3, 0, 0]],
    "starts": [[1.0, 0.5, 0.0]],
    "door": {"a": [1.0, 3.0], "b": [2.0, 3.0]},
}


@pytest.mark.parametrize("name", BUILTIN_MAPS)
def test_builtin_maps_load_with_clear_starts(name: str) -> None:
    spec = load_map(name)
    assert spec.name == name
    assert spec.walls.shape[1] == 4 and spec.walls.dtype.kind == "f"
    assert not spec.walls.flags.writeable
    for x, y, _ in spec.starts:
        assert nearest_wall(spec.walls, x, y)[0] > ROBOT_RADIUS_M


def test_door_map_has_a_door_and_others_do_not() -> None:
    door = load_map("door").door
    assert door is not None and door.width_m > 2 * ROBOT_RADIUS_M
    assert load_map("training").door is None


def test_the_nearest_wall_point_lies_on_the_nearest_wall() -> None:
    walls = load_map("door").walls
    for x, y in ((1.0, 1.0), (2.7, 3.3), (5.9, 6.5), (3.0, 3.55)):
        px, py = nearest_wall_point(walls, x, y)
        assert math.dist((x, y), (px, py)) == pytest.approx(nearest_wall(walls, x, y)[0])
    assert nearest_wall_point(walls, 1.0, 3.3) == pytest.approx((1.0, 3.5))


@pytest.mark.parametrize(
    ("centre", "at_frame"),
    [
        ((2.72, 3.36), True),  # against the west post's corner, before crossing
        ((2.49, 3.83), True),  # past the door, against the west jamb's far corner
        ((3.24, 3.42), True),  # against the east post's end
        ((2.22, 3.28), False),  # the dividing wall a third of a metre from the opening
        ((5.78, 4.10), False),  # the east wall, beyond the door
        ((0.23, 1.50), False),  # the west wall, before it
    ],
)
def test_a_contact_is_at_the_frame_only_near_a_post(
    centre: tuple[float, float], at_frame: bool
) -> None:
    spec = load_map("door")
    assert spec.door is not None
    assert spec.door.frame_touched(spec.walls, *centre) is at_frame


def _wall_groups(walls: Any) -> int:
    """How many separate pieces the walls make (segments touch where an end lies on another)."""
    n = len(walls)
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    def touches(p: tuple[float, float], w: Any) -> bool:
        # p lies on segment w: on its line, and within its bounding box.
        x1, y1, x2, y2 = (float(v) for v in w)
        on_line = abs((x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1)) < 1e-9
        in_x = min(x1, x2) - 1e-9 <= p[0] <= max(x1, x2) + 1e-9
        in_y = min(y1, y2) - 1e-9 <= p[1] <= max(y1, y2) + 1e-9
        return on_line and in_x and in_y

    for i, a in enumerate(walls):
        for j, b in enumerate(walls):
            ends = ((float(a[0]), float(a[1])), (float(a[2]), float(a[3])))
            if i != j and any(touches(p, b) for p in ends):
                parent[root(i)] = root(j)
    return len({root(i) for i in range(n)})


def test_training_joined_is_the_training_room_with_its_box_on_the_outline() -> None:
    # The box stands free in `training`, so a right-wall follower can circle it for
    # ever; joined to the south wall it is one more stretch of the single outline.
    box_room, joined = load_map("training"), load_map("training-joined")
    assert _wall_groups(box_room.walls) == 2
    assert _wall_groups(joined.walls) == 1
    assert {tuple(w) for w in box_room.walls} < {tuple(w) for w in joined.walls}
    assert len(joined.walls) == len(box_room.walls) + 1


def test_load_by_path_matches_builtin(tmp_path: Path) -> None:
    spec = load_map("test")
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(spec.to_dict()))
    again = load_map(path)
    assert again.starts == spec.starts
    assert (again.walls == spec.walls).all()
    assert load_map(str(path)).name == "test"


def test_unknown_name_lists_the_builtins() -> None:
    with pytest.raises(MapError, match=r"unknown map 'nowhere'.*training"):
        load_map("nowhere")


def test_missing_file_and_bad_json(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="does not exist"):
        load_map(tmp_path / "absent.json")
    with pytest.raises(MapError, match="is not a file"):
        load_map(tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x", "walls": [')
    with pytest.raises(MapError, match=r"not valid JSON.*line 1"):
        load_map(bad)
    assert issubclass(MapError, NomadLearnError)


def _with(path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    data = copy.deepcopy(GOOD)
    node: Any = data
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


_DELETE = object()


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("name",), _DELETE, "missing key 'name'"),
        (("walls",), _DELETE, "missing key 'walls'"),
        (("starts",), _DELETE, "missing key 'starts'"),
        (("doors",), {}, "unknown key 'doors'"),
        (("name",), 3, "'name' must be a non-empty string"),
        (("walls",), [], "'walls' must be a non-empty list"),
        (("walls", 1), [4, 0, 4], r"walls\[1\] must be \[x1, y1, x2, y2\], got 3 items"),
        (("walls", 2, 0), "4", r"walls\[2\]\[0\] must be a number, got a string"),
        (("walls", 2, 1), True, r"walls\[2\]\[1\] must be a number, got a boolean"),
        (("walls", 0, 3), math.inf, r"walls\[0\]\[3\] must be a finite number"),
        (("walls", 3), [1, 1, 1, 1], r"walls\[3\] has zero length"),
        (("walls", 1, 2), 4000000, r"walls\[1\]\[2\] = 4000000.0 is beyond 10000 m"),
        (("starts",), "here", "'starts' must be a non-empty list"),
        (("starts", 0), [1, 1], r"starts\[0\] must be \[x, y, heading_deg\]"),
        (("starts", 0, 2), math.nan, r"starts\[0\]\[2\] must be a finite number"),
        (("starts", 0, 2), 1e308, r"starts\[0\]\[2\] = 1e\+308 is not a heading"),
        (("starts", 0, 2), -361, r"starts\[0\]\[2\] = -361.0 is not a heading"),
        (("walls", 0, 1), 10**400, r"walls\[0\]\[1\] is a number of 401 digits"),
        (("walls",), [[0, 0, 1, 0]] * (MAX_WALLS + 1), f"'walls' has {MAX_WALLS + 1} segments"),
        (("starts",), [[1, 1, 0]] * 1025, "'starts' has 1025 poses, more than 1024"),
        (("starts", 0), [9, 1, 0], r"starts\[0\] at \(9.0, 1.0\) is outside the walls' bounds"),
        (("starts", 0), [1, 0.1, 0], r"starts\[0\] at \(1.0, 0.1\) is 0.100 m from walls\[0\]"),
        (("door",), [1, 2], "'door' must be an object"),
        (("door", "b"), _DELETE, "door: missing post 'b'"),
        (("door", "c"), [0, 0], "door: unknown key 'c'"),
        (("door", "a"), [1, "x"], r"door.a\[1\] must be a number"),
        (("door", "b"), [1.2, 3.0], "are 0.200 m apart: the robot"),
        (("door", "b"), [5.0, 3.0], r"door.b at \(5.0, 3.0\) is outside the walls' bounds"),
    ],
)
def test_each_bad_field_names_itself(path: tuple[Any, ...], value: Any, message: str) -> None:
    with pytest.raises(MapError, match=message):
        parse_map(_with(path, value), "m.json")


def test_not_an_object() -> None:
    with pytest.raises(MapError, match="must be a JSON object, got a list"):
        parse_map([1, 2], "m.json")


def test_good_map_parses() -> None:
    spec = parse_map(copy.deepcopy(GOOD))
    assert spec.door is not None and spec.door.centre == (1.5, 3.0)
    assert spec.bounds == (0.0, 0.0, 4.0, 3.0)


_json = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(st.sampled_from(["name", "walls", "starts", "door", "a", "b"]), children)
    ),
    max_leaves=30,
)


@given(st.dictionaries(st.sampled_from(["name", "walls", "starts", "door"]), _json) | _json)
@settings(max_examples=300, deadline=None)
def test_any_json_value_is_a_map_or_a_map_error(data: Any) -> None:
    try:
        parse_map(data, "fuzz.json")
    except MapError as exc:
        assert str(exc).startswith("fuzz.json: ")


DOC_MAPS = sorted((Path(__file__).parents[2] / "docs" / "maps").glob("*.json"))


def test_the_measured_training_map_variants_are_there() -> None:
    # An empty glob would leave the test below with nothing to check.
    assert len(DOC_MAPS) >= 8


@pytest.mark.parametrize("path", DOC_MAPS, ids=[p.stem for p in DOC_MAPS])
def test_the_measured_training_map_variants_load(path: Path) -> None:
    # The README's figures for these maps come from `bench learning --map docs/maps/...`.
    spec = load_map(path)
    assert spec.name == path.stem
    for x, y, _ in spec.starts:
        assert nearest_wall(spec.walls, x, y)[0] > ROBOT_RADIUS_M


def test_a_map_nested_deeper_than_the_stack_is_a_map_error(tmp_path: Path) -> None:
    path = tmp_path / "deep.json"
    path.write_text('{"name": "x", "walls": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(MapError, match=r"deep\.json: nested too deeply"):
        load_map(path)


def test_a_huge_map_file_is_refused_before_it_is_read(tmp_path: Path) -> None:
    path = tmp_path / "huge.json"
    path.write_bytes(b" " * (MAX_FILE_BYTES + 1))
    with pytest.raises(MapError, match=r"huge\.json.*more than"):
        load_map(path)


def test_a_number_of_too_many_digits_is_a_map_error(tmp_path: Path) -> None:
    path = tmp_path / "digits.json"
    path.write_text('{"name": "x", "walls": [[' + "1" * 5000 + ", 0, 1, 0]]}")
    with pytest.raises(MapError, match=r"digits\.json: not valid JSON"):
        load_map(path)


@pytest.mark.parametrize(
    ("given_deg", "kept_deg"), [(0, 0.0), (270, 270.0), (-90, 270.0), (360, 0.0), (-1e-20, 0.0)]
)
def test_headings_are_normalised_to_one_turn(given_deg: float, kept_deg: float) -> None:
    spec = parse_map(_with(("starts", 0, 2), given_deg))
    assert spec.starts[0][2] == kept_deg


def _builtin_json(name: str) -> dict[str, Any]:
    text = (Path(__file__).parents[2] / "sim" / "maps" / f"{name}.json").read_text()
    data: dict[str, Any] = json.loads(text)
    return data


ROOMS = [name for name in BUILTIN_MAPS if "rooms" not in _builtin_json(name)]


def test_builtin_headings_are_unchanged() -> None:
    # Normalising must not move a built-in start (the measured results start from them).
    for name in ROOMS:
        text = _builtin_json(name)
        assert [s[2] for s in load_map(name).starts] == [float(s[2]) for s in text["starts"]]


def _room(*extra: list[float], start: tuple[float, float] = (1.0, 1.0)) -> dict[str, Any]:
    return {
        "name": "room",
        "walls": [[0, 0, 10, 0], [10, 0, 10, 6], [10, 6, 0, 6], [0, 6, 0, 0], *extra],
        "starts": [[start[0], start[1], 0]],
    }


_BOX = [[4, 2, 6, 2], [6, 2, 6, 4], [6, 4, 4, 4], [4, 4, 4, 2]]


def test_a_start_inside_the_training_box_is_refused() -> None:
    data = load_map("training").to_dict()
    data["starts"] = [[5.0, 2.3, 0.0]]
    with pytest.raises(
        MapError,
        match=r"starts\[0\] at \(5.0, 2.3\) is inside the closed loop "
        r"of walls\[8\], walls\[9\], walls\[10\], walls\[11\]: an obstacle",
    ):
        parse_map(data, "m.json")


@pytest.mark.parametrize(
    "obstacle",
    [
        pytest.param(_BOX, id="box"),
        pytest.param(list(reversed(_BOX)), id="box-listed-backwards"),
        # A hash sign: four walls that cross, their ends sticking out, close a square.
        pytest.param(
            [[3.5, 2, 6.5, 2], [3.5, 4, 6.5, 4], [4, 1.5, 4, 4.5], [6, 1.5, 6, 4.5]], id="hash"
        ),
        # Ends that land in the middle of another wall (T-junctions) close it too.
        pytest.param([[4, 2, 7, 2], [6, 1, 6, 4], [6, 4, 4, 4], [4, 4, 4, 1.5]], id="tees"),
        # A triangle with a dangling wall hanging off one corner.
        pytest.param([[4, 2, 6, 2], [6, 2, 5, 4], [5, 4, 4, 2], [6, 2, 7, 1]], id="spur"),
    ],
)
def test_a_start_inside_any_closed_obstacle_is_refused(obstacle: list[list[float]]) -> None:
    with pytest.raises(MapError, match=r"starts\[0\] at \(5.0, 2.8\) is inside the closed loop"):
        parse_map(_room(*obstacle, start=(5.0, 2.8)), "m.json")
    # Beside the obstacle, the same room is fine.
    assert parse_map(_room(*obstacle, start=(1.0, 1.0))).starts[0][:2] == (1.0, 1.0)


def test_an_obstacle_without_an_outline_is_still_one() -> None:
    corridor = {
        "name": "corridor",
        "walls": [[0, 0, 10, 0], [0, 6, 10, 6], *_BOX],
        "starts": [[5.0, 3.0, 0.0], [1.0, 3.0, 0.0]],
    }
    with pytest.raises(MapError, match=r"starts\[0\].*inside the closed loop of walls\[2\]"):
        parse_map(corridor, "m.json")
    corridor["starts"] = [[1.0, 3.0, 0.0]]
    assert len(parse_map(corridor).starts) == 1


def test_rooms_of_the_outline_are_floor() -> None:
    # A wall across the room makes two rooms of one outline: both are floor.
    spec = parse_map({**_room([5, 0, 5, 6]), "starts": [[1.0, 1.0, 0.0], [9.0, 5.0, 90.0]]})
    assert len(spec.starts) == 2
    assert obstacle_loops(spec.walls) == []


def test_only_the_training_box_is_an_obstacle_in_the_builtins() -> None:
    found = {name: [loop.walls for loop in obstacle_loops(load_map(name).walls)] for name in ROOMS}
    assert found == {name: [(8, 9, 10, 11)] if name == "training" else [] for name in ROOMS}


def test_a_world_lays_its_rooms_side_by_side_out_of_sonar_reach() -> None:
    other = _room(start=(2.0, 3.0))
    world = parse_map({"name": "w", "rooms": ["training", other]})
    training = load_map("training")
    n = len(training.walls)
    assert world.name == "w" and world.door is None
    assert np.array_equal(world.walls[:n], training.walls)
    assert world.starts[: len(training.starts)] == training.starts
    # The second room starts a sonar's reach and more beyond the first one's east wall.
    shift = training.bounds[2] + ROOM_GAP_M
    assert ROOM_GAP_M > SONAR_MAX_M
    assert np.allclose(world.walls[n:, [0, 2]], np.array(other["walls"])[:, [0, 2]] + shift)
    assert world.starts[-1] == pytest.approx((2.0 + shift, 3.0, 0.0))


def test_a_world_written_out_loads_again_as_the_same_world() -> None:
    world = load_map("training-rooms")
    again = parse_map(json.loads(json.dumps(world.to_dict())))
    assert np.array_equal(again.walls, world.walls) and again.starts == world.starts
    assert [room.name for room in again.rooms] == ["training", "hall"]


def test_the_builtin_world_holds_training_and_the_hall() -> None:
    world = load_map("training-rooms")
    assert world.starts[: len(load_map("training").starts)] == load_map("training").starts
    assert len(world.starts) > len(load_map("training").starts)


@pytest.mark.parametrize(
    ("world", "message"),
    [
        ({"name": "w", "rooms": []}, "'rooms' must be a non-empty list"),
        ({"name": "w", "rooms": "training"}, "'rooms' must be a non-empty list"),
        ({"name": "w", "rooms": ["nowhere"]}, "rooms[0]: 'nowhere' is not a built-in map"),
        ({"name": "w", "rooms": ["door"]}, "rooms[0]: a world's rooms have no door"),
        ({"name": "w", "rooms": [3]}, "rooms[0]: a room is a built-in map's name"),
        ({"name": "w", "rooms": [{"name": "w", "rooms": ["room"]}]}, "cannot be a world"),
        ({"name": "w", "rooms": ["room"], "walls": []}, "unknown key 'walls' in a world"),
        ({"rooms": ["room"]}, "'name' must be a non-empty string"),
        (
            {"name": "w", "rooms": ["room", _room([4, 2, 6, 2], start=(-1.0, 1.0))]},
            "rooms[1]: starts[0] at (-1.0, 1.0) is outside",
        ),
        (
            {"name": "w", "rooms": ["room", _room(*_BOX, start=(5.0, 3.0))]},
            "rooms[1]: starts[0] at (5.0, 3.0) is inside the closed loop",
        ),
        ({"name": "w", "rooms": ["room"] * (MAX_ROOMS + 1)}, "more than"),
    ],
)
def test_a_bad_world_names_its_room(world: dict[str, Any], message: str) -> None:
    with pytest.raises(MapError, match=re.escape(message)):
        parse_map(world, "w.json")


_coord = st.floats(-2, 12, allow_nan=False).map(lambda v: round(v, 1))
_wall = st.lists(_coord, min_size=4, max_size=4)
_pose = st.tuples(_coord, _coord, st.floats(-400, 400) | st.just(math.nan) | st.just(1e308))


@given(
    walls=st.lists(_wall | _json, min_size=0, max_size=12),
    starts=st.lists(st.lists(_coord | _json, min_size=3, max_size=3) | _pose.map(list), max_size=4),
    door=st.none() | st.just({"a": [1.0, 6.0], "b": [2.0, 6.0]}) | _json,
)
@settings(max_examples=400, deadline=None)
def test_any_map_like_value_is_a_map_or_a_map_error(walls: Any, starts: Any, door: Any) -> None:
    # Near-valid maps reach the geometry checks (bounds, clearance, obstacle loops) too.
    data: dict[str, Any] = {
        "name": "fuzz",
        "walls": [[0, 0, 10, 0], [10, 0, 10, 6], [10, 6, 0, 6], [0, 6, 0, 0], *walls],
        "starts": starts,
    }
    if door is not None:
        data["door"] = door
    try:
        spec = parse_map(data, "fuzz.json")
    except MapError as exc:
        assert str(exc).startswith("fuzz.json: ") and "\n" not in str(exc)
        return
    for x, y, h in spec.starts:
        assert 0.0 <= h < 360.0
        assert not any(loop.encloses(x, y) for loop in obstacle_loops(spec.walls))


def test_walls_crossing_without_end_are_refused() -> None:
    # Two combs of 300 walls each cross at 90,000 points: no building, and minutes of work.
    walls = [[0.01 * k, 0, 0.01 * k, 6] for k in range(1, 301)]
    walls += [[0, 0.01 * k, 10, 0.01 * k] for k in range(1, 301)]
    with pytest.raises(MapError, match=r"m\.json: 'walls' meet or cross at more than 50000"):
        parse_map(_room(*walls, start=(5.0, 5.0)), "m.json")
