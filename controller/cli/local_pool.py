"""The bench's runs in a pool of processes on this machine (``--workers W``)."""

from __future__ import annotations

import multiprocessing as mp
import os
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
        # One core per worker: numpy's BLAS sizes its thread pool when numpy is imported,
        # so a worker forked from this process (numpy loaded) would keep a thread per core
        # and the workers would fight over the cores. The workers fork from a server
        # started with the limit in its environment instead, as Ray's workers get it from
        # Ray: measured, docs/results.md#benches-on-ray.
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        ctx = mp.get_context("forkserver" if sys.platform != "win32" else "spawn")
        if sys.platform != "win32":
            ctx.set_forkserver_preload(["controller.cli.bench_runs"])
        with ctx.Pool(min(self.slots, len(specs))) as pool:
            yield from pool.imap_unordered(_attempt, specs)
