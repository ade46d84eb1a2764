"""The bench's runs as Ray tasks (``--ray [ADDRESS]``): one task per run, on any machine
of the cluster.

This module imports Ray, which only the benches depend on: it is imported in one place,
:func:`controller.cli.bench_pool.open_pool`, and only when ``--ray`` is given, so that
no other command pays for Ray or needs it installed.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import ray
import ray.exceptions

from controller.cli.bench_runs import RunSpec, failed_record, run_one
from drivers.errors import NomadLearnError

#: A run whose worker dies, or that raises, is tried once more: two attempts in all, as
#: the local pool gives (controller.cli.local_pool.ATTEMPTS).
MAX_RETRIES = 1


class RayStartError(NomadLearnError):
    """Ray could not start, or the cluster could not be joined."""


class RayPool:
    """A Ray cluster: a new one on this machine (``address`` None) with ``cpus`` CPUs,
    or the one at ``address``. Use it as a context manager: the driver leaves the
    cluster (and stops the one it started) on the way out."""

    def __init__(self, address: str | None, cpus: int) -> None:
        self.address = address
        self.cpus = cpus
        self.slots = cpus
        self.description = ""

    def __enter__(self) -> RayPool:
        common: dict[str, Any] = {
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        try:
            if self.address is None:
                # A cluster of its own (address "local"), never one another user started
                # on this machine; no dashboard.
                ray.init(address="local", num_cpus=self.cpus, include_dashboard=False, **common)
            else:
                ray.init(address=self.address, **common)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"at {self.address}" if self.address else "on this machine"
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RayStartError(
                f"--ray: cannot start or join a Ray cluster {where}: {first}"
            ) from None
        self.slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        where = "a local Ray" if self.address is None else f"Ray at {self.address}"
        self.description = f"{where}, {self.slots} CPUs"
        return self

    def __exit__(self, *_exc: object) -> None:
        ray.shutdown()

    def results(self, specs: list[RunSpec]) -> Iterator[tuple[RunSpec, dict[str, Any]]]:
        """Each run with its record, as the runs finish."""
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=True)(run_one)
        pending = {task.remote(spec): spec for spec in specs}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    spec = pending.pop(ref)
                    try:
                        yield spec, ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        yield spec, failed_record(spec, _first_line(exc))
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)


def _first_line(exc: BaseException) -> str:
    """What went wrong, in one line: a task's error, or how its worker died."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = exc.cause
        if cause is not None:
            return f"{type(cause).__name__}: {cause}".splitlines()[0]
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"
