"""``bench learning --ray`` on real Ray clusters of this machine (127.0.0.1 only, 2 CPUs):
the same figures as the local pool, a killed worker's run retried, a run that fails twice
a row of the table.

Every Ray here runs in a process of its own (the bench's, or ``ray start --head``), so
that this test process never loads Ray and each cluster ends with its process.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.cli.main import main

from .worker_kills import assert_one_failed_row, kill_twice, start_bench

pytest.importorskip("ray")

# Short runs: seeds 29 and 31 learn within 6 and 7 robot-minutes (so test drives and
# re-drives count), seed 30 reaches the 30-minute cap; about a second each.
BENCH = ["bench", "learning", "--seeds", "3", "--first-seed", "29", "--max-minutes", "30"]
BENCH += ["--map", "training", "--redrives", "1", "--workers", "2", "--quiet"]
# The Ray processes listen on loopback only and send no usage statistics.
RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
# The title of a Ray worker while it runs a bench's run.
RUN_TITLE = b"ray::run_one"


def _figures(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each method's figures without the mean wall time."""
    return {
        m: {k: v for k, v in st.items() if k != "mean_wall_s"}
        for m, st in result["methods"].items()
    }


def _runs(result: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """The JSON's runs without their wall times, the one figure that may differ."""
    return {
        m: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]
        for m, rs in result["runs"].items()
    }


@pytest.fixture(scope="module")
def local_result(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """rlga and ttd, seeds 29-31, in the local pool."""
    out = tmp_path_factory.mktemp("local") / "local.json"
    assert main([*BENCH, "--methods", "rlga,ttd", "--json", str(out)]) == 0
    result: dict[str, Any] = json.loads(out.read_text())
    assert [r["converged"] for r in result["runs"]["rlga"]] == [True, False, True]
    assert result["runs"]["rlga"][0]["test"] is not None
    return result


def _bench(*extra: str) -> subprocess.Popen[str]:
    return start_bench([*BENCH, *extra], RAY_ENV)


def _descendants(root: int) -> list[int]:
    """Every process below ``root``, from /proc."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _running_run(root: int, skip: set[int], proc: subprocess.Popen[str]) -> int:
    """The pid of a Ray worker below ``root`` running a run, not one of ``skip``."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and proc.poll() is None:
        for pid in _descendants(root):
            try:
                title = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if title.startswith(RUN_TITLE) and pid not in skip:
                return pid
        time.sleep(0.01)
    raise AssertionError("no Ray worker ran a run")


@pytest.fixture(autouse=True)
def ray_token(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A token the head and the benches that join it share, as a cluster's machines do under
    Ray's token authentication: written before the head starts (a head that makes its own
    in ~/.ray may not have written it when a bench joins), and the test's own, not the
    user's ~/.ray."""
    token = tmp_path / "ray-auth-token"
    token.write_text(secrets.token_hex(32))
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))


@pytest.fixture
def ray_head(loopback_port: int, tmp_path: Path) -> Iterator[str]:
    """A Ray head on 127.0.0.1 with 2 CPUs, as ``ray start --head`` starts one on a
    cluster's first machine; stopped (with everything it started) at the end."""
    ray = Path(sys.executable).with_name("ray")
    head = subprocess.Popen(
        [
            *(str(ray), "start", "--head", "--port", str(loopback_port), "--num-cpus", "2"),
            *("--include-dashboard=false", "--disable-usage-stats"),
            *("--node-ip-address", "127.0.0.1", "--block"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "head.log").open("w"),
        env={**os.environ, **RAY_ENV},
    )
    try:
        yield f"127.0.0.1:{loopback_port}"
    finally:
        # `ray start --block` stops the cluster's processes when it is terminated; `ray
        # stop` would stop every Ray of this machine, other users' too.
        head.send_signal(signal.SIGTERM)
        head.wait(timeout=60)


def test_ray_cluster_gives_the_local_pools_runs(
    local_result: dict[str, Any], ray_head: str, tmp_path: Path
) -> None:
    out = tmp_path / "ray.json"
    proc = _bench("--methods", "rlga,ttd", "--ray", ray_head, "--json", str(out))
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    result = json.loads(out.read_text())
    assert result["pool"] == f"Ray at {ray_head}, 2 CPUs"
    assert _runs(result) == _runs(local_result)
    assert _figures(result) == _figures(local_result)


def test_a_killed_worker_has_its_run_retried(local_result: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "ray.json"
    proc = _bench("--methods", "rlga", "--ray", "--json", str(out))
    try:
        victim = _running_run(proc.pid, set(), proc)
        os.kill(victim, signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    result = json.loads(out.read_text())
    assert result["pool"] == "a local Ray, 2 CPUs" and result["failed_runs"] == 0
    assert _runs(result)["rlga"] == _runs(local_result)["rlga"]


def test_a_run_whose_worker_dies_twice_is_a_failed_row(tmp_path: Path) -> None:
    out, md = tmp_path / "ray.json", tmp_path / "ray.md"
    argv = ["--methods", "rlga", "--seeds", "1", "--workers", "1", "--ray"]
    proc = _bench(*argv, "--json", str(out), "--markdown", str(md))
    err = kill_twice(proc, lambda skip: _running_run(proc.pid, skip, proc))
    # The table is written, and the exit code says a run failed.
    assert_one_failed_row(proc, err, out, md, "Worker")
