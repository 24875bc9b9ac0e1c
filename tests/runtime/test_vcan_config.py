"""hw_config/vcan.yaml is the robot's configuration on vcan0 (HIL), nothing else.

The kernel-vcan tests (tests/runtime/test_hil_vcan.py) and the README's HIL commands run
the controller with it; a drift from hw_config/ballbot.yaml would test another robot.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from ballbot_rt.config import config_to_dict, load_config

from ..conftest import HW_YAML

VCAN_YAML = HW_YAML.parent / "vcan.yaml"
BUS_KEYS = ("interface", "channel")  # the only keys allowed to differ


def _without_bus(tree: dict[str, Any]) -> dict[str, Any]:
    can = {k: v for k, v in tree["can"].items() if k not in BUS_KEYS}
    return {**tree, "can": can}


def _yaml(path: Path) -> dict[str, Any]:
    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def test_vcan_yaml_is_the_robot_config_on_vcan0() -> None:
    robot, vcan = _yaml(HW_YAML), _yaml(VCAN_YAML)
    assert vcan["can"]["interface"] == "socketcan"
    assert vcan["can"]["channel"] == "vcan0"
    # key for key and value for value the same file (defaults are not filled in here)
    assert _without_bus(vcan) == _without_bus(robot)


def test_vcan_yaml_loads_to_the_same_robot() -> None:
    robot, vcan = load_config(HW_YAML), load_config(VCAN_YAML)
    assert (vcan.can.interface, vcan.can.channel) == ("socketcan", "vcan0")
    assert vcan.dbc_path.resolve() == robot.dbc_path.resolve()
    a, b = config_to_dict(robot), config_to_dict(vcan)
    assert a.pop("source") != b.pop("source")
    assert _without_bus(a) == _without_bus(b)
