"""The learners through the synchronous runner: relocation, checkpoints, resume."""

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.learning.api import (
    WALL_REFLEX_VISITS,
    LearnerSettings,
    OnlineLearner,
    Relocate,
    default_settings,
    paper_settings,
)
from controller.learning.base import LearnerBase
from controller.learning.methods import make_learner
from controller.perception.model import Perception
from controller.policy.file import CHECKPOINT, PolicyFile, load_policy, policy_to_bytes
from controller.runtime.evaluation import evaluate_policy, redrive_policy
from controller.runtime.training import run_learning
from controller.tasks import ACTIONS_DEG_S, DOOR_ACTIONS_DEG_S, WALL_ACTIONS_DEG_S
from drivers.base import ROBOT_RADIUS_M, Pose
from sim.driver import SimDriver
from sim.maps import MapSpec, load_map


def with_cycle(**changes: Any) -> LearnerSettings:
    """The default settings with some cycle settings changed."""
    base = LearnerSettings()
    return dataclasses.replace(base, cycle=dataclasses.replace(base.cycle, **changes))


def test_learner_is_push_style_and_relocates(small_perception: Perception) -> None:
    spec = load_map("training")
    learner = make_learner("wall-following", "rlga", 3, spec, perception=small_perception)
    assert isinstance(learner, OnlineLearner)
    drv = SimDriver(spec, seed=3)
    relocations = 0
    for _ in range(3000):
        d = learner.act(drv.observe_sync())
        if isinstance(d, Relocate):
            relocations += 1
            assert all(isinstance(p, Pose) for p in d.path)
            drv.place_sync(d.pose)
        else:
            assert -60.0 <= d <= 60.0
            drv.command_sync(d)
    st = learner.status
    assert relocations > 0 and st.ticks > 0 and st.robot_time_s == st.ticks * 0.3
    assert st.generation > 0  # failures led to GA explorations
    pf = learner.checkpoint()
    assert pf.greedy.shape == (220,) and pf.perception_hash == small_perception.content_hash


def test_same_seed_same_run(small_perception: Perception) -> None:
    a = run_learning("wall-following", "rlga", 4, perception=small_perception, max_minutes=4)
    b = run_learning("wall-following", "rlga", 4, perception=small_perception, max_minutes=4)
    assert (a.ticks, a.generations, a.failures) == (b.ticks, b.generations, b.failures)


def test_a_contact_margin_makes_near_misses_failures_of_the_learning_twin(
    small_perception: Perception,
) -> None:
    # A 0.15 m margin: hugging the wall at the band's lower edge (0.125 m of clearance)
    # becomes a contact. The default's near miss already fails a robot that close, so it
    # is off on both sides. The two runs of a seed are the same tick for tick until the
    # margin first closes the bumpers, so its first failure comes no later, and on the
    # seeds that brush a wall before they fail otherwise, earlier.
    base = default_settings("wall-following")
    base = dataclasses.replace(base, task=dataclasses.replace(base.task, near_miss_m=None))
    wide = dataclasses.replace(base, cycle=dataclasses.replace(base.cycle, contact_margin_m=0.15))
    first: list[tuple[float, float]] = []
    for seed in range(1, 6):
        plain, near = (
            run_learning(
                "wall-following",
                "rlga",
                seed,
                map_name="training",
                perception=small_perception,
                max_minutes=4,
                settings=s,
            )
            for s in (base, wide)
        )
        first.append((near.failures[0][0], plain.failures[0][0]))
    assert all(n <= p for n, p in first) and any(n < p for n, p in first)


def test_door_traversal_learns_with_a_contact_margin_and_the_paper_reading_without(
    tmp_path: Path,
) -> None:
    from controller.cli.main import main

    assert default_settings("door-traversal").cycle.contact_margin_m == 0.04
    assert default_settings("wall-following").cycle.contact_margin_m == 0.0
    for task in ("wall-following", "door-traversal"):
        assert paper_settings(task).cycle.contact_margin_m == 0.0
    out, md = tmp_path / "bench.json", tmp_path / "bench.md"
    bench = ["bench", "learning", "--task", "door-traversal", "--seeds", "1", "--methods", "rlga"]
    bench += ["--max-minutes", "1", "--redrives", "0", "--json", str(out), "--markdown", str(md)]
    assert main([*bench, "--quiet"]) == 0
    assert json.loads(out.read_text())["contact_margin_m"] == 0.04
    assert "bumpers close 4 cm before the body touches" in md.read_text()
    # Door traversal's own turn rates, in the settings, the paper's reading and the record.
    for settings in (default_settings, paper_settings):
        assert settings("door-traversal").actions_deg_s == DOOR_ACTIONS_DEG_S
    assert default_settings("wall-following").actions_deg_s == WALL_ACTIONS_DEG_S
    assert paper_settings("wall-following").actions_deg_s == ACTIONS_DEG_S
    assert json.loads(out.read_text())["actions_deg_s"] == list(DOOR_ACTIONS_DEG_S)
    assert "turn rates -20, 0, 20 deg/s" in md.read_text()
    # The body's own bumpers, side by side: --contact-margin 0.
    assert main([*bench, "--contact-margin", "0", "--quiet"]) == 0
    assert json.loads(out.read_text())["contact_margin_m"] == 0.0
    assert "bumpers close" not in md.read_text()
    assert main([*bench, "--contact-margin", "0.3", "--quiet"]) == 2


