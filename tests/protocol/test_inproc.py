"""The in-process backend behaves like python-can's ``virtual`` bus, only cheaper."""

from __future__ import annotations

import can
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.bus import open_bus
from ballbot_rt.protocol.inproc import InProcessBus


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
