"""The perception model: deterministic fit, stable hash, strict loading."""

from pathlib import Path

import numpy as np
import pytest

from controller.perception.model import (
    Perception,
    PerceptionError,
    default_perception,
    fit_perception,
    scale_ranges,
)


def test_scaling_gives_near_readings_the_resolution() -> None:
    s = scale_ranges([0.1, 0.15, 0.3, 1.0, 3.0, 6.0])
    assert s.tolist() == pytest.approx([1.0, 1.0, 0.5, 0.15, 0.05, 0.05])


def test_same_seed_same_model_and_round_trip(tmp_path: Path, small_perception: Perception) -> None:
    rng = np.random.default_rng(0)
    scans = rng.uniform(0.2, 4.0, size=(600, 16))
    a = fit_perception(scans, np.random.default_rng(1), epochs=4)
    b = fit_perception(scans, np.random.default_rng(1), epochs=4)
    assert a.content_hash == b.content_hash
    assert a.n_states == 220
    small_perception.save(tmp_path / "m.msgpack")
    back = Perception.load(tmp_path / "m.msgpack")
    assert back.content_hash == small_perception.content_hash
    assert np.array_equal(back.states(scans), small_perception.states(scans))
    assert 0 <= back.state(scans[0]) < 220


def test_bad_models_are_refused(tmp_path: Path) -> None:
    with pytest.raises(PerceptionError):
        Perception.from_params({"layers": 2, "groups": "x"})
    (tmp_path / "bad").write_bytes(b"\x00\x01")
    with pytest.raises(PerceptionError):
        Perception.load(tmp_path / "bad")


def test_shipped_model_loads() -> None:
    p = default_perception()
    assert p.n_states == 220
    assert len(p.content_hash) == 16


def test_fit_command_writes_the_model_it_is_asked_for(tmp_path: Path) -> None:
    from controller.cli.main import main

    def fit(out: Path) -> Perception:
        argv = ["perception", "fit", "--out", str(out), "--ticks", "1500", "--seed", "3"]
        assert main([*argv, "--l1-units", "5", "--disturb", "0.1"]) == 0
        return Perception.load(out)

    model = fit(tmp_path / "fit.msgpack")
    assert model.n_states == 220
    assert [(g["rows"], g["cols"]) for g in model.params["groups"]] == [(5, 5), (5, 5)]
    assert fit(tmp_path / "again.msgpack").content_hash == model.content_hash
    door = tmp_path / "door.msgpack"
    argv = ["perception", "fit", "--out", str(door), "--ticks", "1500", "--l1-units", "4"]
    assert main([*argv, "--task", "door-traversal", "--groups", "all-round"]) == 0
    assert [g["sonars"][0] for g in Perception.load(door).params["groups"]] == [6, 2, 14]
    assert main([*argv, "--state-grid", "20x22"]) == 0
    assert Perception.load(door).n_states == 440


@pytest.mark.parametrize(
    "bad", [["--disturb", "1.5"], ["--l1-units", "1"], ["--state-grid", "220"]]
)
def test_fit_command_refuses_bad_options(tmp_path: Path, bad: list[str]) -> None:
    from controller.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["perception", "fit", "--out", str(tmp_path / "m.msgpack"), *bad])
    assert exc.value.code == 2


def test_fit_command_gathers_its_scans_in_the_map_it_is_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from controller.cli.main import main

    def fit(*extra: str) -> dict[str, object]:
        out = tmp_path / f"m{len(list(tmp_path.iterdir()))}.msgpack"
        argv = ["perception", "fit", "--out", str(out), "--ticks", "1500", "--json", *extra]
        assert main(argv) == 0
        return dict(json.loads(capsys.readouterr().out))

    default, joined = fit(), fit("--map", "training-joined")
    assert default["map"] == "training" and joined["map"] == "training-joined"
    # Other walls, other scans, another model.
    assert joined["perception_hash"] != default["perception_hash"]
    assert fit("--map", "training")["perception_hash"] == default["perception_hash"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--map", "nowhere"], "unknown map 'nowhere'"),
        (["--task", "door-traversal", "--map", "test"], "for wall following only"),
    ],
)
def test_fit_command_refuses_a_map_it_cannot_use(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    from controller.cli.main import main

    out = tmp_path / "m.msgpack"
    assert main(["perception", "fit", "--out", str(out), "--ticks", "1500", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
