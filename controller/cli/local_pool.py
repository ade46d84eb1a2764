"""The bench's runs in worker processes on this machine (``--workers W``).

Each worker is a process of its own that takes one run at a time over a pipe and sends
back its record. The pool watches every busy worker's pipe and its process together, so a
worker that dies in a run (killed, or out of memory) is seen at once: its run counts an
attempt and goes back to the queue, and a new worker takes the dead one's place. A run
whose worker dies on every attempt is a failed row, as a run that raises twice is, and as
Ray's ``max_retries=1`` gives (:mod:`controller.cli.ray_pool`). ``multiprocessing.Pool``
cannot do this: it replaces a dead worker but waits for ever for the run it held.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import traceback
from collections import deque
from collections.abc import Iterator
from multiprocessing.connection import Connection, wait
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from typing import Any

from controller.cli.bench_runs import RunSpec, failed_record, run_one

#: Attempts of a run before it is a failed row, as Ray's ``max_retries=1`` gives.
ATTEMPTS = 2


def _attempt(spec: RunSpec) -> dict[str, Any]:
    error = ""
    for _ in range(ATTEMPTS):
        try:
            return run_one(spec)
        except Exception as exc:
            # A run's error is a row of the table, not the end of hours of others.
            error = "".join(traceback.format_exception_only(exc)).strip()
    return failed_record(spec, error)


def _serve(conn: Connection) -> None:
    """A worker: run each spec the pool sends, send back its record, until told to stop."""
    while True:
        try:
            spec = conn.recv()
        except EOFError:
            return
        if spec is None:
            return
        conn.send(_attempt(spec))


class _Worker:
    """One worker process and the pool's end of its pipe."""

    def __init__(self, ctx: BaseContext) -> None:
        self.conn, child = ctx.Pipe()
        self.process: BaseProcess = ctx.Process(  # type: ignore[attr-defined]
            target=_serve, args=(child,), daemon=True
        )
        self.process.start()
        child.close()
        self.job: tuple[int, RunSpec] | None = None

    def give(self, job: tuple[int, RunSpec]) -> bool:
        """Send a run; False when the worker is already gone."""
        try:
            self.conn.send(job[1])
        except (BrokenPipeError, ConnectionResetError, EOFError):
            return False
        self.job = job
        return True

    def stop(self, *, graceful: bool = False) -> None:
        """End the process: an idle one is told to stop and given a second to; a busy
        one is terminated (a run cut short is run again next time, with ``--out``)."""
        if graceful and self.job is None and self.process.is_alive():
            try:
                self.conn.send(None)
                self.process.join(timeout=1.0)
            except (BrokenPipeError, ConnectionResetError):
                pass
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(timeout=5.0)
        self.conn.close()


class LocalPool:
    """``workers`` processes of this machine."""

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
            ctx.set_forkserver_preload(["controller.cli.local_pool"])
        queue: deque[tuple[int, RunSpec]] = deque(enumerate(specs))
        deaths = [0] * len(specs)
        workers: list[_Worker] = []
        try:
            workers = [_Worker(ctx) for _ in range(min(self.slots, len(specs)))]
            while queue or any(w.job is not None for w in workers):
                for k, w in enumerate(workers):
                    while w.job is None and queue:
                        if not w.give(queue[0]):
                            # Gone before it was given anything: nothing to charge.
                            w.stop()
                            w = workers[k] = _Worker(ctx)
                            continue
                        queue.popleft()
                busy = [w for w in workers if w.job is not None]
                wait([w.conn for w in busy] + [w.process.sentinel for w in busy])
                for k, w in enumerate(workers):
                    if w.job is None:
                        continue
                    record = _record(w)
                    if record is not None:
                        (_, spec), w.job = w.job, None
                        yield spec, record
                    elif not w.process.is_alive():
                        (i, spec), code = w.job, w.process.exitcode
                        w.stop()
                        workers[k] = _Worker(ctx)
                        deaths[i] += 1
                        if deaths[i] < ATTEMPTS:
                            queue.appendleft((i, spec))
                            continue
                        error = (
                            f"its worker process died (exit code {code}) in each of "
                            f"{ATTEMPTS} attempts"
                        )
                        yield spec, failed_record(spec, error)
        finally:
            for w in workers:
                w.stop(graceful=True)


def _record(w: _Worker) -> dict[str, Any] | None:
    """The record a worker sent, if one is there (None: none yet, or it died sending)."""
    try:
        if w.conn.poll():
            record: dict[str, Any] = w.conn.recv()
            return record
    except (EOFError, ConnectionResetError, OSError):
        return None
    return None
