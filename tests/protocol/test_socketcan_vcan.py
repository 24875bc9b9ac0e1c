"""Kernel SocketCAN over a vcan interface (``pytest -m vcan``; tools/vcan-vm runs it in a VM).

Needs an up vcan interface: ``$BALLBOT_VCAN`` or ``vcan0`` (tests/vcan_support.py);
skipped with the reason otherwise. Each test waits at most a second, and only when failing.
"""

from __future__ import annotations

import random

import can
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import BusError
from ballbot_rt.protocol.bus import id_filters, open_bus
from ballbot_rt.protocol.codec import Codec

from ..vcan_support import VCAN, VCAN_MARKS

RECV_TIMEOUT_S = 1.0
SILENCE_S = 0.1

pytestmark = VCAN_MARKS


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=SILENCE_S)) is not None:
        out.append(msg)
    return out


def vcan_bus(hw: HwConfig, **kwargs) -> can.BusABC:
    return open_bus(hw.can, interface="socketcan", channel=VCAN, **kwargs)


def test_kernel_filters_deliver_only_configured_ids(hw: HwConfig, codec: Codec) -> None:
    # what the controller needs: sensor answers and heartbeats of the other nodes
    wanted = {
        codec[n].frame_id
        for n in ("IMU_ANGLES", "IMU_RATES", "DRIVE_X_STATUS", "DRIVE_Y_STATUS", "ESTOP")
    }
    with vcan_bus(hw) as tx, vcan_bus(hw, can_filters=id_filters(wanted)) as rx:
        drain(rx)
        for mc in codec:
            tx.send(mc.message(mc.encode_raw(3, 1, *([0] * len(mc.signals)))))
        got = sorted(m.arbitration_id for m in drain(rx))
        assert got == sorted(wanted)


@pytest.mark.parametrize("own", [False, True])
def test_own_messages(hw: HwConfig, codec: Codec, own: bool) -> None:
    sync = codec["SYNC"]
    with vcan_bus(hw, receive_own_messages=own) as a, vcan_bus(hw) as b:
        drain(a)
        drain(b)
        a.send(sync.message(sync.encode(9, 1)))
        other = b.recv(timeout=RECV_TIMEOUT_S)  # local loopback: other sockets see it
        assert other is not None and bytes(other.data) == sync.encode(9, 1)
        mine = drain(a)
        assert len(mine) == (1 if own else 0)


def _decode(mc, data, sender: int) -> tuple:
    """``decode`` checked against ``sender`` where it is implicit (docs/DESIGN.md §4.5)."""
    return mc.decode(data, sender) if mc.implicit_sender else mc.decode(data)


def test_codec_frames_round_trip_over_the_kernel(hw: HwConfig, codec: Codec) -> None:
    rng = random.Random(3)
    sent = {}
    senders: dict[int, int] = {}
    with vcan_bus(hw) as tx, vcan_bus(hw) as rx:
        drain(rx)
        for mc in codec:
            values = [
                rng.uniform(s.minimum, s.maximum)
                if not s.is_integer
                else rng.randint(s.raw_min, s.raw_max)
                for s in mc.signals
            ]
            sender = rng.randrange(1, 16)
            data = mc.encode(rng.randrange(16), sender, *values)
            senders[mc.frame_id] = sender
            sent[mc.frame_id] = _decode(mc, data, sender)
            tx.send(mc.message(data))
        received = {}
        for _ in range(len(sent)):
            msg = rx.recv(timeout=RECV_TIMEOUT_S)
            assert msg is not None
            fid = msg.arbitration_id
            received[fid] = _decode(codec.by_id[fid], msg.data, senders[fid])
        assert received == sent
        assert all(v[0] is True for v in received.values())


def test_missing_interface_message(hw: HwConfig) -> None:
    with pytest.raises(BusError, match=r"^bbnosuch0 not found — is the interface up\? use --sim$"):
        open_bus(hw.can, interface="socketcan", channel="bbnosuch0")
