"""Map files: the built-ins load, and every malformed field gets its own clear error."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import ROBOT_RADIUS_M
from drivers.errors import NomadLearnError
from sim.maps import BUILTIN_MAPS, MapError, load_map, nearest_wall, parse_map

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
