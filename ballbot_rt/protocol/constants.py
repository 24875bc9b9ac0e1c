"""Names for the wire protocol's enumerations and bits (mirror of hw_config/ballbot.dbc).

The DBC is the source of truth; ``tests/protocol/test_dbc.py`` checks that these enums
equal its value tables and signal names, so a change on one side fails the tests.
"""

from __future__ import annotations

import enum
from typing import Any

HEADER_SIGNALS: tuple[str, str, str] = ("CRC", "Counter", "Sender")
"""E2E header of every frame: CRC 0|8, Counter 8|4, Sender 12|4."""

COUNTER_MODULO = 16  # 4-bit alive counter
MAX_DLC = 8  # classic CAN


class DriveState(enum.IntEnum):
    """``DRIVE_*_STATUS.DriveState``."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2
    RESERVED = 3


class NodeState(enum.IntEnum):
    """``HEARTBEAT_*.NodeState`` (CANopen-like NMT states)."""

    BOOT = 0
    PRE_OPERATIONAL = 1
    OPERATIONAL = 2
    STOPPED = 3
    FAULT = 4


class EstopReason(enum.IntEnum):
    """``ESTOP.Reason``: why a node stopped the robot (one per safety check)."""

    UNSPECIFIED = 0
    OPERATOR = 1
    TILT_LIMIT = 2
    TILT_RATE_LIMIT = 3
    SENSOR_TIMEOUT = 4
    STALE_DATA = 5
    E2E_ERRORS = 6
    HEARTBEAT_LOST = 7
    OVERRUN = 8
    TRACKING_ERROR = 9
    DRIVE_FAULT = 10
    FALL_DETECTED = 11
    INTERNAL_ERROR = 12
    SENSOR_INVALID = 13
    IMU_INVALID = 14
    ESTOP_RECEIVED = 15
    ARM_TIMEOUT = 16
    BUS_ERROR = 17
    NODE_FAULT = 18


class DriveFault(enum.IntFlag):
    """Fault bits of ``DRIVE_*_STATUS`` (bits 58..63), packed LSB-first into one flag."""

    OVERCURRENT = 1 << 0
    OVERTEMP = 1 << 1
    ENCODER = 1 << 2
    WATCHDOG = 1 << 3
    ESTOP = 1 << 4
    UNDERVOLTAGE = 1 << 5


FAULT_SIGNALS: tuple[str, ...] = (
    "FaultOvercurrent",
    "FaultOvertemp",
    "FaultEncoder",
    "FaultWatchdog",
    "FaultEstop",
    "FaultUndervoltage",
)
"""The fault-bit signal names in DBC (and payload) order; bit i ↔ ``DriveFault(1 << i)``."""

IMU_STATUS_VALID = 0x01  # IMU_ANGLES.ImuStatus bit 0


def fault_flags(*bits: int) -> DriveFault:
    """Fold decoded fault-bit values (in :data:`FAULT_SIGNALS` order) into a flag."""
    value = 0
    for i, b in enumerate(bits):
        if b:
            value |= 1 << i
    return DriveFault(value)


def fold_fault_values(values: tuple[Any, ...], first: int) -> int:
    """The fault bits of a decoded status tuple, starting at index ``first``, as one int.

    Bit i of the result is :data:`FAULT_SIGNALS` [i] (bit 0 = overcurrent); unrolled for
    the controller's hot path (no loop, no enum).
    """
    return (
        values[first]
        | values[first + 1] << 1
        | values[first + 2] << 2
        | values[first + 3] << 3
        | values[first + 4] << 4
        | values[first + 5] << 5
    )


def fault_names(flags: int) -> tuple[str, ...]:
    """Lower-case names of the fault bits set in ``flags`` (``("watchdog",)``)."""
    return tuple(f.name.lower() for f in DriveFault if flags & f)  # type: ignore[union-attr]


def fault_bits(flags: int) -> tuple[int, ...]:
    """The inverse of :func:`fault_flags`: one 0/1 per fault signal, for ``encode``."""
    return tuple((flags >> i) & 1 for i in range(len(FAULT_SIGNALS)))


def heartbeat_message(node: str) -> str:
    """Name of the heartbeat message of a node named in ``can.nodes`` (``drive_x`` → …)."""
    return f"HEARTBEAT_{node.upper()}"
