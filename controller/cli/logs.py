"""Log lines that say what happened in words, with the facts as ``key=value`` after.

A robot's log is read by a person at a terminal and by ``journalctl``'s filters, so
each line is a sentence ("bumper contact at tick 812: stopped the robot") followed by the
record's structured fields (``event=bumper_stop tick=812``) that a script can grep for.
Pass fields with ``extra={"event": ..., "tick": ...}``. Under systemd the journal adds
the time itself, so the daemon's format leaves it out.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import TextIO

# Attributes every LogRecord has; anything else on a record came in through ``extra``.
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class StructuredFormatter(logging.Formatter):
    """``<time> <LEVEL> <logger>: <message> [key=value ...]``."""

    def __init__(self, *, with_time: bool = True) -> None:
        fmt = "%(levelname)s %(name)s: %(message)s"
        super().__init__(("%(asctime)s " + fmt) if with_time else fmt)

    def format(self, record: logging.LogRecord) -> str:
        """The message, then the ``extra`` fields as sorted ``key=value`` pairs."""
        line = super().format(record)
        fields = {k: v for k, v in vars(record).items() if k not in _STANDARD}
        if fields:
            line += " [" + " ".join(f"{k}={_text(v)}" for k, v in sorted(fields.items())) + "]"
        return line


def _text(value: object) -> str:
    text = str(value)
    return repr(text) if (" " in text or not text) else text


def configure(verbose: bool = False, stream: TextIO | None = None) -> None:
    """Send structured lines to stderr (replacing any earlier setup of the root logger).

    Under systemd (``JOURNAL_STREAM`` set) the time stamp is left to the journal.
    """
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(StructuredFormatter(with_time="JOURNAL_STREAM" not in os.environ))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
