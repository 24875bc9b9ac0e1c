"""The optional yaw drive in the schedule (docs/DESIGN.md §8.8): in the DBC, scheduled only
when ``drive.yaw`` is configured — answers, commands, heartbeats, kernel filters, bus load."""

from __future__ import annotations

import dataclasses

import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import ConfigError
from ballbot_rt.protocol.codec import Codec


def _yaw(hw: HwConfig) -> HwConfig:
    can = dataclasses.replace(hw.can, nodes={**hw.can.nodes, "drive_z": 5})
    return dataclasses.replace(hw, can=can, drive=dataclasses.replace(hw.drive, yaw=True))


def test_without_drive_yaw_nothing_of_the_yaw_drive_is_scheduled(hw: HwConfig) -> None:
    codec = Codec.from_config(hw)
    s = codec.schedule
    assert not s.has_yaw_drive
    assert s.per_cycle == (
        "SYNC", "IMU_ANGLES", "IMU_RATES", "DRIVE_X_STATUS", "DRIVE_Y_STATUS",
        "DRIVE_CMD",
    )  # fmt: skip
    assert "drive_z" not in s.heartbeats
    z_ids = {codec[n].frame_id for n in ("DRIVE_Z_CMD", "DRIVE_Z_STATUS", "HEARTBEAT_DRIVE_Z")}
    assert not z_ids & set(s.controller_rx_ids(codec, hw.can.nodes))
    assert not z_ids & set(s.simulator_rx_ids(codec))
    bl = s.bus_load(codec, 500.0, 1_000_000, len(hw.can.nodes), 0.1)
    assert bl["frames_per_cycle"] == 6 and bl["bits_per_cycle"] == 570


def test_with_drive_yaw_the_third_drive_follows_the_other_two(hw: HwConfig) -> None:
    cfg = _yaw(hw)
    codec = Codec.from_config(cfg)
    s = codec.schedule
    assert s.has_yaw_drive
    assert s.answers[-1] == "DRIVE_Z_STATUS" and s.answer_nodes[-1] == "drive_z"
    assert s.commands == ("DRIVE_CMD", "DRIVE_Z_CMD")
    assert s.command_nodes == ("drive_x", "drive_y", "drive_z")
    # each drive's field: (message, index of its current, index of Enable)
    assert s.command_fields == (("DRIVE_CMD", 0, 2), ("DRIVE_CMD", 1, 2), ("DRIVE_Z_CMD", 0, 1))
    assert s.heartbeats["drive_z"] == "HEARTBEAT_DRIVE_Z"
    rx = set(s.controller_rx_ids(codec, cfg.can.nodes))
    assert {codec["DRIVE_Z_STATUS"].frame_id, codec["HEARTBEAT_DRIVE_Z"].frame_id} <= rx
    assert codec["DRIVE_Z_CMD"].frame_id in set(s.simulator_rx_ids(codec))
    bl = s.bus_load(codec, 500.0, 1_000_000, len(cfg.can.nodes), 0.1)
    assert bl["frames_per_cycle"] == 8 and bl["load_percent_worst"] < 70.0


def test_drive_yaw_needs_the_yaw_drive_node(tmp_path, hw: HwConfig) -> None:
    from pathlib import Path

    from ballbot_rt.config import load_config

    text = Path(hw.source).read_text().replace("  yaw: false ", "  yaw: true  ")
    text = text.replace("dbc: ballbot.dbc", f"dbc: {Path(hw.source).parent / 'ballbot.dbc'}")
    p = tmp_path / "yaw.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="drive_z"):
        load_config(p)
