"""The lost-wall search: when it takes over from a policy, what it drives, when it hands back."""

from __future__ import annotations

import numpy as np
import pytest

from controller.cli.config import apply_flags, parse_config
from controller.policy.file import policy_from_bytes
from controller.policy.greedy import GreedyPolicy
from controller.runtime.brain import PolicyBrain
from controller.runtime.evaluation import evaluate_policy, policy_search
from controller.runtime.step import Event, Move, TickStep
from controller.runtime.wall_search import Phase, WallSearch, WallSearchSettings
from controller.tasks import right_wall_distance_m
from drivers.base import LINEAR_SPEED_M_S, Observation, Pose
from sim.maps import parse_map

from ..fakes import perception_model, turning_policy

FAR_M = 6.48
ORIGIN = Pose(0.0, 0.0, 0.0)
# An empty 8 x 8 m room, the start in its middle: 4 m from every wall, out of the band.
OPEN_ROOM = parse_map(
    {
        "name": "open-room",
        "walls": [[0, 0, 8, 0], [8, 0, 8, 8], [8, 8, 0, 8], [0, 8, 0, 0]],
        "starts": [[4.0, 4.0, 0.0]],
    }
)


def _obs(sonar: dict[int, float], heading_deg: float = 0.0) -> Observation:
    ranges = np.full(16, FAR_M)
    for i, r in sonar.items():
        ranges[i] = r
    return Observation(ranges, np.zeros(20, dtype=bool), Pose.from_deg(0, 0, heading_deg), 0.0)


OPEN = _obs({})
WALL_AHEAD = _obs({0: 0.3, 15: 0.35, 1: 0.35})
WALL_ON_RIGHT = _obs({12: 0.3, 11: 0.32, 13: 0.32})


def test_the_policy_drives_until_the_wall_has_been_out_of_reach_long_enough() -> None:
    search = WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=5))
    assert [search.check(OPEN, -30.0) for _ in range(4)] == [(-30.0, LINEAR_SPEED_M_S)] * 4
    assert not search.searching
    # The fifth tick out of reach: the robot is lost, and crosses the floor straight ahead.
    assert search.check(OPEN, -30.0) == (0.0, LINEAR_SPEED_M_S)
    assert search.phase is Phase.CROSS and search.searches == 1


def test_with_no_glimpse_allowed_a_wall_in_reach_starts_the_count_again() -> None:
    search = WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=5))
    for _ in range(4):
        search.check(OPEN, -30.0)
    search.check(WALL_ON_RIGHT, 10.0)
    for _ in range(4):
        assert search.check(OPEN, -30.0) == (-30.0, LINEAR_SPEED_M_S)
    assert search.searches == 0


def test_a_wall_ahead_is_turned_from_in_place_until_it_is_on_the_right() -> None:
    search = WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=1, turn_deg_s=40.0))
    assert search.check(OPEN, -30.0) == (0.0, LINEAR_SPEED_M_S)
    # The wall comes up ahead: turn left in place, away from the side the wall is kept on.
    assert search.check(WALL_AHEAD, -30.0) == (40.0, 0.0)
    assert search.phase is Phase.TURN
    assert search.check(WALL_AHEAD, -30.0) == (40.0, 0.0)
    # The wall on the right, in reach, nothing ahead: the policy drives again.
    assert search.check(WALL_ON_RIGHT, -30.0) == (-30.0, LINEAR_SPEED_M_S)
    assert not search.searching and search.ticks == 3
    # ...and has the whole allowance again before the next search.
    assert search.check(OPEN, -30.0) == (0.0, LINEAR_SPEED_M_S)
    assert search.searches == 2


