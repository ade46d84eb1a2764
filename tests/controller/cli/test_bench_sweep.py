"""``bench sweep`` and what it shares with ``bench learning``: the grid's names and values,
the runs' fingerprints, runs kept in ``--out`` and a bench that continues where it was
interrupted, and Ray left out of every command that does not ask for it."""

from __future__ import annotations

import dataclasses
import io
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import controller
import drivers
import sim
from controller.cli.bench_progress import BenchProgress
from controller.cli.bench_runs import (
    RunSpec,
    WorkerCodeError,
    code_digest,
    failed_record,
    map_digest,
    run_one,
)
from controller.cli.main import main
from controller.cli.settings_grid import GridError, grid_cells, parse_grid
from controller.learning.api import LearnerSettings, SettingsError, default_settings
from controller.perception.model import default_perception
from sim.maps import load_map

# Runs of about a second: seed 4 learns within 13 robot-minutes, seed 5 reaches the cap.
SHORT = ["--seeds", "2", "--first-seed", "4", "--max-minutes", "30", "--redrives", "1"]


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if ": error: " in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_grid_values_take_their_settings_types() -> None:
    assert parse_grid("k_back=5,10,20").values == (5, 10, 20)
    assert parse_grid("ga.mutation_temperature=1,3").values == (1.0, 3.0)
    assert parse_grid("progress_m=none,0.5").values == (None, 0.5)
    assert parse_grid("use_ga=on,false").values == (True, False)
    assert parse_grid("actions_deg_s=-40/0/40").values == ((-40.0, 0.0, 40.0),)
    axes = [parse_grid("k_back=5,20"), parse_grid("use_markov=true,false")]
    cells = grid_cells(default_settings("wall-following"), axes)
    assert [names for names, _ in cells] == [
        (("k_back", "5"), ("use_markov", "true")),
        (("k_back", "5"), ("use_markov", "false")),
        (("k_back", "20"), ("use_markov", "true")),
        (("k_back", "20"), ("use_markov", "false")),
    ]
    last = cells[-1][1]
    assert last.cycle.k_back == 20 and not last.use_markov
    # The other settings are the base's: the task's defaults.
    assert last.cycle.extend_pins and last.ga == LearnerSettings().ga


@pytest.mark.parametrize(
    ("grid", "says"),
    [
        ("k_bak=5,10", "not a learner setting"),
        ("k_back=5,ten", "expected a whole number"),
        ("k_back=-1", "0 or more"),
        ("mutation_temperature=1,inf", "finite"),
        ("use_ga=maybe", "true or false"),
        ("band_m=0.3", "2 numbers"),
        ("actions_deg_s=40/0", "strictly increasing"),
        ("progress_m=0", "above 0"),
        ("contact_margin_m=0.5", "0 to 0.2 m"),
        ("near_miss_m=0.3", "nearest echo a sonar reads"),
        ("near_miss_m=1.5", "at most 1 m"),
        ("max_robot_s=60", "--max-minutes"),
        ("k_back=5,5", "twice"),
        ("k_back=5,", "empty"),
        ("k_back", "NAME=V1,V2"),
    ],
)
def test_a_bad_grid_is_one_line_before_any_run(
    grid: str, says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SettingsError, match=says):
        parse_grid(grid)
    out = tmp_path / "runs"
    assert main(["bench", "sweep", "--grid", grid, "--out", str(out), "--quiet"]) == 2
    assert says in _one_error_line(capsys)
    assert not out.exists()


def test_a_setting_in_two_grids_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "sweep", "--grid", "k_back=5", "--grid", "cycle.k_back=10", "--quiet"]
    assert main(argv) == 2
    assert "more than one --grid" in _one_error_line(capsys)
    assert issubclass(GridError, SettingsError)


def _spec(**change: object) -> RunSpec:
    base = RunSpec(
        task="wall-following",
        method="rlga",
        seed=3,
        max_minutes=30.0,
        redrives=1,
        settings=default_settings("wall-following"),
        train_map=None,
        perception_params=None,
        map_digest=map_digest(load_map("training")),
        perception_hash="d09cc3f88e3ba626",
    )
    return dataclasses.replace(base, **change)  # type: ignore[arg-type]


