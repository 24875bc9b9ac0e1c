"""Why a run FAULTs: one typed reason per safety check, with its ESTOP code on the wire.

:class:`FaultReason` is the single list of fault reasons (the README's safety table is
checked against it by ``tests/runtime/test_reasons.py``). A :class:`Fault` is the text
``"<name>: <detail>"`` that summaries, logs and tests read, carrying its reason; it is
built only when a check fails, so the per-cycle path allocates nothing.
"""

from __future__ import annotations

import enum

from ..protocol.constants import EstopReason

__all__ = ["Fault", "FaultReason", "markdown_table"]


class FaultReason(enum.Enum):
    """A FAULT reason: its ESTOP ``Reason`` on the wire and what it means."""

    estop: EstopReason
    description: str

    def __new__(cls, estop: EstopReason, description: str) -> FaultReason:
        obj = object.__new__(cls)
        obj._value_ = len(cls.__members__) + 1
        obj.estop = estop
        obj.description = description
        return obj

    TILT_LIMIT = (EstopReason.TILT_LIMIT, "tilt φ beyond ±`tilt_limit_deg` while balancing")
    TILT_RATE_LIMIT = (
        EstopReason.TILT_RATE_LIMIT,
        "tilt rate φ̇ beyond ±`tilt_rate_limit_dps` while balancing",
    )
    SENSOR_TIMEOUT = (
        EstopReason.SENSOR_TIMEOUT,
        "a cyclic frame not received valid for `sensor_timeout_cycles`",
    )
    STALE = (
        EstopReason.STALE_DATA,
        "a cyclic frame repeated / answering an old SYNC for `stale_limit_cycles` in a row",
    )
    CRC_ERROR_BUDGET = (
        EstopReason.E2E_ERRORS,
        "more than `crc_error_budget` CRC errors within one second",
    )
    WRONG_SENDER = (
        EstopReason.E2E_ERRORS,
        "a sensor frame or heartbeat whose E2E sender is not the configured node",
    )
    FOREIGN_COMMAND = (
        EstopReason.E2E_ERRORS,
        "a frame on an id only this controller sends (SYNC, commands, its heartbeat) or "
        "with its sender id: another node is driving the motors",
    )
    DRIVE_FAULT = (EstopReason.DRIVE_FAULT, "a drive reports DriveState=fault or a fault bit")
    IMU_INVALID = (EstopReason.IMU_INVALID, 'IMU status "valid" bit cleared after arming')
    SENSOR_INVALID_VALUE = (
        EstopReason.SENSOR_INVALID,
        "a sensor value NaN/inf or beyond the plausible range (`sensor_max_*`)",
    )
    HEARTBEAT_TIMEOUT = (
        EstopReason.HEARTBEAT_LOST,
        "a node's heartbeat not heard for `heartbeat_timeout_s`",
    )
    NODE_FAULT = (EstopReason.NODE_FAULT, "a node's heartbeat reports NodeState=fault")
    ESTOP_RECEIVED = (EstopReason.ESTOP_RECEIVED, "another node broadcast an emergency stop")
    OVERRUN_IN_A_ROW = (EstopReason.OVERRUN, "`overrun_in_a_row` consecutive overrunning cycles")
    OVERRUN_RATE = (
        EstopReason.OVERRUN,
        "more than `overrun_per_second` overruns within one second",
    )
    TRACKING_ERROR = (
        EstopReason.TRACKING_ERROR,
        "distance pos − pos_ref beyond `max_tracking_error_m` in TRACK/HOLD",
    )
    ARM_TIMEOUT = (
        EstopReason.ARM_TIMEOUT,
        "nodes not ready or robot not upright within `arm_timeout_s`",
    )
    BUS_ERROR = (
        EstopReason.BUS_ERROR,
        "receiving failed, or two frames not sent (the last cycle's and this SYNC)",
    )
    INTERNAL_ERROR = (
        EstopReason.INTERNAL_ERROR,
        "an unexpected exception in the loop (drives commanded safe first)",
    )

    @property
    def key(self) -> str:
        """The stable lower-case name that starts the FAULT text (``tilt_limit``)."""
        return self.name.lower()


def markdown_table() -> str:
    """The README's safety table: one row per reason (name, ESTOP code, meaning)."""
    rows = ["| FAULT reason | ESTOP `Reason` on the wire | when |", "|---|---|---|"]
    for r in FaultReason:
        assert "|" not in r.description, r  # it would split the markdown row
        rows.append(f"| `{r.key}` | {r.estop.name} ({int(r.estop)}) | {r.description} |")
    return "\n".join(rows)


class Fault(str):
    """A FAULT's text, ``"<reason key>: <detail>"``, with its typed :attr:`reason`."""

    reason: FaultReason

    def __new__(cls, reason: FaultReason, detail: str) -> Fault:
        obj = super().__new__(cls, f"{reason.key}: {detail}")
        obj.reason = reason
        return obj

    def __reduce__(self) -> tuple[object, ...]:
        return (Fault, (self.reason, self.split(": ", 1)[1]))