def test_ttd_baseline_runs_trials(small_perception: Perception) -> None:
    r = run_learning("wall-following", "ttd", 1, perception=small_perception, max_minutes=5)
    assert not r.converged and r.robot_time_s >= 300.0
    assert r.learning_time_s is None and r.detected_time_s is None


def test_resume_continues_from_checkpoint(tmp_path: Path, small_perception: Perception) -> None:
    first = run_learning(
        "wall-following",
        "rlga",
        2,
        perception=small_perception,
        out_dir=tmp_path,
        stop_after_ticks=700,
    )
    ckpt = load_policy(tmp_path / CHECKPOINT)
    assert ckpt.learner_state is not None and ckpt.learner_state["ticks"] == first.ticks
    second = run_learning(
        "wall-following",
        "rlga",
        2,
        perception=small_perception,
        out_dir=tmp_path,
        resume=ckpt,
        stop_after_ticks=300,
    )
    assert second.ticks > first.ticks
    again = load_policy(tmp_path / CHECKPOINT)
    assert again.learner_state is not None and again.learner_state["ticks"] == second.ticks
    # What was learnt before the stop is where the resumed run started from.
    assert np.count_nonzero(again.q != ckpt.q) > 0


def test_evaluate_counts_clean_ticks(small_perception: Perception) -> None:
    spec = load_map("training")
    learner = make_learner(
        "wall-following", "rlga", 0, spec, LearnerSettings(), perception=small_perception
    )
    pf = learner.checkpoint()
    ev = evaluate_policy(pf, load_map("test"), minutes=1.0)
    assert ev.ticks == 200 and 0.0 <= ev.fraction_ok <= 1.0
    assert ev.negative_reinforcements == round((1 - ev.fraction_ok) * 200)


def test_policy_file_fills_states_never_met(small_perception: Perception) -> None:
    spec = load_map("training")
    # The reflex off: it gives some met states the follower's turn (tested below).
    settings = dataclasses.replace(default_settings("wall-following"), reflex_visits=0)
    learner = make_learner(
        "wall-following", "rlga", 6, spec, settings=settings, perception=small_perception
    )
    drv = SimDriver(spec, seed=6)
    for _ in range(400):
        d = learner.act(drv.observe_sync())
        if isinstance(d, Relocate):
            drv.place_sync(d.pose)
        else:
            drv.command_sync(d)
    assert isinstance(learner, LearnerBase)
    c = learner.counts.counts
    met = (c.sum(axis=1) > 0) | (c.sum(axis=0) > 0)
    assert 0 < met.sum() < 220
    table = learner.greedy_table()
    pf = learner.checkpoint()
    assert np.array_equal(pf.greedy[met], table[met])
    nearest = small_perception.nearest_within(met)
    assert np.all(met[nearest])
    assert np.array_equal(pf.greedy[~met], table[nearest[~met]])


def _learn_ticks(learner: OnlineLearner, drv: SimDriver, n: int) -> None:
    for _ in range(n):
        d = learner.act(drv.observe_sync())
        if isinstance(d, Relocate):
            drv.place_sync(d.pose)
        else:
            drv.command_sync(d)


@pytest.mark.parametrize("method", ["rlga", "ttd"])
def test_close_ahead_states_left_untaught_take_the_reflex(
    small_perception: Perception, method: str
) -> None:
    split = small_perception.with_close_ahead()
    spec = load_map("training")
    tables = {}
    for visits in (0, 5):
        settings = dataclasses.replace(default_settings("wall-following"), reflex_visits=visits)
        learner = make_learner(
            "wall-following", method, 6, spec, settings=settings, perception=split
        )
        _learn_ticks(learner, SimDriver(spec, seed=6), 1500)
        assert isinstance(learner, LearnerBase)
        tables[visits] = learner.checkpoint().greedy
    left = learner.counts.counts.sum(axis=1)
    # The greedy window under way drove through its states with their turns: they keep them.
    assert learner.window_met.any()
    taught = (left >= 5) | learner.pinned_states() | learner.window_met
    untaught = split.close_ahead_states() & ~taught
    assert 0 < untaught.sum() < 220
    assert learner.pinned_states().any() == (method == "rlga")
    # The reflex is the hardest left turn with something close ahead, and the follower's
    # turn where a near miss is read; every other state keeps the table's turn.
    assert set(tables[5][untaught].tolist()) == {int(np.argmax(WALL_ACTIONS_DEG_S))}
    near = (learner.near_miss_turns >= 0) & ~taught
    assert near.any() and not (near & untaught).any()
    assert np.array_equal(tables[5][near], learner.near_miss_turns[near])
    kept = ~untaught & ~near
    assert np.array_equal(tables[5][kept], tables[0][kept])
    # The same run with the reflex off is the run before it: the reflex is the file's alone.
    assert not np.array_equal(tables[5], tables[0])


def test_the_reflex_is_wall_followings_and_off_for_the_paper_and_doors() -> None:
    assert default_settings("wall-following").reflex_visits == WALL_REFLEX_VISITS == 10
    assert default_settings("door-traversal").reflex_visits == 0
    assert paper_settings("wall-following").reflex_visits == 0


