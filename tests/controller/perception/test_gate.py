"""The perception gates: what a table over the states can do, for each task."""

import json
from pathlib import Path

import numpy as np
import pytest

from controller.cli.main import main
from controller.names import Task
from controller.perception.check import (
    door_steering_deg_s,
    gate,
    gather_door_scans,
    gather_scans,
    nearest_action,
    project,
    run_door,
)
from controller.perception.model import default_perception
from controller.policy.file import PolicyFile, save_policy
from controller.tasks import ACTIONS_DEG_S, DoorGeometry
from drivers.base import Observation, Pose

DOOR = DoorGeometry((2.55, 3.5), (3.45, 3.5))


def test_door_steering_turns_towards_the_door_centre_and_holds_once_crossed() -> None:
    # Left of the door, heading north: the centre is to the right, a clockwise turn.
    assert door_steering_deg_s(Pose.from_deg(2.0, 2.0, 90), DOOR, False) < 0
    assert door_steering_deg_s(Pose.from_deg(4.0, 2.0, 90), DOOR, False) > 0
    # Far off the bearing the turn is the fastest rate there is.
    assert door_steering_deg_s(Pose.from_deg(3.0, 2.0, -90), DOOR, False) in (-40.0, 40.0)
    assert door_steering_deg_s(Pose.from_deg(3.2, 3.8, 70), DOOR, True) == 0.0


def test_door_scans_are_labelled_with_the_steering_they_were_driven_by() -> None:
    scans, labels = gather_door_scans(400, seed=2)
    assert scans.shape == (400, 16) and labels.shape == (400,)
    assert np.all((scans > 0) & np.isfinite(scans))
    assert set(labels.tolist()) <= set(range(len(ACTIONS_DEG_S)))
    # The wanderer turns both ways on its way to the door.
    assert len(set(labels.tolist())) > 2


def test_the_door_steering_crosses_every_episode_and_a_circling_table_none() -> None:
    def steering(obs: Observation, crossed: bool) -> float:
        return ACTIONS_DEG_S[nearest_action(door_steering_deg_s(obs.pose, DOOR, crossed))]

    good = run_door(steering, 2000, seed=0)
    assert good.crossings >= 25 and good.failures == 0 and good.collisions == 0
    assert good.longest_run == 2000
    # Turning on the spot never reaches the door; "not facing" ends each episode.
    bad = run_door(lambda obs, crossed: ACTIONS_DEG_S[-1], 2000, seed=0)
    assert bad.crossings == 0 and bad.failures > 100
    assert bad.failures_per_100_episodes == 100.0


def _circling_policy(tmp_path: Path, task: str) -> Path:
    pf = PolicyFile.constant(default_perception(task), task, ACTIONS_DEG_S, len(ACTIONS_DEG_S) - 1)
    path = tmp_path / f"{task}.msgpack"
    save_policy(path, pf)
    return path


def test_door_check_sets_a_policy_beside_the_projected_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = _circling_policy(tmp_path, Task.DOOR_TRAVERSAL)
    argv = ["perception", "check", "--task", "door-traversal", "--ticks", "2000", "--json"]
    assert main([*argv, "--policy", str(policy)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["task"] == "door-traversal"
    assert out["perception_hash"] == default_perception(Task.DOOR_TRAVERSAL).content_hash
    runs = out["runs"]
    assert set(runs) == {"steering", "table", "policy"}
    assert runs["steering"]["failures"] == 0 and runs["steering"]["crossings"] >= 25
    assert runs["table"]["crossings"] >= 25
    assert runs["policy"]["crossings"] == 0
    assert 0.5 < out["purity"] <= 1.0


def test_wall_check_drives_a_policy_in_both_maps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = _circling_policy(tmp_path, Task.WALL_FOLLOWING)
    assert main(["perception", "check", "--ticks", "600", "--policy", str(policy)]) == 0
    text = capsys.readouterr().out
    assert "projected training" in text and "policy    test" in text


def test_check_refuses_a_policy_of_the_other_task(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = _circling_policy(tmp_path, Task.WALL_FOLLOWING)
    argv = ["perception", "check", "--task", "door-traversal", "--policy", str(policy)]
    assert main(argv) == 2
    assert "not 'door-traversal'" in capsys.readouterr().err


def test_wall_check_drives_the_tables_in_the_bar_rooms_as_a_bench_does(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = _circling_policy(tmp_path, Task.WALL_FOLLOWING)
    argv = ["perception", "check", "--ticks", "600", "--drives", "1", "--json"]
    assert main([*argv, "--rooms", "room", "--policy", str(policy)]) == 0
    drives = json.loads(capsys.readouterr().out)["drives"]
    assert set(drives) == {"follower", "projected", "policy"}
    # The follower and its projection go round `room` without a contact; a table that
    # turns on the spot never reaches a wall, and its ticks are all too far from one.
    for name in ("follower", "projected"):
        room = drives[name]["room"]
        assert room["drives"] == 1 and room["meeting_bar"] == 1, name
        assert room["collisions_total"] == 0 and room["fraction_ok_min"] >= 0.95, name
    circling = drives["policy"]["room"]
    assert circling["meeting_bar"] == 0 and circling["fraction_ok_mean"] < 0.5
    assert main(["perception", "check", "--ticks", "600", "--drives", "1"]) == 0
    text = capsys.readouterr().out
    for room in ("test", "corridor", "room"):
        assert f"projected {room}" in text and f"follower  {room}" in text
    assert "drives meet the bar" in text


def test_check_drives_refuse_the_door_task_and_an_unknown_room(
    capsys: pytest.CaptureFixture[str],
) -> None:
    door = ["perception", "check", "--task", "door-traversal", "--drives", "1"]
    assert main(door) == 2
    assert "wall following" in capsys.readouterr().err
    assert main(["perception", "check", "--drives", "1", "--rooms", "nowhere"]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_wall_check_projects_the_follower_from_the_scans_of_a_given_map(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # A model fitted in another world is projected from that world's scans: the table is
    # the one the follower's own scans in that map give, not training's.
    perception = default_perception()
    result, table = gate(perception, 600, 0, scans_map="room")
    expected, purity, used = project(perception, *gather_scans("room", 10_000, 0))
    assert result["scans_map"] == "room"
    assert np.array_equal(table, expected) and result["purity"] == purity
    training, _ = gate(perception, 600, 0)
    assert training["scans_map"] == "training" and training["states_used"] != used
    assert main(["perception", "check", "--ticks", "600", "--map", "room"]) == 0
    assert "the follower's scans in room" in capsys.readouterr().out


def test_check_refuses_a_scans_map_for_the_door_and_an_unknown_one(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["perception", "check", "--task", "door-traversal", "--map", "room"]) == 2
    assert "--map is for wall following" in capsys.readouterr().err
    assert main(["perception", "check", "--map", "nowhere"]) == 2
    assert "nowhere" in capsys.readouterr().err
