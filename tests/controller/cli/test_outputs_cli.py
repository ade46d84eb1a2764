"""Output paths and run folders: refused before any work, with one line naming the flag."""

import json
import logging
from pathlib import Path

import matplotlib
import pytest

from controller.cli.learning_bench import collisions_header, run_stats
from controller.cli.learning_bench import test_figures as table_figures
from controller.cli.main import main
from controller.policy.file import CHECKPOINT, POLICY, load_policy
from sim.plot import PLOT_FORMATS

matplotlib.use("Agg")
import matplotlib.pyplot as plt

# One tick of robot time: the shortest run train and evaluate take.
TICK_MIN = "0.005"


def _train(out: Path, *extra: str) -> int:
    return main(["train", "--out", str(out), "--max-minutes", TICK_MIN, "--quiet", *extra])


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if ": error: " in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_train_refuses_a_folder_holding_a_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert _train(run) == 0
    before = (run / POLICY).read_bytes()
    capsys.readouterr()
    assert _train(run) == 2
    line = _one_error_line(capsys)
    assert "already holds a run" in line and CHECKPOINT in line and "--force" in line
    assert (run / POLICY).read_bytes() == before
    # A checkpoint alone is a run too (a run killed before its end).
    (run / POLICY).unlink()
    assert _train(run) == 2
    assert CHECKPOINT in _one_error_line(capsys)


def test_train_resumes_its_own_folder_and_force_replaces_a_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert _train(run, "--seed", "3") == 0
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert main(["train", "--resume", str(run), "--out", str(run), "--quiet"]) == 0
    assert _train(run, "--seed", "4", "--force") == 0
    assert load_policy(run / POLICY).provenance["seed"] == 4
    assert load_policy(run / CHECKPOINT).provenance["seed"] == 4


def test_train_refuses_an_out_that_is_a_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    in_the_way = tmp_path / "file"
    in_the_way.write_text("")
    assert _train(in_the_way) == 2
    assert "--out" in (line := _one_error_line(capsys)) and "is a file" in line
    assert _train(in_the_way / "run") == 2
    assert "is a file, not a folder" in _one_error_line(capsys)


