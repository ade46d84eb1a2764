"""The sonar collision guard: geometry, its choices, and the twin kept off a wall."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.cli.commands.run import run_guard
from controller.cli.config import apply_flags, parse_config
from controller.learning.api import ACTIONS_DEG_S
from controller.policy.file import policy_from_bytes
from controller.runtime.brain import LearnerBrain
from controller.runtime.clock import FastClock
from controller.runtime.evaluation import policy_step
from controller.runtime.guard import (
    _CONE_OFFSETS,
    _FLOOR_M,
    _SONAR_BEARINGS,
    BODY_RADIUS_M,
    CollisionGuard,
    GuardSettings,
    arc_positions,
    echo_points,
)
from controller.runtime.loop import ControlLoop, TickRecord
from controller.tasks import DoorGeometry, followed_wall_side
from drivers.base import LINEAR_SPEED_M_S, TICK_S, Observation, Pose
from sim.driver import SimDriver
from sim.maps import load_map

from ..fakes import ConstantPolicy, perception_model, turning_policy

FAR_M = 6.48


ORIGIN = Pose(0.0, 0.0, 0.0)
# A margin wide enough that echoes a little beyond the module's floor (which stands for
# the rim) already block the sharper arcs, so the choices are seen at whole-inch ranges.
WIDE = GuardSettings(margin_m=0.12)


def _obs(sonar: dict[int, float], pose: Pose = ORIGIN) -> Observation:
    ranges = np.full(16, FAR_M)
    for i, r in sonar.items():
        ranges[i] = r
    return Observation(ranges, np.zeros(20, dtype=bool), pose, 0.0)


def test_a_reading_stands_for_points_across_its_cone_at_its_range() -> None:
    pts = echo_points(_obs({0: 1.0, 4: 0.5, 8: 2.0}).sonar_m, max_range_m=1.5)
    assert pts.shape == (10, 2)  # two readings kept (2.0 m is beyond range), five each
    front = pts[:5]
    # From the transducer on the rim, 1 m out, across +-12.5 deg of the axis.
    mount = np.array([BODY_RADIUS_M, 0.0])
    assert np.allclose(np.hypot(*(front - mount).T), 1.0)
    assert np.allclose(front[2], [BODY_RADIUS_M + 1.0, 0.0])
    angles = np.degrees(np.arctan2(*(front - mount).T[::-1]))
    assert angles.min() == pytest.approx(-12.5) and angles.max() == pytest.approx(12.5)
    left = pts[5:]
    assert np.allclose(left[2], [0.0, BODY_RADIUS_M + 0.5], atol=1e-12)


def test_arcs_follow_the_unicycle_at_the_task_speed() -> None:
    arcs = arc_positions(np.array([0.0, 40.0]), ticks=2, speed_m_s=LINEAR_SPEED_M_S)
    straight, left = arcs
    assert np.allclose(straight[-1], [2 * TICK_S * LINEAR_SPEED_M_S, 0.0])
    # Turning left at 40 deg/s: on the circle of radius v / w to the left of the start.
    rho = LINEAR_SPEED_M_S / math.radians(40.0)
    assert np.allclose(np.hypot(left[:, 0], left[:, 1] - rho), rho)
    assert (left[:, 1] > 0).all()


def test_a_clear_turn_is_commanded_as_chosen() -> None:
    guard = CollisionGuard(ACTIONS_DEG_S)
    # A wall on the right at wall-following distance does not touch any forward arc.
    assert guard.check(_obs({12: 0.35, 11: 0.4, 13: 0.4}), -10.0) == (-10.0, LINEAR_SPEED_M_S)
    assert guard.bent == guard.spun == 0


def test_an_edge_close_on_the_right_bends_the_turn_to_the_nearest_clear_one() -> None:
    guard = CollisionGuard(ACTIONS_DEG_S, WIDE)
    # An edge ahead and to the right, 20 cm off: the hardest right turn would come
    # within the margin, a gentler one does not; the guard takes the clear rate
    # nearest the chosen one, not the hardest left.
    obs = _obs({14: 0.2})
    gaps = guard.clearances(echo_points(obs.sonar_m, 1.5))
    margin = guard.settings.margin_m
    assert gaps[0] < margin < gaps[-1]
    turn, speed = guard.check(obs, -40.0)
    assert speed == LINEAR_SPEED_M_S and -40.0 < turn < 40.0
    clear = [a for a, g in zip(ACTIONS_DEG_S, gaps, strict=True) if g > margin]
    assert turn == min(clear, key=lambda a: abs(a + 40.0))
    assert guard.bent == 1


def test_no_clear_arc_stops_and_turns_in_place_away_from_the_nearer_side() -> None:
    guard = CollisionGuard(ACTIONS_DEG_S, WIDE)
    # A wall across the front, nearer on the left: turn in place to the right.
    turn, speed = guard.check(_obs({15: 0.25, 0: 0.22, 1: 0.18, 2: 0.18}), 20.0)
    assert speed == 0.0 and turn < 0.0
    # The turn is kept while no arc clears, even if the nearer side swaps.
    turn2, speed2 = guard.check(_obs({15: 0.18, 14: 0.18, 0: 0.22, 1: 0.25}), 20.0)
    assert (turn2, speed2) == (turn, 0.0)
    assert guard.spun == 2


def test_a_wall_follower_turns_in_place_away_from_its_wall_side() -> None:
    # The same wall across the front, nearer on the left, where the rule for no side
    # turns right: a policy that keeps its wall on the right turns left (the wall stays
    # on its right, where its states look), one that keeps it on the left turns right.
    blocked = {15: 0.25, 0: 0.22, 1: 0.18, 2: 0.18}
    turns = {
        side: CollisionGuard(ACTIONS_DEG_S, WIDE, wall_side=side).check(_obs(blocked), 0.0)
        for side in (None, "right", "left")
    }
    assert turns[None][0] < 0.0 and turns["right"][0] > 0.0 and turns["left"][0] < 0.0
    assert all(speed == 0.0 for _, speed in turns.values())
    assert followed_wall_side("wall-following") == "right"
    assert followed_wall_side("door-traversal") is None
    with pytest.raises(ValueError, match="wall side"):
        CollisionGuard(ACTIONS_DEG_S, wall_side="behind")


def test_the_run_command_guards_a_policy_by_its_own_task_and_turn_rates() -> None:
    actions = (-40.0, 0.0, 40.0)
    door = load_map("door").door
    assert door is not None
    for task, side, face, map_name in (
        ("wall-following", "right", None, "training"),
        (
            "door-traversal",
            None,
            ((door.a[0] + door.b[0]) / 2, (door.a[1] + door.b[1]) / 2),
            "door",
        ),
    ):
        pf = policy_from_bytes(turning_policy(perception_model(), 0.0, actions, task))
        guard = run_guard(parse_config(f'[sim]\nmap = "{map_name}"\n', source="x"), pf)
        assert guard is not None and guard.wall_side == side
        assert list(guard.turns) == list(actions)
        assert guard.face == face  # a door policy's guard turns in place towards its door
    off = parse_config('[robot]\nguard = false\n[sim]\nmap = "door"\n', source="x")
    assert run_guard(off, pf) is None


def test_a_guard_given_a_point_turns_in_place_towards_it() -> None:
    # The wall across the front of the side rules' tests, nearer on the left: those rules
    # turn right (no side) or left (a wall on the right). A point to face decides instead, the
    # shorter way round, whichever side is nearer and whatever the wall side.
    blocked = _obs({15: 0.25, 0: 0.22, 1: 0.18, 2: 0.18})
    for side in (None, "right"):
        for point, sign in (((0.0, 2.0), 1.0), ((0.0, -2.0), -1.0), ((-2.0, 0.1), 1.0)):
            guard = CollisionGuard(ACTIONS_DEG_S, WIDE, wall_side=side, face=point)
            turn, speed = guard.check(blocked, 0.0)
            assert speed == 0.0 and turn * sign > 0.0, (side, point)
    # The turn holds while no arc clears, as for the side rules.
    guard = CollisionGuard(ACTIONS_DEG_S, WIDE, face=(0.0, -2.0))
    first = guard.check(blocked, 0.0)
    assert guard.check(_obs({15: 0.18, 14: 0.18, 0: 0.22, 1: 0.25}), 0.0) == first
    # The drives that score a door policy (evaluate, the benches, run) face its door.
    door_map = load_map("door")
    pf = policy_from_bytes(
        turning_policy(perception_model(), 0.0, (-20.0, 0.0, 20.0), "door-traversal")
    )
    step = policy_step(pf, door_map, start=ORIGIN, can_place=True, guard=GuardSettings())
    assert step.guard is not None and door_map.door is not None
    assert step.guard.face == DoorGeometry(door_map.door.a, door_map.door.b).centre


def test_an_edge_lost_inside_the_blanking_distance_is_remembered() -> None:
    # Tick 1: an edge 0.4 m ahead of the rim. Tick 2: the robot has come 0.3 m closer
    # and the edge is inside the transducer's blanking distance: it reads far away.
    near = Pose(0.3, 0.0, 0.0)
    remembering = CollisionGuard(ACTIONS_DEG_S)
    remembering.check(_obs({0: 0.4}), 0.0)
    turn, speed = remembering.check(_obs({}, near), 0.0)
    assert (turn, speed) != (0.0, LINEAR_SPEED_M_S)
    for forget in (GuardSettings(memory_ticks=0), GuardSettings(memory_m=0.0)):
        forgetful = CollisionGuard(ACTIONS_DEG_S, forget)
        forgetful.check(_obs({0: 0.4}), 0.0)
        assert forgetful.check(_obs({}, near), 0.0) == (0.0, LINEAR_SPEED_M_S)


def test_echoes_are_forgotten_by_distance_driven_not_by_ticks_turning_in_place() -> None:
    # An edge 0.3 m ahead of the rim, then ten ticks turning in place (no distance
    # driven, more ticks than a time-based memory would keep): still there.
    guard = CollisionGuard(ACTIONS_DEG_S, GuardSettings(memory_m=0.3, memory_ticks=20))
    guard.check(_obs({0: 0.3}), 0.0)
    for _ in range(10):
        guard.check(_obs({}), 0.0)
    kept = guard._points(_obs({}))
    assert len(kept) == 5 and np.allclose(kept[2], [BODY_RADIUS_M + 0.3, 0.0])
    # Driven 0.35 m on (past memory_m), the old echo is dropped.
    guard.check(_obs({}, Pose(0.2, 0.0, 0.0)), 0.0)
    assert len(guard._points(_obs({}, Pose(0.35, 0.0, 0.0)))) == 0


def test_a_reading_at_the_module_floor_stands_for_points_on_the_rim() -> None:
    # 6 in, the least reading: the wall may be anywhere nearer, so the guard puts it
    # on the body; one inch more is a range like any other.
    on_rim = echo_points(_obs({12: 6 * 0.0254}).sonar_m, max_range_m=1.5)
    assert np.allclose(np.hypot(*on_rim.T), BODY_RADIUS_M)
    beyond = echo_points(_obs({12: 7 * 0.0254}).sonar_m, max_range_m=1.5)
    assert np.allclose(beyond[2], [0.0, -(BODY_RADIUS_M + 7 * 0.0254)], atol=1e-12)
    # Sliding along such a wall on the right, the guard leaves it rather than drive on
    # or turn into it.
    guard = CollisionGuard(ACTIONS_DEG_S)
    turn, speed = guard.check(_obs({11: 0.1524, 12: 0.1524, 13: 0.1524}), -10.0)
    assert turn > 0.0 or speed == 0.0


@pytest.mark.parametrize(
    "bad",
    [
        {"margin_m": -0.1},
        {"horizon_ticks": 0},
        {"memory_m": -0.1},
        {"memory_ticks": 99},
        {"turn_deg_s": 90.0},
    ],
)
def test_settings_out_of_range_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="guard"):
        GuardSettings(**bad)  # type: ignore[arg-type]


async def test_the_guard_keeps_the_twin_off_a_wall_it_drives_straight_at() -> None:
    # 1 m from the training room's east wall, facing it, a policy that never turns.
    driver = SimDriver("training", seed=3, start=Pose(9.0, 3.0, 0.0))
    twin = driver.twin
    trace: list[tuple[TickRecord, tuple[float, float]]] = []
    loop = ControlLoop(
        driver,
        FastClock(),
        ConstantPolicy(0.0),
        sinks=[lambda r: trace.append((r, (twin.pose[0], twin.pose[1])))],
        max_ticks=120,
        guard=CollisionGuard(ACTIONS_DEG_S),
    )
    async with driver:
        stats = await loop.run()
    assert twin.collisions == 0 and stats.bumper_stops == 0
    assert stats.guard_stops + stats.guard_turns > 0
    acted = {"guard_stop", "guard_turn"}
    first = next(i for i, (r, _) in enumerate(trace) if acted & set(r.events))
    # It did not just stop for good: it turned away and drove on, metres of it.
    xy = np.array([p for _, p in trace[first:]])
    assert np.hypot(*np.diff(xy, axis=0).T).sum() > 1.5
    assert any(r.action_deg_s == 0.0 for r, _ in trace[-10:])


async def test_a_learner_is_never_guarded() -> None:
    class Learner:
        status = None

        def act(self, obs: Observation) -> float:
            return 0.0

        def note_retrace_ticks(self, n: int) -> None:
            pass

    driver = SimDriver("training", seed=3, start=Pose(9.0, 3.0, 0.0))
    loop = ControlLoop(
        driver,
        FastClock(),
        LearnerBrain(Learner()),
        max_ticks=60,
        guard=CollisionGuard(ACTIONS_DEG_S),
    )
    async with driver:
        stats = await loop.run()
    assert stats.guard_stops == stats.guard_turns == 0
    assert driver.twin.collisions >= 1


def test_the_robot_config_guards_by_default_and_can_be_told_not_to() -> None:
    assert parse_config("", source="x").robot.guard is True
    assert parse_config("[robot]\nguard = false\n", source="x").robot.guard is False
    assert apply_flags(parse_config("", source="x"), {"no_guard": True}).robot.guard is False


@settings(max_examples=60, deadline=None)
@given(
    ranges=st.lists(st.floats(0.1524, 2.0), min_size=3 * 16, max_size=3 * 16),
    turns=st.lists(st.sampled_from([float(a) for a in ACTIONS_DEG_S]), min_size=3, max_size=3),
)
def test_dropping_far_echoes_changes_no_choice(ranges: list[float], turns: list[float]) -> None:
    # The guard drops echoes beyond its arcs' reach plus the margin before measuring
    # gaps; one that keeps every echo must choose the same, tick after tick.
    fast = CollisionGuard(ACTIONS_DEG_S)
    full = CollisionGuard(ACTIONS_DEG_S)
    full._near_m = math.inf
    for k, turn in enumerate(turns):
        obs = Observation(
            np.array(ranges[16 * k : 16 * (k + 1)]),
            np.zeros(20, dtype=bool),
            Pose(0.03 * k, 0.0, 0.1 * k),
            0.0,
        )
        assert fast.check(obs, turn) == full.check(obs, turn)


class ReferenceGuard:
    """The guard's rule in plain vectorised numpy, every echo and arc at once: an oracle.

    Written from the rule, not from the guard's loops: the compiled guard must remember
    the same points, measure the same gaps and decide the same (the same turn, the same
    bends and turns in place), to the last bit.
    """

    def __init__(self, turns: list[float], settings: GuardSettings, wall_side: str | None) -> None:
        self.turns = np.asarray(turns, dtype=np.float64)
        self.settings = settings
        self.wall_side = wall_side
        self.arcs = arc_positions(self.turns, settings.horizon_ticks, LINEAR_SPEED_M_S)
        reach = float(np.sqrt((self.arcs * self.arcs).sum(axis=2)).max())
        self.near_m = reach + BODY_RADIUS_M + settings.margin_m
        self.memory: deque[tuple[float, np.ndarray]] = deque(maxlen=settings.memory_ticks + 1)
        self.odometer_m = 0.0
        self.last_xy: tuple[float, float] | None = None
        self.spin = 0.0
        self.bent = self.spun = 0

    def reset(self) -> None:
        self.memory.clear()
        self.last_xy = None
        self.spin = 0.0

    def points(self, obs: Observation) -> np.ndarray:
        """Remember this tick's echoes; all those kept, robot frame, oldest first."""
        r = np.asarray(obs.sonar_m, dtype=np.float64)
        near = r < self.settings.max_range_m
        r = np.where(r <= _FLOOR_M, 0.0, r)
        bearing = _SONAR_BEARINGS[near]
        ang = bearing[:, None] + _CONE_OFFSETS[None, :]
        px = BODY_RADIUS_M * np.cos(bearing)[:, None] + r[near, None] * np.cos(ang)
        py = BODY_RADIUS_M * np.sin(bearing)[:, None] + r[near, None] * np.sin(ang)
        here = np.stack([px.ravel(), py.ravel()], axis=1)
        x, y, h = obs.pose.x, obs.pose.y, obs.pose.heading
        if self.last_xy is not None:
            self.odometer_m += math.hypot(x - self.last_xy[0], y - self.last_xy[1])
        self.last_xy = (x, y)
        c, s = math.cos(h), math.sin(h)
        world = np.stack(
            [x + c * here[:, 0] - s * here[:, 1], y + s * here[:, 0] + c * here[:, 1]], axis=1
        )
        self.memory.append((self.odometer_m, world))
        since = self.odometer_m - self.settings.memory_m
        kept = [w for heard, w in self.memory if heard >= since]
        allp = np.concatenate(kept) if len(kept) > 1 else world
        dx, dy = allp[:, 0] - x, allp[:, 1] - y
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)

    def gaps(self, points: np.ndarray) -> np.ndarray:
        """Least gap along each turn's arc to any of ``points``."""
        if len(points) == 0:
            return np.full(len(self.turns), np.inf)
        d = self.arcs[:, :, None, :] - points[None, None, :, :]
        return np.sqrt((d * d).sum(axis=3)).min(axis=(1, 2)) - BODY_RADIUS_M

    def check(self, obs: Observation, turn_deg_s: float) -> tuple[float, float]:
        points = self.points(obs)
        d2 = (points * points).sum(axis=1)
        near = d2 <= self.near_m**2
        points, d2 = points[near], d2[near]
        gaps = self.gaps(points)
        now = math.sqrt(d2.min()) - BODY_RADIUS_M if len(points) else math.inf
        clear = (gaps > self.settings.margin_m) | (gaps >= now)
        i = int(np.argmin(np.abs(self.turns - turn_deg_s)))
        if clear[i]:
            self.spin = 0.0
            return float(turn_deg_s), LINEAR_SPEED_M_S
        if clear.any():
            self.spin = 0.0
            self.bent += 1
            ok = np.flatnonzero(clear)
            j = int(ok[np.argmin(np.abs(self.turns[ok] - turn_deg_s))])
            return float(self.turns[j]), LINEAR_SPEED_M_S
        self.spun += 1
        if self.spin == 0.0:
            if self.wall_side is not None:
                left = self.wall_side == "right"
            else:
                left = bool(points[int(np.argmin(d2))][1] <= 0)
            self.spin = self.settings.turn_deg_s if left else -self.settings.turn_deg_s
        return self.spin, 0.0


