"""The bench's runs in a pool of processes on this machine (``--workers W``)."""

from __future__ import annotations

import multiprocessing as mp
import sys
import traceback
from collections.abc import Iterator
from typing import Any

from controller.cli.bench_runs import RunSpec, failed_record, run_one

#: Attempts of a run before it is a failed row, as Ray's ``max_retries=1`` gives.
ATTEMPTS = 2


def _attempt(spec: RunSpec) -> tuple[RunSpec, dict[str, Any]]:
    error = ""
    for _ in range(ATTEMPTS):
        try:
            return spec, run_one(spec)
        except Exception as exc:
            # A run's error is a row of the table, not the end of hours of others.
            error = "".join(traceback.format_exception_only(exc)).strip()
    return spec, failed_record(spec, error)


class LocalPool:
    """``workers`` processes, forked from this one."""

    def __init__(self, workers: int) -> None:
        self.slots = workers
        self.description = f"{workers} worker{'s' if workers != 1 else ''}"

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, *_exc: object) -> None:
        return None

    def results(self, specs: list[RunSpec]) -> Iterator[tuple[RunSpec, dict[str, Any]]]:
        """Each run with its record, as the runs finish."""
        if not specs:
            return
        ctx = mp.get_context("fork" if sys.platform != "win32" else "spawn")
        with ctx.Pool(min(self.slots, len(specs))) as pool:
            yield from pool.imap_unordered(_attempt, specs)
