"""Atomic writes: old or new content, never half, and the modes they promise."""

import stat
from pathlib import Path

import pytest

from controller.atomic_file import NEW_FILE_MODE, save_bytes_atomic


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("old_mode", [0o600, 0o640, 0o644])
def test_keep_mode_keeps_the_replaced_files_mode(tmp_path: Path, old_mode: int) -> None:
    path = tmp_path / "policy.msgpack"
    path.write_bytes(b"old")
    path.chmod(old_mode)
    save_bytes_atomic(path, b"new", keep_mode=True)
    assert path.read_bytes() == b"new" and _mode(path) == old_mode
    assert not list(tmp_path.glob(".*tmp"))


def test_a_new_file_is_private(tmp_path: Path) -> None:
    save_bytes_atomic(tmp_path / "a", b"x", keep_mode=True)
    save_bytes_atomic(tmp_path / "b", b"x")
    assert _mode(tmp_path / "a") == _mode(tmp_path / "b") == NEW_FILE_MODE == 0o600


def test_without_keep_mode_a_replaced_file_becomes_private(tmp_path: Path) -> None:
    path = tmp_path / "bench.json"
    path.write_bytes(b"old")
    path.chmod(0o644)
    save_bytes_atomic(path, b"new")
    assert _mode(path) == 0o600