def test_evaluate_backs_a_held_robot_off_as_the_loop_does(
    small_perception: Perception,
) -> None:
    spec = load_map("training")
    learner = make_learner("wall-following", "rlga", 0, spec, perception=small_perception)
    pf = learner.checkpoint()
    # A policy that drives straight on meets a wall and, alone, stays pressed to it.
    pf.greedy = np.full_like(pf.greedy, len(pf.actions_deg_s) // 2)
    alone = evaluate_policy(pf, load_map("test"), minutes=2.0, backoff=False)
    backed = evaluate_policy(pf, load_map("test"), minutes=2.0)
    assert alone.backoffs == 0 and alone.collisions == 1
    assert backed.backoffs > 0 and backed.collisions > 1


def test_evaluate_tells_a_door_frame_contact_from_the_other_walls(
    small_perception: Perception,
) -> None:
    learner = make_learner(
        "door-traversal", "rlga", 0, load_map("door"), perception=small_perception
    )
    pf = learner.checkpoint()
    pf.greedy = np.full_like(pf.greedy, len(pf.actions_deg_s) // 2)  # straight on
    # Straight at the west post's end, then (placed at the next start after the failures)
    # straight at the dividing wall 1.3 m from it, and along it.
    spec = dataclasses.replace(load_map("door"), starts=((2.55, 2.5, 90.0), (1.2, 2.5, 90.0)))
    assert spec.door is not None
    ev = evaluate_policy(pf, spec, minutes=1.0, seed=0)
    near_post = [
        min(math.dist(c, spec.door.a), math.dist(c, spec.door.b)) < 0.3 for c in ev.contacts
    ]
    assert near_post[0] and not all(near_post)
    assert ev.frame_contacts == sum(near_post)


def _wall_distance(spec: MapSpec, x: float, y: float) -> float:
    best = math.inf
    for x1, y1, x2, y2 in spec.walls:
        dx, dy = x2 - x1, y2 - y1
        t = min(1.0, max(0.0, ((x - x1) * dx + (y - y1) * dy) / (dx * dx + dy * dy)))
        best = min(best, math.hypot(x - x1 - t * dx, y - y1 - t * dy))
    return best


def test_evaluate_says_where_the_robot_met_walls(
    tmp_path: Path, small_perception: Perception, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.cli.main import main

    learner = make_learner(
        "wall-following", "rlga", 0, load_map("training"), perception=small_perception
    )
    pf = learner.checkpoint()
    pf.greedy = np.full_like(pf.greedy, len(pf.actions_deg_s) // 2)  # straight on
    test_map = load_map("test")
    ev = evaluate_policy(pf, test_map, minutes=2.0)
    # One place per contact onset, each with the robot's body against a wall.
    assert len(ev.contacts) == ev.collisions > 1
    for x, y in ev.contacts:
        assert _wall_distance(test_map, x, y) <= ROBOT_RADIUS_M + 0.05, (x, y)
    # The states the policy drove through into each wall, as the perception sees them.
    assert len(ev.contact_states) == len(ev.contacts)
    assert all(1 <= len(states) <= 5 for states in ev.contact_states)
    assert all(0 <= s < small_perception.n_states for ss in ev.contact_states for s in ss)
    # Whether each contact came from a state the learner labelled learnt: nothing is
    # learnt yet, and once every state is, every contact comes from a learnt one.
    assert ev.contact_learnt == [False] * len(ev.contacts) and ev.learnt_ticks == 0
    pf.learnt[:] = True
    taught = evaluate_policy(pf, test_map, minutes=2.0)
    assert taught.contact_learnt == [True] * len(taught.contacts) and taught.contacts
    # With every state labelled learnt, every tick that read a state counts.
    assert 0 < taught.learnt_ticks <= taught.ticks
    pf.learnt[:] = False
    clear = evaluate_policy(pf, test_map, minutes=2.0, backoff=False)
    assert len(clear.contacts) == 1  # pressed against one wall: a single onset

    policy = tmp_path / "straight.msgpack"
    policy.write_bytes(policy_to_bytes(pf))
    png = tmp_path / "run.png"
    args = ["evaluate", "--policy", str(policy), "--minutes", "2", "--json", "--plot", str(png)]
    assert main(args) == 0
    assert png.stat().st_size > 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [tuple(c) for c in printed["contacts"]] == ev.contacts  # same seed, same run
    # Read by a person: where the contacts were, and whether they came from learnt states.
    assert main(["evaluate", "--policy", str(policy), "--minutes", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-2].startswith("contacts at (x, y) m: ")
    assert lines[-1] == (
        f"0 of {len(ev.contacts)} contacts came from a state labelled learnt; 0 % of the ticks "
        "read one"
    )


def test_train_and_bench_take_a_perception_model(
    tmp_path: Path, small_perception: Perception
) -> None:
    from controller.cli.main import main

    model = tmp_path / "model.msgpack"
    small_perception.save(model)
    run = tmp_path / "run"
    argv = ["train", "--perception", str(model), "--out", str(run), "--quiet", "--json"]
    assert main([*argv, "--max-minutes", "1"]) == 0
    assert load_policy(run / CHECKPOINT).perception_hash == small_perception.content_hash
    # A resumed run keeps the model its checkpoint was learnt with, and refuses another.
    assert main(["train", "--resume", str(run), "--max-minutes", "2", "--quiet"]) == 0
    assert load_policy(run / CHECKPOINT).provenance["robot_time_s"] > 60.0
    other = tmp_path / "other.msgpack"
    Perception.from_params({**small_perception.params, "min_m": 0.2}).save(other)
    assert main(["train", "--resume", str(run), "--perception", str(other), "--quiet"]) != 0
    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    assert main([*bench, "--perception", str(model), "--json", str(out), "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert result["perception_hash"] == small_perception.content_hash
    assert result["methods"]["rlga"]["runs"] == 1
    # A run that did not converge has no window to drive again.
    assert result["methods"]["rlga"]["redrive_windows"] == 0
    assert result["runs"]["rlga"][0]["redrive"] is None


def straight_on(perception: Perception) -> PolicyFile:
    """A wall-following policy that drives straight on in every state."""
    return PolicyFile.constant(
        perception, "wall-following", ACTIONS_DEG_S, ACTIONS_DEG_S.index(0.0)
    )


def test_redrive_counts_the_windows_a_policy_passes_again(
    small_perception: Perception,
) -> None:
    spec = load_map("training")
    straight = straight_on(small_perception)
    # Beside the south wall at 0.55 m, heading east: 30 ticks straight on stay in the band.
    along = redrive_policy(straight, spec, (2.0, 0.55, 0.0), windows=3, ticks=30, seed=1)
    assert (along.windows, along.passed, along.clean_ticks) == (3, 3, [30, 30, 30])
    # 1.5 m short of the east wall, the same policy drives into it in every window.
    into = redrive_policy(straight, spec, (8.5, 0.55, 0.0), windows=3, ticks=60, seed=1)
    assert into.passed == 0 and all(10 < c < 40 for c in into.clean_ticks)
    again = redrive_policy(straight, spec, (8.5, 0.55, 0.0), windows=3, ticks=60, seed=1)
    assert again == into


def converged_learner(
    method: str, settings: LearnerSettings, perception: Perception, max_ticks: int
) -> LearnerBase:
    """A wall-following learner (seed 2) fed the twin from a random start of `training`
    until it converges; fails if it has not within ``max_ticks``."""
    spec = load_map("training")
    learner = make_learner("wall-following", method, 2, spec, settings, perception=perception)
    assert isinstance(learner, LearnerBase)
    drv = SimDriver(spec, seed=2)
    drv.place_sync(learner.random_start())
    for _ in range(max_ticks):
        d = learner.act(drv.observe_sync())
        if learner.converged:
            return learner
        if isinstance(d, Relocate):
            drv.place_sync(d.pose)
        else:
            drv.command_sync(d)
    raise AssertionError(f"{method} did not converge in {max_ticks} ticks")


def test_convergence_records_where_its_window_began(small_perception: Perception) -> None:
    settings = with_cycle(converge_ticks=40)
    for method in ("rlga", "ttd"):
        learner = converged_learner(method, settings, small_perception, 20_000)
        start = learner.converged_from
        assert start is not None
        # The window is the current greedy episode: it began where the robot was put.
        first = learner.ep_poses[0]
        assert (round(first.x, 6), round(first.y, 6)) == (round(start.x, 6), round(start.y, 6))
        assert len(learner.ep_poses) == 41


def test_a_window_begun_early_must_hold_longer(small_perception: Perception) -> None:
    cycle = LearnerSettings().cycle
    assert cycle.window_ticks(0) == cycle.window_ticks(10**6) == cycle.converge_ticks
    early = dataclasses.replace(cycle, early_until_ticks=100, early_converge_ticks=3000)
    assert (early.window_ticks(99), early.window_ticks(100)) == (3000, cycle.converge_ticks)
    # Every window of these runs begins early: each converges on a window twice as long.
    settings = with_cycle(converge_ticks=40, early_until_ticks=10**6, early_converge_ticks=80)
    for method in ("rlga", "ttd"):
        learner = converged_learner(method, settings, small_perception, 40_000)
        assert len(learner.ep_poses) == 81, method


def test_door_traversal_demands_more_of_an_early_window() -> None:
    door, wall = default_settings("door-traversal").cycle, default_settings("wall-following").cycle
    assert (door.early_until_ticks, door.early_converge_ticks) == (4000, 4000)
    assert door.window_ticks(3999) == 4000 and door.window_ticks(4000) == 2000
    assert wall.early_until_ticks == 0 and wall.window_ticks(0) == 2000
    for task in ("wall-following", "door-traversal"):
        assert paper_settings(task).cycle.window_ticks(0) == 2000


def test_bench_learns_in_the_map_it_is_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.cli.main import main

    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    assert main([*bench, "--map", "room", "--json", str(out), "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert result["map"] == "room" and result["methods"]["rlga"]["runs"] == 1
    assert "in map 'room'" in capsys.readouterr().out
    # A bad map stops the bench before any run, with the map error's own message.
    assert main([*bench, "--map", str(tmp_path / "nope.json"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_parse_actions_checks_the_turn_rates() -> None:
    from controller.learning.api import ActionsError, parse_actions

    assert parse_actions("-40,-20,0,20,40") == (-40.0, -20.0, 0.0, 20.0, 40.0)
    for bad, why in (
        ("-40,x", "expected a list"),
        ("10", "at least two"),
        ("-70,0,70", "within"),
        ("0,nan", "within"),
        ("10,0", "increasing"),
        ("0,0", "increasing"),
    ):
        with pytest.raises(ActionsError, match=why):
            parse_actions(bad)


def test_a_learner_refuses_turn_rates_it_cannot_use(small_perception: Perception) -> None:
    from controller.learning.api import ActionsError

    spec = load_map("training")
    # As a config file's [learn.settings] would give them: unchecked until the learner.
    for rates in ((0.0,), ("left", "right"), (40.0, -40.0)):
        settings = LearnerSettings(actions_deg_s=rates)  # type: ignore[arg-type]
        with pytest.raises(ActionsError, match=r"settings\.actions_deg_s"):
            make_learner("wall-following", "rlga", 0, spec, settings, perception=small_perception)


def test_a_learner_chooses_from_the_turn_rates_it_is_given(small_perception: Perception) -> None:
    rates = (-60.0, -20.0, 0.0, 20.0, 60.0)
    settings = LearnerSettings(actions_deg_s=rates)
    spec = load_map("training")
    learner = make_learner("wall-following", "rlga", 5, spec, settings, perception=small_perception)
    drv = SimDriver(spec, seed=5)
    seen: set[float] = set()
    for _ in range(1500):
        d = learner.act(drv.observe_sync())
        if isinstance(d, Relocate):
            drv.place_sync(d.pose)
        else:
            seen.add(d)
            drv.command_sync(d)
    assert seen <= set(rates) and len(seen) >= 3
    pf = learner.checkpoint()
    assert pf.actions_deg_s == rates and pf.q.shape == (220, 5)


def test_train_and_bench_take_turn_rates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.cli.main import main

    run = tmp_path / "run"
    argv = ["train", "--out", str(run), "--quiet", "--max-minutes", "1"]
    assert main([*argv, "--actions=-40,-20,0,20,40"]) == 0
    assert load_policy(run / CHECKPOINT).actions_deg_s == (-40.0, -20.0, 0.0, 20.0, 40.0)
    # A resumed run keeps its own turn rates, and refuses others.
    assert main(["train", "--resume", str(run), "--max-minutes", "2", "--quiet"]) == 0
    ckpt = load_policy(run / CHECKPOINT)
    assert ckpt.actions_deg_s == (-40.0, -20.0, 0.0, 20.0, 40.0)
    assert ckpt.provenance["robot_time_s"] > 60.0
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--actions=-40,0,40", "--quiet"]) == 2
    assert "differ from the checkpoint" in capsys.readouterr().err
    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    assert main([*bench, "--actions=-30,0,30", "--json", str(out), "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert result["actions_deg_s"] == [-30.0, 0.0, 30.0]
    assert "turn rates -30, 0, 30 deg/s" in capsys.readouterr().out
    assert main([*bench, "--actions=30,0", "--quiet"]) == 2
    assert "strictly increasing" in capsys.readouterr().err


def test_a_segmented_window_moves_the_robot_and_goes_on(small_perception: Perception) -> None:
    spec = load_map("training")
    settings = with_cycle(converge_ticks=80, window_segment_ticks=25)
    for method in ("rlga", "ttd"):
        learner = make_learner(
            "wall-following", method, 2, spec, settings, perception=small_perception
        )
        assert isinstance(learner, LearnerBase)
        drv = SimDriver(spec, seed=2)
        drv.place_sync(learner.random_start())
        moves: list[int] = []
        for _ in range(40_000):
            failures, stage = len(learner.failures), learner.stage
            d = learner.act(drv.observe_sync())
            if learner.converged:
                break
            if isinstance(d, Relocate):
                same = stage in ("greedy", "trial") and learner.stage == stage
                if same and len(learner.failures) == failures and learner.clean_run > 0:
                    moves.append(learner.clean_run)
                drv.place_sync(d.pose)
            else:
                drv.command_sync(d)
        assert learner.converged, method
        # Every move comes after a whole segment, and the window counts on across it.
        assert moves and all(m % 25 == 0 for m in moves), (method, moves)
        assert 25 in moves and 50 in moves and 75 in moves


def test_every_window_moves_at_its_segment_ends(small_perception: Perception) -> None:
    spec = load_map("training")
    settings = with_cycle(window_segment_ticks=25)
    learner = make_learner("wall-following", "rlga", 0, spec, settings, perception=small_perception)
    assert isinstance(learner, LearnerBase)
    for _window in range(3):  # a failure, then a new window that gets as far again
        learner.clean_run, learner.ep_actions = 25, [0]
        assert isinstance(learner.window_moves_now(0, 0.0), Relocate)
        # The first tick after the move has driven nothing yet: no second move.
        assert learner.ep_actions == [] and learner.window_moves_now(0, 0.0) is None
    learner.clean_run, learner.ep_actions = 26, [0]
    assert learner.window_moves_now(0, 0.0) is None


def test_redrive_moves_the_robot_as_a_segmented_window_does(
    small_perception: Perception,
) -> None:
    spec = load_map("training")
    straight = straight_on(small_perception)
    # Straight on beside the south wall lasts 90 ticks, in one stretch...
    one = redrive_policy(straight, spec, (2.0, 0.55, 0.0), windows=6, ticks=90, seed=3)
    assert one.passed == 6
    # ... but not from every start of the map, where a segmented window puts it.
    moved = redrive_policy(
        straight, spec, (2.0, 0.55, 0.0), windows=6, ticks=90, seed=3, segment_ticks=30
    )
    assert moved.passed < 6 and all(c >= 30 for c in moved.clean_ticks)
    again = redrive_policy(
        straight, spec, (2.0, 0.55, 0.0), windows=6, ticks=90, seed=3, segment_ticks=30
    )
    assert again == moved


def test_bench_takes_a_segmented_window(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from controller.cli.main import main

    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    assert main([*bench, "--window-segment", "500", "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["window_segment_ticks"] == 500
    assert "random start every 500 ticks" in capsys.readouterr().out
    assert main([*bench, "--window-segment", "-1", "--quiet"]) == 2
    assert "--window-segment" in capsys.readouterr().err


def test_extended_pins_give_unpinned_states_the_nearest_pinned_action(
    small_perception: Perception,
) -> None:
    from controller.learning.rlga import RLGALearner

    spec = load_map("training")
    base = LearnerSettings()
    on = with_cycle(extend_pins=True)
    plain = make_learner("wall-following", "rlga", 1, spec, base, perception=small_perception)
    ext = make_learner("wall-following", "rlga", 1, spec, on, perception=small_perception)
    assert isinstance(plain, RLGALearner) and isinstance(ext, RLGALearner)
    argmax = plain.ttd.greedy_policy()
    # No solution pinned yet: both are argmax Q.
    assert np.array_equal(ext.greedy_table(), argmax)
    pins = {3: 0, 100: 8, 200: 4}
    for learner in (plain, ext):
        for s, a in pins.items():
            learner.pinned[s] = a
    near = small_perception.nearest_within(plain.pinned >= 0)
    table = ext.greedy_table()
    for s in range(small_perception.n_states):
        want = pins.get(s, pins[int(near[s])])
        assert table[s] == want == ext._greedy_action(s)
        assert plain._greedy_action(s) == pins.get(s, int(argmax[s]))
    # A new pin moves the nearest pinned state of its neighbours.
    ext.pinned[150] = 2
    assert ext.greedy_table()[150] == 2
    assert ext._greedy_action(int(np.flatnonzero(ext.greedy_table() == 2)[0])) == 2


def test_extended_pins_are_the_wall_following_default_and_a_flag(tmp_path: Path) -> None:
    from controller.cli.main import main
    from controller.learning.api import default_settings

    assert default_settings("wall-following").cycle.extend_pins is True
    assert default_settings("door-traversal").cycle.extend_pins is False
    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    for flags, want in (([], True), (["--no-extend-pins"], False)):
        assert main([*bench, *flags, "--json", str(out), "--quiet"]) == 0
        assert json.loads(out.read_text())["extend_pins"] is want
    door = [*bench, "--task", "door-traversal", "--json", str(out), "--quiet"]
    assert main(door) == 0 and json.loads(out.read_text())["extend_pins"] is False
    assert main([*door, "--extend-pins"]) == 0 and json.loads(out.read_text())["extend_pins"]
    run = tmp_path / "run"
    argv = ["train", "--extend-pins", "--out", str(run), "--quiet", "--max-minutes", "1"]
    assert main(argv) == 0 and (run / CHECKPOINT).exists()


def _drive_until(learner: OnlineLearner, drv: SimDriver, ticks: int, stop: Any) -> bool:
    """Drive ``learner`` on ``drv`` until ``stop(before_stage, decision)`` says so."""
    for _ in range(ticks):
        obs = drv.observe_sync()
        before = learner.stage  # type: ignore[attr-defined]
        d = learner.act(obs)
        if stop(before, d, obs):
            return True
        if isinstance(d, Relocate):
            drv.place_sync(d.pose)
        else:
            drv.command_sync(d)
    return False


def test_a_chromosome_past_its_problem_becomes_the_greedy_policy_there(
    small_perception: Perception,
) -> None:
    from controller.learning.rlga import RLGALearner

    spec = load_map("training")
    settings = with_cycle(adopt_at_progress=True, progress_m=0.5)
    learner = make_learner("wall-following", "rlga", 2, spec, settings, perception=small_perception)
    assert isinstance(learner, RLGALearner)
    seen: dict[str, Any] = {}

    def adopted(before: str, d: Any, obs: Any) -> bool:
        if before == "explore" and learner.stage == "explore":
            # What the chromosome has driven so far, and where its problem failed.
            seen.update(
                states=list(learner.ep_states),
                actions=list(learner.ep_actions),
                fail=learner.fail_pose,
                solved=learner.solved_problems,
            )
        return before == "explore" and learner.stage == "greedy" and not isinstance(d, Relocate)

    drv = SimDriver(spec, seed=2)
    assert _drive_until(learner, drv, 30_000, adopted)
    pose = drv.observe_sync().pose
    # The greedy stage and its window begin where the chromosome got past the problem,
    # at least 0.5 m from its failure point; the solution is pinned and counted.
    assert learner.window_pose is not None
    assert (
        math.hypot(learner.window_pose.x - seen["fail"].x, learner.window_pose.y - seen["fail"].y)
        >= 0.5
    )
    assert math.hypot(learner.window_pose.x - pose.x, learner.window_pose.y - pose.y) < 0.1
    assert learner.clean_run == 1 and learner.solved_problems == seen["solved"] + 1
    states, actions = seen["states"], seen["actions"]
    last = {s: a for s, a in zip(states[: len(actions)], actions, strict=True)}
    later = set(states[len(actions) :])  # met on the adopting tick: may be re-pinned
    assert all(learner.pinned[s] == a for s, a in last.items() if s not in later)


def test_without_adoption_a_solution_drives_again_from_its_start(
    small_perception: Perception,
) -> None:
    spec = load_map("training")
    learner = make_learner(
        "wall-following", "rlga", 2, spec, LearnerSettings(), perception=small_perception
    )
    assert not LearnerSettings().cycle.adopt_at_progress
    switches: list[bool] = []

    def watch(before: str, d: Any, obs: Any) -> bool:
        if before == "explore" and learner.stage == "greedy":  # type: ignore[attr-defined]
            switches.append(isinstance(d, Relocate))
        return len(switches) >= 3

    assert _drive_until(learner, SimDriver(spec, seed=2), 60_000, watch)
    assert all(switches)  # every greedy stage after exploring starts with a relocation


def test_adoption_and_progress_are_wall_following_defaults_and_flags(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.cli.main import main
    from controller.learning.api import default_settings

    wall, door = default_settings("wall-following").cycle, default_settings("door-traversal").cycle
    assert (wall.adopt_at_progress, wall.progress_m) == (True, 0.5)
    assert (door.adopt_at_progress, door.progress_m) == (False, 2.0)
    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    cases = (
        ([], True, 0.5),
        (["--no-adopt-at-progress"], False, 0.5),
        (["--progress", "1.5"], True, 1.5),
        (["--task", "door-traversal"], False, 2.0),
        (["--task", "door-traversal", "--adopt-at-progress", "--progress", "1"], True, 1.0),
    )
    for flags, adopt, progress in cases:
        assert main([*bench, *flags, "--json", str(out), "--quiet"]) == 0
        got = json.loads(out.read_text())
        assert (got["adopt_at_progress"], got["progress_m"]) == (adopt, progress), flags
    capsys.readouterr()
    for bad in ("0", "-1", "nan"):
        assert main([*bench, "--progress", bad, "--quiet"]) == 2
        assert "--progress" in capsys.readouterr().err
    run = tmp_path / "run"
    argv = ["train", "--no-adopt-at-progress", "--progress", "1", "--out", str(run)]
    assert main([*argv, "--quiet", "--max-minutes", "1"]) == 0 and (run / CHECKPOINT).exists()


def _first_problem(learner: Any, drv: SimDriver) -> tuple[Any, list[Pose], list[int]]:
    """Drive ``learner`` to its first local problem: the decision that opens it, and the
    poses and actions of the greedy drive that met it (its failing tick has no action)."""
    for _ in range(30_000):
        obs = drv.observe_sync()
        poses, actions = [*learner.ep_poses, obs.pose], list(learner.ep_actions)
        d = learner.act(obs)
        if learner.stage == "explore":
            return d, poses, actions
        if isinstance(d, Relocate):
            drv.place_sync(d.pose)
        else:
            drv.command_sync(d)
    raise AssertionError("no local problem in 30,000 ticks")


def test_a_problems_first_generation_takes_the_greedy_run_from_the_drive_that_met_it(
    small_perception: Perception,
) -> None:
    from controller.learning.rlga import RLGALearner

    spec = load_map("training")
    runs: dict[bool, Any] = {}
    for reuse in (False, True):
        learner = make_learner(
            "wall-following",
            "rlga",
            2,
            spec,
            with_cycle(reuse_greedy_drive=reuse),
            perception=small_perception,
        )
        assert isinstance(learner, RLGALearner)
        drv = SimDriver(spec, seed=2)
        runs[reuse] = (learner, drv, *_first_problem(learner, drv))
    plain, _, d_plain, *_ = runs[False]
    reused, _, d, poses, actions = runs[True]
    # The same drive met the same problem: both go back to its starting position.
    assert isinstance(d, Relocate) and isinstance(d_plain, Relocate)
    assert d.pose == d_plain.pose == reused.start_pose
    # Without it the greedy chromosome is driven there first; with it, a mutant is, and the
    # greedy chromosome's fitness and run are the greedy drive's from the start on.
    assert (plain.chrom_index, plain.fitness, plain.sequences) == (0, [], [])
    i = poses.index(reused.start_pose)
    assert reused.chrom_index == 1 and reused.fitness == [float(len(actions) - i)]
    run_states, run_actions, run_rewards, outcome, s_last = reused.sequences[0]
    assert run_actions == actions[i:] and len(run_states) == len(run_rewards) + 1
    assert (outcome, s_last) == ("failure", None)
    assert reused.frontiers[0].any() and np.array_equal(reused.frontiers[0], reused.focus)
    assert reused.population_n == len(reused.population) > 1
    # One tick of the first chromosome driven: counted as exploring, and as the greedy
    # chromosome's only where it is the one driven.
    for learner, drv, decision, *_ in runs.values():
        assert (learner.explore_ticks, learner.greedy_explore_ticks) == (0, 0)
        drv.place_sync(decision.pose)
        learner.act(drv.observe_sync())
    assert (plain.explore_ticks, plain.greedy_explore_ticks) == (1, 1)
    assert (reused.explore_ticks, reused.greedy_explore_ticks) == (1, 0)


def test_the_greedy_drive_reused_is_the_wall_following_default_and_a_flag(
    tmp_path: Path,
) -> None:
    from controller.cli.main import main
    from controller.learning.api import default_settings, paper_settings

    assert default_settings("wall-following").cycle.reuse_greedy_drive is True
    assert default_settings("door-traversal").cycle.reuse_greedy_drive is False
    assert paper_settings("wall-following").cycle.reuse_greedy_drive is False
    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    for flags, want in (
        ([], True),
        (["--no-reuse-greedy-drive"], False),
        (["--paper"], False),
        (["--task", "door-traversal", "--reuse-greedy-drive"], True),
    ):
        assert main([*bench, *flags, "--json", str(out), "--quiet"]) == 0
        got = json.loads(out.read_text())
        assert got["reuse_greedy_drive"] is want, flags
        # Where the robot time went is reported, unknown while no run has converged.
        assert got["methods"]["rlga"]["explore_share"] is None
        assert got["runs"]["rlga"][0]["explore_ticks"] >= 0


def test_bench_refuses_a_bad_test_map_and_search_ticks_before_any_run(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from controller.cli.main import main

    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--quiet"]
    assert main([*bench, "--test-maps", "room,nowhere"]) == 2
    assert "unknown map 'nowhere'" in capsys.readouterr().err
    assert main([*bench, "--search-ticks", "-3"]) == 2
    assert "--search-ticks" in capsys.readouterr().err


def test_room_table_counts_the_runs_meeting_the_bar() -> None:
    from controller.runtime.evaluation import room_stats

    def drive(clean: float, contacts: int, lost: int) -> dict[str, object]:
        negative = round((1.0 - clean) * 2000)
        return {
            "fraction_ok": clean,
            "collisions": contacts,
            "longest_negative": lost,
            "negative_reinforcements": negative,
            "far_ticks": negative - contacts,
        }

    st = room_stats([drive(0.99, 0, 3), drive(0.94, 0, 9), drive(0.999, 1, 2), drive(1.0, 0, 0)])
    assert st["negative_total"] == 20 + 120 + 2 and st["far_ticks_total"] == 20 + 120 + 1
    assert st["drives"] == 4 and st["meeting_bar"] == 2
    assert st["collisions_total"] == 1 and st["runs_with_collision"] == 1
    assert st["longest_negative_max"] == 9
    assert st["fraction_ok_min"] == 0.94


def test_all_genes_offer_every_unlearnt_state_and_the_steady_vector_keeps_the_visited(
    small_perception: Perception,
) -> None:
    from controller.learning.rlga import RLGALearner

    spec = load_map("training")
    learner = make_learner(
        "wall-following",
        "rlga",
        2,
        spec,
        with_cycle(local_genes=False),
        perception=small_perception,
    )
    assert isinstance(learner, RLGALearner)
    n = learner.n_states
    # A loop through states 0..4, met many times; state 5 met once on the way in; no other
    # state met (the restart keeps every met state of so few above the threshold).
    for _ in range(200):
        for s in range(5):
            learner.counts.add(s, (s + 1) % 5)
    learner.counts.add(5, 0)
    learner.learnt[1] = True
    learner._new_generation_masks()
    assert np.flatnonzero(learner.mutable).tolist() == [0, 2, 3, 4, 5]
    assert (learner.gene_masks, learner.candidate_genes, learner.kept_genes) == (1, n - 1, 5)
    # Local genes: only the local problem's states are offered, and the steady vector
    # has little left to remove.
    local = make_learner(
        "wall-following", "rlga", 2, spec, with_cycle(), perception=small_perception
    )
    assert isinstance(local, RLGALearner)
    local.counts, local.learnt = learner.counts, learner.learnt
    local.focus[[1, 3, 4, 9]] = True
    local._new_generation_masks()
    assert np.flatnonzero(local.mutable).tolist() == [3, 4]
    assert (local.candidate_genes, local.kept_genes) == (3, 2)


def test_a_solution_that_changes_an_earlier_pin_is_counted_and_the_count_resumes(
    small_perception: Perception,
) -> None:
    from controller.learning.rlga import RLGALearner

    spec = load_map("training")
    learner = make_learner("wall-following", "rlga", 4, spec, perception=small_perception)
    assert isinstance(learner, RLGALearner)
    learner._imprint([1, 2, 3], [0, 0, 0])
    assert learner.repins == 0
    # A new problem frees state 2's pin; its solution gives 2 another action, keeps 3's
    # and pins 4 for the first time: one pin changed.
    learner.pinned[2] = -1
    learner._imprint([2, 3, 4, 2], [1, 0, 5, 1])
    assert learner.repins == 1
    assert learner.last_pin[[1, 2, 3, 4]].tolist() == [0, 1, 0, 5]
    # Freed again and given back its first action: a change again.
    learner.pinned[2] = -1
    learner._imprint([2], [0])
    assert learner.repins == 2

    state = learner.run_state()
    again = make_learner("wall-following", "rlga", 4, spec, perception=small_perception)
    assert isinstance(again, RLGALearner)
    again.pinned = learner.pinned.copy()
    again.restore_run_state(state)
    assert again.repins == 2
    assert np.array_equal(again.last_pin, learner.last_pin)
    # A run state written before pins were counted: none counted, the pins as they are.
    cycle = {k: v for k, v in state["rlga"].items() if k not in ("last_pin", "repins")}
    before = make_learner("wall-following", "rlga", 4, spec, perception=small_perception)
    assert isinstance(before, RLGALearner)
    before.pinned = learner.pinned.copy()
    before.restore_run_state({**state, "rlga": cycle})
    assert before.repins == 0
    assert np.array_equal(before.last_pin, learner.pinned)


def test_the_window_record_resets_with_each_window_and_resumes(
    small_perception: Perception,
) -> None:
    def fresh() -> LearnerBase:
        made = make_learner(
            "wall-following", "ttd", 4, load_map("training"), perception=small_perception
        )
        assert isinstance(made, LearnerBase)
        return made

    learner = fresh()
    learner.note_window_state(3, 60.0)
    learner.note_window_state(7, 60.0)
    assert np.flatnonzero(learner.window_met).tolist() == [3, 7]
    state = learner.run_state()
    learner.note_window_state(5, 90.0)  # a new window: a new record
    assert np.flatnonzero(learner.window_met).tolist() == [5]

    again = fresh()
    again.restore_run_state(state)
    assert np.flatnonzero(again.window_met).tolist() == [3, 7]
    again.note_window_state(9, 60.0)  # the same window goes on
    assert np.flatnonzero(again.window_met).tolist() == [3, 7, 9]
    # A run state written before the record: none, and the next window starts one.
    older = fresh()
    older.restore_run_state(
        {k: v for k, v in state.items() if k not in ("window_met", "window_met_start_s")}
    )
    assert not older.window_met.any() and older.window_met_start_s is None
