"""The link with the ODrive profile (docs/DESIGN.md §9.1, §9.3): freshness by reception
time (no counter, no CRC), foreign commands on the boards' ids, heartbeat → drive state."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import can
import pytest

from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.profiles import odrive as od
from ballbot_rt.runtime.link import ControllerLink

from .conftest import REPO


@pytest.fixture
def setup() -> Iterator[tuple[ControllerLink, can.BusABC, HwConfig]]:
    cfg = load_config(REPO / "hw_config" / "odrive.yaml")
    codec = Codec.from_config(cfg)
    a = can.Bus(interface="virtual", channel="od-link", ignore_config=True)
    b = can.Bus(interface="virtual", channel="od-link", ignore_config=True)
    try:
        yield ControllerLink(a, codec, cfg, own_messages=False), b, cfg
    finally:
        a.shutdown()
        b.shutdown()


def _enc(node: int, turns: float, turns_s: float = 0.0) -> can.Message:
    return can.Message(
        arbitration_id=od.frame_id(node, od.Cmd.GET_ENCODER_ESTIMATES),
        is_extended_id=False,
        data=struct.pack("<ff", turns, turns_s),
    )


def _hb(node: int, error: int, state: int) -> can.Message:
    return can.Message(
        arbitration_id=od.frame_id(node, od.Cmd.HEARTBEAT),
        is_extended_id=False,
        data=struct.pack("<IBBBx", error, state, 0, 0),
    )


def test_only_an_answer_after_this_cycles_request_is_fresh(setup) -> None:
    link, board, _cfg = setup
    f = link.frames
    link.begin_cycle(0, 0.0)
    board.send(_enc(16, 20.0))  # queued before the SYNC: answers an earlier request
    link.send_sync()  # handles it as late, then SYNC + the two RTRs
    rtr = [board.recv(0.1) for _ in range(3)][1:]
    assert [(m.arbitration_id, m.is_remote_frame) for m in rtr] == [(0x209, True), (0x229, True)]
    assert not f.fresh[2] and f.stale[2] and f.frames_late == 1
    board.send(_enc(16, 20.0, 2.0))  # one motor turn per gear_ratio (20) of the ball
    board.send(_enc(17, -10.0))
    link.drain()
    assert f.fresh[2] and f.fresh[3]
    assert f.theta_x == pytest.approx(2 * 3.141592653589793)
    assert f.dtheta_x == pytest.approx(2 * 3.141592653589793 / 10)
    assert f.theta_y == pytest.approx(-3.141592653589793)
    board.send(_enc(16, 99.0))  # a second answer in the same cycle: not trusted
    link.drain()
    assert f.stale[2] and f.theta_x == pytest.approx(2 * 3.141592653589793)
    board.send(can.Message(arbitration_id=0x209, is_extended_id=False, data=b"\x00" * 4))
    link.drain()
    assert f.crc_errors == 1  # a frame of the wrong length


def test_a_command_on_a_boards_id_from_elsewhere_is_foreign(setup) -> None:
    link, board, _cfg = setup
    link.begin_cycle(0, 0.0)
    board.send(can.Message(arbitration_id=0x22E, is_extended_id=False, data=bytes(8)))
    link.drain()
    assert link.frames.foreign_id == 0x22E


def test_heartbeat_maps_state_and_errors(setup) -> None:
    link, board, _cfg = setup
    f = link.frames
    link.begin_cycle(0, 0.0)
    board.send(_hb(16, 0, int(od.AxisState.IDLE)))
    board.send(_hb(17, int(od.ODriveError.WATCHDOG_TIMER_EXPIRED), int(od.AxisState.IDLE)))
    link.drain()
    assert (f.drive_state_x, f.drive_state_y) == (0, 2)
    assert f.fault_bits_y == 1 << 3  # DriveFault.WATCHDOG
    assert all(f.heard[i] for i in (1, 2)) and f.heartbeat_t[1] == 0.0
    assert "WATCHDOG_TIMER_EXPIRED" in f.describe_drive(1)
    # armed: a board that never shows CLOSED_LOOP_CONTROL within arm_grace_s is a fault
    link.send_commands(0.0, 0.0, True)
    link.begin_cycle(100, 0.2)
    board.send(_hb(16, 0, int(od.AxisState.IDLE)))
    link.drain()
    assert f.drive_state_x == 2
    assert "did not enter CLOSED_LOOP_CONTROL" in f.describe_drive(0)
