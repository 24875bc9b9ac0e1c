"""The in-process backend behaves like python-can's ``virtual`` bus, only cheaper."""

from __future__ import annotations

import can
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.bus import open_bus
from ballbot_rt.protocol.inproc import Frame, InProcessBus, LockstepBus


def test_open_bus_virtual_uses_the_inprocess_backend(hw: HwConfig, virtual_channel: str) -> None:
    with open_bus(hw.can, interface="virtual", channel=virtual_channel) as bus:
        assert isinstance(bus, InProcessBus)
        assert isinstance(bus, can.interfaces.virtual.VirtualBus)


@pytest.mark.parametrize("fast_sends", [True, False])
def test_interoperates_with_plain_python_can_handles(
    hw: HwConfig, virtual_channel: str, fast_sends: bool
) -> None:
    fast = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    plain = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    try:
        tx, rx = (fast, plain) if fast_sends else (plain, fast)
        sent = can.Message(arbitration_id=0x181, data=b"\x01\x02\x03", is_extended_id=False)
        tx.send(sent)
        got = rx.recv(timeout=1.0)
        assert got is not None
        assert (got.arbitration_id, bytes(got.data), got.dlc) == (0x181, b"\x01\x02\x03", 3)
        assert got.is_rx and not got.is_extended_id
        assert tx.recv(timeout=0.01) is None  # no own messages unless asked for
    finally:
        fast.shutdown()
        plain.shutdown()


def test_every_receiver_gets_its_own_copy(hw: HwConfig, virtual_channel: str) -> None:
    tx = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    rx1 = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    rx2 = open_bus(hw.can, interface="virtual", channel=virtual_channel)
    try:
        msg = can.Message(arbitration_id=0x80, data=bytearray(b"\xaa\x01"), is_extended_id=False)
        tx.send(msg)
        msg.data[0] = 0x00  # the sender reusing its buffer must not change what was sent
        a, b = rx1.recv(timeout=1.0), rx2.recv(timeout=1.0)
        assert a is not None and b is not None and a is not b
        a.data[1] = 0xFF  # one receiver mutating its frame must not affect another
        assert bytes(b.data) == b"\xaa\x01"
    finally:
        for bus in (tx, rx1, rx2):
            bus.shutdown()


def test_receive_own_messages(hw: HwConfig, virtual_channel: str) -> None:
    with open_bus(
        hw.can, interface="virtual", channel=virtual_channel, receive_own_messages=True
    ) as bus:
        bus.send(can.Message(arbitration_id=0x1, data=b"\x00", is_extended_id=False))
        own = bus.recv(timeout=1.0)
        assert own is not None and not own.is_rx


# --- the lockstep transport (docs/DESIGN.md §5.8) ------------------------------------------


def _lockstep(hw: HwConfig, channel: str, **kw: object) -> can.BusABC:
    return open_bus(hw.can, interface="virtual", channel=channel, lockstep=True, **kw)  # type: ignore[arg-type]


def test_open_bus_lockstep_is_a_virtual_bus(hw: HwConfig, virtual_channel: str) -> None:
    with _lockstep(hw, virtual_channel) as bus:
        assert isinstance(bus, LockstepBus)
        assert isinstance(bus, can.interfaces.virtual.VirtualBus)


def test_lockstep_receivers_share_one_immutable_frame(hw: HwConfig, virtual_channel: str) -> None:
    tx, rx1, rx2 = (_lockstep(hw, virtual_channel) for _ in range(3))
    try:
        msg = can.Message(arbitration_id=0x181, data=bytearray(b"\xaa\x01"), is_extended_id=False)
        tx.send(msg)
        msg.data[0] = 0x00  # the sender reusing its buffer must not change what was sent
        a, b = rx1.recv(0.0), rx2.recv(0.0)
        assert isinstance(a, Frame) and a is b  # one object for every lockstep receiver
        assert isinstance(a, can.Message)
        assert bytes(a.data) == b"\xaa\x01" and isinstance(a.data, bytes)  # cannot change
        assert (a.arbitration_id, a.dlc, a.channel) == (0x181, 2, virtual_channel)
        assert a.is_rx and not (a.is_extended_id or a.is_remote_frame or a.is_error_frame)
        assert not (a.is_fd or a.bitrate_switch or a.error_state_indicator)
        assert tx.recv(0.0) is None  # no own messages
        assert rx1.recv(0.0) is None and rx2.recv(0.0) is None
    finally:
        for bus in (tx, rx1, rx2):
            bus.shutdown()


