"""``--close-ahead`` and ``--min2``: a model option that a run learns over and keeps.

The shipped wall-following model has both, so each is tried on the plain model ``--paper``
reads its states with, given as ``--perception``."""

import json
from pathlib import Path

import pytest

from controller.cli.main import main
from controller.perception.model import Perception, paper_perception
from controller.policy.file import CHECKPOINT, load_policy

PLAIN = paper_perception()


@pytest.mark.parametrize(
    ("flag", "key", "model"),
    [
        ("--close-ahead", "close_ahead", PLAIN.with_close_ahead()),
        ("--min2", "min2", PLAIN.with_min2()),
    ],
)
def test_train_learns_over_it_and_a_resumed_run_keeps_its_own(
    flag: str, key: str, model: Perception, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plain_file = tmp_path / "plain.msgpack"
    PLAIN.save(plain_file)
    over = ["--perception", str(plain_file)]
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--quiet", "--max-minutes", "1", *over, flag]) == 0
    pf = load_policy(run / CHECKPOINT)
    assert pf.n_states == model.n_states and pf.perception[key] is True
    assert pf.perception_hash == model.content_hash
    assert main(["train", "--resume", str(run), "--max-minutes", "2", "--quiet"]) == 0
    plain = tmp_path / "plain"
    assert main(["train", "--out", str(plain), "--quiet", "--max-minutes", "1", *over]) == 0
    capsys.readouterr()
    argv = ["train", "--resume", str(plain), "--max-minutes", "2", "--quiet", flag]
    assert main(argv) == 2
    assert f"{flag} is not the perception" in capsys.readouterr().err
    out = tmp_path / "bench.json"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--max-minutes", "1"]
    assert main([*bench, *over, flag, "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["perception_hash"] == model.content_hash
