"""The twin: sonar against hand-computed geometry, walls that stop, bumpers, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import ROBOT_RADIUS_M
from sim.maps import MapSpec, load_map, parse_map
from sim.sonar import INCH_M, SONAR_MAX_M, SONAR_MOUNT_M
from sim.twin import LINEAR_SPEED_M_S, SUBSTEPS, TICK_S, Twin

HALF_INCH = INCH_M / 2 + 1e-9
# Under the sonar's resolution: the body may sink this far into a wall on impact.
MAX_PENETRATION_M = 0.01
BIG_ROOM = [[-10, -10, 10, -10], [10, -10, 10, 10], [10, 10, -10, 10], [-10, 10, -10, -10]]


def room(*walls: list[float], start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> MapSpec:
    return parse_map({"name": "t", "walls": [*BIG_ROOM, *walls], "starts": [list(start)]})


def twin(spec: MapSpec, x: float = 0.0, y: float = 0.0, heading_deg: float = 0.0) -> Twin:
    t = Twin(spec, np.random.default_rng(0), noise=False)
    t.place(x, y, math.radians(heading_deg))
    return t


def test_wall_on_the_right_reads_its_perpendicular_distance() -> None:
    t = twin(room([-5, -1.0, 5, -1.0]))
    sonar = t.sonar_m()
    # Sonar 12 points straight at the wall (-90 deg): range from the rim.
    assert sonar[12] == pytest.approx(1.0 - SONAR_MOUNT_M, abs=HALF_INCH)
    # Sonar 13 (-67.5 deg): its ray at -80 deg is the nearest within the specular limit.
    mount_y = -SONAR_MOUNT_M * math.sin(math.radians(67.5))
    expected = (1.0 + mount_y) / math.cos(math.radians(10.0))
    assert sonar[13] == pytest.approx(expected, abs=HALF_INCH)
    assert t.right_wall_distance_m() == pytest.approx(1.0, abs=1e-3)


def test_wall_ahead_at_15_degrees_reads_along_the_least_oblique_ray() -> None:
    # A wall through (2, 0) whose normal is 15 deg off sonar 0's axis.
    n = (math.cos(math.radians(195)), math.sin(math.radians(195)))
    along = (-n[1], n[0])
    a = (2 + 4 * along[0], 4 * along[1])
    b = (2 - 4 * along[0], -4 * along[1])
    t = twin(room([a[0], a[1], b[0], b[1]]))
    # Perpendicular distance from sonar 0's mount point to the wall line.
    d_perp = abs((2 - SONAR_MOUNT_M) * n[0])
    expected = d_perp / math.cos(math.radians(15 - 12.5))
    assert t.sonar_m()[0] == pytest.approx(expected, abs=HALF_INCH)


def test_steep_wall_reads_max_range_even_with_a_wall_behind_it() -> None:
    # Incidence of sonar 0's axis ~40 deg: every ray of its cone is beyond 22.5 deg.
    t = twin(room([1.0, -1.0, 3.0, 1.4], [4.0, -3.0, 4.0, 3.0]))
    assert t.sonar_m()[0] == pytest.approx(SONAR_MAX_M, abs=INCH_M)


def test_corner_inside_a_cone_echoes_from_off_axis() -> None:
    # A free wall end 10 deg left of sonar 0's axis; the wall itself runs along the axis
    # direction so no ray meets it near the normal.
    end = (3.0 * math.cos(math.radians(10)), 3.0 * math.sin(math.radians(10)))
    t = twin(room([end[0], end[1], end[0] + 3.0, end[1] + 0.3]))
    d = math.dist((SONAR_MOUNT_M, 0.0), end)
    assert t.sonar_m()[0] == pytest.approx(d, abs=HALF_INCH)


def test_readings_are_whole_inches_within_the_module_range() -> None:
    t = Twin(load_map("training"), np.random.default_rng(3))
    for _ in range(50):
        t.step(20)
        inches = t.sonar_m() / INCH_M
        assert np.allclose(inches, np.rint(inches))
        assert inches.min() >= 6 and inches.max() <= 255


def test_free_motion_is_at_the_fixed_speed() -> None:
    t = twin(room())
    for _ in range(10):
        t.step(0.0)
    x, y, h = t.pose
    # The first sub-step of the first tick still carries the rest velocity.
    assert 9 * TICK_S * LINEAR_SPEED_M_S < x <= 10 * TICK_S * LINEAR_SPEED_M_S + 1e-9
    assert y == pytest.approx(0.0, abs=1e-9) and h == pytest.approx(0.0, abs=1e-9)


def _head_on_penetration(substeps: int) -> float:
    # Where the contact falls within a sub-step decides the overshoot: try several phases.
    worst = 0.0
    for x0 in np.linspace(0.0, 0.05, 6):
        t = Twin(room([1.0, -2.0, 1.0, 2.0]), noise=False, substeps=substeps)
        t.place(float(x0), 0.0, 0.0)
        for _ in range(25):
            t.step(0.0)
            worst = max(worst, t.pose[0] - (1.0 - ROBOT_RADIUS_M))
    return worst


def test_a_wall_stops_the_robot_and_closes_the_front_bumper() -> None:
    t = twin(room([1.0, -2.0, 1.0, 2.0]))
    for _ in range(40):
        t.step(0.0)
    assert t.pose[0] == pytest.approx(1.0 - ROBOT_RADIUS_M, abs=0.002)
    assert list(np.flatnonzero(t.bumpers())) == [0]
    assert t.collisions == 1
    assert _head_on_penetration(SUBSTEPS) < MAX_PENETRATION_M


def test_side_contact_closes_the_right_bumper() -> None:
    t = twin(room([-5, -1.0, 5, -1.0]), 0.0, -1.0 + ROBOT_RADIUS_M + 0.001, 0.0)
    # Switch k sits at k * 18 deg CCW from the front: the right side is switch 15.
    assert list(np.flatnonzero(t.bumpers())) == [15]


def test_a_bumper_margin_closes_the_switch_before_the_touch() -> None:
    # 3 cm of clearance: a contact for a twin learning with a 4 cm margin, not for the body.
    spec = room([-5, -1.0, 5, -1.0])
    pose = (0.0, -1.0 + ROBOT_RADIUS_M + 0.03, 0.0)
    plain = twin(spec, *pose)
    assert not plain.bumped
    margin = Twin(spec, np.random.default_rng(0), noise=False, bumper_margin_m=0.04)
    margin.place(pose[0], pose[1], pose[2])
    assert margin.bumped and list(np.flatnonzero(margin.bumpers())) == [15]
    np.testing.assert_array_equal(margin.bumpers(), margin.contacts_reference())
    # The body is unchanged: driven on along the wall, it goes where the plain twin goes.
    for _ in range(10):
        plain.step(0.0)
        margin.step(0.0)
    assert margin.pose == plain.pose and plain.pose[0] > 0.4


@pytest.mark.parametrize("bad", [-0.01, math.nan, math.inf, 0.25])
def test_a_bumper_margin_out_of_range_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="bumper margin"):
        Twin(room(), bumper_margin_m=bad)


def _deepest_penetration(substeps: int, ticks: int) -> tuple[float, int]:
    # A 1.2 m box: the robot keeps hitting its walls while turning at the limit.
    # The box is the whole map: inside a room, a closed box is an obstacle, no place to start.
    box = [[-0.6, -0.6, 0.6, -0.6], [0.6, -0.6, 0.6, 0.6], [0.6, 0.6, -0.6, 0.6]]
    walls = [*box, [-0.6, 0.6, -0.6, -0.6]]
    spec = parse_map({"name": "box", "walls": walls, "starts": [[0.0, 0.0, 0.0]]})
    t = Twin(spec, noise=False, substeps=substeps)
    t.place(0.0, 0.0, 0.0)
    deepest = 0.0
    for k in range(ticks):
        t.step(60.0 if (k // 25) % 2 else -60.0)
        x, y, _ = t.pose
        deepest = max(deepest, max(abs(x), abs(y)) - (0.6 - ROBOT_RADIUS_M))
    return deepest, t.collisions


def test_full_turn_into_walls_never_tunnels() -> None:
    deepest, collisions = _deepest_penetration(SUBSTEPS, 600)
    assert deepest < MAX_PENETRATION_M
    assert collisions > 3


def test_fewer_substeps_would_let_the_body_sink_into_walls() -> None:
    deepest, _ = _deepest_penetration(SUBSTEPS - 1, 600)
    assert max(deepest, _head_on_penetration(SUBSTEPS - 1)) > MAX_PENETRATION_M


def _episode(seed: int) -> tuple[np.ndarray, np.ndarray]:
    t = Twin(load_map("training"), np.random.default_rng(seed))
    sonars, poses = [], []
    for k in range(300):
        t.step(25.0 * math.sin(k / 7.0))
        sonars.append(t.sonar_m())
        poses.append(t.pose)
    return np.array(sonars), np.array(poses)


def test_same_seed_same_episode_and_other_seed_other_noise() -> None:
    s1, p1 = _episode(5)
    s2, p2 = _episode(5)
    s3, _ = _episode(6)
    assert (s1 == s2).all() and (p1 == p2).all()
    assert not (s1 == s3).all()


def test_fast_physics_path_matches_the_public_api() -> None:
    spec = load_map("test")
    runs = []
    for fast in (True, False):
        t = Twin(spec, np.random.default_rng(4), fast_path=fast)
        assert (t._c is not None) == fast
        poses = []
        for k in range(400):  # long enough to meet walls
            t.step(50.0 * math.sin(k / 11.0))
            poses.append(t.pose)
        runs.append((poses, t.collisions))
    assert runs[0] == runs[1]
    assert runs[0][1] > 0


@pytest.mark.parametrize("name", ["training", "test", "corridor"])
def test_wall_following_starts_have_the_wall_half_a_metre_to_the_right(name: str) -> None:
    spec = load_map(name)
    t = Twin(spec, noise=False)
    for x, y, h in spec.starts:
        t.place(x, y, math.radians(h))
        assert t.right_wall_distance_m() == pytest.approx(0.5, abs=0.02)
        assert not t.bumped


def test_door_starts_face_the_door_within_reach() -> None:
    spec = load_map("door")
    assert spec.door is not None
    cx, cy = spec.door.centre
    for x, y, h in spec.starts:
        bearing = math.degrees(math.atan2(cy - y, cx - x)) - h
        assert abs((bearing + 180) % 360 - 180) < 30
        assert math.hypot(cx - x, cy - y) < 2.0


def test_a_transducer_pressed_into_a_wall_reads_the_minimum_not_through_it() -> None:
    # 5 mm into the wall: sonar 0's mount point is just behind the surface.
    t = twin(room([1.0, -2.0, 1.0, 2.0]), 1.0 - ROBOT_RADIUS_M + 0.005, 0.0, 0.0)
    assert t.sonar_m()[0] == pytest.approx(6 * INCH_M)


def test_a_non_finite_turn_is_refused_not_clipped() -> None:
    t = twin(room())
    with pytest.raises(ValueError, match="finite"):
        t.step(math.nan)
    assert t.time_s == 0.0
