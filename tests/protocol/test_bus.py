"""Bus factory: virtual buses exchange frames, filters, own messages, config precedence, errors."""

from __future__ import annotations

import dataclasses
import errno
from pathlib import Path

import can
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import BusError
from ballbot_rt.protocol import bus as bus_mod
from ballbot_rt.protocol.bus import id_filters, open_bus
from ballbot_rt.protocol.codec import Codec

RECV_TIMEOUT_S = 1.0  # generous: only reached when a test is about to fail
SILENCE_S = 0.05  # how long "nothing arrives" is watched


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=SILENCE_S)) is not None:
        out.append(msg)
    return out


def test_two_virtual_handles_exchange_a_frame(hw: HwConfig, codec: Codec, virtual_channel: str):
    with (
        open_bus(hw.can, interface="virtual", channel=virtual_channel) as a,
        open_bus(hw.can, interface="virtual", channel=virtual_channel) as b,
    ):
        mc = codec["IMU_ANGLES"]
        a.send(mc.message(mc.encode(4, hw.can.nodes["imu"], 1.25, -0.5, 45.0, 1)))
        msg = b.recv(timeout=RECV_TIMEOUT_S)
        assert msg is not None
        assert msg.arbitration_id == mc.frame_id and not msg.is_extended_id
        assert codec.by_id[msg.arbitration_id].decode(msg.data) == (True, 4, 2, 1.25, -0.5, 45.0, 1)
        assert drain(a) == []  # receive_own_messages is off in hw_config


def test_filters_pass_only_the_configured_ids(hw: HwConfig, codec: Codec, virtual_channel: str):
    wanted = {codec["SYNC"].frame_id, codec["DRIVE_CMD"].frame_id, codec["ESTOP"].frame_id}
    with (
        open_bus(hw.can, interface="virtual", channel=virtual_channel) as tx,
        open_bus(
            hw.can, interface="virtual", channel=virtual_channel, can_filters=id_filters(wanted)
        ) as rx,
    ):
        for mc in codec:
            tx.send(mc.message(mc.encode_raw(0, 1, *([0] * len(mc.signals)))))
        got = [m.arbitration_id for m in drain(rx)]
        assert sorted(got) == sorted(wanted)


def test_id_filters() -> None:
    assert id_filters([0x102, 0x080, 0x102]) == [
        {"can_id": 0x080, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x102, "can_mask": 0x7FF, "extended": False},
    ]


@pytest.mark.parametrize("own", [True, False])
def test_receive_own_messages(hw: HwConfig, codec: Codec, virtual_channel: str, own: bool):
    with (
        open_bus(
            hw.can, interface="virtual", channel=virtual_channel, receive_own_messages=own
        ) as a,
        open_bus(hw.can, interface="virtual", channel=virtual_channel) as b,
    ):
        sync = codec["SYNC"]
        a.send(sync.message(sync.encode(1, 1)))
        assert b.recv(timeout=RECV_TIMEOUT_S) is not None  # it went out
        own_frames = drain(a)
        assert len(own_frames) == (1 if own else 0)


def test_receive_own_messages_from_config(hw: HwConfig, virtual_channel: str) -> None:
    cfg = dataclasses.replace(hw.can, receive_own_messages=True)
    with open_bus(cfg, interface="virtual", channel=virtual_channel) as a:
        a.send(can.Message(arbitration_id=0x080, is_extended_id=False, data=b"\x00\x11"))
        assert a.recv(timeout=RECV_TIMEOUT_S) is not None


def test_python_can_config_ignored_by_default(
    hw: HwConfig, virtual_channel: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "bogus7")
    cfg = dataclasses.replace(hw.can, interface="virtual", channel=virtual_channel)
    with open_bus(cfg) as b:
        assert b.channel_info == f"Virtual bus channel {virtual_channel}"


