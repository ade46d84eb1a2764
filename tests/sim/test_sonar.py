"""The compiled sonar and bumper kernels against their numpy reference; the wall estimate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.tasks import right_wall_distance_m as right_wall_distance_from_sonar
from drivers.base import ROBOT_RADIUS_M
from sim.maps import BUILTIN_MAPS, load_map, parse_map
from sim.sonar import (
    N_SONARS,
    SonarCaster,
    echo_points,
    quantise_into,
    quantise_readings,
)
from sim.twin import Twin


@pytest.mark.parametrize("name", BUILTIN_MAPS)
def test_kernel_matches_the_vectorised_reference(name: str) -> None:
    spec = load_map(name)
    caster = SonarCaster(spec.walls)
    rng = np.random.default_rng(1)
    xmin, ymin, xmax, ymax = spec.bounds
    for _ in range(300):
        x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        h = rng.uniform(-math.pi, math.pi)
        fast, ref = caster.ranges(x, y, h), caster.ranges_reference(x, y, h)
        np.testing.assert_allclose(fast, ref, rtol=1e-12)
    # Axis-aligned headings make rays exactly parallel to walls: no division trouble.
    for h in (0.0, math.pi / 2, math.pi, -math.pi / 2):
        x, y, _ = spec.starts[0]
        np.testing.assert_allclose(caster.ranges(x, y, h), caster.ranges_reference(x, y, h))


def test_kernel_matches_reference_in_random_clutter() -> None:
    # Random segments, many crossing or sharing end points: ties, occluded corners, walls
    # touching the transducers.
    rng = np.random.default_rng(7)
    for _ in range(20):
        pts = rng.choice(np.linspace(0.0, 5.0, 11), size=(30, 2))
        walls = np.concatenate([pts[:-1], pts[1:]], axis=1)
        walls = walls[np.hypot(walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1]) > 0]
        caster = SonarCaster(walls)
        for _ in range(30):
            x, y = rng.uniform(0.0, 5.0, size=2)
            h = rng.uniform(-math.pi, math.pi)
            np.testing.assert_allclose(
                caster.ranges(x, y, h), caster.ranges_reference(x, y, h), rtol=1e-12
            )


@pytest.mark.parametrize("name", ["training", "door"])
def test_bumper_kernel_matches_reference_near_walls(name: str) -> None:
    spec = load_map(name)
    t = Twin(spec, np.random.default_rng(0), noise=False)
    rng = np.random.default_rng(2)
    closed = 0
    for w in spec.walls[rng.integers(0, len(spec.walls), size=200)]:
        s = rng.uniform(0, 1)
        px, py = w[0] + s * (w[2] - w[0]), w[1] + s * (w[3] - w[1])
        a = rng.uniform(-math.pi, math.pi)
        d = ROBOT_RADIUS_M + rng.uniform(-0.01, 0.01)
        t.place(px + d * math.cos(a), py + d * math.sin(a), rng.uniform(-math.pi, math.pi))
        np.testing.assert_array_equal(t.bumpers(), t.contacts_reference())
        closed += int(t.bumped)
    assert closed > 50


def test_quantise_kernel_matches_reference() -> None:
    r = np.array([0.1, 0.2, 0.5, 1.0, 2.0, 3.0, 6.0, 6.47, 6.5, 7.0, np.inf] + [1.5] * 5)
    for seed in range(20):
        ref = quantise_readings(r, np.random.default_rng(seed))
        g = np.random.default_rng(seed)
        out = np.empty(N_SONARS)
        quantise_into(r, g.standard_normal(N_SONARS), g.random(N_SONARS), out)
        np.testing.assert_array_equal(out, ref)


def test_a_straight_wall_drawn_in_two_pieces_has_no_corner_in_the_middle() -> None:
    pts = echo_points(np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 2.0, 0.0], [2, 0, 2, 1.0]]))
    assert sorted(map(tuple, pts)) == [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0)]


@pytest.mark.parametrize("distance", [0.4, 0.45, 0.55, 0.75, 1.0])
@pytest.mark.parametrize("heading_deg", [-20.0, -10.0, 0.0, 10.0, 20.0])
def test_sonar_estimate_of_the_right_wall_follows_ground_truth(
    distance: float, heading_deg: float
) -> None:
    spec = parse_map(
        {"name": "w", "walls": [[-10, 0, 10, 0], [-10, 5, 10, 5]], "starts": [[0, 2, 0]]}
    )
    t = Twin(spec, np.random.default_rng(0), noise=False)
    t.place(0.0, distance, math.radians(heading_deg))
    truth = t.right_wall_distance_m()
    assert truth == pytest.approx(distance, abs=1e-3)
    estimate = right_wall_distance_from_sonar(t.sonar_m())
    assert estimate == pytest.approx(truth, abs=0.0127 + 0.025 * truth)


def test_closer_than_the_blanking_distance_the_estimate_saturates() -> None:
    # Readings below 0.15 m report 0.15 m (6 in): from the sonars alone a robot 0.30 m
    # from the wall looks 0.375 m away; only the bumpers tell it is closer still.
    spec = parse_map(
        {"name": "w", "walls": [[-10, 0, 10, 0], [-10, 5, 10, 5]], "starts": [[0, 2, 0]]}
    )
    t = Twin(spec, np.random.default_rng(0), noise=False)
    t.place(0.0, 0.30, 0.0)
    assert right_wall_distance_from_sonar(t.sonar_m()) == pytest.approx(0.375, abs=0.003)
