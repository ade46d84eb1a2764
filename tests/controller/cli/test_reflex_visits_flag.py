"""``--reflex-visits``: wall following's default has the close-ahead reflex, 0, the paper's
settings and door traversal leave it off, and a negative count is refused before anything
runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from controller.cli.learner_flags import add_learner_flags, learner_settings_from_flags
from controller.cli.main import main
from controller.learning.api import (
    WALL_REFLEX_VISITS,
    SettingsError,
    default_settings,
    settings_from_dict,
    settings_to_dict,
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="wall-following")
    add_learner_flags(parser)
    return parser


def _visits(*args: str) -> int:
    return learner_settings_from_flags(_parser().parse_args(list(args)), None).reflex_visits


def test_the_flag_sets_the_threshold_over_each_default() -> None:
    assert _visits() == WALL_REFLEX_VISITS
    assert _visits("--reflex-visits", "0") == 0
    assert _visits("--paper") == 0 and _visits("--task", "door-traversal") == 0
    assert _visits("--paper", "--reflex-visits", "3") == 3


def test_a_negative_count_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SettingsError, match="--reflex-visits"):
        _visits("--reflex-visits", "-1")
    assert main(["train", "--reflex-visits", "-1", "--max-minutes", "1", "--quiet"]) == 2
    assert "--reflex-visits" in capsys.readouterr().err


def test_the_bench_reports_the_threshold_it_ran_with(tmp_path: Path) -> None:
    out, md = tmp_path / "bench.json", tmp_path / "bench.md"
    bench = ["bench", "learning", "--seeds", "1", "--methods", "ttd", "--max-minutes", "1"]
    for flags, want in (([], WALL_REFLEX_VISITS), (["--reflex-visits", "0"], 0)):
        argv = [*bench, *flags, "--json", str(out), "--markdown", str(md), "--quiet"]
        assert main(argv) == 0
        assert json.loads(out.read_text())["reflex_visits"] == want
        assert ("fewer than 10 times" in md.read_text()) == bool(want)


def test_a_negative_count_in_a_settings_record_is_refused() -> None:
    raw = settings_to_dict(default_settings("wall-following"))
    assert settings_from_dict(raw).reflex_visits == WALL_REFLEX_VISITS
    raw["reflex_visits"] = -1
    with pytest.raises(SettingsError, match="reflex_visits"):
        settings_from_dict(raw)