def test_train_removes_the_temp_files_a_kill_left(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    run = tmp_path / "run"
    assert _train(run) == 0
    left = [run / f".{CHECKPOINT}.k1ll3d.tmp", run / f".{POLICY}.x9.tmp"]
    for tmp in left:
        tmp.write_bytes(b"half a file")
    unrelated = run / "notes.tmp"
    unrelated.write_text("mine")
    with caplog.at_level(logging.INFO, logger="controller.cli"):
        assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert not any(tmp.exists() for tmp in left) and unrelated.exists()
    assert all(f"removed {tmp}" in caplog.text for tmp in left), caplog.text
    # A --force run clears them too.
    left[0].write_bytes(b"half a file")
    assert _train(run, "--force") == 0
    assert not left[0].exists()


def test_train_refuses_empty_actions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _train(tmp_path / "run", "--actions=") == 2
    line = _one_error_line(capsys)
    assert "--actions= is empty" in line
    assert not (tmp_path / "run").exists()


def test_bench_learning_refuses_empty_actions_and_bad_outputs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bench = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--quiet"]
    assert main([*bench, "--actions="]) == 2
    assert "--actions= is empty" in _one_error_line(capsys)
    in_the_way = tmp_path / "file"
    in_the_way.write_text("")
    for flag in ("--json", "--markdown", "--plot"):
        assert main([*bench, flag, str(in_the_way / "out.png")]) == 2
        line = _one_error_line(capsys)
        assert flag in line and "is a file, not a folder" in line
        assert main([*bench, flag, str(tmp_path)]) == 2
        assert "is a folder" in _one_error_line(capsys)
    assert main([*bench, "--plot", str(tmp_path / "curves.xyz")]) == 2
    line = _one_error_line(capsys)
    assert "--plot" in line and ".png" in line


def test_bench_learning_writes_its_outputs_in_folders_it_makes(tmp_path: Path) -> None:
    out = tmp_path / "new" / "folder"
    argv = ["bench", "learning", "--seeds", "1", "--methods", "rlga", "--quiet"]
    argv += ["--max-minutes", TICK_MIN, "--redrives", "0"]
    argv += ["--json", str(out / "r.json"), "--markdown", str(out / "r.md")]
    assert main([*argv, "--plot", str(out / "curves.png")]) == 0
    result = json.loads((out / "r.json").read_text())
    assert result["seeds"] == 1
    # Each run says how often a solution changed an earlier solution's pin.
    assert [type(r["repins"]) for r in result["runs"]["rlga"]] == [int]
    assert (out / "curves.png").stat().st_size > 0 and (out / "r.md").exists()


def test_door_tables_count_the_runs_touching_the_frame() -> None:
    drive = {"fraction_ok": 0.9, "collisions": 3, "frame_contacts": 2}
    runs = [
        {
            "converged": True,
            "learning_time_s": 60.0,
            "wall_s": 1.0,
            "generations": 1,
            "test": dict(drive, collisions=c, frame_contacts=f),
        }
        for c, f in ((3, 2), (4, 0), (0, 0))
    ]
    st = run_stats(runs)
    assert (st["test_runs_with_collision"], st["test_runs_touching_frame"]) == (2, 1)
    assert table_figures(st, "door-traversal")["collisions"] == "7 (2; 1)"
    assert table_figures(st, "wall-following")["collisions"] == "7 (2)"
    assert "frame" in collisions_header("door-traversal")
    # Drives stored before frame contacts were counted say nothing of the frame.
    for r in runs:
        del r["test"]["frame_contacts"]
    old = run_stats(runs)
    assert old["test_runs_touching_frame"] is None
    assert table_figures(old, "door-traversal")["collisions"] == "7 (2)"


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("policy") / "run"
    assert _train(run) == 0
    return run / POLICY


def test_evaluate_refuses_a_plot_it_cannot_draw_before_the_drive(
    policy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Half an hour of robot time to drive: the refusal comes before it.
    evaluate = ["evaluate", "--policy", str(policy), "--minutes", "30"]
    assert main([*evaluate, "--plot", str(tmp_path / "run.xyz")]) == 2
    line = _one_error_line(capsys)
    assert "--plot" in line and "run.xyz" in line and ".png" in line and ".svg" in line
    assert main([*evaluate, "--plot", str(tmp_path / "run")]) == 2
    assert "without an extension" in _one_error_line(capsys)
    assert main([*evaluate, "--plot", str(tmp_path)]) == 2
    assert "is a folder" in _one_error_line(capsys)


def test_evaluate_draws_a_plot_it_accepts(
    policy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plot = tmp_path / "figures" / "run.SVG"
    assert (
        main(["evaluate", "--policy", str(policy), "--minutes", TICK_MIN, "--plot", str(plot)]) == 0
    )
    assert plot.read_text().lstrip().startswith("<?xml")
    assert "1 ticks" in capsys.readouterr().out


def test_the_plot_formats_are_ones_matplotlib_writes() -> None:
    fig = plt.figure()
    try:
        assert set(PLOT_FORMATS) <= set(fig.canvas.get_supported_filetypes())
    finally:
        plt.close(fig)


def test_resume_takes_the_run_from_its_checkpoint_and_refuses_a_contradiction(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "ttd"
    assert _train(run, "--method", "ttd", "--map", "training-joined") == 0
    # The README's own form: --resume alone, for a run of another method and map.
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--quiet", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "ttd"
    assert load_policy(run / CHECKPOINT).provenance["map"] == "training-joined"
    for flag, value in (
        ("--method", "rlga"),
        ("--task", "door-traversal"),
        ("--map", "training"),
    ):
        assert main(["train", "--resume", str(run), flag, value, "--quiet"]) == 2
        line = _one_error_line(capsys)
        assert flag in line and "leave" in line
    # Repeating what the checkpoint holds is no contradiction.
    assert main(["train", "--resume", str(run), "--method", "ttd", "--quiet"]) == 0


@pytest.mark.parametrize(
    "argv",
    [
        ["perception", "fit", "--ticks", "100000"],
        ["run", "--driver", "sim", "--fast", "--ticks", "100000", "--policy", "missing.msgpack"],
    ],
)
def test_an_output_under_a_file_is_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    in_the_way = tmp_path / "file"
    in_the_way.write_text("")
    flag = "--out" if argv[0] == "perception" else "--record"
    assert main([*argv, flag, str(in_the_way / "out")]) == 2
    line = _one_error_line(capsys)
    assert flag in line and "is a file, not a folder" in line
