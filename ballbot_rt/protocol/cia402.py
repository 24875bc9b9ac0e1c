"""CiA 402 over CANopen (CiA 301): objects, power state machine, cyclic PDO codec, id plan.

The facts of the CiA 402 drive profile in one place (docs/DESIGN.md §9.2): object
indices, controlword commands and statusword states, the pure power state machine (the
simulated drive runs it, the controller's status decoder reads it), the cyclic PDO
layout and its codec (one precompiled ``struct.Struct`` per PDO, like :mod:`.codec`; the
loop's per-cycle side is :mod:`.cia402_link`), the CiA 301 SYNC encoder, EMCY decoding,
the node/COB-ID plan and the per-cycle frame lengths for the bus load. The non-cyclic
side (NMT, SDO configuration) is :mod:`.cia402_setup`; the object types are those of
``hw_config/cia402_drive.eds`` (``tests/protocol/test_cia402.py`` checks both against
the ``canopen`` library).
"""

from __future__ import annotations

import enum
import math
import numbers
import struct
from dataclasses import dataclass
from pathlib import Path

from ..errors import ProtocolError

__all__ = [
    "COB_ID_SYNC",
    "CONTROLLER_NODE_ID",
    "CW_FAULT_RESET_BIT",
    "DEFAULT_DRIVE_NODE_IDS",
    "DEVICE_PROFILE_402",
    "EDS_PATH",
    "EMCY_CLASSES",
    "EMCY_CODES",
    "EMCY_FRAME",
    "EMCY_HEARTBEAT_ERROR",
    "EMCY_PDO_LENGTH",
    "EMCY_SYNC_LENGTH",
    "HEARTBEAT_OPERATIONAL",
    "MODE_CYCLIC_SYNCHRONOUS_TORQUE",
    "OBJECT_FORMAT",
    "PDOS",
    "PDO_COB_ID_INVALID",
    "RPDO1",
    "SUPPORTED_MODE_CST_BIT",
    "SW_REMOTE",
    "SW_VOLTAGE_ENABLED",
    "SW_WARNING",
    "SYNC_OVERFLOW_MAX",
    "TPDO1",
    "TPDO2",
    "TRANSMISSION_EVERY_SYNC",
    "AbortConnection",
    "Cia402Ids",
    "Cia402Settings",
    "Command",
    "CommandCodec",
    "DriveScaling",
    "NmtCommand",
    "NmtState",
    "Od",
    "PdoCodec",
    "PdoLayout",
    "PowerState",
    "SdoStep",
    "StatusFault",
    "SyncEncoder",
    "check_status",
    "cia402_can_ids",
    "configuration_steps",
    "cycle_frame_dlcs",
    "decode_emcy",
    "decode_power_state",
    "emcy_description",
    "emcy_reason",
    "enable_controlword",
    "next_power_state",
    "quick_stop_stays_active",
    "status_reason",
    "statusword",
]

#: The EDS written for the simulated drive (docs/DESIGN.md §9.2).
EDS_PATH = Path(__file__).resolve().parents[2] / "hw_config" / "cia402_drive.eds"

#: CiA 402 device profile number in the low 16 bits of 0x1000 (device type).
DEVICE_PROFILE_402 = 402
#: Bit of 0x6502 (supported drive modes) that says cyclic synchronous torque.
SUPPORTED_MODE_CST_BIT = 1 << 9
#: Mode of operation 0x6060/0x6061: cyclic synchronous torque.
MODE_CYCLIC_SYNCHRONOUS_TORQUE = 10
#: PDO transmission type 1: synchronous, every SYNC (CiA 301 §7.5.2.35).
TRANSMISSION_EVERY_SYNC = 1
#: COB-ID bit 31 of a PDO communication parameter: PDO not valid (disabled).
PDO_COB_ID_INVALID = 0x8000_0000
#: Largest SYNC counter overflow value 0x1019 (0: SYNC without counter; 1 is reserved).
SYNC_OVERFLOW_MAX = 240


