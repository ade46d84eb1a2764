"""`bench learning --test-maps`: the rooms table says how the drives fall short."""

import json
from pathlib import Path

from controller.cli.main import main


def test_the_rooms_table_gives_the_share_of_ticks_too_far_from_the_wall(tmp_path: Path) -> None:
    out, md = tmp_path / "bench.json", tmp_path / "bench.md"
    # Seed 204 converges within a couple of robot-minutes.
    bench = ["bench", "learning", "--seeds", "1", "--first-seed", "204", "--methods", "rlga"]
    bench += ["--redrives", "0", "--test-maps", "test", "--json", str(out), "--markdown", str(md)]
    assert main([*bench, "--quiet"]) == 0
    alone = json.loads(out.read_text())["methods"]["rlga"]["rooms"]["test"]["alone"]
    assert alone["drives"] == 1 and alone["negative_total"] > 0
    assert 0 <= alone["far_ticks_total"] <= alone["negative_total"]
    share = f"{100 * alone['far_ticks_total'] / alone['negative_total']:.0f} %"
    row = next(line for line in md.read_text().splitlines() if line.startswith("| rlga | test |"))
    assert "| too far |" in md.read_text() and f"| {share} |" in row
