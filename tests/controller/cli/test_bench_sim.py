"""``nomad-learn bench sim``: one JSON object with the figure and its parts."""

from __future__ import annotations

import json

import pytest

from controller.cli.main import main


def test_bench_sim_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", "--ticks", "300", "--rounds", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ticks_per_s"] > 0 and out["ticks"] == 300 and out["rounds"] == 2
    assert out["ticks_per_s"] >= out["ticks_per_s_mean"]
    assert out["ticks_per_cpu_s"] > 0
    parts = out["detail_us"]
    for key in ("physics", "sonar_cones", "sensors", "observation", "policy_lookup"):
        assert parts[key] > 0


def test_bench_sim_refuses_too_few_ticks(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", "--ticks", "5"]) == 2
    assert "at least 100 ticks" in capsys.readouterr().err