class Od(enum.IntEnum):
    """Object indices the profile uses (CiA 301 communication, CiA 402 device profile)."""

    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    COB_ID_SYNC = 0x1005
    COMMUNICATION_CYCLE_PERIOD = 0x1006  # µs
    SYNC_WINDOW_LENGTH = 0x1007  # µs
    COB_ID_EMCY = 0x1014
    CONSUMER_HEARTBEAT_TIME = 0x1016  # :01 = node id << 16 | time ms
    PRODUCER_HEARTBEAT_TIME = 0x1017  # ms
    IDENTITY = 0x1018
    SYNC_COUNTER_OVERFLOW = 0x1019
    RPDO1_COMMUNICATION = 0x1400
    RPDO1_MAPPING = 0x1600
    TPDO1_COMMUNICATION = 0x1800
    TPDO2_COMMUNICATION = 0x1801
    TPDO1_MAPPING = 0x1A00
    TPDO2_MAPPING = 0x1A01
    ABORT_CONNECTION_OPTION = 0x6007
    ERROR_CODE = 0x603F
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    QUICK_STOP_OPTION = 0x605A
    MODES_OF_OPERATION = 0x6060
    MODES_OF_OPERATION_DISPLAY = 0x6061
    POSITION_ACTUAL = 0x6064  # increments
    VELOCITY_ACTUAL = 0x606C  # increments/s (this drive's velocity unit)
    TARGET_TORQUE = 0x6071  # per mille of 0x6076
    MAX_TORQUE = 0x6072  # per mille of 0x6076
    MOTOR_RATED_CURRENT = 0x6075  # mA
    MOTOR_RATED_TORQUE = 0x6076  # mN·m
    TORQUE_ACTUAL = 0x6077  # per mille of 0x6076
    CURRENT_ACTUAL = 0x6078  # per mille of 0x6075
    SUPPORTED_DRIVE_MODES = 0x6502


#: struct format of each object's data type (the EDS's DataType; checked in the tests).
OBJECT_FORMAT: dict[int, str] = {
    Od.DEVICE_TYPE: "<I",
    Od.ERROR_REGISTER: "<B",
    Od.COB_ID_SYNC: "<I",
    Od.COMMUNICATION_CYCLE_PERIOD: "<I",
    Od.SYNC_WINDOW_LENGTH: "<I",
    Od.COB_ID_EMCY: "<I",
    Od.CONSUMER_HEARTBEAT_TIME: "<I",
    Od.PRODUCER_HEARTBEAT_TIME: "<H",
    Od.SYNC_COUNTER_OVERFLOW: "<B",
    Od.ABORT_CONNECTION_OPTION: "<h",
    Od.ERROR_CODE: "<H",
    Od.CONTROLWORD: "<H",
    Od.STATUSWORD: "<H",
    Od.QUICK_STOP_OPTION: "<h",
    Od.MODES_OF_OPERATION: "<b",
    Od.MODES_OF_OPERATION_DISPLAY: "<b",
    Od.POSITION_ACTUAL: "<i",
    Od.VELOCITY_ACTUAL: "<i",
    Od.TARGET_TORQUE: "<h",
    Od.MAX_TORQUE: "<H",
    Od.MOTOR_RATED_CURRENT: "<I",
    Od.MOTOR_RATED_TORQUE: "<I",
    Od.TORQUE_ACTUAL: "<h",
    Od.CURRENT_ACTUAL: "<h",
    Od.SUPPORTED_DRIVE_MODES: "<I",
}


# --- power state machine (CiA 402 §6.1) -------------------------------------------------


class Command(enum.IntEnum):
    """Controlword 0x6040 commands (bits 0 switch on, 1 enable voltage, 2 quick stop (low
    active), 3 enable operation, 7 fault reset)."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007  # also "disable operation" from Operation enabled
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080  # acts on the rising edge of bit 7


CW_FAULT_RESET_BIT = 0x0080


class PowerState(enum.Enum):
    """The eight states of the CiA 402 power state machine: (statusword mask, value)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def mask(self) -> int:
        """Statusword bits that identify the state."""
        return self.value[0]

    @property
    def bits(self) -> int:
        """Value of the masked statusword bits in this state."""
        return self.value[1]


# Statusword bits beyond the state (CiA 402 §6.1.5).
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200

#: Decode order: the 0x6F states first (they are the more specific masks).
_DECODE_ORDER = (
    PowerState.OPERATION_ENABLED,
    PowerState.READY_TO_SWITCH_ON,
    PowerState.SWITCHED_ON,
    PowerState.QUICK_STOP_ACTIVE,
    PowerState.FAULT,
    PowerState.FAULT_REACTION_ACTIVE,
    PowerState.SWITCH_ON_DISABLED,
    PowerState.NOT_READY_TO_SWITCH_ON,
)
#: Every statusword state bit pattern (bits 0–3, 5, 6) → its state (the 128-entry table
#: keeps :func:`decode_power_state` one lookup on the loop thread; None: not a state).
_STATE_TABLE: tuple[PowerState | None, ...] = tuple(
    next((s for s in _DECODE_ORDER if (sw & s.mask) == s.bits), None)
    for sw in (((k & 0x0F) | ((k & 0x30) << 1)) for k in range(64))
)


def decode_power_state(sw: int) -> PowerState | None:
    """The power state a statusword reports (None: a bit pattern CiA 402 does not define)."""
    return _STATE_TABLE[(sw & 0x0F) | ((sw >> 1) & 0x30)]


_VOLTAGE_ON = frozenset(
    (
        PowerState.READY_TO_SWITCH_ON,
        PowerState.SWITCHED_ON,
        PowerState.OPERATION_ENABLED,
        PowerState.QUICK_STOP_ACTIVE,
    )
)