# Readings a guard meets: the module's floor and the inch above it, near walls, echoes
# beyond any range kept, and none at all; a few sonars at a time (the rest read far), so
# that some arcs are blocked and others clear; whole inches, as the module reports.
_READING = st.one_of(
    st.sampled_from([6 * 0.0254, 7 * 0.0254, FAR_M, math.inf]),
    st.integers(6, 24).map(lambda inches: inches * 0.0254),
    st.floats(0.1524, 1.2),
)
_TICKS = st.lists(
    st.tuples(
        st.dictionaries(st.integers(0, 15), _READING, max_size=10),
        st.floats(0.0, 0.06),  # metres driven since the last tick
        st.floats(-0.5, 0.5),  # heading change, radians
        st.one_of(st.sampled_from([float(a) for a in ACTIONS_DEG_S]), st.floats(-45.0, 45.0)),
        st.integers(0, 9).map(lambda k: k == 0),  # relocated before this tick
    ),
    min_size=1,
    max_size=30,
)
Tick = tuple[dict[int, float], float, float, float, bool]
# Longer horizons than the default's two ticks spread the arcs apart, so that one is
# blocked while another is clear often enough to test the bends.
_SETTINGS = st.builds(
    GuardSettings,
    margin_m=st.one_of(st.sampled_from([0.0, 0.08, 0.12]), st.floats(0.0, 0.5)),
    horizon_ticks=st.integers(1, 12),
    memory_m=st.floats(0.0, 0.6),
    memory_ticks=st.integers(0, 25),
    max_range_m=st.floats(0.2, 6.5),
)


