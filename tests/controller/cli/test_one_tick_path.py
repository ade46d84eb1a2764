"""``evaluate`` and ``run`` on the twin drive a policy through the one tick path."""

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from controller.cli.main import main
from controller.policy.file import load_policy
from controller.runtime.evaluation import evaluate_policy
from sim.maps import load_map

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


def test_evaluate_without_noise_drives_the_exact_geometry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = tmp_path / "policy.msgpack"
    policy.write_bytes(turning_policy(perception_model(), 0.0))
    starts = 4  # `room` has four starts: seeds 1 and 5 start at the same pose

    def drive(seed: int, *extra: str) -> dict[str, object]:
        argv = ["evaluate", "--policy", str(policy), "--map", "room", "--minutes", "2"]
        assert main([*argv, "--seed", str(seed), "--json", *extra]) == 0
        out = json.loads(capsys.readouterr().out)
        out.pop("policy_id")
        return dict(out)

    exact = drive(1, "--no-noise")
    assert exact == drive(1 + starts, "--no-noise")  # the seed gives only the start
    assert exact["contacts"]  # straight into a wall, and backed off it by the sonars
    # What the sonars reported, tick by tick: with noise each seed has its own readings.
    pf, room = load_policy(policy), load_map("room")

    def echoes(seed: int, noise: bool) -> npt.NDArray[np.float64]:
        hits: list[npt.NDArray[np.float64]] = []
        evaluate_policy(pf, room, minutes=0.5, seed=seed, hits=hits, noise=noise)
        return np.stack(hits)  # NaN where a sonar had no echo

    def same(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> bool:
        return bool(np.array_equal(a, b, equal_nan=True))

    assert same(echoes(1, noise=False), echoes(1 + starts, noise=False))
    assert not same(echoes(1, noise=True), echoes(1 + starts, noise=True))
