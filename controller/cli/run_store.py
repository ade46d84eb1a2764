"""A bench's finished runs on disk, one file per run, so that an interrupted bench continues.

Each run that finishes is written at once, atomically, as ``<fingerprint>.json`` in the
folder ``--out`` names (:attr:`controller.cli.bench_runs.RunSpec.fingerprint`: every input
of the run, the map and perception model by content). The same command run again reads
the folder and runs only the runs it lacks; a run with other settings has another
fingerprint and never takes a stored result. Failed runs are not stored: they run again.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

from controller.atomic_file import save_bytes_atomic
from controller.cli.bench_runs import RECORD_FORMAT, RunSpec

log = logging.getLogger(__name__)

_NAME = re.compile(r"^[0-9a-f]{32}\.json$")


class RunStore:
    """The finished runs in ``folder``."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def path(self, spec: RunSpec) -> Path:
        """Where ``spec``'s record is kept."""
        return self.folder / f"{spec.fingerprint}.json"

    def load(self, specs: list[RunSpec]) -> dict[str, dict[str, Any]]:
        """The stored records of ``specs``, by fingerprint (a file that does not read as
        a record of its fingerprint is run again, with a log line)."""
        found: dict[str, dict[str, Any]] = {}
        if not self.folder.is_dir():
            return found
        wanted = {s.fingerprint for s in specs}
        for path in sorted(self.folder.iterdir()):
            if not _NAME.match(path.name) or path.stem not in wanted:
                continue
            try:
                data = json.loads(path.read_text("utf-8"))
                ok = (
                    isinstance(data, dict)
                    and data.get("format") == RECORD_FORMAT
                    and data.get("fingerprint") == path.stem
                    and isinstance(data.get("result"), dict)
                )
            except (OSError, UnicodeDecodeError, ValueError):
                ok = False
            if not ok:
                log.warning("%s does not hold a run's record: that run runs again", path)
                continue
            found[path.stem] = data["result"]
        return found

    def save(self, spec: RunSpec, record: dict[str, Any]) -> None:
        """Keep ``record``, the result of ``spec``, unless it failed."""
        if record.get("failed"):
            return
        data = {
            "format": RECORD_FORMAT,
            "fingerprint": spec.fingerprint,
            "run": spec.label,
            "result": record,
        }
        save_bytes_atomic(self.path(spec), json.dumps(data, indent=1).encode())
