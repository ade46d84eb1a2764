"""A checkpoint's record of its settings, read back: values checked, old records kept."""

from __future__ import annotations

import pytest

from controller.learning.api import (
    SettingsError,
    default_settings,
    settings_from_dict,
    settings_to_dict,
)


def test_a_record_reads_back_as_the_settings_it_was() -> None:
    door = default_settings("door-traversal")
    assert settings_from_dict(settings_to_dict(door)) == door


def test_a_record_from_before_the_contact_margin_learns_without_one() -> None:
    raw = settings_to_dict(default_settings("door-traversal"))
    del raw["cycle"]["contact_margin_m"]
    assert settings_from_dict(raw).cycle.contact_margin_m == 0.0


@pytest.mark.parametrize("bad", [-0.01, 0.5])
def test_a_record_with_a_margin_the_twin_cannot_take_is_refused(bad: float) -> None:
    raw = settings_to_dict(default_settings("door-traversal"))
    raw["cycle"]["contact_margin_m"] = bad
    with pytest.raises(SettingsError, match=r"ckpt.cycle.contact_margin_m: 0 to 0.2 m"):
        settings_from_dict(raw, "ckpt")


def test_a_record_keeps_its_near_miss_and_refuses_one_no_sonar_can_meet() -> None:
    raw = settings_to_dict(default_settings("wall-following"))
    assert settings_from_dict(raw).task.near_miss_m == 0.39
    raw["task"]["near_miss_m"] = None
    assert settings_from_dict(raw).task.near_miss_m is None
    raw["task"]["near_miss_m"] = 0.405
    assert settings_from_dict(raw).task.near_miss_m == 0.405
    raw["task"]["near_miss_m"] = 0.2
    with pytest.raises(SettingsError, match=r"ckpt.task.near_miss_m: .*nearest echo"):
        settings_from_dict(raw, "ckpt")
