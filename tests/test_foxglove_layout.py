"""docs/foxglove-layout.json is the layout ``server/foxglove/layout.py`` builds, and every topic
and field it shows is one the console sends (so the saved layout cannot go stale)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from omniball.server.foxglove.channels import (
    JSON_CHANNELS,
    TOPIC_POSE_MEASURED,
    TOPIC_POSE_PLANNED,
    TOPIC_SCENE,
)
from omniball.server.foxglove.layout import layout_json

DOC = Path(__file__).resolve().parent.parent / "docs" / "foxglove-layout.json"


def _panels(node: Any) -> list[dict[str, Any]]:
    if node.get("type") == "panel":
        return [node]
    return [p for item in node.get("items", []) for p in _panels(item["content"])]


def test_the_saved_layout_is_the_built_one() -> None:
    assert DOC.read_text(encoding="utf-8") == layout_json(), (
        "regenerate: .venv/bin/python -m omniball.server.foxglove.layout > docs/foxglove-layout.json"
    )


def test_a_3d_panel_and_plots_of_fields_the_console_sends() -> None:
    panels = _panels(json.loads(DOC.read_text(encoding="utf-8"))["content"])
    kinds = [p["panelType"] for p in panels]
    assert kinds.count("ThreeDee") == 1 and kinds.count("Plot") >= 2
    three_d = next(p for p in panels if p["panelType"] == "ThreeDee")["config"]
    assert three_d["followTf"] == "base_link" and three_d["fixedFrame"] == "world"
    assert set(three_d["topics"]) == {TOPIC_SCENE, TOPIC_POSE_MEASURED, TOPIC_POSE_PLANNED}
    paths = [s["value"] for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]]
    assert paths
    for path in paths:
        m = re.fullmatch(r"(/[a-z/]+)\.([a-z_]+)(\[\d+\])?", path)
        assert m is not None, path
        topic, field, index = m.groups()
        assert topic in JSON_CHANNELS, path
        prop = JSON_CHANNELS[topic]["properties"].get(field)
        assert prop is not None, path
        assert (prop["type"] == "array") == (index is not None), path