def test_a_runs_fingerprint_is_every_input_it_depends_on(tmp_path: Path) -> None:
    same = _spec().fingerprint
    assert _spec().fingerprint == same
    # A map file of the built-in map's content, under another name: the same run.
    copy = tmp_path / "mine.json"
    copy.write_text(json.dumps(dict(load_map("training").to_dict(), name="mine")))
    mine = load_map(str(copy))
    assert _spec(train_map=mine, map_digest=map_digest(mine)).fingerprint == same
    # The cell's names are labels, not inputs.
    assert _spec(cell=(("k_back", "10"),)).fingerprint == same
    settings = default_settings("wall-following")
    others = [
        _spec(seed=4),
        _spec(method="ttd"),
        _spec(task="door-traversal"),
        _spec(max_minutes=31.0),
        _spec(redrives=0),
        _spec(map_digest=map_digest(load_map("room"))),
        _spec(perception_hash="0" * 16),
        _spec(wall_search=False),
        _spec(settings=dataclasses.replace(settings, use_markov=False)),
        _spec(
            settings=dataclasses.replace(
                settings, ga=dataclasses.replace(settings.ga, tournament=3)
            )
        ),
    ]
    prints = {s.fingerprint for s in others}
    assert len(prints) == len(others) and same not in prints


def test_a_run_carries_its_maps_and_model_and_reads_no_file_of_the_bench(
    tmp_path: Path,
) -> None:
    # As on another machine of a Ray cluster: the files the bench read are gone, and the
    # run learns, and drives its room, from what the spec carries.
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(dict(load_map("room").to_dict(), name="mine")))
    mine = load_map(str(path))
    path.unlink()
    model = default_perception()
    spec = _spec(
        seed=1,  # converges in `room` within 21 robot-minutes, its window's corner wait included
        redrives=0,
        train_map=mine,
        perception_params=model.params,
        perception_hash=model.content_hash,
        map_digest=map_digest(mine),
        rooms=("mine",),
        room_digests=(map_digest(mine),),
        room_maps=(mine,),
        code=code_digest(),
    )
    record = run_one(spec)
    assert record["converged"] and record["rooms"]["mine"]["alone"]["map"] == "mine"
    assert record["rooms"]["mine"]["guarded"]["ticks"] == 2000


def test_a_worker_running_other_code_refuses_the_run() -> None:
    with pytest.raises(WorkerCodeError, match="install the same version on every machine"):
        run_one(_spec(code="0" * 32))


