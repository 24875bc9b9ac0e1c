"""Start-up of CiA 402 drives with the ``canopen`` library: NMT and SDO configuration.

Everything non-cyclic goes through ``canopen`` (docs/DESIGN.md §9.2): each drive is put
in pre-operational, identified (0x1000 says CiA 402, 0x6502 offers cyclic synchronous
torque), configured by the SDO writes of :func:`.cia402.configuration_steps` — each one
read back — and finally started by NMT. A write the drive aborts, or one it does not
answer, is a :class:`~ballbot_rt.errors.DriveSetupError` (exit 3, nothing armed) naming
the object, the value and the abort code. The cyclic PDOs are not canopen's: the loop
encodes and decodes them itself (:class:`.cia402.PdoCodec`).
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from ..errors import DriveSetupError
from .cia402 import (
    CONTROLLER_NODE_ID,
    DEVICE_PROFILE_402,
    OBJECT_FORMAT,
    SUPPORTED_MODE_CST_BIT,
    AbortConnection,
    Cia402Settings,
    NmtCommand,
    Od,
    SdoStep,
    configuration_steps,
)

log = logging.getLogger(__name__)

__all__ = [
    "Supervision",
    "configure_drive",
    "drive_label",
    "read_supervision",
    "sdo_network",
    "start_drives",
    "stop_drives",
]

#: SDO answer timeout [s] per transfer (canopen retries once).
SDO_TIMEOUT_S = 0.3
#: Receive timeout of the start-up network's notifier thread [s] (canopen's default 1 s
#: would add up to 1 s to every start-up when the notifier is stopped).
NOTIFIER_CYCLE_S = 0.02


def drive_label(node_id: int, axis_name: str = "") -> str:
    """``drive x (CiA 402 node 0x21)``: how errors name a drive."""
    axis = f"drive {axis_name}" if axis_name else "drive"
    return f"{axis} (CiA 402 node 0x{node_id:02X})"


@contextmanager
def sdo_network(bus: can.BusABC) -> Iterator[canopen.Network]:
    """A ``canopen.Network`` on ``bus`` with its notifier thread, for the start-up only.

    Use a bus handle of its own (the notifier reads every frame of it); the handle stays
    open afterwards, it is the caller's.
    """
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S  # the notifier's recv timeout bounds its stop
    network.connect()
    try:
        yield network
    finally:
        if network.notifier is not None:
            network.notifier.stop(network.NOTIFIER_SHUTDOWN_TIMEOUT)
            network.notifier = None


def _remote(network: canopen.Network, node_id: int, timeout_s: float) -> canopen.RemoteNode:
    node = network.nodes.get(node_id)
    if not isinstance(node, canopen.RemoteNode):
        # No EDS needed: the steps carry their own data types (the drive's EDS may differ).
        node = network.add_node(canopen.RemoteNode(node_id, canopen.ObjectDictionary()))
    node.sdo.RESPONSE_TIMEOUT = timeout_s
    return node


def _upload(node: canopen.RemoteNode, index: int, sub: int, fmt: str, label: str) -> int:
    try:
        data = node.sdo.upload(index, sub)
    except SdoAbortedError as exc:
        raise DriveSetupError(
            label,
            f"SDO read 0x{index:04X}:{sub:02X} aborted by the drive: abort code "
            f"0x{exc.code:08X} ({SdoAbortedError.CODES.get(exc.code, 'unknown')})",
            abort_code=exc.code,
        ) from None
    except SdoCommunicationError as exc:
        raise DriveSetupError(
            label, f"no SDO answer reading 0x{index:04X}:{sub:02X} ({exc})"
        ) from None
    size = struct.calcsize(fmt)
    if len(data) < size:
        raise DriveSetupError(
            label, f"SDO read 0x{index:04X}:{sub:02X} gave {len(data)} bytes, expected {size}"
        )
    return struct.unpack(fmt, bytes(data[:size]))[0]


def _download(node: canopen.RemoteNode, step: SdoStep, label: str) -> None:
    try:
        node.sdo.download(step.index, step.subindex, step.data())
    except SdoAbortedError as exc:
        raise DriveSetupError(
            label,
            f"SDO write {step.label()} = {step.value} rejected: abort code 0x{exc.code:08X} "
            f"({SdoAbortedError.CODES.get(exc.code, 'unknown')})",
            abort_code=exc.code,
        ) from None
    except SdoCommunicationError as exc:
        raise DriveSetupError(label, f"no SDO answer writing {step.label()} ({exc})") from None


def configure_drive(
    network: canopen.Network,
    node_id: int,
    settings: Cia402Settings,
    *,
    axis_name: str = "",
    controller_node_id: int = CONTROLLER_NODE_ID,
    sdo_timeout_s: float = SDO_TIMEOUT_S,
) -> int:
    """Identify and configure one drive over SDO (pre-operational); returns the writes done.

    Every write is read back; any refusal raises :class:`DriveSetupError`.
    """
    label = drive_label(node_id, axis_name)
    node = _remote(network, node_id, sdo_timeout_s)
    node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)
    device_type = _upload(node, Od.DEVICE_TYPE, 0, OBJECT_FORMAT[Od.DEVICE_TYPE], label)
    if device_type & 0xFFFF != DEVICE_PROFILE_402:
        raise DriveSetupError(
            label, f"0x1000 device type 0x{device_type:08X} is not a CiA 402 device"
        )
    modes = _upload(
        node, Od.SUPPORTED_DRIVE_MODES, 0, OBJECT_FORMAT[Od.SUPPORTED_DRIVE_MODES], label
    )
    if not modes & SUPPORTED_MODE_CST_BIT:
        raise DriveSetupError(
            label, f"0x6502 supported modes 0x{modes:08X} lack cyclic synchronous torque (bit 9)"
        )
    steps = configuration_steps(node_id, settings, controller_node_id)
    for step in steps:
        _download(node, step, label)
        back = _upload(node, step.index, step.subindex, step.fmt, label)
        if back != step.value:
            raise DriveSetupError(
                label, f"{step.label()} reads back {back} after writing {step.value}"
            )
        log.debug("%s: %s = %d", label, step.label(), step.value)
    log.info("%s configured (%d SDO writes)", label, len(steps))
    return len(steps)


def start_drives(network: canopen.Network, node_ids: tuple[int, ...]) -> None:
    """NMT start (operational) for each configured drive: its PDOs begin with the next SYNC."""
    for node_id in node_ids:
        _remote(network, node_id, SDO_TIMEOUT_S).nmt.send_command(NmtCommand.START)


def stop_drives(network: canopen.Network, node_ids: tuple[int, ...]) -> None:
    """NMT enter pre-operational for each drive (PDOs stop; the drive's 0x6007 reaction)."""
    for node_id in node_ids:
        _remote(network, node_id, SDO_TIMEOUT_S).nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)


