"""The shipped Foxglove layout plots topics and fields that the bags really contain."""
from __future__ import annotations

import json
import re

from ros_helpers import ROOT
from stage_control import interface
from stage_control.bags.recording import RECORDED_TOPICS

LAYOUT = ROOT / "docs" / "foxglove" / "stage_layout.json"
#: first words of a series label -> the CONTROLLER_STATE entry it must read
STATE_LABELS = {"error": "error", "reference": "reference", "carriage encoder": "measured_carriage",
                "command u": "force", "P": "proportional", "I": "integral", "D": "derivative",
                "resets": "resets", "phase": "phase"}


def _series(layout):
    for panel_id, config in layout["configById"].items():
        for path in config.get("paths", []):
            yield panel_id, path["value"], path.get("label", "")
        if "topicPath" in config:
            yield panel_id, config["topicPath"], ""


def _panels(tree):
    if isinstance(tree, str):
        return {tree}
    return _panels(tree["first"]) | _panels(tree["second"])


def test_every_panel_is_placed_and_every_series_is_a_recorded_field():
    layout = json.loads(LAYOUT.read_text())
    assert _panels(layout["layout"]) == set(layout["configById"])
    recorded = {f"/stage/{name}" for name, *_ in RECORDED_TOPICS}
    checked = 0
    for panel_id, value, label in _series(layout):
        topic = re.match(r"(/[\w/]+)", value).group(1)
        assert topic in recorded, (panel_id, value)
        index = re.search(r"\.data\[(\d+)\]$", value)
        if topic == f"/stage/{interface.CONTROLLER_STATE}":
            assert index, value
            word = next(key for key in sorted(STATE_LABELS, key=len, reverse=True)
                        if label.startswith(key))
            assert interface.STATE_FIELDS[int(index.group(1))] == STATE_LABELS[word], (value, label)
            checked += 1
    assert checked >= 8
