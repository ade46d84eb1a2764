"""A bench whose worker processes are killed in their runs, for the pools' tests."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path


def start_bench(argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """``nomad-learn`` with ``argv`` in a process of its own, its output piped."""
    return subprocess.Popen(
        [sys.executable, "-m", "controller.cli.main", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )


def kill_twice(bench: subprocess.Popen[str], busy_worker: Callable[[set[int]], int]) -> str:
    """SIGKILL a worker running the bench's one run, then the one that runs it again; the
    bench's stderr once it has ended."""
    try:
        first = busy_worker(set())
        os.kill(first, signal.SIGKILL)
        os.kill(busy_worker({first}), signal.SIGKILL)
        _, err = bench.communicate(timeout=300)
    finally:
        bench.kill()
    return err


def assert_one_failed_row(
    bench: subprocess.Popen[str], err: str, out: Path, md: Path, why: str
) -> None:
    """The bench wrote its table with the run as a failed row, and exited 1."""
    assert bench.returncode == 1, err
    result = json.loads(out.read_text())
    (run,) = result["runs"]["rlga"]
    assert run["failed"] and run["seed"] == 29 and why in run["error"], run
    assert result["methods"]["rlga"]["runs"] == 1 and result["methods"]["rlga"]["failed"] == 1
    assert "| rlga | 1 (1 failed) | 0 |" in md.read_text()
