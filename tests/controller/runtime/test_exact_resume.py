"""A learning run stopped or killed anywhere and resumed ends exactly as the run never
stopped: same convergence, learning time, ticks, generations, policy table."""

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.cli.main import main
from controller.learning.base import LearnerBase
from controller.policy.file import (
    CHECKPOINT,
    POLICY,
    PolicyFile,
    PolicyFileError,
    load_policy,
    policy_to_bytes,
    save_policy,
)
from controller.runtime.training import RunResult, run_learning, twin_noise
from sim.driver import SimDriver
from sim.maps import load_map

TASK = "wall-following"
# rlga seed 1 converges at 17.3 robot-minutes (5,470 ticks); ttd is capped short of its
# convergence, so that its runs take a fraction of a second.
RUNS = {"rlga": (1, 300.0), "ttd": (2, 15.0)}


@dataclasses.dataclass
class Trace:
    """An uninterrupted run, and what its learner was doing after each of the loop's ticks."""

    result: RunResult
    policy: PolicyFile
    ticks: list[tuple[str, int, int, int]]  # stage, generation, chromosome, episode ticks


def _observe(learner: LearnerBase) -> tuple[str, int, int, int]:
    return (
        learner.stage,
        learner.generation,
        int(getattr(learner, "chrom_index", 0)),
        len(learner.ep_actions),
    )


def _trace(method: str) -> Trace:
    seed, cap = RUNS[method]
    seen: list[tuple[str, int, int, int]] = []
    result = run_learning(
        TASK,
        method,
        seed,
        max_minutes=cap,
        progress=lambda learner: seen.append(_observe(learner)),
        progress_every_s=0.0,  # every tick
        keep_policy=True,
    )
    assert result.policy_file is not None
    return Trace(result, result.policy_file, seen)


@pytest.fixture(scope="module")
def traces() -> dict[str, Trace]:
    return {method: _trace(method) for method in RUNS}


def _kill_points(method: str, trace: Trace) -> dict[str, int]:
    """Loop ticks to stop at: a stage boundary, the middle of a generation (or of a
    trial), and a tick late in the run."""
    ticks = trace.ticks
    boundary = next(k for k in range(1, len(ticks)) if ticks[k][0] != ticks[k - 1][0] and k > 50)
    if method == "rlga":
        # A chromosome past the first of its generation, halfway through its episode.
        middle = next(
            k
            for k, (stage, _g, chrom, ep) in enumerate(ticks)
            if stage == "explore" and chrom >= 1 and ep >= 20
        )
    else:
        middle = next(
            k for k, (stage, *_rest) in enumerate(ticks) if stage == "trial" and k > boundary + 30
        )
    return {"stage boundary": boundary + 1, "mid-generation": middle + 1, "late": len(ticks) - 40}


def _same_policy(a: PolicyFile, b: PolicyFile) -> bool:
    # Only the time the file was made may differ.
    def norm(pf: PolicyFile) -> bytes:
        return policy_to_bytes(
            dataclasses.replace(pf, provenance={**pf.provenance, "created": ""}, run_state=None)
        )

    return norm(a) == norm(b)


def _summary(r: RunResult) -> tuple[Any, ...]:
    return (r.converged, r.learning_time_s, r.ticks, r.robot_time_s, r.generations, r.failures)


@pytest.mark.parametrize("method", sorted(RUNS))
def test_a_run_stopped_anywhere_resumes_exactly(
    method: str, traces: dict[str, Trace], tmp_path: Path
) -> None:
    trace = traces[method]
    seed, cap = RUNS[method]
    if method == "rlga":
        assert trace.result.converged  # the comparison covers the learning time too
    for name, tick in _kill_points(method, trace).items():
        out = tmp_path / name.replace(" ", "-")
        stopped = run_learning(
            TASK, method, seed, max_minutes=cap, out_dir=out, stop_after_ticks=tick
        )
        checkpoint = load_policy(out / CHECKPOINT)
        assert checkpoint.run_state is not None
        # The run was stopped at the tick asked for (or a tick or two later, after a contact).
        held = checkpoint.run_state["tick"]["stats"]["ticks"]
        assert tick <= held <= tick + 3, name
        if name == "stage boundary":
            # The tick whose decision began a stage: the new one, its first move to come.
            assert held == tick and trace.ticks[held - 1][0] != trace.ticks[held - 2][0]
        assert checkpoint.run_state["learner"]["stage"] == trace.ticks[held - 1][0], name
        assert stopped.ticks < trace.result.ticks
        resumed = run_learning(
            TASK, method, seed, max_minutes=cap, out_dir=out, resume=checkpoint, keep_policy=True
        )
        assert _summary(resumed) == _summary(trace.result), name
        assert resumed.policy_file is not None
        assert np.array_equal(resumed.policy_file.q, trace.policy.q), name
        assert _same_policy(resumed.policy_file, trace.policy), name
        assert _same_policy(load_policy(out / POLICY), trace.policy), name