def _drive(ticks: list[Tick]) -> list[tuple[Observation, float, bool]]:
    """Each tick's observation along the driven path, the policy's turn, and a relocation."""
    x = y = heading = 0.0
    out = []
    for sonar, step_m, dh, chosen, relocated in ticks:
        heading += dh
        x += step_m * math.cos(heading)
        y += step_m * math.sin(heading)
        out.append((_obs(sonar, Pose(x, y, heading)), chosen, relocated))
    return out


@settings(max_examples=300, deadline=None)
@given(
    guard_settings=_SETTINGS,
    turns=st.one_of(
        st.just([float(a) for a in ACTIONS_DEG_S]),
        st.lists(st.floats(-40.0, 40.0), min_size=1, max_size=9, unique=True),
    ),
    wall_side=st.sampled_from([None, "right", "left"]),
    ticks=_TICKS,
)
def test_the_guard_decides_exactly_as_the_plain_formulation_of_its_rule(
    guard_settings: GuardSettings, turns: list[float], wall_side: str | None, ticks: list[Tick]
) -> None:
    guard = CollisionGuard(turns, guard_settings, wall_side=wall_side)
    reference = ReferenceGuard(turns, guard_settings, wall_side)
    for obs, chosen, relocated in _drive(ticks):
        if relocated:
            guard.reset()
            reference.reset()
        assert guard.check(obs, chosen) == reference.check(obs, chosen)
    assert (guard.bent, guard.spun) == (reference.bent, reference.spun)


@settings(max_examples=200, deadline=None)
@given(guard_settings=_SETTINGS, ticks=_TICKS)
def test_the_guard_remembers_and_measures_bit_for_bit_as_the_plain_formulation(
    guard_settings: GuardSettings, ticks: list[Tick]
) -> None:
    # Not only the same choices: the same remembered points and the same gaps, to the
    # last bit, so that no input can meet a rounding that flips a choice.
    guard = CollisionGuard(ACTIONS_DEG_S, guard_settings)
    reference = ReferenceGuard(list(ACTIONS_DEG_S), guard_settings, None)
    for obs, _, relocated in _drive(ticks):
        if relocated:
            guard.reset()
            reference.reset()
        points, expected = guard._points(obs), reference.points(obs)
        assert points.shape == expected.shape and points.tobytes() == expected.tobytes()
        gaps = guard.clearances(points)
        assert gaps.tobytes() == reference.gaps(expected).tobytes()
