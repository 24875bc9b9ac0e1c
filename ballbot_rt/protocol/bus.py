"""python-can bus factory for the robot's CAN link (docs/DESIGN.md §4.6).

``open_bus(cfg.can)`` builds a python-can bus from hw_config, with explicit arguments
winning over the config (the CLIs pass ``--interface``/``--channel``). python-can's own
configuration (``can.rc``, ``$CAN_INTERFACE``/``$CAN_CHANNEL``, ``~/.canrc``) is
ignored (``ignore_config=True``) unless ``can.use_can_rc`` is set; then it supplies
interface, channel and interface options the arguments do not give (hw_config is the
fallback). It is resolved here, so the result is validated the same way.

Supported interfaces: ``socketcan`` (kernel SocketCAN: can0 on the robot, vcan0 for
HIL) and ``virtual`` (python-can's in-process bus: tests and ``--sim``). Failures raise
:class:`~ballbot_rt.errors.BusError` with one line saying what to do; python-can itself
raises a bare ``OSError`` (ENODEV for a missing interface, EAFNOSUPPORT on a kernel
without AF_CAN) and logs at ERROR level, which is not what a robot operator should read.

Kernel filters: ``can_filters`` (e.g. :func:`id_filters`) make a socketcan node receive
only the ids it needs — the kernel drops the rest before Python ever sees them. On the
virtual bus python-can applies the same filters in software.

SocketCAN bitrate is a property of the network interface, set when it is brought up
(``ip link set can0 up type can bitrate 1000000``); python-can's socketcan backend
cannot set it and ignores ``bitrate``.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import socket
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from ..errors import BusError

if TYPE_CHECKING:
    from ..config import CanConfig

SUPPORTED_INTERFACES: tuple[str, ...] = ("socketcan", "virtual")
STANDARD_MASK = 0x7FF
_ARPHRD_CAN = 280  # /sys/class/net/<if>/type of a CAN interface (linux/if_arp.h)
_IFF_UP = 0x1
_SYS_NET = Path("/sys/class/net")


def id_filters(frame_ids: Iterable[int]) -> list[dict[str, Any]]:
    """python-can filters passing exactly these standard (11-bit) ids."""
    return [
        {"can_id": int(i), "can_mask": STANDARD_MASK, "extended": False}
        for i in sorted(set(frame_ids))
    ]


def open_bus(
    can_cfg: CanConfig,
    *,
    interface: str | None = None,
    channel: str | None = None,
    receive_own_messages: bool | None = None,
    can_filters: Sequence[dict[str, Any]] | None = None,
    lockstep: bool = False,
) -> can.BusABC:
    """Open the configured bus; keyword arguments override ``can_cfg``.

    ``lockstep`` (``virtual`` only): the in-process lockstep transport
    (:class:`~.inproc.LockstepBus`, one shared frame per send, docs/DESIGN.md §5.8).

    Raises :class:`BusError` when the interface is unsupported or the channel cannot be
    opened (missing, down, not a CAN device, no SocketCAN in the kernel).
    """
    given: dict[str, Any] = {}
    if interface is not None:
        given["interface"] = interface
    if channel is not None:
        given["channel"] = channel
    if can_cfg.use_can_rc:
        # The user asked for their python-can configuration: it supplies interface and
        # channel when no argument does; hw_config is the fallback.
        try:
            resolved = can.util.load_config(config=dict(given))
        except Exception as exc:  # python-can raises several types for bad config files
            raise BusError(f"python-can configuration (can.rc): {exc}") from None
        resolved = {k: v for k, v in resolved.items() if v is not None}
    else:
        resolved = dict(given)
    resolved.setdefault("interface", can_cfg.interface)
    resolved.setdefault("channel", can_cfg.channel)
    resolved.setdefault("bitrate", can_cfg.bitrate)
    resolved["receive_own_messages"] = (
        can_cfg.receive_own_messages if receive_own_messages is None else receive_own_messages
    )
    if can_filters is not None:
        resolved["can_filters"] = list(can_filters)

    iface = str(resolved.pop("interface"))
    chan = str(resolved.pop("channel"))
    if iface not in SUPPORTED_INTERFACES:
        raise BusError(
            f"unsupported CAN interface {iface!r} (supported: {', '.join(SUPPORTED_INTERFACES)})"
        )
    if iface == "socketcan":
        _check_socketcan(chan, int(resolved.get("bitrate", can_cfg.bitrate)))
    # python-can logs the OSError at ERROR level before re-raising; we report it ourselves.
    sc_log = logging.getLogger("can.interfaces.socketcan.socketcan")
    saved_disabled = sc_log.disabled
    sc_log.disabled = True
    try:
        if iface == "virtual":
            # python-can's virtual bus with a cheaper per-receiver copy (inproc.py); in
            # lockstep one shared frame for every receiver.
            from .inproc import InProcessBus, LockstepBus

            if lockstep:
                return LockstepBus(channel=chan, **resolved)
            return InProcessBus(channel=chan, **resolved)
        return can.Bus(interface=iface, channel=chan, ignore_config=True, **resolved)
    except OSError as exc:
        raise BusError(_socketcan_problem(chan, exc)) from None
    except can.CanError as exc:
        raise BusError(f"{iface} {chan}: {exc}") from None
    finally:
        sc_log.disabled = saved_disabled


def _af_can_problem() -> str | None:
    """Why this machine cannot make SocketCAN sockets (None if it can)."""
    if not sys.platform.startswith("linux") or not hasattr(socket, "AF_CAN"):
        return "socketcan needs Linux (this is " + sys.platform + ")"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return "this kernel has no SocketCAN support: AF_CAN unavailable, try modprobe can_raw"
        return f"cannot create a SocketCAN socket ({exc.strerror})"
    s.close()
    return None


def _check_socketcan(channel: str, bitrate: int) -> None:
    """Explain a socketcan channel that cannot work, before python-can tries it."""
    af_problem = _af_can_problem()
    ifdir = _SYS_NET / channel
    sysfs = _SYS_NET.is_dir() and channel and "/" not in channel
    if sysfs and not ifdir.exists():
        extra = f" ({af_problem})" if af_problem else ""
        raise BusError(f"{channel} not found — is the interface up? use --sim{extra}")
    if af_problem:
        raise BusError(f"cannot open socketcan {channel}: {af_problem}; use --sim")
    if sysfs:
        with contextlib.suppress(OSError, ValueError):
            if int((ifdir / "type").read_text().strip()) != _ARPHRD_CAN:
                raise BusError(f"{channel} is not a CAN interface; use --sim")
        with contextlib.suppress(OSError, ValueError):
            if not int((ifdir / "flags").read_text().strip(), 16) & _IFF_UP:
                how = (
                    f"sudo ip link set {channel} up"
                    if channel.startswith("vcan")
                    else f"sudo ip link set {channel} up type can bitrate {bitrate}"
                )
                raise BusError(f"{channel} is down — bring it up ({how}) or use --sim")


def _socketcan_problem(channel: str, exc: OSError) -> str:
    if exc.errno == errno.ENODEV:
        return f"{channel} not found — is the interface up? use --sim"
    if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
        return f"cannot open socketcan {channel}: this kernel has no SocketCAN support; use --sim"
    if exc.errno == errno.ENETDOWN:
        return f"{channel} is down — bring it up (ip link set {channel} up) or use --sim"
    reason = exc.strerror or os.strerror(exc.errno or 0) or str(exc)
    return f"cannot open socketcan {channel}: {reason}"
