"""The shipped Foxglove layout is the one built from the published topics."""

from __future__ import annotations

import json
from pathlib import Path

from controller.observe import topics
from controller.observe.layout import layout_json

SHIPPED = Path(__file__).parents[3] / "docs" / "foxglove-layout.json"


def test_the_shipped_layout_is_built_from_the_topics_the_view_publishes() -> None:
    # To refresh it: python -c "from controller.observe.layout import layout_json;
    # print(layout_json(), end='')" > docs/foxglove-layout.json
    assert SHIPPED.read_text() == layout_json()
    layout = json.loads(SHIPPED.read_text())
    three_d, right = layout["content"]["items"]
    assert three_d["content"]["panelType"] == "ThreeDee"
    shown = set(three_d["content"]["config"]["topics"])
    assert shown == {
        t.topic for t in (topics.MAP, topics.ROBOT, topics.SONAR, topics.TRAJECTORY, topics.POSE)
    }
    plot, raw = (item["content"] for item in right["content"]["items"])
    assert plot["panelType"] == "Plot" and raw["panelType"] == "RawMessages"
    series = {p["value"] for p in plot["config"]["paths"]}
    assert series == {f"{topics.TICK.topic}.reward", f"{topics.PROGRESS.topic}.clean_run"}
    assert raw["config"]["topicPath"] == topics.TICK.topic
