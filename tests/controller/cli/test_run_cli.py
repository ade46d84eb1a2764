"""``nomad-learn run`` end to end on the twin: learning to convergence, signals, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controller.cli.commands.run import learner_settings
from controller.cli.main import main
from controller.learning.api import WALL_NEAR_MISS_M
from controller.policy.file import load_policy

NOMAD_LEARN = [sys.executable, "-m", "controller.cli.main"]


def test_learn_fast_on_the_twin_converges_and_leaves_a_loadable_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A 500-tick convergence window (the default is 2000) keeps the test short; the
    # setting goes through the config file, as a robot's would.
    config = tmp_path / "robot.toml"
    config.write_text("[learn.settings.cycle]\nconverge_ticks = 500\n")
    out = tmp_path / "out"
    code = main(
        [
            "run",
            "--config",
            str(config),
            "--driver",
            "sim",
            "--learn",
            "--task",
            "wall-following",
            "--fast",
            "--seed",
            "2",
            "--ticks",
            "40000",  # a bound, so that a learner that no longer converges fails quickly
            "--out",
            str(out),
            "--json",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["converged"] is True
    assert summary["end_reason"] == "the run's goal was reached"
    assert summary["overruns"] == 0 and summary["relocations"] > 0
    pf = load_policy(out / "checkpoint.msgpack", expect_task="wall-following")
    assert pf.n_states > 0 and pf.provenance.get("converged") is True


def test_sigterm_in_real_time_stops_the_robot_and_exits_cleanly(tmp_path: Path) -> None:
    record = tmp_path / "commands.json"
    proc = subprocess.Popen(
        [
            *NOMAD_LEARN,
            "run",
            "--driver",
            "sim",
            "--learn",
            "--task",
            "wall-following",
            "--out",
            str(tmp_path / "out"),
            "--seed",
            "0",
            "--record",
            str(record),
        ],
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stderr is not None
    log: list[str] = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        log.append(line)
        if "event=loop_start" in line:
            break
    time.sleep(1.2)
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=20)
    text = "".join(log) + rest
    assert proc.returncode == 0, text
    assert "SIGTERM received" in text
    commands = json.loads(record.read_text())
    assert 2 <= sum(c is not None for c in commands) <= 8  # about 1.2 s of 0.3 s ticks
    assert commands[-1] is None  # the last thing the body was told: stop
    assert (tmp_path / "out" / "checkpoint.msgpack").exists()  # written on the way out


def test_a_bad_config_key_is_one_clear_line(tmp_path: Path) -> None:
    config = tmp_path / "robot.toml"
    config.write_text("[driver]\nkind = 'sim'\nbuad = 9600\n")
    proc = subprocess.run(
        [*NOMAD_LEARN, "run", "--config", str(config), "--learn", "--task", "wall-following"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "[driver]" in lines[0] and "'buad'" in lines[0] and "Traceback" not in proc.stderr


def test_fast_is_refused_on_a_real_robot(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "run",
            "--driver",
            "nomad200",
            "--port",
            "/dev/null",
            "--fast",
            "--learn",
            "--task",
            "wall-following",
        ]
    )
    assert code == 2
    assert "--fast is for the twin only" in capsys.readouterr().err


def test_without_place_learning_and_a_policy_run_get_past_collisions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The twin standing in for a real robot: nothing teleports it, so every collision
    # is backed away from and every relocation is driven.
    out = tmp_path / "out"
    common = ["run", "--driver", "sim", "--fast", "--no-place", "--json"]
    learn = ["--learn", "--task", "wall-following", "--ticks", "1000"]
    assert main([*common, "--seed", "3", *learn, "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["end_reason"] == "tick budget reached (1000 ticks)"
    assert summary["backoffs"] > 3 and summary["relocations"] > 3
    assert summary["retrace_ticks"] > 0
    # Another learning, once with the reflex and once without: the bare file keeps the table's
    # guesses where the robot brushes a wall, and the drives below are made to meet walls.
    config = tmp_path / "no-reflex.toml"
    config.write_text("[learn.settings]\nreflex_visits = 0\n", "utf-8")
    out_reflex, out_bare = tmp_path / "reflex", tmp_path / "bare"
    assert main([*common, "--seed", "4", *learn, "--out", str(out_reflex)]) == 0
    bare = [*learn, "--out", str(out_bare), "--config", str(config)]
    assert main([*common, "--seed", "4", *bare]) == 0
    capsys.readouterr()
    # A barely learnt policy without the guard hits walls often: each time it backs off
    # and carries on. (Its drive, in the `test` map and with a seed of its own, meets the
    # walls that its 1,000 ticks of learning never reached.)
    drive = ["--seed", "9", "--ticks", "2000", "--map", "test"]
    policy = [*drive, "--policy", str(out_bare / "checkpoint.msgpack")]
    assert main([*common, *policy, "--no-guard"]) == 0
    unguarded = json.loads(capsys.readouterr().out)
    assert unguarded["end_reason"] == "tick budget reached (2000 ticks)"
    assert unguarded["backoffs"] > 3 and unguarded["relocations"] == 0
    assert unguarded["guard_turns"] == unguarded["guard_stops"] == 0
    # With it (the default) the same policy is steered or stopped before most contacts.
    assert main([*common, *policy]) == 0
    guarded = json.loads(capsys.readouterr().out)
    assert guarded["end_reason"] == "tick budget reached (2000 ticks)"
    assert guarded["guard_turns"] + guarded["guard_stops"] > 0
    assert guarded["bumper_stops"] < unguarded["bumper_stops"]
    # The default's file, from the same learning, turns away where a wall brushes the
    # robot (the reflex) and meets fewer walls on its own.
    reflex = [*drive, "--policy", str(out_reflex / "checkpoint.msgpack"), "--no-guard"]
    assert main([*common, *reflex]) == 0
    assert json.loads(capsys.readouterr().out)["bumper_stops"] < unguarded["bumper_stops"]


def _learn_on_the_twin(config: Path, task: str, out: Path) -> list[str]:
    """``run --learn`` on the twin for 300 fast ticks, configured by ``config``."""
    argv = ["run", "--config", str(config), "--driver", "sim", "--learn", "--fast"]
    return [*argv, "--task", task, "--ticks", "300", "--out", str(out)]


def test_learn_takes_turn_rates_from_the_config_and_refuses_bad_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "robot.toml"
    out = tmp_path / "out"
    argv = _learn_on_the_twin(config, "wall-following", out)
    config.write_text("[learn.settings]\nactions_deg_s = [-40.0, -20.0, 0.0, 20.0, 40.0]\n")
    assert main(argv) == 0
    pf = load_policy(out / "checkpoint.msgpack")
    assert pf.actions_deg_s == (-40.0, -20.0, 0.0, 20.0, 40.0) and pf.q.shape[1] == 5
    capsys.readouterr()
    # Other rates cannot continue that checkpoint's action indices.
    config.write_text("[learn.settings]\nactions_deg_s = [-40.0, 0.0, 40.0]\n")
    assert main(argv) == 2
    assert "differ from this run's" in capsys.readouterr().err
    config.write_text('[learn.settings]\nactions_deg_s = ["left", 40.0]\n')
    assert main([*argv, "--fresh"]) == 2
    assert "[learn.settings] actions_deg_s" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("good", "section", "key", "bad_values"),
    [
        # The cycle's adoption distance, and a rule that is off by default (None), which a
        # number turns on.
        ("adopt_at_progress = false\nprogress_m = 1", "cycle", "progress_m", ("0", "-1.5")),
        ("near_miss_m = 0.405", "task", "near_miss_m", ("0.2", "2.0")),
    ],
)
def test_learn_takes_a_setting_from_the_config_and_refuses_a_bad_value(
    good: str,
    section: str,
    key: str,
    bad_values: tuple[str, ...],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    config = tmp_path / "robot.toml"
    argv = _learn_on_the_twin(config, "wall-following", tmp_path / "out")
    config.write_text(f"[learn.settings.{section}]\n{good}\n")
    assert main(argv) == 0
    capsys.readouterr()
    for bad in bad_values:
        config.write_text(f"[learn.settings.{section}]\n{key} = {bad}\n")
        assert main([*argv, "--fresh"]) == 2
        assert f"[learn.settings.{section}] {key}" in capsys.readouterr().err


def test_a_config_turns_wall_followings_near_miss_off_with_0() -> None:
    # TOML has no null: 0 undoes the default's near miss, as --near-miss 0 does.
    assert learner_settings({}).task.near_miss_m == WALL_NEAR_MISS_M
    assert learner_settings({"task": {"near_miss_m": 0}}).task.near_miss_m is None
    assert learner_settings({"task": {"near_miss_m": 0.45}}).task.near_miss_m == 0.45
    assert learner_settings({}, "door-traversal").task.near_miss_m is None


def test_learn_on_the_twin_takes_a_contact_margin_and_refuses_a_bad_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "robot.toml"
    argv = _learn_on_the_twin(config, "door-traversal", tmp_path / "out")
    # A map without a door: one line, no traceback.
    config.write_text("[learn.settings.cycle]\ncontact_margin_m = 0.05\n")
    assert main(argv) == 2
    assert "door traversal needs the door's posts" in capsys.readouterr().err
    door = '[sim]\nmap = "door"\n'
    config.write_text(door + "[learn.settings.cycle]\ncontact_margin_m = 0.05\n")
    assert main(argv) == 0
    capsys.readouterr()
    for bad in ("-0.01", "0.5"):
        config.write_text(door + f"[learn.settings.cycle]\ncontact_margin_m = {bad}\n")
        assert main([*argv, "--fresh"]) == 2
        assert "[learn.settings.cycle] contact_margin_m" in capsys.readouterr().err