def test_the_comparison_fails_for_a_resume_in_another_world(
    traces: dict[str, Trace], tmp_path: Path
) -> None:
    # The checkpoint of the mid-generation kill point with its twin replaced by a fresh
    # one placed where the robot was (the learner's state untouched): the resumed run
    # must not pass for the uninterrupted one, or the test above would prove nothing.
    trace = traces["rlga"]
    seed, cap = RUNS["rlga"]
    tick = _kill_points("rlga", trace)["mid-generation"]
    run_learning(TASK, "rlga", seed, max_minutes=cap, out_dir=tmp_path, stop_after_ticks=tick)
    checkpoint = load_policy(tmp_path / CHECKPOINT)
    assert checkpoint.run_state is not None
    pose = checkpoint.run_state["body"]["twin"]["pose"]
    fresh = SimDriver(load_map("training"), rng=twin_noise(seed + 1))
    fresh.twin.place(*pose)
    other = fresh.snapshot()
    assert other is not None
    run_state = {**checkpoint.run_state, "body": other}
    moved = dataclasses.replace(checkpoint, run_state=run_state)
    resumed = run_learning(TASK, "rlga", seed, max_minutes=cap, resume=moved, keep_policy=True)
    assert resumed.policy_file is not None
    assert _summary(resumed) != _summary(trace.result)
    assert not _same_policy(resumed.policy_file, trace.policy)


def test_a_checkpoint_without_the_run_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--max-minutes", "1", "--quiet"]) == 0
    learnt_only = dataclasses.replace(load_policy(run / CHECKPOINT), run_state=None)
    save_policy(run / CHECKPOINT, learnt_only)
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "format 1" in lines[0] and "Traceback" not in err, err
    with pytest.raises(PolicyFileError, match="format 1"):
        run_learning(TASK, "rlga", 0, max_minutes=1, resume=learnt_only)


def test_a_damaged_run_state_is_refused(tmp_path: Path) -> None:
    run_learning(TASK, "rlga", 3, max_minutes=2, out_dir=tmp_path, stop_after_ticks=150)
    checkpoint = load_policy(tmp_path / CHECKPOINT)
    assert checkpoint.run_state is not None
    learner = dict(checkpoint.run_state["learner"])
    learner["ep_states"] = {"dtype": "<i8", "shape": [1], "data": (10**6).to_bytes(8, "little")}
    bad_twin = json.loads(json.dumps(checkpoint.run_state["body"]))
    bad_twin["twin"]["pose"] = [0.0, "x", 0.0]
    for run_state, what in (
        ({**checkpoint.run_state, "learner": learner}, "ep_states"),
        ({**checkpoint.run_state, "body": bad_twin}, "pose"),
        ({**checkpoint.run_state, "tick": {"stats": {}}}, "tick"),
        ({**checkpoint.run_state, "version": 1}, "format 1"),
    ):
        with pytest.raises(PolicyFileError, match=what):
            run_learning(
                TASK,
                "rlga",
                3,
                max_minutes=2,
                resume=dataclasses.replace(checkpoint, run_state=run_state),
            )


def _train(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "controller.cli.main", "train", *args, "--json", "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )


def test_a_run_killed_with_sigkill_resumes_exactly(tmp_path: Path) -> None:
    # A cap of 120 robot-minutes (24,000 ticks, a second or two of drive): long enough to
    # be killed between two checkpoints (ttd seed 101 converges later).
    flags = ["--method", "ttd", "--seed", "101", "--max-minutes", "120"]
    whole = json.loads(_train(*flags, "--out", str(tmp_path / "whole")).stdout)
    assert whole["ticks"] == 24_000 and not whole["converged"]
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "controller.cli.main", "train", *flags, "--out", str(out)]
    proc = subprocess.Popen([*cmd, "--quiet"], stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        ticks = 0
        while ticks == 0 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
            if (out / CHECKPOINT).exists():
                # The first checkpoint is the run's start; wait for one of its periods.
                ticks = load_policy(out / CHECKPOINT).provenance["ticks"]
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / POLICY).exists()
    killed_at = load_policy(out / CHECKPOINT).provenance["ticks"]
    assert 0 < killed_at < whole["ticks"]
    resumed = json.loads(_train("--resume", str(out)).stdout)
    for key in ("converged", "learning_time_s", "ticks", "robot_time_s", "generations"):
        assert resumed[key] == whole[key], key
    a, b = load_policy(tmp_path / "whole" / POLICY), load_policy(out / POLICY)
    assert np.array_equal(a.q, b.q) and _same_policy(a, b)