def test_lockstep_frames_arrive_in_order(hw: HwConfig, virtual_channel: str) -> None:
    tx, rx = _lockstep(hw, virtual_channel), _lockstep(hw, virtual_channel)
    try:
        for i in range(20):
            tx.send(can.Message(arbitration_id=0x100 + i, data=bytes([i]), is_extended_id=False))
        got = [rx.recv(0.0) for _ in range(21)]
        assert got[-1] is None
        assert [(m.arbitration_id, bytes(m.data)) for m in got[:-1]] == [
            (0x100 + i, bytes([i])) for i in range(20)
        ]
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.mark.parametrize("other", ["plain", "inproc"])
def test_lockstep_interoperates_with_other_handles(
    hw: HwConfig, virtual_channel: str, other: str
) -> None:
    fast = _lockstep(hw, virtual_channel)
    peer = (
        can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
        if other == "plain"
        else open_bus(hw.can, interface="virtual", channel=virtual_channel)
    )
    try:
        fast.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        got = peer.recv(timeout=1.0)
        assert got is not None and not isinstance(got, Frame)  # its own mutable copy
        assert (got.arbitration_id, bytes(got.data), got.dlc) == (0x181, b"\x01\x02", 2)
        assert got.is_rx
        got.data[0] = 0xFF
        peer.send(can.Message(arbitration_id=0x80, data=b"\x03", is_extended_id=False))
        back = fast.recv(timeout=1.0)
        assert back is not None and (back.arbitration_id, bytes(back.data)) == (0x80, b"\x03")
    finally:
        fast.shutdown()
        peer.shutdown()


def test_lockstep_special_frames_keep_their_flags(hw: HwConfig, virtual_channel: str) -> None:
    tx, rx = _lockstep(hw, virtual_channel), _lockstep(hw, virtual_channel)
    try:
        sent = [
            can.Message(arbitration_id=0x1234567, data=b"\x01", is_extended_id=True),
            can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=8, is_extended_id=False),
            can.Message(arbitration_id=0x10, data=bytes(12), is_fd=True, is_extended_id=False),
        ]
        for m in sent:
            tx.send(m)
        got = [rx.recv(0.0) for _ in sent]
        assert all(g is not None and not isinstance(g, Frame) for g in got)
        assert [g.is_extended_id for g in got] == [True, False, False]  # type: ignore[union-attr]
        assert [g.is_remote_frame for g in got] == [False, True, False]  # type: ignore[union-attr]
        assert [g.is_fd for g in got] == [False, False, True]  # type: ignore[union-attr]
        assert got[1].dlc == 8  # type: ignore[union-attr]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_lockstep_receive_own_messages(hw: HwConfig, virtual_channel: str) -> None:
    with _lockstep(hw, virtual_channel, receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x1, data=b"\x00", is_extended_id=False))
        own = bus.recv(0.0)
        assert own is not None and not own.is_rx


def test_lockstep_recv_waits_up_to_the_timeout_and_filters(
    hw: HwConfig, virtual_channel: str
) -> None:
    rx = _lockstep(hw, virtual_channel, can_filters=[{"can_id": 0x80, "can_mask": 0x7FF}])
    tx = _lockstep(hw, virtual_channel)
    try:
        assert rx.recv(timeout=0.002) is None  # nothing: None once the timeout has passed
        tx.send(can.Message(arbitration_id=0x81, data=b"", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x80, data=b"\x07", is_extended_id=False))
        got = rx.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x80  # 0x81 filtered out
        assert rx.recv(0.0) is None
    finally:
        rx.shutdown()
        tx.shutdown()
    with pytest.raises(can.CanOperationError):
        rx.recv(0.0)
    with pytest.raises(can.CanOperationError):
        tx.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
