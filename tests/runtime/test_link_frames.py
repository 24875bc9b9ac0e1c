"""What the link reports before anything arrived, and each drive's fault bits on their own.

Mutation-run findings (tools/mutate.py): a :class:`CycleFrames` must read as "nothing
received" from the start (the loop reads it in the very first cycle, before any frame),
and each drive's fault bits must reach the monitor even while its DriveState still says
enabled.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.bus import open_bus
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.constants import DriveFault
from ballbot_rt.runtime.link import ControllerLink, CycleFrames

from .conftest import CYCLIC_MESSAGES, session
from .test_link import answer_cycle, send

DRIVE_FAULT_BIT_NAMES = tuple(f.name.lower() for f in DriveFault)  # bit order


@pytest.fixture
def link_and_other(hw: HwConfig, virtual_channel: str):
    codec = Codec.from_config(hw)
    bus = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    other = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    yield ControllerLink(bus, codec, hw), other, codec
    bus.shutdown()
    other.shutdown()


def test_cycle_frames_before_any_frame_read_as_nothing_received() -> None:
    f = CycleFrames(3)
    n = len(CYCLIC_MESSAGES)
    assert f.fresh == [False] * n and f.stale == [False] * n and f.fresh_mask == 0
    assert not f.all_fresh and f.frames_missing == n
    values = (f.phi_x, f.phi_y, f.dphi_x, f.dphi_y, f.theta_x, f.theta_y, f.dtheta_x, f.dtheta_y)
    assert values == (0.0,) * 8
    assert not f.imu_valid
    assert (f.drive_state_x, f.drive_state_y, f.fault_bits_x, f.fault_bits_y) == (0, 0, 0, 0)
    assert f.heartbeat_t == [-math.inf] * 3 and f.heard == [False] * 3
    assert all(s < 0 for s in f.node_state)
    assert (f.crc_errors, f.frames_late, f.tx_errors, f.unknown_frames) == (0, 0, 0, 0)
    nobody = (f.foreign_id, f.foreign_sender, f.wrong_sender_id, f.wrong_sender, f.estop_sender)
    assert all(v < 0 for v in nobody)


def test_a_robot_that_never_answers_ends_in_arm_timeout_not_an_internal_error(
    hw: HwConfig, tmp_path: Path
) -> None:
    res = session(hw, tmp_path, faults=("silent@0",), balance_duration_s=1.0)
    s = res.summary
    assert res.exit_code == 3 and s["end"] == "fault", s["fault"]
    assert s["fault"]["reason"].split(":", 1)[0] == "arm_timeout", s["fault"]["reason"]
    a = res.telemetry.arrays()
    assert not a["current_cmd"].any() and not a["enable"].any()


@pytest.mark.parametrize("axis", ["x", "y"])
@pytest.mark.parametrize("bit", range(len(DRIVE_FAULT_BIT_NAMES)))
def test_each_fault_bit_of_each_drive_reaches_the_monitor(
    link_and_other, hw: HwConfig, axis: str, bit: int
) -> None:
    link, other, codec = link_and_other
    n = hw.can.nodes
    link.begin_cycle(0, 0.0)
    answer_cycle(other, codec, hw, 0)
    link.drain()
    assert (link.frames.fault_bits_x, link.frames.fault_bits_y) == (0, 0)
    link.begin_cycle(1, 0.002)
    bits = [1 if b == bit else 0 for b in range(len(DRIVE_FAULT_BIT_NAMES))]
    name, node = f"DRIVE_{axis.upper()}_STATUS", f"drive_{axis}"
    send(other, codec, name, 1, n[node], 100, 0.0, 1, *bits)  # DriveState 1: enabled
    link.drain()
    f = link.frames
    assert getattr(f, f"fault_bits_{axis}") == 1 << bit
    assert getattr(f, f"drive_state_{axis}") == 1
    other_axis = "y" if axis == "x" else "x"
    assert getattr(f, f"fault_bits_{other_axis}") == 0


def test_a_cyclic_frame_of_the_wrong_length_counts_as_a_crc_error(
    link_and_other, hw: HwConfig
) -> None:
    import can

    link, other, codec = link_and_other
    link.begin_cycle(0, 0.0)
    mc = codec["IMU_ANGLES"]
    other.send(can.Message(arbitration_id=mc.frame_id, is_extended_id=False, data=b"\x01\x02\x03"))
    link.drain()
    f = link.frames
    assert f.crc_errors == 1 and link.crc_errors_total == 1
    assert not f.fresh[0]


def test_heartbeat_from_a_wrong_sender_names_that_sender(link_and_other, hw: HwConfig) -> None:
    """A heartbeat on a node's id carrying another node id: the link records who sent it."""
    link, other, codec = link_and_other
    rogue = 9  # no configured node has it
    hb = codec.schedule.heartbeats["imu"]
    link.begin_cycle(0, 0.0)
    send(other, codec, hb, 1, rogue, 2)
    link.drain()
    f = link.frames
    assert f.wrong_sender_id == codec[hb].frame_id and f.wrong_sender == rogue
    assert f.heard == [False] * len(link.node_names)  # and it does not count as heard