def test_a_lost_robot_first_faces_the_nearest_wall() -> None:
    # Lost in a corridor's middle: walls 1.2 m away on either side, the left one nearer.
    # Straight ahead would drive the corridor's length; the search turns to face the wall.
    search = WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=1, turn_deg_s=40.0))
    sides = {4: 1.0, 12: 1.1}
    assert search.check(_obs(sides), -30.0) == (40.0, 0.0)  # sonar 4: 90 deg to the left
    assert search.phase is Phase.AIM
    # Odometry says how far it has turned: at 60 deg it goes on, at 85 it is aimed.
    assert search.check(_obs({4: 1.0}, heading_deg=60.0), -30.0) == (40.0, 0.0)
    assert search.check(_obs({0: 1.0}, heading_deg=85.0), -30.0) == (0.0, LINEAR_SPEED_M_S)
    assert search.phase is Phase.CROSS
    # A nearest echo on the right is turned to clockwise, the shorter way.
    right = WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=1, turn_deg_s=40.0))
    assert right.check(_obs({13: 1.0}, heading_deg=170.0), 0.0) == (-40.0, 0.0)


def test_a_turn_that_finds_no_wall_on_the_right_hands_back_after_its_limit() -> None:
    search = WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=1, max_turn_ticks=3))
    search.check(OPEN, 0.0)
    assert [search.check(WALL_AHEAD, -30.0)[1] for _ in range(3)] == [0.0, 0.0, 0.0]
    assert search.check(WALL_AHEAD, -30.0) == (-30.0, LINEAR_SPEED_M_S)
    assert not search.searching


def test_nothing_near_ahead_is_required_to_start_a_search() -> None:
    # Out of reach of the right-hand wall but facing one: a concave corner's approach, the
    # policy's to take.
    search = WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=1))
    assert search.check(WALL_AHEAD, 20.0) == (20.0, LINEAR_SPEED_M_S)
    assert not search.searching


def test_a_robot_that_glimpses_its_wall_once_a_turn_is_lost() -> None:
    # Circling between two walls: one of them comes within reach on the right for a tick
    # each turn, so no run of ticks out of reach is ever as long as the window.
    search = WallSearch(WallSearchSettings(lost_after_ticks=10, max_glimpses=2))
    ticks = ([OPEN] * 4 + [WALL_ON_RIGHT]) * 2
    assert [search.check(obs, -30.0) for obs in ticks] == [(-30.0, LINEAR_SPEED_M_S)] * 10
    # Ten ticks looked back over, two of them with the wall in reach, and none now: lost.
    assert search.check(OPEN, -30.0) == (0.0, LINEAR_SPEED_M_S)
    assert search.phase is Phase.CROSS and search.searches == 1


def test_a_robot_that_meets_its_wall_often_enough_is_not_lost() -> None:
    search = WallSearch(WallSearchSettings(lost_after_ticks=10, max_glimpses=2))
    # Three ticks in ten with the wall in reach, however they fall: the policy drives on.
    for obs in ([OPEN] * 2 + [WALL_ON_RIGHT]) * 20:
        assert search.check(obs, -30.0) == (-30.0, LINEAR_SPEED_M_S)
    assert search.searches == 0


def test_glimpses_leave_the_window_as_it_slides() -> None:
    search = WallSearch(WallSearchSettings(lost_after_ticks=10, max_glimpses=2))
    for obs in [WALL_ON_RIGHT] * 3 + [OPEN] * 7:
        assert search.check(obs, -30.0) == (-30.0, LINEAR_SPEED_M_S)
    # The window holds three glimpses and seven ticks out of reach: one tick more pushes
    # the first glimpse out and leaves two.
    assert search.check(OPEN, -30.0) == (0.0, LINEAR_SPEED_M_S)


def test_a_search_never_starts_on_a_tick_the_wall_is_in_reach() -> None:
    search = WallSearch(WallSearchSettings(lost_after_ticks=10, max_glimpses=2))
    for obs in [OPEN] * 9 + [WALL_ON_RIGHT]:
        assert search.check(obs, -30.0) == (-30.0, LINEAR_SPEED_M_S)
    assert not search.searching


@pytest.mark.parametrize(
    "bad",
    [
        {"lost_after_ticks": 0},
        {"max_turn_ticks": 0},
        {"front_m": 0.0},
        {"turn_deg_s": -5},
        {"max_glimpses": -1},
        {"lost_after_ticks": 5, "max_glimpses": 5},
    ],
)
def test_settings_that_cannot_work_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="wall search"):
        WallSearchSettings(**bad)  # type: ignore[arg-type]