def statusword(state: PowerState, *, remote: bool = True, warning: bool = False) -> int:
    """The statusword a drive in ``state`` reports (voltage-enabled bit per state)."""
    sw = state.bits
    if state in _VOLTAGE_ON:
        sw |= SW_VOLTAGE_ENABLED
    if remote:
        sw |= SW_REMOTE
    if warning:
        sw |= SW_WARNING
    return sw


def _is_shutdown(cw: int) -> bool:
    return (cw & 0x87) == 0x06


def _is_switch_on(cw: int) -> bool:  # also "disable operation"
    return (cw & 0x8F) == 0x07


def _is_enable_operation(cw: int) -> bool:
    return (cw & 0x8F) == 0x0F


def _is_disable_voltage(cw: int) -> bool:
    return (cw & 0x82) == 0x00


def _is_quick_stop(cw: int) -> bool:
    return (cw & 0x86) == 0x02


def quick_stop_stays_active(quick_stop_option: int) -> bool:
    """0x605A codes 5–8 stay in Quick stop active; 0–4 end in Switch on disabled."""
    return 5 <= quick_stop_option <= 8


def next_power_state(
    state: PowerState, cw: int, previous_cw: int, quick_stop_option: int = 2
) -> PowerState:
    """The state after the drive receives controlword ``cw`` (CiA 402 transitions 2–12, 15, 16).

    Pure: the simulated drive calls it on every controlword; ``previous_cw`` gives the
    fault-reset edge (bit 7 0 → 1). Automatic transitions (0, 1, 13, 14, the end of a
    quick stop) are the drive's, not a command's.
    """
    P = PowerState
    if state is P.FAULT:
        rising = (cw & CW_FAULT_RESET_BIT) and not (previous_cw & CW_FAULT_RESET_BIT)
        return P.SWITCH_ON_DISABLED if rising else state  # 15
    if cw & CW_FAULT_RESET_BIT:
        return state  # bit 7 outside FAULT: no command (the commands all have bit 7 = 0)
    if state is P.SWITCH_ON_DISABLED:
        return P.READY_TO_SWITCH_ON if _is_shutdown(cw) else state  # 2
    if state is P.READY_TO_SWITCH_ON:
        if _is_disable_voltage(cw) or _is_quick_stop(cw):
            return P.SWITCH_ON_DISABLED  # 7
        if _is_switch_on(cw):
            return P.SWITCHED_ON  # 3
        if _is_enable_operation(cw):
            return P.OPERATION_ENABLED  # 3 + 4 ("switch on + enable operation")
        return state
    if state is P.SWITCHED_ON:
        if _is_disable_voltage(cw) or _is_quick_stop(cw):
            return P.SWITCH_ON_DISABLED  # 10
        if _is_shutdown(cw):
            return P.READY_TO_SWITCH_ON  # 6
        if _is_enable_operation(cw):
            return P.OPERATION_ENABLED  # 4
        return state
    if state is P.OPERATION_ENABLED:
        if _is_disable_voltage(cw):
            return P.SWITCH_ON_DISABLED  # 9
        if _is_quick_stop(cw):
            return P.QUICK_STOP_ACTIVE  # 11
        if _is_shutdown(cw):
            return P.READY_TO_SWITCH_ON  # 8
        if _is_switch_on(cw):
            return P.SWITCHED_ON  # 5
        return state
    if state is P.QUICK_STOP_ACTIVE:
        if _is_disable_voltage(cw):
            return P.SWITCH_ON_DISABLED  # 12
        if _is_enable_operation(cw) and quick_stop_stays_active(quick_stop_option):
            return P.OPERATION_ENABLED  # 16
        return state
    return state  # NOT_READY_TO_SWITCH_ON, FAULT_REACTION_ACTIVE: automatic only


def enable_controlword(sw: int, previous_cw: int) -> int:
    """The controlword that moves a drive one step towards Operation enabled.

    Fault reset → shutdown → switch on → enable operation; from Quick stop active via
    disable voltage (canopen's ``p402`` path). A fault reset acts on an edge, so after
    one that did not clear the fault the next word is 0 (bit 7 low) and then reset again.
    """
    state = decode_power_state(sw)
    P = PowerState
    if state is P.FAULT:
        return Command.DISABLE_VOLTAGE if previous_cw & CW_FAULT_RESET_BIT else Command.FAULT_RESET
    if state is P.SWITCH_ON_DISABLED:
        return Command.SHUTDOWN
    if state is P.READY_TO_SWITCH_ON:
        return Command.SWITCH_ON
    if state in (P.SWITCHED_ON, P.OPERATION_ENABLED):
        return Command.ENABLE_OPERATION
    return Command.DISABLE_VOLTAGE  # QSA, FRA, not ready, undefined bits


# --- status decoder (the controller's view) ---------------------------------------------


