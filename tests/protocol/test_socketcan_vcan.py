"""Kernel SocketCAN over a vcan interface (``pytest -m vcan``; tools/vcan-vm runs it in a VM).

Needs an up vcan interface: ``$BALLBOT_VCAN`` or ``vcan0``
(``sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 up``).
Skipped with the reason otherwise. Each test waits at most a second, and only when failing.
"""

from __future__ import annotations

import os
import random
import socket
from pathlib import Path

import can
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import BusError
from ballbot_rt.protocol.bus import id_filters, open_bus
from ballbot_rt.protocol.codec import Codec

VCAN = os.environ.get("BALLBOT_VCAN", "vcan0")
RECV_TIMEOUT_S = 1.0
SILENCE_S = 0.1


def _vcan_unavailable() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "no SocketCAN on this platform"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"kernel has no SocketCAN (AF_CAN: {exc.strerror})"
    ifdir = Path("/sys/class/net") / VCAN
    if not ifdir.exists():
        return f"no {VCAN} interface (set $BALLBOT_VCAN or create vcan0)"
    try:
        if not int((ifdir / "flags").read_text(), 16) & 0x1:
            return f"{VCAN} is down (ip link set {VCAN} up)"
    except (OSError, ValueError):
        pass
    return None


_REASON = _vcan_unavailable()
pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(_REASON is not None, reason=f"needs vcan: {_REASON}"),
]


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


def test_codec_frames_round_trip_over_the_kernel(hw: HwConfig, codec: Codec) -> None:
    rng = random.Random(3)
    sent = {}
    with vcan_bus(hw) as tx, vcan_bus(hw) as rx:
        drain(rx)
        for mc in codec:
            values = [
                rng.uniform(s.minimum, s.maximum)
                if not s.is_integer
                else rng.randint(s.raw_min, s.raw_max)
                for s in mc.signals
            ]
            data = mc.encode(rng.randrange(16), rng.randrange(1, 16), *values)
            sent[mc.frame_id] = mc.decode(data)
            tx.send(mc.message(data))
        received = {}
        for _ in range(len(sent)):
            msg = rx.recv(timeout=RECV_TIMEOUT_S)
            assert msg is not None
            received[msg.arbitration_id] = codec.by_id[msg.arbitration_id].decode(msg.data)
        assert received == sent
        assert all(v[0] is True for v in received.values())


def test_missing_interface_message(hw: HwConfig) -> None:
    with pytest.raises(BusError, match=r"^bbnosuch0 not found — is the interface up\? use --sim$"):
        open_bus(hw.can, interface="socketcan", channel="bbnosuch0")