def test_a_runs_fingerprint_counts_the_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A copy of the packages with one module changed by a byte: the same run is a new one.
    tree = tmp_path / "tree"
    for package in (controller, drivers, sim):
        root = Path(next(iter(package.__path__)))
        shutil.copytree(root, tree / root.name, ignore=shutil.ignore_patterns("__pycache__"))
    probe = (
        "import sys; sys.path.insert(0, sys.argv[1]); "
        "from controller.cli.bench_runs import code_digest; print(code_digest())"
    )
    digest = subprocess.run(
        [sys.executable, "-c", probe, str(tree)], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert digest == code_digest()
    (tree / "controller" / "tasks.py").write_text(
        (tree / "controller" / "tasks.py").read_text() + "\n"
    )
    changed = subprocess.run(
        [sys.executable, "-c", probe, str(tree)], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert changed != digest


def test_a_sweep_writes_a_row_per_cell_and_shares_runs_with_bench_learning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = tmp_path / "runs"
    learning = tmp_path / "learning.json"
    argv = ["bench", "learning", "--methods", "rlga", *SHORT, "--workers", "2"]
    assert main([*argv, "--out", str(runs), "--json", str(learning)]) == 0
    assert len(list(runs.glob("*.json"))) == 2
    capsys.readouterr()
    out = tmp_path / "sweep"
    argv = ["bench", "sweep", "--grid", "k_back=10,20", *SHORT, "--workers", "2"]
    argv += ["--out", str(runs), "--json", str(out / "s.json"), "--markdown", str(out / "s.md")]
    assert main([*argv, "--plot", str(out / "s.png")]) == 0
    # k_back=10 is the default: its two runs are bench learning's, taken from --out.
    err = capsys.readouterr().err
    assert "2 of 4 runs already in" in err and err.count("] k_back=20 rlga seed ") == 2, err
    assert "] k_back=10" not in err
    result = json.loads((out / "s.json").read_text())
    assert [(c["settings"], c["method"], c["runs"]) for c in result["cells"]] == [
        ({"k_back": 10}, "rlga", 2),
        ({"k_back": 20}, "rlga", 2),
    ]
    assert result["grid"] == [{"name": "k_back", "setting": "cycle.k_back", "values": [10, 20]}]
    default_runs = [r for r in result["runs"] if r["settings"] == {"k_back": 10}]
    assert [
        {k: v for k, v in r.items() if k not in ("settings", "method")} for r in default_runs
    ] == (json.loads(learning.read_text())["runs"]["rlga"])
    assert result["stored_runs"] == 2 and result["ran_runs"] == 2
    table = (out / "s.md").read_text()
    assert "| k_back | method | runs | converged | mean learning time ± s.e." in table
    assert table.count("| rlga | 2 |") == 2
    assert (out / "s.png").stat().st_size > 0
    assert len(list(runs.glob("*.json"))) == 4


def _interruptible() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_an_interrupted_bench_runs_only_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = tmp_path / "runs"
    argv = ["bench", "learning", "--methods", "rlga", "--seeds", "5", "--first-seed", "0"]
    argv += ["--max-minutes", "30", "--redrives", "1", "--workers", "1", "--out", str(runs)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller.cli.main", *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        # A suite started in the background of a shell inherits SIGINT ignored, and Python
        # then keeps it ignored: give the bench the default, as a terminal's Ctrl-C has it.
        preexec_fn=_interruptible,
    )
    try:
        deadline = time.monotonic() + 120.0
        while len(list(runs.glob("*.json"))) < 2 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()[1]
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    kept = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in runs.glob("*.json")}
    assert 2 <= len(kept) < 5 and f"{len(kept)} runs kept in {runs}" in err, err
    assert not list(runs.glob(".*.tmp"))
    capsys.readouterr()
    assert main([*argv, "--quiet", "--json", str(tmp_path / "r.json")]) == 0
    # The runs kept were not run again, nor written again; the others were run once.
    after = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in runs.glob("*.json")}
    assert len(after) == 5 and all(after[name] == kept[name] for name in kept)
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["stored_runs"] == len(kept) and result["ran_runs"] == 5 - len(kept)
    assert [r["seed"] for r in result["runs"]["rlga"]] == [0, 1, 2, 3, 4]


def test_run_leaves_ray_unloaded() -> None:
    code = (
        "import sys\n"
        "from controller.cli.main import build_parser\n"
        "build_parser()\n"
        "import controller.cli.commands.run\n"
        "loaded = sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.'))\n"
        "assert not loaded and 'controller.cli.ray_pool' not in sys.modules, loaded\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_ray_asked_without_ray_installed_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # As on a machine without Ray: its import fails.
    monkeypatch.setitem(sys.modules, "ray", None)
    monkeypatch.delitem(sys.modules, "controller.cli.ray_pool", raising=False)
    # What the bench sets before Ray's import, put back after the test.
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    argv = ["bench", "learning", "--methods", "rlga", "--seeds", "1", "--quiet", "--ray"]
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert "--ray needs Ray" in line and "pip install 'nomad-learn[sweep]'" in line


def test_progress_says_runs_done_running_failed_and_time_left() -> None:
    stream = io.StringIO()
    progress = BenchProgress(total=4, stored=1, slots=2, quiet=False, stream=stream)
    done = dict(failed_record(_spec(), ""), failed=False, wall_s=1.0)
    progress.finished(_spec(), done)
    progress.finished(_spec(seed=4), failed_record(_spec(seed=4), "WorkerCrashedError: gone"))
    progress.close()
    first, second = stream.getvalue().splitlines()
    assert first.startswith("[2/4] rlga seed 3: not converged (1.0 s); running 2, failed 0, about")
    assert second.startswith("[3/4] rlga seed 4: failed (WorkerCrashedError: gone); running 1, ")
    assert "failed 1, about" in second and second.endswith(" left")
