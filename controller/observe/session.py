"""One run's view: an SDK context whose channels feed a live server and an MCAP file.

Every channel logs to every sink of its context, so the live view and the recording
carry the same messages from one :class:`~controller.observe.view.TickView`. The
session is a context manager, entered before the run and left on every way out: the
server stops and the recording is finished (its summary and footer written), after a
normal end, an exception, Ctrl-C or SIGTERM (turned into an exit while the session is
open). A kill that leaves no time for that leaves the file readable up to its last
chunk: the recording finishes a chunk at least every :data:`FLUSH_EVERY_S` of wall time.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, NamedTuple, Self

import foxglove
from foxglove.mcap import MCAPWriteOptions

from controller.observe.view import Channels, TickView
from controller.runtime.loop import ControlLoop, Sink
from drivers.errors import NomadLearnError
from sim.maps import MapSpec

log = logging.getLogger("controller.observe")

#: A recording finishes its open chunk at least this often (wall time): what a kill -9
#: can lose.
FLUSH_EVERY_S = 1.0
#: The exit status of a run ended by SIGTERM while a view or recording is open.
SIGTERM_EXIT = 128 + signal.SIGTERM


class ObserveError(NomadLearnError):
    """The live view or the recording could not be opened."""


class Address(NamedTuple):
    """Where the live server listens."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.host}:{self.port}"


class ObserveSession:
    """The live server and the recording of one run.

    Args:
        map_spec: the map drawn under the robot.
        task: the task driven.
        server: where to serve the live view (None: no server).
        mcap: where to record (None: no recording); an existing file is replaced.
        robot_time: stamp with robot time (the twin) rather than the wall clock.
        ground_truth: the body has ground truth (the twin): the odometry frame too.
        exit_on_sigterm: while open, SIGTERM exits through the session (False: the
            caller handles SIGTERM itself, as ``run`` does).
    """

    def __init__(
        self,
        map_spec: MapSpec,
        task: str,
        *,
        server: Address | None = None,
        mcap: Path | None = None,
        robot_time: bool,
        ground_truth: bool,
        exit_on_sigterm: bool = True,
    ) -> None:
        self.map_spec = map_spec
        self.task = task
        self.address = server
        self.mcap = mcap
        self.robot_time = robot_time
        self.ground_truth = ground_truth
        self.exit_on_sigterm = exit_on_sigterm
        self.context = foxglove.Context()
        self.channels: Channels | None = None
        self.server: Any = None
        self.writer: Any = None
        self._last_flush = 0.0
        self._old_sigterm: Any = None

    @property
    def port(self) -> int | None:
        """The port the live server listens on (it picks one for port 0)."""
        return None if self.server is None else int(self.server.port)

    def __enter__(self) -> Self:
        try:
            if self.mcap is not None:
                self.writer = foxglove.open_mcap(
                    self.mcap,
                    allow_overwrite=True,
                    context=self.context,
                    # Chunks compressed on the thread that finishes them (a flush a second,
                    # a few ticks' worth), not by a pool of threads contending with the loop.
                    writer_options=MCAPWriteOptions(profile="nomad-learn", compression_threads=0),
                )
                log.info("recording to %s", self.mcap, extra={"event": "mcap_open"})
            if self.address is not None:
                self.server = foxglove.start_server(
                    name="nomad-learn",
                    host=self.address.host,
                    port=self.address.port,
                    context=self.context,
                )
                log.info(
                    "live view at ws://%s:%d (Foxglove: open connection, Foxglove WebSocket)",
                    self.address.host,
                    self.port,
                    extra={"event": "foxglove_server", "port": self.port},
                )
        except Exception as exc:
            what = (
                f"the recording {self.mcap}"
                if self.mcap is not None and self.writer is None
                else f"the live view at {self.address}"
            )
            self._close()
            raise ObserveError(f"cannot open {what}: {exc}") from exc
        self.channels = Channels.open(self.context, ground_truth=self.ground_truth)
        self._last_flush = time.monotonic()
        if self.exit_on_sigterm and threading.current_thread() is threading.main_thread():
            # SIGTERM's default ends the process on the spot; while the session is open
            # it becomes an exit that unwinds, so the recording is finished.
            self._old_sigterm = signal.signal(signal.SIGTERM, _exit_on_sigterm)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._close()

    def _close(self) -> None:
        if self._old_sigterm is not None:
            with contextlib.suppress(ValueError):
                signal.signal(signal.SIGTERM, self._old_sigterm)
            self._old_sigterm = None
        if self.writer is not None:
            writer, self.writer = self.writer, None
            writer.close()
            log.info("recording %s closed", self.mcap, extra={"event": "mcap_close"})
        if self.server is not None:
            server, self.server = self.server, None
            server.stop()

    def watch(self, loop: ControlLoop) -> Sink:
        """A sink that shows ``loop``'s ticks (a :data:`~controller.runtime.loop.Watcher`)."""
        if self.channels is None:
            raise RuntimeError("enter the session before watching a loop")
        return TickView(
            self.channels,
            loop,
            self.map_spec,
            self.task,
            robot_time=self.robot_time,
            flush=self._flush if self.writer is not None else None,
        )

    def _flush(self) -> None:
        """Finish the recording's open chunk when it is due (after a tick)."""
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_EVERY_S and self.writer is not None:
            self.writer.flush()
            self._last_flush = now


def _exit_on_sigterm(signum: int, _frame: FrameType | None) -> None:
    log.info("SIGTERM received: finishing the view and the recording", extra={"event": "signal"})
    raise SystemExit(SIGTERM_EXIT)
