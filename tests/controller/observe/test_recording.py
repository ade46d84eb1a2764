"""``--mcap``: a run's channels recorded, read back with the ``mcap`` reader library."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controller.cli.main import main
from controller.observe import topics
from controller.observe.session import SIGTERM_EXIT, ObserveSession
from controller.policy.file import load_policy
from controller.runtime.evaluation import evaluate_policy
from sim.maps import load_map

from ..fakes import perception_model, turning_policy
from .reading import read_recording

NOMAD_LEARN = [sys.executable, "-m", "controller.cli.main"]
TICK_NS = 300_000_000


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A wall-following policy that drives straight on (it meets walls: back-offs)."""
    path = tmp_path_factory.mktemp("policy") / "straight.policy"
    path.write_bytes(turning_policy(perception_model(), 0.0))
    return path


def _heading(q: object) -> float:
    return 2.0 * math.atan2(q.z, q.w)  # type: ignore[attr-defined]


def test_200_twin_ticks_read_back_one_message_a_tick_a_channel(
    policy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.mcap"
    # One robot-minute: 200 ticks.
    assert main(["evaluate", "--policy", str(policy), "--minutes", "1", "--mcap", str(out)]) == 0
    capsys.readouterr()
    rec = read_recording(out)
    assert rec.complete
    expected = topics.published(ground_truth=True)
    assert {c.topic for c in rec.channels.values()} == {t.topic for t in expected}
    for t in expected:
        assert rec.schema_of(t.topic) == t.schema
        times = [m.log_time for m in rec.messages[t.topic]]
        assert len(times) == 200, t.topic
        assert times == [k * TICK_NS for k in range(200)], t.topic  # robot time, 300 ms a tick

    # The poses are the run's: the same drive again, its pose after each tick, which is
    # the pose the next tick observes.
    pf = load_policy(policy)
    after: list[tuple[float, float, float]] = []
    evaluate_policy(pf, load_map("test"), minutes=1.0, seed=0, record=after)
    x0, y0, h0 = load_map("test").starts[0]
    observed = [(x0, y0, math.radians(h0)), *after[:-1]]
    poses = rec.decoded(topics.POSE.topic)
    assert len(poses) == len(observed)
    for msg, (x, y, h) in zip(poses, observed, strict=True):
        assert msg.frame_id == topics.MAP_FRAME
        assert msg.pose.position.x == pytest.approx(x, abs=1e-9)
        assert msg.pose.position.y == pytest.approx(y, abs=1e-9)
        assert math.remainder(_heading(msg.pose.orientation) - h, math.tau) == pytest.approx(
            0.0, abs=1e-9
        )
    tf = rec.decoded(topics.TF.topic)
    assert tf[57].child_frame_id == topics.BASE_FRAME
    assert tf[57].translation.x == pytest.approx(observed[57][0], abs=1e-9)

    # The brain's tick and the score, as JSON: a straight-on policy meets a wall, the
    # bumper stops it and it is backed away, and the failure streak and clean run show it.
    ticks = rec.decoded(topics.TICK.topic)
    assert [t["tick"] for t in ticks] == list(range(200))
    assert any(t["bumpers_closed"] for t in ticks) and any(t["back_off"] for t in ticks)
    assert all(t["right_wall_m"] is not None for t in ticks)  # wall following
    assert any(t["reward"] == -1.0 for t in ticks) and max(t["streak"] for t in ticks) >= 1
    progress = rec.decoded(topics.PROGRESS.topic)
    assert all(p["learning"] is False for p in progress)
    assert progress[-1]["failures"] >= 1
    sonar = rec.decoded(topics.SONAR.topic)
    assert len(sonar[0].ranges) == 16 and sonar[0].frame_id == topics.BASE_FRAME
    assert len(rec.decoded(topics.MAP.topic)[0].entities[0].lines[0].points) == 2 * len(
        load_map("test").walls
    )


def test_train_records_the_learners_progress(tmp_path: Path) -> None:
    out = tmp_path / "train.mcap"
    argv = ["train", "--out", str(tmp_path / "run"), "--max-minutes", "0.5", "--quiet"]
    assert main([*argv, "--mcap", str(out)]) == 0
    rec = read_recording(out)
    assert rec.complete
    progress = rec.decoded(topics.PROGRESS.topic)
    assert len(progress) >= 100 and all(p["learning"] for p in progress)
    assert progress[-1]["robot_time_s"] == pytest.approx(30.0, abs=0.31)
    assert {"population", "local_problems", "solved_problems", "clean_run"} <= set(progress[-1])
    stages = {t["stage"] for t in rec.decoded(topics.TICK.topic)}
    assert stages & {"greedy", "explore"}


def test_an_exception_inside_the_session_still_finishes_the_file(
    policy: Path, tmp_path: Path
) -> None:
    out = tmp_path / "crash.mcap"
    spec = load_map("test")
    pf = load_policy(policy)
    with (
        pytest.raises(RuntimeError, match="boom"),
        ObserveSession(spec, pf.task, mcap=out, robot_time=True, ground_truth=True) as session,
    ):
        evaluate_policy(pf, spec, minutes=0.1, watchers=[session.watch])
        raise RuntimeError("boom")
    rec = read_recording(out)
    assert rec.complete and len(rec.messages[topics.POSE.topic]) == 20


def _started(proc: subprocess.Popen[str], path: Path, at_least: int) -> None:
    """Wait until the run's recording holds ``at_least`` bytes (at most 60 s)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and path.stat().st_size >= at_least:
            return
        time.sleep(0.05)
    raise AssertionError(f"no recording of {at_least} bytes at {path} (exit {proc.poll()})")


def _evaluate(policy: Path, out: Path) -> subprocess.Popen[str]:
    # Far more robot time than the test waits for: it ends by a signal.
    argv = ["evaluate", "--policy", str(policy), "--minutes", "100000", "--mcap", str(out)]
    return subprocess.Popen(
        [*NOMAD_LEARN, *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def test_sigterm_finishes_the_recording(policy: Path, tmp_path: Path) -> None:
    out = tmp_path / "term.mcap"
    proc = _evaluate(policy, out)
    _started(proc, out, 200_000)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == SIGTERM_EXIT, err
    assert "Traceback" not in err
    rec = read_recording(out)
    assert rec.complete
    counts = [len(rec.messages[t.topic]) for t in topics.published(ground_truth=True)]
    # Every channel, every tick, to the end (the signal may land between two channels).
    assert min(counts) > 100 and max(counts) - min(counts) <= 1


def test_sigint_on_run_finishes_the_recording(policy: Path, tmp_path: Path) -> None:
    out = tmp_path / "int.mcap"
    argv = ["run", "--driver", "sim", "--fast", "--policy", str(policy), "--mcap", str(out)]
    proc = subprocess.Popen(
        [*NOMAD_LEARN, *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    _started(proc, out, 200_000)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    rec = read_recording(out)
    assert rec.complete and len(rec.messages[topics.TICK.topic]) > 100


def test_kill_9_leaves_a_file_readable_up_to_its_last_chunk(policy: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    proc = _evaluate(policy, out)
    _started(proc, out, 200_000)
    proc.kill()
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(out)
    assert not rec.complete  # no summary, no footer: the process had no time to write them
    ticks = rec.decoded(topics.TICK.topic)
    assert len(ticks) > 100
    assert [t["tick"] for t in ticks] == list(range(len(ticks)))  # no gap up to the cut
    for t in topics.published(ground_truth=True):
        # The cut falls inside one tick's messages at most.
        assert abs(len(rec.messages[t.topic]) - len(ticks)) <= 1, t.topic
