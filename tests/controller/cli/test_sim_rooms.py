"""``nomad-learn sim rooms``: a world of random rooms the hand-written follower can follow."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from controller.cli.commands import sim as sim_command
from controller.cli.main import main
from controller.runtime.evaluation import follower_drives
from sim.maps import load_map


def test_the_follower_meets_the_bar_in_the_plain_room() -> None:
    # `room` is the built-in rectangle the follower drives cleanly (docs/results.md).
    stats = follower_drives(load_map("room"), 2)
    assert stats["drives"] == 2 and stats["meeting_bar"] == 2
    assert stats["collisions_total"] == 0


def test_rooms_writes_a_world_of_the_rooms_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rooms.json"
    argv = ["sim", "rooms", "--seed", "3", "--rooms", "2", "--drives", "1", "--meet", "0"]
    assert main([*argv, "--out", str(out)]) == 0
    world = load_map(out)
    assert world.name == "random-rooms-3" and len(world.rooms) == 2
    lines = capsys.readouterr().out.splitlines()
    assert sum("kept" in line for line in lines) == 2
    assert "meets the bar in" in lines[0] and lines[-1].startswith(f"wrote {out}")
    # The same seed, the same world.
    again = tmp_path / "again.json"
    assert main([*argv, "--out", str(again)]) == 0
    assert json.loads(again.read_text()) == json.loads(out.read_text())


def test_rooms_the_follower_cannot_follow_are_left_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    met = iter([0, 3, 2, 3])

    def follower(room: Any, drives: int) -> dict[str, Any]:
        return {"meeting_bar": next(met)}

    monkeypatch.setattr(sim_command, "follower_drives", follower)
    out = tmp_path / "rooms.json"
    argv = ["sim", "rooms", "--rooms", "2", "--drives", "3", "--meet", "3", "--out", str(out)]
    assert main(argv) == 0
    assert [r.name for r in load_map(out).rooms] == ["random-rooms-0-1", "random-rooms-0-3"]
    capsys.readouterr()
    # Draws that run out before enough rooms are kept write nothing.
    met = iter([3, 0, 1])
    out.unlink()
    assert main([*argv[:-2], "--draws", "3", "--out", str(out)]) == 2
    assert not out.exists()
    assert "1 of 2 rooms kept in 3 draws" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--rooms", "40"], "a world holds 1 to"),
        (["--drives", "2", "--meet", "3"], "--meet 3"),
        (["--rooms", "5", "--draws", "4"], "--draws 4"),
    ],
)
def test_rooms_refuses_flags_it_cannot_meet(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], says: str
) -> None:
    out = tmp_path / "rooms.json"
    assert main(["sim", "rooms", "--out", str(out), *flags]) == 2
    assert says in capsys.readouterr().err
    assert not out.exists()


def test_rooms_wants_a_room_or_more(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["sim", "rooms", "--out", str(tmp_path / "r.json"), "--rooms", "0"])
    assert exit_.value.code == 2
    assert "--rooms: expected a whole number of at least 1" in capsys.readouterr().err


def test_rooms_refuses_a_folder_for_its_file_before_drawing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", "rooms", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr()
    assert "is a folder" in err.err and "meets the bar" not in err.out