def test_python_can_config_used_when_asked(
    hw: HwConfig, virtual_channel: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", virtual_channel)
    cfg = dataclasses.replace(hw.can, use_can_rc=True)  # hw_config says socketcan can0
    with open_bus(cfg) as b:
        assert b.channel_info == f"Virtual bus channel {virtual_channel}"
    # explicit arguments still win over the user's configuration
    with open_bus(cfg, channel=virtual_channel + "-x") as b:
        assert b.channel_info == f"Virtual bus channel {virtual_channel}-x"


def test_unsupported_interface(hw: HwConfig) -> None:
    with pytest.raises(BusError, match=r"unsupported CAN interface 'pcan' \(supported: socketcan"):
        open_bus(hw.can, interface="pcan", channel="PCAN_USBBUS1")


def test_socketcan_missing_channel_says_what_to_do(hw: HwConfig) -> None:
    # Real: on this machine (no AF_CAN) and on any Linux without such an interface.
    with pytest.raises(BusError, match=r"^bbnosuch0 not found — is the interface up\? use --sim"):
        open_bus(hw.can, interface="socketcan", channel="bbnosuch0")


def test_socketcan_default_channel_from_config(hw: HwConfig, monkeypatch) -> None:
    monkeypatch.setattr(bus_mod, "_SYS_NET", Path("/nonexistent-sysfs"))
    seen = {}

    def fake_bus(**kwargs):
        seen.update(kwargs)
        raise OSError(errno.ENODEV, "No such device")

    monkeypatch.setattr(bus_mod, "_af_can_problem", lambda: None)
    monkeypatch.setattr(can, "Bus", fake_bus)
    with pytest.raises(BusError, match=r"^can0 not found — is the interface up\? use --sim$"):
        open_bus(hw.can)
    assert seen["interface"] == "socketcan" and seen["channel"] == "can0"
    assert seen["ignore_config"] is True
    assert seen["receive_own_messages"] is False


def test_kernel_without_af_can(hw: HwConfig, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_af_can(*args, **kwargs):
        raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")

    monkeypatch.setattr(bus_mod.socket, "socket", no_af_can)
    with pytest.raises(BusError, match=r"bbnosuch0 not found .* no SocketCAN support: AF_CAN"):
        open_bus(hw.can, interface="socketcan", channel="bbnosuch0")
    with pytest.raises(BusError, match=r"cannot open socketcan lo: this kernel has no SocketCAN"):
        open_bus(hw.can, interface="socketcan", channel="lo")  # exists, but no AF_CAN


def _fake_sysfs(root: Path, name: str, iftype: int, flags: int) -> None:
    d = root / name
    d.mkdir(parents=True)
    (d / "type").write_text(f"{iftype}\n")
    (d / "flags").write_text(f"0x{flags:x}\n")


def test_interface_down_or_not_can(hw: HwConfig, tmp_path: Path, monkeypatch) -> None:
    _fake_sysfs(tmp_path, "vcan7", 280, 0x80)  # CAN, not IFF_UP
    _fake_sysfs(tmp_path, "can3", 280, 0x80)
    _fake_sysfs(tmp_path, "eth9", 1, 0x1003)  # Ethernet, up
    monkeypatch.setattr(bus_mod, "_SYS_NET", tmp_path)
    monkeypatch.setattr(bus_mod, "_af_can_problem", lambda: None)
    with pytest.raises(
        BusError, match=r"vcan7 is down — bring it up \(sudo ip link set vcan7 up\)"
    ):
        open_bus(hw.can, interface="socketcan", channel="vcan7")
    with pytest.raises(BusError, match=r"type can bitrate 1000000"):
        open_bus(hw.can, interface="socketcan", channel="can3")
    with pytest.raises(BusError, match=r"eth9 is not a CAN interface"):
        open_bus(hw.can, interface="socketcan", channel="eth9")


@pytest.mark.parametrize(
    ("err", "expected"),
    [
        (errno.ENODEV, r"^can0 not found — is the interface up\? use --sim$"),
        (errno.EAFNOSUPPORT, r"no SocketCAN support"),
        (errno.ENETDOWN, r"can0 is down"),
        (errno.EPERM, r"cannot open socketcan can0: Operation not permitted"),
    ],
)
def test_python_can_os_errors_become_bus_errors(
    hw: HwConfig, monkeypatch: pytest.MonkeyPatch, err: int, expected: str
) -> None:
    """python-can raises a bare OSError from bind(); the user must see one clear line."""

    def failing_bus(**kwargs):
        raise OSError(err, bus_mod.os.strerror(err))

    monkeypatch.setattr(bus_mod, "_SYS_NET", Path("/nonexistent-sysfs"))
    monkeypatch.setattr(bus_mod, "_af_can_problem", lambda: None)
    monkeypatch.setattr(can, "Bus", failing_bus)
    with pytest.raises(BusError, match=expected):
        open_bus(hw.can)
