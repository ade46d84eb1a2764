"""A bench's runs, from the store or from the pool, with progress: :func:`run_bench`."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.cli.bench_pool import open_pool
from controller.cli.bench_progress import BenchProgress
from controller.cli.bench_runs import RunSpec
from controller.cli.run_store import RunStore
from controller.names import Method


@dataclass
class BenchRuns:
    """The records of a bench's runs.

    Attributes:
        records: each run's record, by fingerprint.
        wall_s: wall-clock seconds of the runs this call ran.
        ran: runs this call ran.
        stored: runs taken from the store.
        failed: runs that failed on every attempt.
        pool: where the runs ran (``2 workers``, ``a local Ray, 2 CPUs``).
    """

    records: dict[str, dict[str, Any]]
    wall_s: float
    ran: int
    stored: int
    failed: int
    pool: str

    def of(self, spec: RunSpec) -> dict[str, Any]:
        """``spec``'s record."""
        return self.records[spec.fingerprint]


def run_bench(
    specs: list[RunSpec],
    *,
    workers: int,
    ray_address: str | None,
    out: str | Path | None,
    quiet: bool,
) -> BenchRuns:
    """Run every run of ``specs`` that ``out`` does not hold yet, keeping each in ``out``
    as it finishes (``out`` None: keep none)."""
    store = RunStore(out) if out is not None else None
    unique = list({s.fingerprint: s for s in specs}.values())
    records = store.load(unique) if store is not None else {}
    stored = len(records)
    # The slow method first, so the workers finish together.
    todo = sorted(
        (s for s in unique if s.fingerprint not in records), key=lambda s: s.method != Method.TTD
    )
    if store is not None and stored and not quiet:
        print(
            f"{stored} of {len(unique)} runs already in {store.folder}: running the other "
            f"{len(todo)}",
            file=sys.stderr,
            flush=True,
        )
    failed = 0
    pool_text = f"{workers} worker{'s' if workers != 1 else ''}"
    t0 = time.perf_counter()
    if todo:
        with open_pool(workers, ray_address) as pool:
            pool_text = pool.description
            progress = BenchProgress(len(unique), stored, pool.slots, quiet=quiet)
            try:
                for spec, record in pool.results(todo):
                    records[spec.fingerprint] = record
                    if store is not None:
                        store.save(spec, record)
                    failed += bool(record.get("failed"))
                    progress.finished(spec, record)
            except KeyboardInterrupt:
                progress.close()
                if store is not None:
                    kept = len(records) - failed
                    print(
                        f"{kept} runs kept in {store.folder}: the same command runs the rest",
                        file=sys.stderr,
                    )
                raise
            finally:
                progress.close()
    return BenchRuns(
        records=records,
        wall_s=time.perf_counter() - t0,
        ran=len(todo),
        stored=stored,
        failed=failed,
        pool=pool_text,
    )
