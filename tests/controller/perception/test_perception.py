"""The perception model: deterministic fit, stable hash, strict loading."""

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from controller.cli.main import main
from controller.names import Task
from controller.perception.model import (
    NEAREST_OF,
    Perception,
    PerceptionError,
    default_perception,
    fit_perception,
    nearest_of,
    paper_perception,
    scale_ranges,
)


def test_scaling_gives_near_readings_the_resolution() -> None:
    s = scale_ranges([0.1, 0.15, 0.3, 1.0, 3.0, 6.0])
    assert s.tolist() == pytest.approx([1.0, 1.0, 0.5, 0.15, 0.05, 0.05])


@given(
    arrays(np.float64, 16, elements=st.floats(0.15, 6.48)),
    st.sampled_from(NEAREST_OF),
)
def test_each_sonar_reads_the_nearest_echo_of_its_window_around_the_ring(
    ranges: np.ndarray, width: int
) -> None:
    out = nearest_of(ranges, width)
    half = width // 2
    for i in range(16):
        window = [ranges[(i + k) % 16] for k in range(-half, half + 1)]
        assert out[i] == min(window)
    assert np.array_equal(nearest_of(ranges[None, :], width)[0], out)


def test_a_model_over_the_nearest_echoes_reads_them_on_both_paths() -> None:
    rng = np.random.default_rng(0)
    scans = rng.uniform(0.2, 4.0, size=(600, 16))
    scans[rng.random(scans.shape) < 0.2] = 6.48  # echoes lost
    plain = fit_perception(scans, np.random.default_rng(1), epochs=4)
    assert "nearest_of" not in plain.params and plain.nearest_of == 1
    near = fit_perception(scans, np.random.default_rng(1), epochs=4, nearest=3)
    assert near.params["nearest_of"] == 3 and near.content_hash != plain.content_hash
    # The same maps read the raw scans as a model without the option reads their
    # nearest echoes: the batch path and the per-tick path alike.
    same_maps = Perception.from_params({k: v for k, v in near.params.items() if k != "nearest_of"})
    expected = same_maps.states(nearest_of(scans, 3))
    assert np.array_equal(near.states(scans), expected)
    assert [near.state(s) for s in scans[:200]] == expected[:200].tolist()
    back = Perception.from_bytes(near.to_bytes())
    assert back.nearest_of == 3 and back.content_hash == near.content_hash
    for bad in (2, "3", True, 7):
        with pytest.raises(PerceptionError, match="nearest_of"):
            Perception.from_params(near.params | {"nearest_of": bad})
    # A key this version does not know could change what the states mean: refused.
    with pytest.raises(PerceptionError, match="unknown model keys"):
        Perception.from_params(plain.params | {"nearest_of_v2": 3})
    group = plain.params["groups"][0] | {"dilate": 1}
    with pytest.raises(PerceptionError, match="unknown keys"):
        Perception.from_params(plain.params | {"groups": [group, plain.params["groups"][1]]})
    with pytest.raises(PerceptionError, match="nearest"):
        fit_perception(scans, np.random.default_rng(1), epochs=1, nearest=4)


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


def test_a_model_tells_ranges_apart_only_as_far_as_its_own_reach() -> None:
    rng = np.random.default_rng(0)
    scans = rng.uniform(0.2, 4.0, size=(600, 16))
    far = fit_perception(scans, np.random.default_rng(1), epochs=4)
    near = fit_perception(scans, np.random.default_rng(1), epochs=4, max_m=1.2)
    assert (far.max_m, near.max_m) == (3.0, 1.2) and near.params["max_m"] == 1.2
    assert Perception.from_bytes(near.to_bytes()).max_m == 1.2
    # Beyond its reach a model reads every range alike, on the batch and the per-tick path.
    beyond = scans.copy()
    beyond[scans > 1.2] = 6.48
    assert np.array_equal(near.features(beyond), near.features(scans))
    assert np.array_equal(near.states(beyond), near.states(scans))
    assert [near.state(s) for s in beyond[:100]] == near.states(scans[:100]).tolist()
    assert not np.array_equal(far.features(beyond), far.features(scans))
    assert scale_ranges([1.0, 1.2, 2.0], max_m=1.2).tolist() == pytest.approx([0.15, 0.125, 0.125])