def _leaves(tree: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(tree, dict):
        return [p for k, v in tree.items() for p in _leaves(v, (*path, k))] or [path]
    if isinstance(tree, list):
        return [p for i, v in enumerate(tree) for p in _leaves(v, (*path, i))] or [path]
    return [path]


def _replaced(tree: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        return {**tree, head: _replaced(tree[head], rest, value)}
    return [_replaced(v, rest, value) if i == head else v for i, v in enumerate(tree)]


@pytest.fixture(scope="module")
def mid_run_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> PolicyFile:
    out = tmp_path_factory.mktemp("mid-run")
    run_learning(TASK, "rlga", 3, max_minutes=2, out_dir=out, stop_after_ticks=150)
    return load_policy(out / CHECKPOINT)


_JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e300, -1e300, 1e15, 7.0, -0.5]),
    st.text(max_size=5),
    st.binary(max_size=16),
    st.lists(st.integers(-5, 5), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_value_of_a_run_state_is_used_or_refused(
    mid_run_checkpoint: PolicyFile, data: st.DataObject
) -> None:
    # A crafted checkpoint (its digest matches): each value of its run state replaced by
    # anything at all is refused with one message, or makes a run that drives on.
    state = mid_run_checkpoint.run_state
    leaf = data.draw(st.sampled_from(_leaves(state)))
    changed = _replaced(state, leaf, data.draw(_JUNK))
    with contextlib.suppress(PolicyFileError):
        run_learning(
            TASK,
            "rlga",
            3,
            max_minutes=2,
            resume=dataclasses.replace(mid_run_checkpoint, run_state=changed),
            stop_after_ticks=20,
        )


def test_resume_alone_keeps_the_runs_settings_and_map_and_refuses_other_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A world in a file, and settings that are not the defaults: a resumed run must take
    # them from its checkpoint, even with the file gone.
    world = tmp_path / "world.json"
    world.write_text(json.dumps({"name": "two", "rooms": ["room", "training"]}))
    flags = ["--window-segment", "300", "--search-ticks", "20", "--all-genes", "--quiet"]
    common = ["train", "--seed", "4", "--map", str(world), *flags]
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert main([*common, "--max-minutes", "6", "--out", str(whole)]) == 0
    assert main([*common, "--max-minutes", "3", "--out", str(part)]) == 0
    world.unlink()
    capsys.readouterr()
    assert main(["train", "--resume", str(part), "--window-segment", "100", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "cycle.window_segment_ticks 300 -> 100" in err and "leave them out" in err
    assert main(["train", "--resume", str(part), "--max-minutes", "6", "--quiet"]) == 0
    a, b = load_policy(whole / CHECKPOINT), load_policy(part / CHECKPOINT)
    assert a.provenance["settings"] == b.provenance["settings"]
    assert a.provenance["map"] == b.provenance["map"] == "two"
    assert a.provenance["ticks"] == b.provenance["ticks"]
    assert np.array_equal(a.q, b.q) and np.array_equal(a.greedy, b.greedy)


def test_paper_settings_read_the_paper_literally_and_a_resume_keeps_its_own(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.learning.api import default_settings, paper_settings

    paper = paper_settings(TASK).cycle
    assert (paper.imprint, paper.extend_pins, paper.adopt_at_progress) == (False, False, False)
    assert paper.progress_m is None and not paper.local_genes and paper.window_segment_ticks == 0
    # Where the paper is silent, the defaults stay.
    assert paper_settings(TASK).ttd == default_settings(TASK).ttd
    out = tmp_path / "p"
    assert (
        main(
            ["train", "--paper", "--seed", "3", "--max-minutes", "2", "--out", str(out), "--quiet"]
        )
        == 0
    )
    kept = load_policy(out / CHECKPOINT).provenance["settings"]["cycle"]
    assert kept["imprint"] is False and kept["local_genes"] is False
    capsys.readouterr()
    assert main(["train", "--resume", str(out), "--paper", "--quiet"]) == 2
    assert "leave --paper out" in capsys.readouterr().err