def test_the_tick_searches_for_a_policy_only_never_for_a_learner() -> None:
    pf = policy_from_bytes(turning_policy(perception_model(), -30.0))
    step = TickStep(
        can_place=True, search=WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=1))
    )
    result = step.tick(OPEN, PolicyBrain(GreedyPolicy(pf)), 0)
    assert result.commands == (Move(0.0),) and Event.WALL_SEARCH in result.events

    class Learner:
        """A learner's turns are its own: the tick passes them on as proposed."""

        guarded = False
        policy_id = ""

        def propose(self, obs: Observation) -> float:
            return -30.0

        def report(self) -> tuple[int | None, float | None, str]:
            return None, None, "learn"

        def note_unseen_ticks(self, n: int) -> None:
            pass

    learner_step = TickStep(
        can_place=True, search=WallSearch(WallSearchSettings(max_glimpses=0, lost_after_ticks=1))
    )
    for tick in range(5):
        assert learner_step.tick(OPEN, Learner(), tick).commands == (Move(-30.0),)


def test_a_circling_policy_on_open_floor_finds_a_wall_and_keeps_finding_it() -> None:
    # A policy that turns right hard in every state: a convex corner's answer, and on
    # open floor a circle for ever.
    pf = policy_from_bytes(turning_policy(perception_model(), -30.0))
    alone = evaluate_policy(pf, OPEN_ROOM, minutes=5.0, seed=0)
    assert alone.longest_negative == alone.ticks  # never once in the band
    assert alone.far_ticks == alone.negative_reinforcements  # and never near a wall
    trace: list[tuple[float, float, float]] = []
    found = evaluate_policy(
        pf, OPEN_ROOM, minutes=5.0, seed=0, search=WallSearchSettings(), record=trace
    )
    assert found.searches >= 1 and found.search_ticks > 0
    # Crossing 3.7 m of floor at 15.24 cm/s takes some 80 ticks; after that the wall is
    # on the right again, each time the circle loses it.
    assert found.longest_negative < 150
    assert found.fraction_ok > 0.2
    xs, ys = np.array([p[0] for p in trace]), np.array([p[1] for p in trace])
    edge = np.minimum.reduce([xs, ys, 8.0 - xs, 8.0 - ys])
    assert edge.min() < 0.8  # it reached a wall


def test_a_policy_circling_beside_a_wall_is_searched_for_again() -> None:
    # Handed back 1 m off the west wall, the right-turning policy circles beside it, and
    # each turn brings the wall within reach for a tick or two: never 40 ticks in a row out
    # of reach, so the rule of a run of them (no glimpse allowed) never searches again.
    beside = parse_map({**OPEN_ROOM.to_dict(), "starts": [[1.3, 4.0, 270.0]]})
    pf = policy_from_bytes(turning_policy(perception_model(), -30.0))
    runs = [
        evaluate_policy(
            pf, beside, minutes=3.0, seed=0, search=WallSearchSettings(max_glimpses=glimpses)
        )
        for glimpses in (0, WallSearchSettings().max_glimpses)
    ]
    in_a_row, share = runs
    assert in_a_row.searches == 1 and in_a_row.fraction_ok < 0.1
    assert share.searches > in_a_row.searches and share.fraction_ok > 3 * in_a_row.fraction_ok


def test_door_traversal_policies_get_no_search() -> None:
    model = perception_model()
    door = policy_from_bytes(turning_policy(model, 0.0, task="door-traversal"))
    walls = policy_from_bytes(turning_policy(model, 0.0))
    assert policy_search(door, WallSearchSettings()) is None
    assert policy_search(walls, WallSearchSettings()) is not None
    assert policy_search(walls, None) is None


def test_the_robot_config_and_run_flag_turn_the_search_off() -> None:
    assert parse_config("", source="x").robot.wall_search is True
    off = parse_config("[robot]\nwall_search = false\n", source="x")
    assert off.robot.wall_search is False
    flagged = apply_flags(parse_config("", source="x"), {"no_search": True})
    assert flagged.robot.wall_search is False


def test_the_search_reads_the_task_estimate() -> None:
    # The hand-back rule and the reinforcement read one estimate of the right-hand wall.
    assert (
        right_wall_distance_m(WALL_ON_RIGHT.sonar_m) <= 0.75 < right_wall_distance_m(OPEN.sonar_m)
    )
