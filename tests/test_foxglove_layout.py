"""tools/foxglove/ballbot_layout.json only names topics and fields that run.mcap has."""

from __future__ import annotations

import json
import re
from pathlib import Path

from ballbot_rt.runtime.recorder import state_columns, timing_columns

LAYOUT = Path(__file__).resolve().parent.parent / "tools" / "foxglove" / "ballbot_layout.json"
TOPICS = {"/robot/state", "/loop/timing", "/tf", "/log", "/plan", "/plan/path", "/can/raw"}


def _paths(node: object) -> list[str]:
    if isinstance(node, dict):
        return [p for k, v in node.items() for p in ([v] if k == "value" else _paths(v))]
    if isinstance(node, list):
        return [p for v in node for p in _paths(v)]
    return []


def test_layout_names_only_recorded_topics_and_fields() -> None:
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    fields = {
        "/robot/state": {k for k, _ in state_columns()},
        "/loop/timing": {k for k, _ in timing_columns()},
    }
    paths = _paths(layout["configById"])
    assert len(paths) >= 10
    for p in paths:
        m = re.fullmatch(r"(/[\w/]+)\.(\w+)(\.@degrees)?", p)
        assert m, p
        assert m.group(2) in fields[m.group(1)], p
    panels = set(layout["configById"])
    assert {p.split("!")[0] for p in panels} >= {"Plot", "StateTransitions", "3D", "RosOut"}
    tree = json.dumps(layout["layout"])
    assert all(f'"{p}"' in tree for p in panels)  # every panel is placed
    assert layout["configById"]["RosOut!log"]["topicToRender"] in TOPICS
    assert set(layout["configById"]["3D!pose"]["topics"]) <= TOPICS