@pytest.mark.parametrize(
    "reach", [{"max_m": "far"}, {"max_m": True}, {"max_m": 0.1}, {"max_m": 4.0}]
)
def test_a_model_with_a_range_it_cannot_be_read_with_is_refused(reach: dict[str, object]) -> None:
    params = dict(default_perception().params) | reach
    with pytest.raises(PerceptionError, match="'max_m'"):
        Perception.from_params(params)


def test_bad_models_are_refused(tmp_path: Path) -> None:
    with pytest.raises(PerceptionError):
        Perception.from_params({"layers": 2, "groups": "x"})
    (tmp_path / "bad").write_bytes(b"\x00\x01")
    with pytest.raises(PerceptionError):
        Perception.load(tmp_path / "bad")


def test_shipped_models_load() -> None:
    # Wall following's: 220 units split by something close ahead, read through min2.
    p = default_perception()
    assert (p.units, p.n_states, p.close_ahead, p.min2) == (220, 440, True, True)
    assert len(p.content_hash) == 16
    # What --paper reads its states with: the fit in `training`, neither split nor filtered.
    paper = paper_perception()
    assert (paper.n_states, paper.close_ahead, paper.min2) == (220, False, False)
    door = default_perception(Task.DOOR_TRAVERSAL)
    assert paper_perception(Task.DOOR_TRAVERSAL).content_hash == door.content_hash


def test_fit_command_writes_the_model_it_is_asked_for(tmp_path: Path) -> None:
    def fit(out: Path, *options: str) -> Perception:
        argv = ["perception", "fit", "--out", str(out), "--ticks", "1500", "--seed", "3"]
        assert main([*argv, "--l1-units", "5", "--disturb", "0.1", *options]) == 0
        return Perception.load(out)

    model = fit(tmp_path / "fit.msgpack")
    assert model.n_states == 220
    assert [(g["rows"], g["cols"]) for g in model.params["groups"]] == [(5, 5), (5, 5)]
    assert fit(tmp_path / "again.msgpack").content_hash == model.content_hash
    # The shipped wall-following model's two options, recorded over the same maps.
    both = fit(tmp_path / "both.msgpack", "--close-ahead", "--min2")
    assert both.content_hash == model.with_close_ahead().with_min2().content_hash
    assert fit(tmp_path / "near.msgpack", "--max-range", "1.2").max_m == 1.2
    door = tmp_path / "door.msgpack"
    argv = ["perception", "fit", "--out", str(door), "--ticks", "1500", "--l1-units", "4"]
    assert main([*argv, "--task", "door-traversal", "--groups", "all-round"]) == 0
    assert [g["sonars"][0] for g in Perception.load(door).params["groups"]] == [6, 2, 14]
    assert main([*argv, "--state-grid", "20x22"]) == 0
    assert Perception.load(door).n_states == 440


@pytest.mark.parametrize(
    "bad",
    [
        ["--disturb", "1.5"],
        ["--l1-units", "1"],
        ["--state-grid", "220"],
        ["--nearest-of", "2"],
        ["--max-range", "0.1"],
        ["--max-range", "5"],
    ],
)
def test_fit_command_refuses_bad_options(tmp_path: Path, bad: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["perception", "fit", "--out", str(tmp_path / "m.msgpack"), *bad])
    assert exc.value.code == 2


def test_fit_command_gathers_its_scans_in_the_map_it_is_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:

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
    out = tmp_path / "m.msgpack"
    assert main(["perception", "fit", "--out", str(out), "--ticks", "1500", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_the_gate_names_a_model_over_the_nearest_echoes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    near = tmp_path / "near.msgpack"
    argv = ["perception", "fit", "--out", str(near), "--ticks", "1500", "--l1-units", "4"]
    assert main([*argv, "--nearest-of", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["nearest_of"] == 3
    assert main(["perception", "check", "--model", str(near), "--ticks", "300", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["nearest_of"] == 3
    assert main(["perception", "check", "--model", str(near), "--ticks", "300"]) == 0
    assert "(2 layer(s), nearest of 3)" in capsys.readouterr().out
