"""Files written atomically: a reader sees the old content or the new, never half of it.

Policies, checkpoints, perception models, deployment state and bench results all go
through :func:`save_bytes_atomic`, so a kill or a power cut mid-write loses nothing.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path

#: The mode of a new file: the temporary file's, which only its owner can read or write.
NEW_FILE_MODE = 0o600


def save_bytes_atomic(path: str | Path, data: bytes, *, keep_mode: bool = False) -> None:
    """Write ``data`` to ``path`` atomically: temp file in the same folder, fsync, rename.

    Args:
        path: the file to write or replace.
        data: its new content.
        keep_mode: give the new file the permission bits of the file it replaces (a file
            an operator made readable, or private, stays so); a new file gets
            :data:`NEW_FILE_MODE`. Without it the file always gets :data:`NEW_FILE_MODE`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = NEW_FILE_MODE
    if keep_mode:
        with contextlib.suppress(FileNotFoundError):
            mode = stat.S_IMODE(path.stat().st_mode)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            # Set before the rename, so the file never shows under its name with other bits.
            os.fchmod(fh.fileno(), mode)
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
