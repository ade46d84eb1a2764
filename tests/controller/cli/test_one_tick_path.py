"""``evaluate`` and ``run`` on the twin drive a policy through the one tick path."""

import json
from pathlib import Path

import pytest

from controller.cli.main import main

from ..fakes import perception_model, turning_policy

#: What both commands report of a drive, under the same names.
SHARED = ("negative_reinforcements", "failures", "contacts", "backoffs")
GUARD = ("guard_turns", "guard_stops")


@pytest.mark.parametrize(("turn_deg_s", "guarded"), [(-30.0, True), (0.0, True), (0.0, False)])
def test_evaluate_and_a_fast_twin_run_report_the_same_drive(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], turn_deg_s: float, guarded: bool
) -> None:
    policy = tmp_path / "policy.msgpack"
    policy.write_bytes(turning_policy(perception_model(), turn_deg_s))
    common = ["--policy", str(policy), "--map", "test", "--seed", "3", "--json"]
    assert main(["evaluate", *common, "--minutes", "3", *(["--guard"] if guarded else [])]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    run = ["run", "--driver", "sim", "--fast", "--ticks", "600", *common]
    assert main([*run, *([] if guarded else ["--no-guard"])]) == 0
    ran = json.loads(capsys.readouterr().out)
    assert evaluated["ticks"] == ran["ticks"] == 600
    for name in SHARED + GUARD:
        assert evaluated[name] == ran[name], name
    # Not a vacuous match: the drives meet walls, and the guard acts where it is on.
    if guarded:
        assert evaluated["guard_turns"] + evaluated["guard_stops"] > 0
    else:
        assert evaluated["contacts"] and evaluated["backoffs"] > 0
        assert evaluated["guard_turns"] == evaluated["guard_stops"] == 0


def test_a_guarded_evaluation_draws_the_policy_alone_beneath(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = tmp_path / "policy.msgpack"
    policy.write_bytes(turning_policy(perception_model(), 0.0))
    picture = tmp_path / "run.png"
    argv = ["evaluate", "--policy", str(policy), "--map", "test", "--minutes", "1"]
    assert main([*argv, "--guard", "--plot", str(picture), "--json"]) == 0
    guarded = json.loads(capsys.readouterr().out)
    assert guarded["guarded"] and picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
