"""The controller's CAN node: frame classification and what it puts on the wire.

A second handle on the same virtual channel plays the other nodes; what the controller
sends is decoded with cantools (an independent reading of the DBC).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import can
import cantools
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.bus import open_bus
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.runtime.link import ControllerLink


@pytest.fixture(scope="module")
def codec(hw: HwConfig) -> Codec:
    return Codec.from_config(hw)


@pytest.fixture
def pair(
    hw: HwConfig, codec: Codec, virtual_channel: str
) -> Iterator[tuple[ControllerLink, can.BusABC]]:
    bus = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    other = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    yield ControllerLink(bus, codec, hw), other
    bus.shutdown()
    other.shutdown()


def send(other: can.BusABC, codec: Codec, name: str, counter: int, sender: int, *values) -> None:
    mc = codec[name]
    other.send(mc.message(mc.encode(counter, sender, *values)))


def answer_cycle(other: can.BusABC, codec: Codec, hw: HwConfig, counter: int, **over) -> None:
    n = hw.can.nodes
    send(other, codec, "IMU_ANGLES", counter, over.get("imu", n["imu"]), 1.5, -0.25, -90.0, 1)
    send(other, codec, "IMU_RATES", counter, n["imu"], 10.0, -2.5, 57.3)
    send(other, codec, "DRIVE_X_STATUS", counter, n["drive_x"], 1000, 0.5, 1, 0, 0, 0, 0, 0, 0)
    send(other, codec, "DRIVE_Y_STATUS", counter, n["drive_y"], -1500, -1.25, 1, 0, 0, 0, 0, 0, 0)


def cycle(link: ControllerLink, k: int) -> None:
    link.begin_cycle(k, k * 0.002)
    link.drain()


def test_fresh_frames_decoded_to_si_units(pair, codec: Codec, hw: HwConfig) -> None:
    link, other = pair
    link.begin_cycle(0, 0.0)
    answer_cycle(other, codec, hw, 0)
    link.drain()
    f = link.frames
    assert f.all_fresh and f.frames_missing == 0 and f.imu_valid
    assert f.phi_x == pytest.approx(math.radians(1.5))
    assert f.phi_y == pytest.approx(math.radians(-0.25))
    assert f.dphi_x == pytest.approx(math.radians(10.0))
    assert f.dphi_y == pytest.approx(math.radians(-2.5))
    assert f.yaw == pytest.approx(math.radians(-90.0)) and f.dyaw == pytest.approx(1.0, abs=1e-4)
    cpr = hw.drive.encoder_counts_per_rev
    assert f.theta_x == pytest.approx(2 * math.pi * 1000 / cpr)
    assert f.theta_y == pytest.approx(-2 * math.pi * 1500 / cpr)
    assert f.dtheta_x == pytest.approx(0.5) and f.dtheta_y == pytest.approx(-1.25)
    assert f.drive_state_x == 1 and f.fault_bits_x == 0


def test_late_corrupt_wrong_sender_and_foreign_frames(pair, codec: Codec, hw: HwConfig) -> None:
    link, other = pair
    n = hw.can.nodes
    link.begin_cycle(0, 0.0)
    answer_cycle(other, codec, hw, 0)
    link.drain()
    # cycle 1: the IMU answers with last cycle's counter (late), a drive frame is corrupt
    link.begin_cycle(1, 0.002)
    send(other, codec, "IMU_ANGLES", 0, n["imu"], 1.5, -0.25, 0.0, 1)
    mc = codec["DRIVE_X_STATUS"]
    data = mc.encode(1, n["drive_x"], 0, 0.0, 1, 0, 0, 0, 0, 0, 0)
    other.send(mc.message(bytes((data[0] ^ 0x5A,)) + data[1:]))
    link.drain()
    f = link.frames
    assert not f.fresh[0] and f.stale[0] and f.frames_late == 1
    assert not f.fresh[2] and f.crc_errors == 1
    assert f.frames_missing == 4
    # cycle 2: IMU frame from the wrong node id, and a command frame on the bus from node 9
    link.begin_cycle(2, 0.004)
    send(other, codec, "IMU_ANGLES", 2, n["drive_y"], 0.0, 0.0, 0.0, 1)
    send(other, codec, "DRIVE_CMD", 2, 9, 5.0, 5.0, 1)  # its CRC over node 9 (implicit)
    link.drain()
    assert link.frames.wrong_sender_id == codec["IMU_ANGLES"].frame_id
    assert link.frames.wrong_sender == n["drive_y"]
    assert link.frames.foreign_id == codec["DRIVE_CMD"].frame_id
    assert link.frames.foreign_sender == 9
    # cycle 3: a sensor frame claiming to come from the controller itself
    link.begin_cycle(3, 0.006)
    send(other, codec, "IMU_RATES", 3, n["controller"], 0.0, 0.0, 0.0)
    link.drain()
    assert link.frames.foreign_id == codec["IMU_RATES"].frame_id


def test_drive_status_from_another_node_fails_its_crc(pair, codec: Codec, hw: HwConfig) -> None:
    """The drive status carries its sender in the CRC only (docs/DESIGN.md §4.5): a frame
    another node sends on DRIVE_X_STATUS — the y drive's id, the IMU's, ours, a stranger's —
    is never fresh and counts as a CRC error (not as wrong_sender: a CRC that fits another
    id cannot be told from corruption)."""
    link, other = pair
    n = hw.can.nodes
    for k, sender in enumerate((n["drive_y"], n["imu"], n["controller"], 9, 15)):
        link.begin_cycle(k, k * 0.002)
        send(other, codec, "DRIVE_X_STATUS", k, sender, 100, 0.5, 1, 0, 0, 0, 0, 0, 0)
        link.drain()
        f = link.frames
        assert not f.fresh[2] and f.crc_errors == 1, sender
        assert f.wrong_sender_id < 0 and f.foreign_id < 0, sender
    link.begin_cycle(5, 0.01)
    send(other, codec, "DRIVE_X_STATUS", 5, n["drive_x"], 100, 0.5, 1, 0, 0, 0, 0, 0, 0)
    link.drain()
    assert link.frames.fresh[2] and link.frames.crc_errors == 0


def test_unwrap_bound(codec: Codec, hw: HwConfig) -> None:
    """sensor_max_ball_speed · (sensor_timeout_cycles + 1) / rate < half the wrap (π/4 rad
    at 16384 counts/rev): the committed YAML at 500 Hz and 1 kHz passes, 12 timeout cycles
    at 500 Hz pass (0.78 rad), 13 do not, nor the defaults at 200 Hz."""
    from ballbot_rt.errors import ConfigError
    from ballbot_rt.protocol.schedule import position_wrap_counts
    from ballbot_rt.runtime.link import check_unwrap_bound

    from .conftest import tweak

    assert position_wrap_counts(codec) == 4096
    for cfg in (
        hw,
        tweak(hw, control={"rate_hz": 1000.0}),
        tweak(hw, safety={"sensor_timeout_cycles": 12}),
    ):
        check_unwrap_bound(cfg, codec)
    for cfg in (
        tweak(hw, safety={"sensor_timeout_cycles": 13}),
        tweak(hw, control={"rate_hz": 200.0}),
    ):
        with pytest.raises(ConfigError, match="not below half the wrap"):
            check_unwrap_bound(cfg, codec)


def test_wrapping_position_is_unwrapped(pair, codec: Codec, hw: HwConfig) -> None:
    """The 12-bit Position wraps every 4096 counts; the link follows the shortest step
    (< 2048 counts between fresh samples), over several turns either way."""
    link, other = pair
    x = hw.can.nodes["drive_x"]
    cpr = hw.drive.encoder_counts_per_rev
    true = 0
    steps = [2000] * 12 + [-2047] * 30 + [1234, -5, 0, 2047, -2047, 17]
    for k, step in enumerate(steps):
        true += step
        wrapped = (true + 2048) % 4096 - 2048  # what a drive's encoder field holds
        link.begin_cycle(k, k * 0.002)
        send(other, codec, "DRIVE_X_STATUS", k, x, wrapped, 0.0, 1, 0, 0, 0, 0, 0, 0)
        link.drain()
        assert link.frames.fresh[2]
        assert link.frames.theta_x == pytest.approx(2 * math.pi * true / cpr), (k, true)
    # a stale frame (last cycle's counter) does not move the reference
    link.begin_cycle(len(steps), 1.0)
    send(other, codec, "DRIVE_X_STATUS", len(steps) - 1, x, 0, 0.0, 1, 0, 0, 0, 0, 0, 0)
    link.drain()
    assert not link.frames.fresh[2]
    k = len(steps) + 1
    link.begin_cycle(k, 1.002)
    send(other, codec, "DRIVE_X_STATUS", k, x, (true + 10 + 2048) % 4096 - 2048, 0.0, 1, 0, 0,
         0, 0, 0, 0)  # fmt: skip
    link.drain()
    assert link.frames.theta_x == pytest.approx(2 * math.pi * (true + 10) / cpr)


def test_frozen_counter_is_stale_even_when_it_matches_the_sync(pair, codec, hw) -> None:
    link, other = pair
    imu = hw.can.nodes["imu"]
    link.begin_cycle(0, 0.0)
    send(other, codec, "IMU_RATES", 0, imu, 1.0, 1.0, 0.0)
    link.drain()
    assert link.frames.fresh[1]
    # the node keeps sending counter 0; 16 cycles later it matches SYNC again by chance
    for k in range(1, 17):
        link.begin_cycle(k, k * 0.002)
        send(other, codec, "IMU_RATES", 0, imu, 1.0, 1.0, 0.0)
        link.drain()
        assert not link.frames.fresh[1] and link.frames.stale[1], k


def test_stream_resynchronises_after_more_losses_than_max_delta(pair, codec, hw) -> None:
    link, other = pair
    imu = hw.can.nodes["imu"]
    gap = hw.can.max_delta_counter + 2
    link.begin_cycle(0, 0.0)
    send(other, codec, "IMU_RATES", 0, imu, 1.0, 1.0, 0.0)
    link.drain()
    for k in range(1, gap):  # frames of these cycles lost
        cycle(link, k)
        assert not link.frames.fresh[1]
    for k in range(gap, gap + 3):
        link.begin_cycle(k, k * 0.002)
        send(other, codec, "IMU_RATES", k, imu, 1.0, 1.0, 0.0)
        link.drain()
        assert link.frames.fresh[1], k


def test_heartbeats_estop_and_unknown_ids(pair, codec, hw) -> None:
    link, other = pair
    n = hw.can.nodes
    link.begin_cycle(7, 0.014)
    send(other, codec, "HEARTBEAT_DRIVE_Y", 3, n["drive_y"], 2)
    send(other, codec, "ESTOP", 1, n["imu"], 1)
    other.send(can.Message(arbitration_id=0x7F0, data=b"\x00", is_extended_id=False))
    link.drain()
    j = link.node_names.index("drive_y")
    f = link.frames
    assert f.heard[j] and f.heartbeat_t[j] == pytest.approx(0.014) and f.node_state[j] == 2
    assert f.estop_sender == n["imu"]
    assert f.unknown_frames == 1


def test_collect_returns_at_the_deadline_with_frames_missing(pair, codec, hw) -> None:
    import time

    link, other = pair
    link.begin_cycle(0, 0.0)
    send(other, codec, "IMU_ANGLES", 0, hw.can.nodes["imu"], 0.0, 0.0, 0.0, 1)
    link.collect(time.monotonic_ns(), time.monotonic_ns)  # deadline already passed
    assert link.frames.fresh[0] and link.frames.frames_missing == 3


def test_what_the_controller_sends_decodes_with_cantools(pair, codec, hw) -> None:
    link, other = pair
    db = cantools.database.load_file(str(hw.dbc_path))
    link.begin_cycle(21, 0.042)
    link.send_sync()
    link.send_commands(3.2109, -15.5, True)
    link.send_heartbeat(2)
    link.send_estop(4)
    got = {}
    while (msg := other.recv(0.5)) is not None:
        m = db.get_message_by_frame_id(msg.arbitration_id)
        got[m.name] = m.decode(msg.data, decode_choices=False)
        if len(got) == 4:
            break
    me = hw.can.nodes["controller"]
    assert got["SYNC"]["Counter"] == 21 % 16 and got["SYNC"]["Sender"] == me
    cmd = got["DRIVE_CMD"]  # the group command: both drives' fields, one frame
    assert cmd["CurrentX"] == pytest.approx(3.211)  # rounded to the mA
    assert cmd["CurrentY"] == pytest.approx(-15.5)
    assert cmd["Enable"] == 1 and cmd["Counter"] == 21 % 16 and "Sender" not in cmd
    assert got["HEARTBEAT_CONTROLLER"]["NodeState"] == 2
    assert got["ESTOP"]["Reason"] == 4
    for name in got:  # every frame carries a valid E2E CRC
        mc = codec[name]
        assert mc.decode(bytes(mc.encode(0, me, *([0] * len(mc.signals)))))[0]


@pytest.mark.parametrize("own_messages", [False, True])
def test_frames_created_on_this_host_are_not_taken_for_our_own(
    pair, codec: Codec, hw: HwConfig, own_messages: bool
) -> None:
    """python-can's socketcan backend marks every frame created on this host ``is_rx``
    False (MSG_DONTROUTE) — on vcan, every answer of a simulator process. Such a frame is
    only "ours" when the bus hands our own frames back (regression: the controller over
    vcan ignored everything and never left INIT)."""
    _, other = pair
    link = ControllerLink(other, codec, hw, own_messages=own_messages)
    n = hw.can.nodes
    imu = codec["IMU_ANGLES"]
    data = imu.encode(5, n["imu"], 1.5, -0.25, 0.0, 1)
    link.begin_cycle(5, 0.01)
    link.handle(
        can.Message(arbitration_id=imu.frame_id, data=data, is_extended_id=False, is_rx=False)
    )
    sync = codec["SYNC"]  # what our own reflected SYNC looks like
    own = can.Message(
        arbitration_id=sync.frame_id,
        data=sync.encode(5, n["controller"]),
        is_extended_id=False,
        is_rx=False,
    )
    link.handle(own)
    f = link.frames
    if own_messages:  # both skipped as our own frames
        assert not f.fresh[0] and f.foreign_id == -1 and link.rx_total == 0
    else:  # the IMU frame counts, and a SYNC someone else sent is a foreign controller
        assert f.fresh[0] and f.phi_x == pytest.approx(math.radians(1.5))
        assert f.foreign_id == sync.frame_id and link.rx_total == 2


def test_the_link_follows_the_configured_own_messages_by_default(
    pair, codec: Codec, hw: HwConfig
) -> None:
    _, other = pair
    assert hw.can.receive_own_messages is False
    imu = codec["IMU_RATES"]
    msg = imu.message(imu.encode(0, hw.can.nodes["imu"], 1.0, 2.0, 0.0))
    msg.is_rx = False
    link = ControllerLink(other, codec, hw)
    link.begin_cycle(0, 0.0)
    link.handle(msg)
    assert link.frames.fresh[1]
