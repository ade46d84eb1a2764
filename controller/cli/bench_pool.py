"""Where a bench's runs run: the local pool (``--workers W``) or Ray (``--ray [ADDRESS]``)."""

from __future__ import annotations

import importlib
import ipaddress
import os
from collections.abc import Iterator
from typing import Any, Protocol

from controller.cli.bench_runs import RunSpec
from controller.cli.local_pool import LocalPool
from drivers.errors import NomadLearnError

#: What a user without Ray is told.
INSTALL_RAY = "--ray needs Ray, which is not installed: pip install 'nomad-learn[sweep]'"


class PoolError(NomadLearnError):
    """The pool a bench asked for cannot be had."""


class Pool(Protocol):
    """Runs a bench's runs and hands back each record as its run finishes."""

    slots: int
    description: str

    def __enter__(self) -> Pool: ...

    def __exit__(self, *_exc: object) -> None: ...

    def results(self, specs: list[RunSpec]) -> Iterator[tuple[RunSpec, dict[str, Any]]]:
        """Each run with its record, in the order the runs finish."""
        ...


def _on_this_machine(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def open_pool(workers: int, ray_address: str | None) -> Pool:
    """The local pool of ``workers`` processes (``ray_address`` None); else a new Ray
    cluster on this machine with ``workers`` CPUs (``ray_address`` empty), or the Ray
    cluster at ``ray_address``.

    Raises:
        PoolError: ``--ray`` without Ray installed.
    """
    if ray_address is None:
        return LocalPool(workers)
    address = ray_address or None
    # A bench reports to no one: Ray's usage statistics are off unless a user turns them on.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is None or _on_this_machine(address):
        # Ray replaces a loopback address with the machine's network address, so that
        # other machines can join, unless it takes this machine for one that cannot
        # join a cluster: a cluster of this machine alone then listens on 127.0.0.1 only.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        # Ray is heavy and needed by the benches alone: imported here and nowhere else,
        # only when --ray asks for it, so that `run` on a robot never loads it.
        module = importlib.import_module("controller.cli.ray_pool")
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != "ray":
            raise
        raise PoolError(INSTALL_RAY) from None
    pool: Pool = module.RayPool(address, workers)
    return pool
