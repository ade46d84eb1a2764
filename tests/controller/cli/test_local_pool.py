"""The local pool (``bench learning --workers W``) when a worker process dies in a run:
the run is retried on a new worker, and a run whose worker dies twice is a failed row.

The bench runs in a subprocess; its workers are found through /proc (the children of its
forkserver) and killed with SIGKILL while they run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from controller.cli.main import main

from .worker_kills import assert_one_failed_row, kill_twice, start_bench

# Short runs: seeds 29 and 31 learn within 6 and 7 robot-minutes, seed 30 reaches the
# 30-minute cap.
BENCH = ["bench", "learning", "--seeds", "3", "--first-seed", "29", "--max-minutes", "30"]
BENCH += ["--redrives", "1", "--quiet", "--methods", "rlga"]
# CPU time a worker has used before it is taken to be inside a run (clock ticks: 10 ms).
BUSY_TICKS = 20


def _runs(result: dict[str, Any]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in result["runs"]["rlga"]]


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _busy_worker(bench: subprocess.Popen[str], skip: set[int]) -> int:
    """A worker of ``bench`` (a child of its forkserver) well into a run, not in ``skip``."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and bench.poll() is None:
        parents: dict[int, int] = {}
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit() and (fields := _stat(int(entry.name))) is not None:
                parents[int(entry.name)] = int(fields[1])
        servers = {pid for pid, ppid in parents.items() if ppid == bench.pid}
        for pid, ppid in parents.items():
            if ppid not in servers or pid in skip or (fields := _stat(pid)) is None:
                continue
            if int(fields[11]) + int(fields[12]) >= BUSY_TICKS:
                return pid
        time.sleep(0.005)
    raise AssertionError("no worker ran a run")


def _bench(*extra: str) -> subprocess.Popen[str]:
    return start_bench([*BENCH, *extra])


def test_a_killed_worker_has_its_run_retried(tmp_path: Path) -> None:
    reference = tmp_path / "reference.json"
    assert main([*BENCH, "--workers", "2", "--json", str(reference)]) == 0
    out = tmp_path / "killed.json"
    bench = _bench("--workers", "2", "--json", str(out))
    try:
        os.kill(_busy_worker(bench, set()), signal.SIGKILL)
        _, err = bench.communicate(timeout=300)
    finally:
        bench.kill()
    assert bench.returncode == 0, err
    result = json.loads(out.read_text())
    assert result["failed_runs"] == 0
    assert _runs(result) == _runs(json.loads(reference.read_text()))


def test_a_run_whose_worker_dies_twice_is_a_failed_row(tmp_path: Path) -> None:
    out, md = tmp_path / "pool.json", tmp_path / "pool.md"
    bench = _bench("--seeds", "1", "--workers", "1", "--json", str(out), "--markdown", str(md))
    err = kill_twice(bench, lambda skip: _busy_worker(bench, skip))
    assert_one_failed_row(bench, err, out, md, "died")