class StatusFault(enum.Enum):
    """Why a statusword says the drive is not delivering torque (a named fault reason)."""

    DRIVE_FAULT = "drive in FAULT"
    FAULT_REACTION = "drive in FAULT REACTION ACTIVE"
    QUICK_STOP = "drive in QUICK STOP ACTIVE"
    DROPPED_OUT = "drive left OPERATION ENABLED"
    UNDEFINED = "statusword is no CiA 402 state"


def check_status(sw: int, *, armed: bool = True) -> StatusFault | None:
    """None when the drive is where it should be, else the named fault.

    ``armed``: the controller expects Operation enabled (after the enable sequence);
    unarmed, only FAULT, a fault reaction and an undefined word are faults.
    """
    state = decode_power_state(sw)
    if state is PowerState.OPERATION_ENABLED:
        return None
    if state is PowerState.FAULT:
        return StatusFault.DRIVE_FAULT
    if state is PowerState.FAULT_REACTION_ACTIVE:
        return StatusFault.FAULT_REACTION
    if state is None:
        return StatusFault.UNDEFINED
    if not armed:
        return None
    if state is PowerState.QUICK_STOP_ACTIVE:
        return StatusFault.QUICK_STOP
    return StatusFault.DROPPED_OUT


def status_reason(fault: StatusFault, sw: int, axis_name: str = "") -> str:
    """One-line fault reason: ``drive x: drive left OPERATION ENABLED (statusword 0x0240, …)``."""
    state = decode_power_state(sw)
    where = f"drive {axis_name}: " if axis_name else ""
    now = state.name.replace("_", " ") if state is not None else "undefined"
    return f"{where}{fault.value} (statusword 0x{sw:04X}, {now})"


# --- EMCY (CiA 301 §7.2.7) --------------------------------------------------------------

