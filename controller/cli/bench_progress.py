"""A bench's progress on stderr: runs done, running, failed, and the time left.

On a terminal, a status line held under the runs' lines (rich); elsewhere (a log, a
pipe) the same figures at the end of each run's line.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from rich.console import Console
from rich.live import Live
from rich.text import Text

from controller.cli.bench_runs import RunSpec


def fmt_minutes(s: float | None) -> str:
    """``12 min 03 s``; ``-`` for None."""
    if s is None:
        return "-"
    m, sec = divmod(round(s), 60)
    return f"{m} min {sec:02d} s"


def outcome(record: dict[str, Any]) -> str:
    """A run's result in a few words: its learning time, test drive and re-drives."""
    if record.get("failed"):
        return f"failed ({record.get('error')})"
    text = fmt_minutes(record["learning_time_s"]) if record["converged"] else "not converged"
    test = record.get("test")
    if test is not None:
        text += f", test {100 * test['fraction_ok']:.1f} % clean, {test['collisions']} coll."
    rd = record.get("redrive")
    if rd is not None:
        text += f", re-drives {rd['passed']}/{rd['windows']}"
    return f"{text} ({record['wall_s']:.1f} s)"


class BenchProgress:
    """Counts and prints the runs of one bench as they finish.

    Args:
        total: runs of the bench.
        stored: of those, runs already in the store (not run again).
        slots: runs that can run at once.
        quiet: print nothing.
        stream: where to print (stderr).
    """

    def __init__(
        self, total: int, stored: int, slots: int, *, quiet: bool, stream: TextIO | None = None
    ) -> None:
        self.total = total
        self.done = stored
        self.to_run = total - stored
        self.slots = slots
        self.failed = 0
        self.quiet = quiet
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr
        self.console = Console(file=self.stream)
        self.live: Live | None = None
        if not quiet and self.console.is_terminal and self.to_run:
            self.live = Live(self._live_text(), console=self.console, transient=True)
            self.live.start()

    def status(self) -> str:
        """``running 2, failed 0, about 3 min 10 s left``."""
        left = self.total - self.done
        running = min(self.slots, left)
        ran = self.done - (self.total - self.to_run)
        eta = (time.perf_counter() - self.t0) / ran * left if ran else None
        eta_text = f"about {fmt_minutes(eta)} left" if eta is not None else "time left unknown"
        return f"running {running}, failed {self.failed}, {eta_text}"

    def _live_text(self) -> Text:
        return Text(f"{self.done}/{self.total} done, {self.status()}")

    def finished(self, spec: RunSpec, record: dict[str, Any]) -> None:
        """Count a finished run and print its line."""
        self.done += 1
        self.failed += bool(record.get("failed"))
        if self.quiet:
            return
        line = f"[{self.done}/{self.total}] {spec.label}: {outcome(record)}"
        if self.live is not None:
            self.live.console.print(line, markup=False, highlight=False)
            self.live.update(self._live_text())
        else:
            print(f"{line}; {self.status()}", file=self.stream, flush=True)

    def close(self) -> None:
        """Take the status line away."""
        if self.live is not None:
            self.live.stop()
            self.live = None