@dataclass(frozen=True)
class Supervision:
    """How a drive watches the controller, read back over SDO (for ``ballbot-rt check``)."""

    consumer_node_id: int  # 0x1016:01 bits 16–23
    consumer_ms: int  # 0x1016:01 bits 0–15 (0: off)
    producer_ms: int  # 0x1017
    abort_connection: int  # 0x6007
    statusword: int  # 0x6041
    error_code: int  # 0x603F

    def problems(self, controller_node_id: int = CONTROLLER_NODE_ID) -> list[str]:
        """Why arming would be unsafe (empty: the drive stops itself if the controller dies)."""
        out = []
        if self.consumer_ms == 0:
            out.append("heartbeat consumer 0x1016:01 is off")
        elif self.consumer_node_id != controller_node_id:
            out.append(
                f"heartbeat consumer watches node 0x{self.consumer_node_id:02X}, "
                f"the controller is 0x{controller_node_id:02X}"
            )
        if self.abort_connection == AbortConnection.NO_ACTION:
            out.append("abort connection option 0x6007 is 0 (no reaction)")
        if self.producer_ms == 0:
            out.append("producer heartbeat 0x1017 is off")
        return out


def read_supervision(
    network: canopen.Network,
    node_id: int,
    *,
    axis_name: str = "",
    sdo_timeout_s: float = SDO_TIMEOUT_S,
) -> Supervision:
    """Read a drive's watchdog settings, statusword and error code over SDO."""
    label = drive_label(node_id, axis_name)
    node = _remote(network, node_id, sdo_timeout_s)

    def rd(index: int, sub: int = 0) -> int:
        return _upload(node, index, sub, OBJECT_FORMAT[index], label)

    consumer = rd(Od.CONSUMER_HEARTBEAT_TIME, 1)
    return Supervision(
        consumer_node_id=(consumer >> 16) & 0xFF,
        consumer_ms=consumer & 0xFFFF,
        producer_ms=rd(Od.PRODUCER_HEARTBEAT_TIME),
        abort_connection=rd(Od.ABORT_CONNECTION_OPTION),
        statusword=rd(Od.STATUSWORD),
        error_code=rd(Od.ERROR_CODE),
    )