EMCY_FRAME = struct.Struct("<HB5s")
#: CiA 301 emergency error codes the profile names (class descriptions below).
EMCY_HEARTBEAT_ERROR = 0x8130  # life guard / heartbeat error
EMCY_SYNC_LENGTH = 0x8240  # unexpected SYNC data length
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_CODES: dict[int, str] = {
    0x0000: "error reset / no error",
    0x8110: "CAN overrun",
    0x8120: "CAN in error passive mode",
    EMCY_HEARTBEAT_ERROR: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    EMCY_PDO_LENGTH: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    EMCY_SYNC_LENGTH: "unexpected SYNC data length",
    0x8611: "following error",
    0x2310: "continuous over-current",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4310: "drive temperature too high",
    0x7305: "incremental sensor 1 fault",
}
#: Error-code classes (code, mask, text): CiA 301 Table 21, as canopen's EmcyError has them.
EMCY_CLASSES: tuple[tuple[int, int, str], ...] = (
    (0x0000, 0xFF00, "error reset / no error"),
    (0x1000, 0xFF00, "generic error"),
    (0x2000, 0xF000, "current"),
    (0x3000, 0xF000, "voltage"),
    (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"),
    (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"),
    (0x8000, 0xF000, "monitoring"),
    (0x9000, 0xFF00, "external error"),
    (0xF000, 0xFF00, "additional functions"),
    (0xFF00, 0xFF00, "device specific"),
)


def decode_emcy(data: bytes | bytearray) -> tuple[int, int, bytes]:
    """EMCY payload → (error code, error register 0x1001, manufacturer bytes)."""
    if len(data) != EMCY_FRAME.size:
        raise ProtocolError(f"EMCY frame has {len(data)} bytes, CiA 301 says 8")
    code, register, vendor = EMCY_FRAME.unpack(data)
    return code, register, vendor


def emcy_description(code: int) -> str:
    """What an EMCY error code means: the specific code if known, else its class."""
    if code in EMCY_CODES:
        return EMCY_CODES[code]
    for value, mask, text in EMCY_CLASSES:
        if code & mask == value:
            return text
    return "unknown"


def emcy_reason(code: int, register: int, axis_name: str = "") -> str:
    """One-line fault reason with the error code: ``drive x: EMCY 0x2310 (…), register 0x03``."""
    where = f"drive {axis_name}: " if axis_name else ""
    return f"{where}EMCY 0x{code:04X} ({emcy_description(code)}), error register 0x{register:02X}"


# --- SYNC (CiA 301 §7.2.5) --------------------------------------------------------------

COB_ID_SYNC = 0x080


class SyncEncoder:
    """CiA 301 SYNC payloads: DLC 0, or 1 with a counter 1..overflow when 0x1019 > 0.

    The payloads are built once; ``next()`` returns the next one (no allocation).
    """

    __slots__ = ("_i", "_payloads", "overflow")

    def __init__(self, overflow: int = 0) -> None:
        if overflow == 1 or not 0 <= overflow <= SYNC_OVERFLOW_MAX:
            raise ProtocolError(
                f"SYNC counter overflow 0x1019 must be 0 or 2..{SYNC_OVERFLOW_MAX}, got {overflow}"
            )
        self.overflow = overflow
        self._payloads = tuple(bytes((c,)) for c in range(1, overflow + 1)) if overflow else (b"",)
        self._i = 0

    def next(self) -> bytes:
        """The next SYNC payload (the counter starts at 1 and wraps after ``overflow``)."""
        p = self._payloads[self._i]
        self._i = (self._i + 1) % len(self._payloads)
        return p

    def reset(self) -> None:
        """Restart the counter at 1 (CiA 301: on NMT reset communication)."""
        self._i = 0


# --- NMT / heartbeat (CiA 301 §7.2.8) ---------------------------------------------------


class NmtState(enum.IntEnum):
    """Heartbeat payload byte: the NMT state of the producer."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


#: The controller's CiA 301 heartbeat payload while it runs (id 0x700 + its node id).
HEARTBEAT_OPERATIONAL = bytes((NmtState.OPERATIONAL,))


class NmtCommand(enum.IntEnum):
    """NMT command specifier (frame 0x000 = [command, node id]; node 0 = all)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class AbortConnection(enum.IntEnum):
    """0x6007 abort connection option code: the drive's reaction to a lost controller."""

    NO_ACTION = 0
    FAULT = 1
    DISABLE_VOLTAGE = 2
    QUICK_STOP = 3


# --- cyclic PDOs ------------------------------------------------------------------------

_FIELD_FORMAT = {"<H": "H", "<h": "h", "<I": "I", "<i": "i", "<B": "B", "<b": "b"}


@dataclass(frozen=True)
class PdoLayout:
    """One PDO: its communication/mapping objects, default COB-ID base and mapped objects."""

    name: str
    communication: int  # 0x14xx / 0x18xx
    mapping: int  # 0x16xx / 0x1Axx
    cob_base: int  # predefined connection set: COB-ID = cob_base + node id
    objects: tuple[int, ...]  # mapped object indices (sub-index 0), in frame order
    receive: bool  # True: an RPDO (the drive receives it)

    def mapping_entries(self) -> tuple[int, ...]:
        """Mapping parameter values: index << 16 | sub-index << 8 | length in bits."""
        return tuple(
            (obj << 16) | (struct.calcsize(OBJECT_FORMAT[obj]) * 8) for obj in self.objects
        )

    @property
    def dlc(self) -> int:
        """Frame length [bytes]."""
        return sum(struct.calcsize(OBJECT_FORMAT[obj]) for obj in self.objects)


#: RPDO1: controlword + target torque (per mille of rated torque).
RPDO1 = PdoLayout(
    "RPDO1", Od.RPDO1_COMMUNICATION, Od.RPDO1_MAPPING, 0x200,
    (Od.CONTROLWORD, Od.TARGET_TORQUE), receive=True,
)  # fmt: skip
#: TPDO1: statusword + position actual value.
TPDO1 = PdoLayout(
    "TPDO1", Od.TPDO1_COMMUNICATION, Od.TPDO1_MAPPING, 0x180,
    (Od.STATUSWORD, Od.POSITION_ACTUAL), receive=False,
)  # fmt: skip
#: TPDO2: velocity actual value + torque actual value.
TPDO2 = PdoLayout(
    "TPDO2", Od.TPDO2_COMMUNICATION, Od.TPDO2_MAPPING, 0x280,
    (Od.VELOCITY_ACTUAL, Od.TORQUE_ACTUAL), receive=False,
)  # fmt: skip
PDOS: tuple[PdoLayout, ...] = (RPDO1, TPDO1, TPDO2)

_LIMITS = {"H": (0, 0xFFFF), "h": (-0x8000, 0x7FFF), "I": (0, 0xFFFF_FFFF),
           "i": (-0x8000_0000, 0x7FFF_FFFF), "B": (0, 0xFF), "b": (-0x80, 0x7F)}  # fmt: skip


class PdoCodec:
    """Precompiled encoder/decoder of one PDO layout (the loop's codec, docs/DESIGN.md §9.2).

    ``encode(*values) -> bytes``: integer raw values in frame order; a float is rounded;
    an out-of-range value saturates to the field (a torque cannot wrap to the opposite
    sign); NaN or a non-number raises :class:`ProtocolError`. ``decode(data) -> tuple``:
    a frame of the wrong length raises :class:`ProtocolError`.
    """

    __slots__ = ("_limits", "dlc", "frame", "layout")

    def __init__(self, layout: PdoLayout) -> None:
        fields = "".join(_FIELD_FORMAT[OBJECT_FORMAT[obj]] for obj in layout.objects)
        self.layout = layout
        self.frame = struct.Struct("<" + fields)  # the layout's one precompiled struct
        self._limits = tuple(_LIMITS[f] for f in fields)
        self.dlc = self.frame.size

    def encode(self, *values: float) -> bytes:
        """Pack raw values (saturated, rounded) into the PDO frame."""
        if len(values) != len(self._limits):
            raise ProtocolError(
                f"{self.layout.name}: expected {len(self._limits)} values, got {len(values)}"
            )
        raw = []
        for v, (lo, hi) in zip(values, self._limits, strict=True):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or math.isnan(v):
                raise ProtocolError(f"{self.layout.name}: not a number: {v!r}")
            r = v if isinstance(v, int) else (hi if v >= hi else lo if v <= lo else round(v))
            raw.append(hi if r > hi else (lo if r < lo else r))
        return self.frame.pack(*raw)

    def decode(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Unpack a received PDO frame into its raw values."""
        if not isinstance(data, bytes | bytearray) or len(data) != self.dlc:
            n = len(data) if isinstance(data, bytes | bytearray) else type(data).__name__
            raise ProtocolError(f"{self.layout.name}: frame has {n} bytes, the PDO {self.dlc}")
        return self.frame.unpack(data)


class CommandCodec:
    """RPDO1 fast path: ``encode(controlword, target_torque_permille)`` for the loop."""

    __slots__ = ("_pack", "max_permille")

    def __init__(self, max_torque_permille: int = 0x7FFF) -> None:
        self._pack = PdoCodec(RPDO1).frame.pack
        self.max_permille = max_torque_permille

    def encode(self, controlword: int, torque_permille: float) -> bytes:
        """Frame of RPDO1; the torque saturates at ±``max_permille`` (NaN raises)."""
        t = torque_permille
        if t != t:
            raise ProtocolError("RPDO1: target torque is NaN")
        m = self.max_permille
        t = m if t >= m else (-m if t <= -m else round(t))
        return self._pack(controlword & 0xFFFF, t)


# --- node / COB-ID plan -----------------------------------------------------------------

#: CANopen node id of the controller (its CiA 301 heartbeat 0x720 the drives watch).
#: The project's own protocol uses node ids 1–4 (heartbeats 0x701–0x704, §4.1), and a
#: CiA 402 node 1–4 would put TPDO1 on 0x181–0x184 (IMU_ANGLES is 0x181): the CANopen
#: side of the profile lives in node ids 0x20–0x3F instead.
CONTROLLER_NODE_ID = 0x20
DEFAULT_DRIVE_NODE_IDS: tuple[int, int] = (0x21, 0x22)  # drive x, drive y


@dataclass(frozen=True)
class Cia402Ids:
    """The CAN ids of one CiA 402 drive (predefined connection set of CiA 301)."""

    node_id: int
    emcy: int
    tpdo1: int
    tpdo2: int
    rpdo1: int
    sdo_tx: int  # drive → controller (0x580 + node)
    sdo_rx: int  # controller → drive (0x600 + node)
    heartbeat: int

    @classmethod
    def for_node(cls, node_id: int) -> Cia402Ids:
        """The ids of drive ``node_id`` (1..127)."""
        if not 1 <= node_id <= 127:
            raise ProtocolError(f"CANopen node id must be 1..127, got {node_id}")
        return cls(
            node_id,
            0x080 + node_id,
            TPDO1.cob_base + node_id,
            TPDO2.cob_base + node_id,
            RPDO1.cob_base + node_id,
            0x580 + node_id,
            0x600 + node_id,
            0x700 + node_id,
        )


def cia402_can_ids(
    drive_node_ids: tuple[int, ...] = DEFAULT_DRIVE_NODE_IDS,
    controller_node_id: int = CONTROLLER_NODE_ID,
    axis_names: tuple[str, ...] = ("x", "y"),
) -> dict[int, str]:
    """Every CAN id the CiA 402 profile puts on the bus → what it is (for collision checks).

    NMT 0x000 and SYNC 0x080 (the CiA 301 SYNC is the profile's cycle clock and replaces
    the project's SYNC, §9.2), the controller's heartbeat 0x700 + ``controller_node_id``,
    and per drive EMCY, TPDO1, TPDO2, RPDO1, SDO both ways and heartbeat. Raises
    :class:`ProtocolError` if the plan collides with itself (a repeated node id).
    """
    ids: dict[int, str] = {}

    def put(can_id: int, role: str) -> None:
        if can_id in ids:
            raise ProtocolError(f"CiA 402 id plan: 0x{can_id:03X} is both {ids[can_id]} and {role}")
        ids[can_id] = role

    put(0x000, "NMT")
    put(COB_ID_SYNC, "SYNC")
    if not 1 <= controller_node_id <= 127:
        raise ProtocolError(f"CANopen node id must be 1..127, got {controller_node_id}")
    put(0x700 + controller_node_id, "controller heartbeat (CiA 301)")
    for k, node in enumerate(drive_node_ids):
        d = Cia402Ids.for_node(node)
        name = f"drive {axis_names[k]}" if k < len(axis_names) else f"drive node {node}"
        put(d.emcy, f"{name} EMCY")
        put(d.tpdo1, f"{name} TPDO1 (statusword, position)")
        put(d.tpdo2, f"{name} TPDO2 (velocity, torque)")
        put(d.rpdo1, f"{name} RPDO1 (controlword, target torque)")
        put(d.sdo_tx, f"{name} SDO response")
        put(d.sdo_rx, f"{name} SDO request")
        put(d.heartbeat, f"{name} heartbeat")
    return ids


def cycle_frame_dlcs(n_drives: int = 2, sync_overflow: int = 16) -> tuple[int, ...]:
    """DLCs of the profile's frames in one cycle: SYNC, then per drive TPDO1, TPDO2, RPDO1.

    For the bus load (§4.5 formula, :mod:`.busload`); the CiA 301 heartbeats (DLC 1) are
    the periodic part, the IMU's frames are the project protocol's.
    """
    return (1 if sync_overflow else 0,) + (TPDO1.dlc, TPDO2.dlc, RPDO1.dlc) * n_drives


# --- SDO configuration (the steps; :mod:`.cia402_setup` runs them) -----------------------


@dataclass(frozen=True)
class Cia402Settings:
    """What the controller writes into each drive at start (docs/DESIGN.md §9.2)."""

    rated_torque_mnm: int  # 0x6076, motor rated torque [mN·m]
    max_torque_permille: int  # 0x6072, per mille of the rated torque
    cycle_period_us: int  # 0x1006, the SYNC period [µs]
    sync_overflow: int = 0  # 0x1019: 0 SYNC without counter, else 2..240
    heartbeat_producer_ms: int = 100  # 0x1017
    heartbeat_consumer_ms: int = 250  # 0x1016:01, watching the controller
    abort_connection: AbortConnection = AbortConnection.FAULT  # 0x6007
    quick_stop_option: int = 2  # 0x605A: 2 = stop on the quick-stop ramp → switch on disabled
    rpdo_transmission_type: int = TRANSMISSION_EVERY_SYNC
    tpdo_transmission_type: int = TRANSMISSION_EVERY_SYNC

    def problems(self) -> list[str]:
        """What is out of range (empty: the settings can be written)."""
        out = []
        if not 1 <= self.rated_torque_mnm <= 0xFFFF_FFFF:
            out.append(f"rated torque {self.rated_torque_mnm} mN·m is not 1..2^32-1")
        if not 1 <= self.max_torque_permille <= 0xFFFF:
            out.append(f"max torque {self.max_torque_permille} ‰ is not 1..65535")
        if not 1 <= self.cycle_period_us <= 0xFFFF_FFFF:
            out.append(f"cycle period {self.cycle_period_us} µs is not positive")
        if self.sync_overflow == 1 or not 0 <= self.sync_overflow <= SYNC_OVERFLOW_MAX:
            out.append(f"SYNC counter overflow {self.sync_overflow} is not 0 or 2..240")
        if not 1 <= self.heartbeat_producer_ms <= 0xFFFF:
            out.append(f"producer heartbeat {self.heartbeat_producer_ms} ms is not 1..65535")
        if not 1 <= self.heartbeat_consumer_ms <= 0xFFFF:
            out.append(
                f"consumer heartbeat {self.heartbeat_consumer_ms} ms is not 1..65535 "
                "(0 would switch the drive's watch of the controller off)"
            )
        if not 0 <= self.quick_stop_option <= 8:
            out.append(f"quick stop option {self.quick_stop_option} is not 0..8")
        for name, t in (
            ("RPDO", self.rpdo_transmission_type),
            ("TPDO", self.tpdo_transmission_type),
        ):
            if not (1 <= t <= 240 or t in (254, 255)):
                out.append(f"{name} transmission type {t} is not 1..240, 254 or 255")
        return out


@dataclass(frozen=True)
class SdoStep:
    """One SDO download of the start-up configuration (read back after writing)."""

    index: int
    subindex: int
    value: int
    fmt: str  # struct format of the object's data type
    what: str

    def data(self) -> bytes:
        """The expedited-transfer payload."""
        return struct.pack(self.fmt, self.value)

    def label(self) -> str:
        """``0x6060:00 (modes of operation)``."""
        return f"0x{self.index:04X}:{self.subindex:02X} ({self.what})"


def configuration_steps(
    node_id: int, settings: Cia402Settings, controller_node_id: int = CONTROLLER_NODE_ID
) -> tuple[SdoStep, ...]:
    """The SDO writes that configure drive ``node_id``, in the order they must be done.

    Mode, torque scaling and limits; supervision (quick stop, abort connection, heartbeat
    producer and the consumer watching the controller); SYNC counter before the cycle
    period (CiA 301 refuses 0x1019 while 0x1006 ≠ 0); every PDO disabled, remapped to
    :data:`PDOS` and re-enabled on its planned COB-ID with its transmission type.
    """
    problems = settings.problems()
    if problems:
        raise ProtocolError(f"CiA 402 settings: {'; '.join(problems)}")
    ids = Cia402Ids.for_node(node_id)
    f = OBJECT_FORMAT

    def step(index: int, value: int, what: str, sub: int = 0, fmt: str | None = None) -> SdoStep:
        return SdoStep(index, sub, value, fmt or f[index], what)

    steps = [
        step(Od.MODES_OF_OPERATION, MODE_CYCLIC_SYNCHRONOUS_TORQUE, "modes of operation: CST"),
        step(Od.MOTOR_RATED_TORQUE, settings.rated_torque_mnm, "motor rated torque [mN·m]"),
        step(Od.MAX_TORQUE, settings.max_torque_permille, "max torque [‰ rated]"),
        step(Od.QUICK_STOP_OPTION, settings.quick_stop_option, "quick stop option code"),
        step(Od.ABORT_CONNECTION_OPTION, int(settings.abort_connection), "abort connection option"),
        step(Od.PRODUCER_HEARTBEAT_TIME, settings.heartbeat_producer_ms, "producer heartbeat [ms]"),
        step(
            Od.CONSUMER_HEARTBEAT_TIME,
            (controller_node_id << 16) | settings.heartbeat_consumer_ms,
            "consumer heartbeat: controller node << 16 | ms",
            sub=1,
        ),
        step(Od.COMMUNICATION_CYCLE_PERIOD, 0, "cycle period off while 0x1019 changes [µs]"),
        step(Od.SYNC_COUNTER_OVERFLOW, settings.sync_overflow, "SYNC counter overflow"),
        step(Od.COMMUNICATION_CYCLE_PERIOD, settings.cycle_period_us, "communication cycle [µs]"),
    ]
    cob = {RPDO1.name: ids.rpdo1, TPDO1.name: ids.tpdo1, TPDO2.name: ids.tpdo2}
    for pdo in PDOS:
        cob_id = cob[pdo.name]
        ttype = settings.rpdo_transmission_type if pdo.receive else settings.tpdo_transmission_type
        entries = pdo.mapping_entries()
        steps.append(
            step(pdo.communication, cob_id | PDO_COB_ID_INVALID, f"{pdo.name} off", 1, "<I")
        )
        steps.append(step(pdo.communication, ttype, f"{pdo.name} transmission type", 2, "<B"))
        steps.append(step(pdo.mapping, 0, f"{pdo.name} mapping cleared", 0, "<B"))
        for k, entry in enumerate(entries, start=1):
            steps.append(step(pdo.mapping, entry, f"{pdo.name} object {k}", k, "<I"))
        steps.append(step(pdo.mapping, len(entries), f"{pdo.name} object count", 0, "<B"))
        steps.append(step(pdo.communication, cob_id, f"{pdo.name} on, COB-ID", 1, "<I"))
    return tuple(steps)


# --- drive units <-> SI (the adapter's and the simulated drive's one formula) -----------


@dataclass(frozen=True)
class DriveScaling:
    """Encoder and torque scaling of one drive axis (motor side → ball)."""

    counts_per_motor_rev: int  # encoder increments per motor revolution
    gear_ratio: float  # motor revolutions per ball revolution (relative to the body)
    rated_torque_mnm: int  # 0x6076

    def ball_angle_rad(self, position_inc: int) -> float:
        """0x6064 [increments] → ball angle θ [rad]."""
        return position_inc * (2.0 * math.pi) / (self.counts_per_motor_rev * self.gear_ratio)

    def ball_rate_radps(self, velocity_incps: int) -> float:
        """0x606C [increments/s] → θ̇ [rad/s]."""
        return velocity_incps * (2.0 * math.pi) / (self.counts_per_motor_rev * self.gear_ratio)

    def position_inc(self, ball_angle_rad: float) -> int:
        """Ball angle θ [rad] → 0x6064 [increments] (wrapped to INTEGER32)."""
        n = round(ball_angle_rad * self.counts_per_motor_rev * self.gear_ratio / (2.0 * math.pi))
        return ((n + 0x8000_0000) & 0xFFFF_FFFF) - 0x8000_0000

    def velocity_incps(self, ball_rate_radps: float) -> int:
        """θ̇ [rad/s] → 0x606C [increments/s] (saturated to INTEGER32)."""
        n = round(ball_rate_radps * self.counts_per_motor_rev * self.gear_ratio / (2.0 * math.pi))
        return max(-0x8000_0000, min(0x7FFF_FFFF, n))

    def ball_torque_nm(self, torque_permille: float) -> float:
        """Torque in ‰ of the rated motor torque → ball–body torque τ [N·m] (gear included)."""
        return torque_permille * self.rated_torque_mnm * 1e-6 * self.gear_ratio

    def torque_permille(self, ball_torque_nm: float) -> float:
        """Ball–body torque τ [N·m] → ‰ of the rated motor torque (not rounded)."""
        return ball_torque_nm / (self.rated_torque_mnm * 1e-6 * self.gear_ratio)
