"""ODrive CANSimple profile (firmware 0.6.x, written against 0.6.11; docs/DESIGN.md §9.3).

Wire facts (``hw_config/odrive.dbc`` is their home; the enums below are checked against
the vendor's ``odrive.enums`` by tests/protocol/test_odrive_profile.py):

* 11-bit id = ``node_id << 5 | cmd_id``, node 0..63; little-endian; IEEE-754 float32;
  DLC 8 except ``Estop`` (0). The DBC holds node 0's ids; :func:`frame_id` adds the node.
* No counter, no CRC: a frame is *fresh* when it was received in this cycle, after this
  cycle's request (:class:`ODriveAdapter` docstring).
* 0.5.x differs: 0x003 is Get_Motor_Error there, the heartbeat's error field holds the
  0.5 ``AxisError`` bits (``odrive.enums.AxisError``: watchdog 0x800, e-stop 0x4000), and
  0x004/0x005 (endpoint access) do not exist. This module speaks 0.6 only.

Controller side, per cycle: SYNC (the project's, for the IMU) → ``Get_Encoder_Estimates``
as a remote frame (RTR) to every axis → the answers are decoded into the link's slots →
``Set_Input_Torque`` to every axis. Arm: ``Set_Axis_State CLOSED_LOOP_CONTROL`` once at the
enable edge; disarm / stop: ``IDLE``; FAULT: ``Estop`` and ``IDLE``. Bring-up:
``Clear_Errors``, ``Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH)``, ``IDLE``, and the
watchdog's configuration read back by endpoint access (0x004/0x005).
"""

from __future__ import annotations

import enum
import math
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from ...errors import ConfigError, ProtocolError
from .base import AxisSpec, DriveAdapter, DriveStatus, SendFn

__all__ = [
    "FIRMWARE",
    "AxisState",
    "Cmd",
    "ControlMode",
    "InputMode",
    "ODriveAdapter",
    "ODriveCodec",
    "ODriveError",
    "error_names",
    "frame_id",
    "split_id",
]

FIRMWARE = "0.6.11"
MAX_NODE_ID = 63
CMD_BITS = 5
DEFAULT_DBC = Path(__file__).resolve().parents[3] / "hw_config" / "odrive.dbc"


class Cmd(enum.IntEnum):
    """CANSimple command ids used by this profile (low 5 bits of the CAN id)."""

    HEARTBEAT = 0x001
    ESTOP = 0x002
    GET_ERROR = 0x003
    RX_SDO = 0x004
    TX_SDO = 0x005
    SET_AXIS_STATE = 0x007
    GET_ENCODER_ESTIMATES = 0x009
    SET_CONTROLLER_MODE = 0x00B
    SET_INPUT_TORQUE = 0x00E
    CLEAR_ERRORS = 0x018


#: DBC message name of each command.
CMD_MESSAGES: Mapping[Cmd, str] = {
    Cmd.HEARTBEAT: "Heartbeat",
    Cmd.ESTOP: "Estop",
    Cmd.GET_ERROR: "Get_Error",
    Cmd.RX_SDO: "RxSdo",
    Cmd.TX_SDO: "TxSdo",
    Cmd.SET_AXIS_STATE: "Set_Axis_State",
    Cmd.GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates",
    Cmd.SET_CONTROLLER_MODE: "Set_Controller_Mode",
    Cmd.SET_INPUT_TORQUE: "Set_Input_Torque",
    Cmd.CLEAR_ERRORS: "Clear_Errors",
}


class AxisState(enum.IntEnum):
    """``Heartbeat.Axis_State`` / ``Set_Axis_State`` (0.6: ``odrive.enums.AxisState``)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    """``Set_Controller_Mode.Control_Mode``."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    """``Set_Controller_Mode.Input_Mode``."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    TORQUE_RAMP = 6


class ODriveError(enum.IntFlag):
    """``Heartbeat.Axis_Error`` / ``Get_Error.Active_Errors`` bits (0.6 ``ODriveError``)."""

    INITIALIZING = 0x00000001
    SYSTEM_LEVEL = 0x00000002
    TIMING_ERROR = 0x00000004
    MISSING_ESTIMATE = 0x00000008
    BAD_CONFIG = 0x00000010
    DRV_FAULT = 0x00000020
    MISSING_INPUT = 0x00000040
    DC_BUS_OVER_VOLTAGE = 0x00000100
    DC_BUS_UNDER_VOLTAGE = 0x00000200
    DC_BUS_OVER_CURRENT = 0x00000400
    DC_BUS_OVER_REGEN_CURRENT = 0x00000800
    CURRENT_LIMIT_VIOLATION = 0x00001000
    MOTOR_OVER_TEMP = 0x00002000
    INVERTER_OVER_TEMP = 0x00004000
    VELOCITY_LIMIT_VIOLATION = 0x00008000
    POSITION_LIMIT_VIOLATION = 0x00010000
    REQUESTED_CURRENT_TOO_HIGH = 0x00020000
    WATCHDOG_TIMER_EXPIRED = 0x01000000
    ESTOP_REQUESTED = 0x02000000
    SPINOUT_DETECTED = 0x04000000
    BRAKE_RESISTOR_DISARMED = 0x08000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


#: ODrive error bits → the link's DriveFault bits (protocol.constants.DriveFault order:
#: overcurrent, overtemp, encoder, watchdog, estop, undervoltage). Any other bit still
#: makes the drive state FAULT; the reason text names every ODrive bit.
_FAULT_BIT_MAP: tuple[tuple[int, int], ...] = (
    (ODriveError.DC_BUS_OVER_CURRENT | ODriveError.CURRENT_LIMIT_VIOLATION, 1 << 0),
    (ODriveError.MOTOR_OVER_TEMP | ODriveError.INVERTER_OVER_TEMP, 1 << 1),
    (ODriveError.MISSING_ESTIMATE | ODriveError.SPINOUT_DETECTED, 1 << 2),
    (ODriveError.WATCHDOG_TIMER_EXPIRED, 1 << 3),
    (ODriveError.ESTOP_REQUESTED, 1 << 4),
    (ODriveError.DC_BUS_UNDER_VOLTAGE, 1 << 5),
)

SDO_READ = 0
SDO_WRITE = 1


def frame_id(node_id: int, cmd: int) -> int:
    """The 11-bit CAN id of command ``cmd`` for ODrive node ``node_id``."""
    return (node_id << CMD_BITS) | cmd


def split_id(can_id: int) -> tuple[int, int]:
    """(node id, command id) of a CANSimple CAN id."""
    return can_id >> CMD_BITS, can_id & ((1 << CMD_BITS) - 1)


def error_names(bits: int) -> str:
    """``WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED`` (unknown bits in hex)."""
    names = [e.name for e in ODriveError if bits & e]
    rest = bits & ~sum(int(e) for e in ODriveError)
    if rest:
        names.append(f"0x{rest:08X}")
    return "|".join(n for n in names if n) or "none"


def fault_bits(error: int) -> int:
    """The link's DriveFault bits for an ODrive error word."""
    out = 0
    for mask, bit in _FAULT_BIT_MAP:
        if error & mask:
            out |= bit
    return out


# --- codec: precompiled structs generated from the DBC --------------------------------------

_INT_FMT = {8: "B", 16: "H", 32: "I"}


@dataclass(frozen=True)
class _Msg:
    name: str
    cmd: int
    dlc: int
    signals: tuple[str, ...]
    st: struct.Struct
    masks: tuple[int, ...]  # per signal: 1-bit fields are masked, others 0


class ODriveCodec:
    """CANSimple frames from ``hw_config/odrive.dbc``: one ``struct.Struct`` per message.

    Only byte-aligned little-endian fields of 8/16/32 bits (float32 where the DBC says
    so) and single bits at a byte start are supported — which is all of CANSimple; any
    other layout is a ConfigError, so a DBC edit cannot silently change the wire.
    """

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        import cantools  # start-up only

        path = str(dbc_path)
        try:
            db = cantools.database.load_file(path, strict=True)
        except Exception as exc:  # cantools raises many types
            raise ConfigError(path, "", f"cannot load the ODrive DBC: {exc}") from None
        self.dbc_path = Path(path)
        self._by_name: dict[str, _Msg] = {}
        for m in db.messages:
            fmt, names, masks, pos = "<", [], [], 0
            for s in sorted(m.signals, key=lambda s: s.start):
                if s.byte_order != "little_endian" or s.start % 8 or s.start < pos:
                    raise ConfigError(path, m.name, f"signal {s.name}: not byte-aligned LE")
                fmt += "x" * ((s.start - pos) // 8)
                if s.is_float:
                    if s.length != 32:
                        raise ConfigError(path, m.name, f"signal {s.name}: float32 only")
                    fmt += "f"
                    masks.append(0)
                    pos = s.start + 32
                elif s.length == 1:
                    fmt += "B"
                    masks.append(1)
                    pos = s.start + 8
                elif s.length in _INT_FMT:
                    c = _INT_FMT[s.length]
                    fmt += c.lower() if s.is_signed else c
                    masks.append(0)
                    pos = s.start + s.length
                else:
                    raise ConfigError(path, m.name, f"signal {s.name}: {s.length} bits")
                names.append(s.name)
            fmt += "x" * ((m.length * 8 - pos) // 8)
            st = struct.Struct(fmt)
            if st.size != m.length:
                raise ConfigError(path, m.name, f"layout is {st.size} bytes, DLC {m.length}")
            self._by_name[m.name] = _Msg(
                m.name, m.frame_id, m.length, tuple(names), st, tuple(masks)
            )
        for cmd, name in CMD_MESSAGES.items():
            if name not in self._by_name or self._by_name[name].cmd != int(cmd):
                raise ConfigError(path, name, f"expected message {name} with cmd id 0x{cmd:03X}")

    def __getitem__(self, name: str) -> _Msg:
        return self._by_name[name]

    def encode(self, name: str, *values: Any) -> bytes:
        """Pack a message's signal values (in DBC start-bit order)."""
        m = self._by_name[name]
        return m.st.pack(*values)

    def decode(self, name: str, data: bytes | bytearray) -> tuple[Any, ...]:
        """Unpack a message; ProtocolError on a wrong length."""
        m = self._by_name[name]
        if len(data) != m.dlc:
            raise ProtocolError(f"{name}: expected {m.dlc} bytes, got {len(data)}")
        vals = m.st.unpack(data)
        if any(m.masks):
            vals = tuple(v & 1 if k else v for v, k in zip(vals, m.masks, strict=True))
        return vals


def profile_frame_ids(node_ids: Mapping[str, int]) -> dict[str, int]:
    """Every CAN id the profile puts on the wire, named ``"<axis> <Message> (node N)"``."""
    out = {}
    for axis, node in node_ids.items():
        for cmd, name in CMD_MESSAGES.items():
            out[f"drive {axis} {name} (ODrive node {node})"] = frame_id(node, cmd)
    return out


# --- the controller-side adapter -------------------------------------------------------------

K_HEARTBEAT = 0
K_ENCODER = 1
K_ERROR = 2
K_SDO = 3
K_OWN = 4  # an id only the controller sends

_TWO_PI = 2.0 * math.pi
_CLOSED_LOOP = int(AxisState.CLOSED_LOOP_CONTROL)
_IDLE = int(AxisState.IDLE)
# Notes on an axis beyond its error word (why the adapter itself reports FAULT)
NOTE_NONE = 0
NOTE_NO_CLOSED_LOOP = 1  # armed, but the heartbeat never showed CLOSED_LOOP_CONTROL
NOTE_LEFT_CLOSED_LOOP = 2  # was in CLOSED_LOOP_CONTROL, left it while still commanded


@dataclass(frozen=True)
class WatchdogEndpoints:
    """Endpoint ids (firmware-specific, from its ``flat_endpoints.json``) of the axis's
    ``config.enable_watchdog`` (bool) and ``config.watchdog_timeout`` (float32 [s])."""

    enable_watchdog: int
    watchdog_timeout: int


class ODriveAdapter(DriveAdapter):
    """ODrive CANSimple for every configured axis (see the module docstring).

    Freshness (no counter, no CRC): :meth:`on_sync` first drains nothing itself — the link
    calls :meth:`begin` before the SYNC, which marks every encoder answer still queued
    from earlier cycles as *late* — then sends the remote requests; an answer handled
    after them, within the cycle's collect window, is fresh. An answer that never comes
    leaves the axis not fresh (``sensor_timeout``); one that arrives only in a later
    cycle is late and stale (``stale``).

    Arm: the rising enable edge sends ``CLOSED_LOOP_CONTROL``; the heartbeat must show it
    within ``arm_grace_s``, and once shown the axis must stay in it while enabled — else
    the axis reports FAULT (``drive_fault``), as does any error bit in the heartbeat.
    """

    name = "odrive"
    firmware = FIRMWARE

    def __init__(
        self,
        axes: Sequence[AxisSpec],
        max_current_a: float,
        *,
        codec: ODriveCodec,
        arm_grace_s: float,
        watchdog: WatchdogEndpoints | None = None,
    ) -> None:
        super().__init__(axes, max_current_a)
        for a in self.axes:
            if not 0 <= a.node_id <= MAX_NODE_ID:
                raise ProtocolError(f"ODrive node id {a.node_id} of axis {a.name}: 0..63")
        self.codec = codec
        self.arm_grace_s = arm_grace_s
        self.watchdog = watchdog
        n = len(self.axes)
        c = codec
        self._st_torque = c["Set_Input_Torque"].st
        self._st_state = c["Set_Axis_State"].st
        self._st_hb = c["Heartbeat"].st
        self._st_enc = c["Get_Encoder_Estimates"].st
        self._st_err = c["Get_Error"].st
        self._st_sdo = c["TxSdo"].st

        # Preallocated frames per axis (data overwritten in place; python-can copies on send)
        def msg(node: int, cmd: Cmd, *, rtr: bool = False) -> can.Message:
            dlc = c[CMD_MESSAGES[cmd]].dlc
            return can.Message(
                arbitration_id=frame_id(node, cmd),
                is_extended_id=False,
                is_remote_frame=rtr,
                dlc=dlc,
                data=None if rtr else bytes(dlc),
            )

        self._m_torque = [msg(a.node_id, Cmd.SET_INPUT_TORQUE) for a in self.axes]
        self._m_state = [msg(a.node_id, Cmd.SET_AXIS_STATE) for a in self.axes]
        self._m_rtr = [msg(a.node_id, Cmd.GET_ENCODER_ESTIMATES, rtr=True) for a in self.axes]
        self._m_estop = [msg(a.node_id, Cmd.ESTOP) for a in self.axes]
        self._m_mode = [msg(a.node_id, Cmd.SET_CONTROLLER_MODE) for a in self.axes]
        for m in self._m_mode:
            c["Set_Controller_Mode"].st.pack_into(
                m.data, 0, int(ControlMode.TORQUE_CONTROL), int(InputMode.PASSTHROUGH)
            )
        # current [A] → motor torque [N·m] (signed into the motor's sense); rev → rad of θ
        self._nm_per_a = [a.direction * a.torque_constant_nm_per_a for a in self.axes]
        self._rad_per_rev = [a.direction * _TWO_PI / a.gear_ratio for a in self.axes]
        self._limit_a = max_current_a
        self._rx: dict[int, tuple[int, int]] = {}
        own = []
        for i, a in enumerate(self.axes):
            self._rx[frame_id(a.node_id, Cmd.HEARTBEAT)] = (K_HEARTBEAT, i)
            self._rx[frame_id(a.node_id, Cmd.GET_ENCODER_ESTIMATES)] = (K_ENCODER, i)
            self._rx[frame_id(a.node_id, Cmd.GET_ERROR)] = (K_ERROR, i)
            self._rx[frame_id(a.node_id, Cmd.TX_SDO)] = (K_SDO, i)
            for cmd in (
                Cmd.ESTOP,
                Cmd.RX_SDO,
                Cmd.SET_AXIS_STATE,
                Cmd.SET_CONTROLLER_MODE,
                Cmd.SET_INPUT_TORQUE,
                Cmd.CLEAR_ERRORS,
            ):
                fid = frame_id(a.node_id, cmd)
                self._rx[fid] = (K_OWN, i)
                own.append(fid)
        self._own = tuple(own)
        # per-axis state (plain lists: the hot path indexes them)
        self.axis_state = [int(AxisState.UNDEFINED)] * n
        self.axis_error = [0] * n
        self.active_errors = [0] * n
        self.disarm_reason = [0] * n
        self.note = [NOTE_NONE] * n
        self.sdo_values: dict[tuple[int, int], int] = {}
        self._seen_closed = [False] * n
        self._enabled = False
        self._enable_t = 0.0
        self._t = 0.0
        self._accepting = False
        self._frames: Any = None
        self._answer = list(range(n))
        self._hb_slot = list(range(n))
        self._theta_attr = tuple(f"theta_{a.name}" for a in self.axes)
        self._dtheta_attr = tuple(f"dtheta_{a.name}" for a in self.axes)
        self._state_attr = tuple(f"drive_state_{a.name}" for a in self.axes)
        self._bits_attr = tuple(f"fault_bits_{a.name}" for a in self.axes)

    # --- contract ----------------------------------------------------------------------

    def frame_ids(self) -> Mapping[str, int]:
        """Every id on the wire for the configured axes."""
        return profile_frame_ids({a.name: a.node_id for a in self.axes})

    @property
    def rx_ids(self) -> Mapping[int, tuple[int, int]]:
        """Id → (kind, axis) for the link's dispatch (the controller-only ids included)."""
        return self._rx

    @property
    def controller_ids(self) -> tuple[int, ...]:
        """Commands only this controller sends."""
        return self._own

    def bind(self, frames: Any, answer_index: Sequence[int], hb_index: Sequence[int]) -> None:
        """Attach the link's CycleFrames and each axis's answer / heartbeat slot."""
        self._frames = frames
        self._answer = list(answer_index)
        self._hb_slot = list(hb_index)

    def begin(self, t_s: float) -> None:
        """Start of a cycle at ``t_s``: answers handled from now until :meth:`on_sync`
        (still queued from earlier cycles) are late."""
        self._t = t_s
        self._accepting = False

    def on_sync(self, send: SendFn, t_s: float) -> None:
        """Request every axis's encoder estimate (RTR) right after the SYNC."""
        self._t = t_s
        for m in self._m_rtr:
            send(m)
        self._accepting = True

    def handle(self, kind: int, axis: int, msg: can.Message) -> None:
        """Decode a heartbeat / encoder / error / endpoint answer into the frames."""
        f = self._frames
        data = msg.data
        if kind == K_ENCODER:
            if len(data) != 8:
                f.crc_errors += 1  # the frame's integrity is all a receiver can judge
                return
            pos_rev, vel_revps = self._st_enc.unpack(data)
            idx = self._answer[axis]
            if (
                not self._accepting or f.fresh[idx]
            ):  # a second answer in one cycle: not ours to trust
                f.stale[idx] = True
                f.frames_late += 1
                return
            k = self._rad_per_rev[axis]
            setattr(f, self._theta_attr[axis], pos_rev * k)
            setattr(f, self._dtheta_attr[axis], vel_revps * k)
            f.fresh[idx] = True
            f.fresh_mask |= 1 << idx
        elif kind == K_HEARTBEAT:
            if len(data) != 8:
                f.crc_errors += 1
                return
            error, state, _proc, _done = self._st_hb.unpack(data)
            self.axis_error[axis] = error
            self.axis_state[axis] = state
            j = self._hb_slot[axis]
            f.heartbeat_t[j] = self._t
            f.heard[j] = True
            f.node_state[j] = 2  # NodeState.OPERATIONAL: the node is alive; faults below
            self._judge(axis, error, state)
        elif kind == K_ERROR:
            if len(data) == 8:
                self.active_errors[axis], self.disarm_reason[axis] = self._st_err.unpack(data)
        elif kind == K_SDO:
            if len(data) == 8:
                _r0, endpoint, _r1, value = self._st_sdo.unpack(data)
                self.sdo_values[(axis, endpoint)] = value
        elif kind == K_OWN and f.foreign_id < 0:
            f.foreign_id = msg.arbitration_id
            f.foreign_sender = -1  # CANSimple frames carry no sender

    def _judge(self, axis: int, error: int, state: int) -> None:
        """Map one heartbeat onto the axis's DriveState slot and fault bits."""
        f = self._frames
        closed = state == _CLOSED_LOOP
        if closed:
            self._seen_closed[axis] = True
        note = NOTE_NONE
        if self._enabled:
            if self._seen_closed[axis] and not closed:
                note = NOTE_LEFT_CLOSED_LOOP
            elif not self._seen_closed[axis] and self._t - self._enable_t > self.arm_grace_s:
                note = NOTE_NO_CLOSED_LOOP
        if note != NOTE_NONE and self.note[axis] == NOTE_NONE:
            self.note[axis] = note
        if error or self.note[axis] != NOTE_NONE:
            status = DriveStatus.FAULT
        else:
            status = DriveStatus.ENABLED if closed else DriveStatus.DISABLED
        setattr(f, self._state_attr[axis], int(status))
        setattr(f, self._bits_attr[axis], fault_bits(error))

    def send_commands(self, send: SendFn, currents_a: Sequence[float], enable: bool) -> None:
        """Set_Input_Torque to every axis; the axis state on an enable edge."""
        lim = self._limit_a
        if enable != self._enabled:
            self._enabled = enable
            self._enable_t = self._t
            target = _CLOSED_LOOP if enable else _IDLE
            if enable:  # the mode once more: a board powered up after bring-up has it too
                for m in self._m_mode:
                    send(m)
            for i in range(len(self._m_state)):
                m = self._m_state[i]
                self._st_state.pack_into(m.data, 0, target)
                send(m)
                if enable:
                    self._seen_closed[i] = False
        torque = self._m_torque
        for i in range(len(torque)):  # no iterator objects on the per-cycle path
            m = torque[i]
            cur = currents_a[i] if enable else 0.0
            # Validated before it reaches a motor: NaN → 0, clamped to the drive limit.
            if cur != cur or not enable:  # NaN
                cur = 0.0
            elif cur > lim:
                cur = lim
            elif cur < -lim:
                cur = -lim
            self._st_torque.pack_into(m.data, 0, cur * self._nm_per_a[i])
            send(m)

    def safe_stop(self, send: SendFn) -> None:
        """Estop and IDLE to every axis (the FAULT cycle)."""
        for m in self._m_estop:
            send(m)
        for m in self._m_state:
            self._st_state.pack_into(m.data, 0, _IDLE)
            send(m)
        self._enabled = False

    def describe_error(self, axis: int) -> str:
        """``drive_x (ODrive node 16): axis error WATCHDOG_TIMER_EXPIRED, state IDLE``."""
        a = self.axes[axis]
        st = self.axis_state[axis]
        state = AxisState(st).name if st in AxisState._value2member_map_ else str(st)
        head = f"drive_{a.name} (ODrive node {a.node_id})"
        note = self.note[axis]
        if note == NOTE_LEFT_CLOSED_LOOP:
            return f"{head} left CLOSED_LOOP_CONTROL while armed (state {state}, error {error_names(self.axis_error[axis])})"
        if note == NOTE_NO_CLOSED_LOOP:
            return f"{head} did not enter CLOSED_LOOP_CONTROL within {self.arm_grace_s:g} s (state {state})"
        return f"{head} axis error {error_names(self.axis_error[axis])} (state {state})"

    # --- non-cyclic ----------------------------------------------------------------------

    def bring_up(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        *,
        poll: Callable[[], object] | None = None,
        timeout_s: float = 0.5,
    ) -> dict[str, Any]:
        """Clear_Errors, torque + passthrough mode, IDLE; read the watchdog config back.

        Returns per axis ``{"watchdog_enabled", "watchdog_timeout_s"}`` (None: not read —
        no endpoint ids configured or no answer within ``timeout_s``).
        """
        c = self.codec
        for a in self.axes:
            n = a.node_id
            for cmd, data in (
                (Cmd.CLEAR_ERRORS, c.encode("Clear_Errors", 0)),
                (
                    Cmd.SET_CONTROLLER_MODE,
                    c.encode(
                        "Set_Controller_Mode",
                        int(ControlMode.TORQUE_CONTROL),
                        int(InputMode.PASSTHROUGH),
                    ),
                ),
                (Cmd.SET_AXIS_STATE, c.encode("Set_Axis_State", _IDLE)),
            ):
                send(can.Message(arbitration_id=frame_id(n, cmd), is_extended_id=False, data=data))
        return self.bring_up_read_only(send, recv, poll=poll, timeout_s=timeout_s)

    def bring_up_read_only(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        *,
        poll: Callable[[], object] | None = None,
        timeout_s: float = 0.5,
    ) -> dict[str, Any]:
        """The watchdog settings of every axis, read back (changes nothing: ``check``)."""
        report: dict[str, Any] = {}
        wd = self.watchdog
        for i, a in enumerate(self.axes):
            entry: dict[str, Any] = {
                "node_id": a.node_id,
                "watchdog_enabled": None,
                "watchdog_timeout_s": None,
            }
            if wd is not None:
                en = self.read_endpoint(
                    send, recv, i, wd.enable_watchdog, poll=poll, timeout_s=timeout_s
                )
                to = self.read_endpoint(
                    send, recv, i, wd.watchdog_timeout, poll=poll, timeout_s=timeout_s
                )
                if en is not None:
                    entry["watchdog_enabled"] = en  # raw u32: 1 = on (anything else refused)
                if to is not None:
                    entry["watchdog_timeout_s"] = struct.unpack("<f", struct.pack("<I", to))[0]
            report[f"drive_{a.name}"] = entry
        return report

    def request(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        axis: int,
        cmd: Cmd,
        *,
        timeout_s: float = 0.5,
    ) -> bytes | None:
        """Ask an axis for ``cmd`` by a remote frame (e.g. Get_Error); its data or None."""
        fid = frame_id(self.axes[axis].node_id, cmd)
        dlc = self.codec[CMD_MESSAGES[cmd]].dlc
        send(can.Message(arbitration_id=fid, is_extended_id=False, is_remote_frame=True, dlc=dlc))
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            msg = recv(remaining)
            if msg is not None and msg.arbitration_id == fid and not msg.is_remote_frame:
                return bytes(msg.data)

    def read_endpoint(
        self,
        send: SendFn,
        recv: Callable[[float], can.Message | None],
        axis: int,
        endpoint: int,
        *,
        poll: Callable[[], object] | None = None,
        timeout_s: float = 0.5,
    ) -> int | None:
        """Read one endpoint of an axis (RxSdo opcode READ → TxSdo); raw u32 or None."""
        a = self.axes[axis]
        data = self.codec.encode("RxSdo", SDO_READ, endpoint, 0, 0)
        send(
            can.Message(
                arbitration_id=frame_id(a.node_id, Cmd.RX_SDO), is_extended_id=False, data=data
            )
        )
        want = frame_id(a.node_id, Cmd.TX_SDO)
        deadline = time.monotonic() + timeout_s
        while True:
            if poll is not None:
                poll()
            remaining = deadline - time.monotonic()
            msg = recv(0.0 if poll is not None else max(0.0, remaining))
            if msg is not None:
                if msg.arbitration_id == want and not msg.is_remote_frame and len(msg.data) == 8:
                    _r0, ep, _r1, value = self._st_sdo.unpack(msg.data)
                    if ep == endpoint:
                        return int(value)
                continue
            if remaining <= 0.0:
                return None


def adapter_from_config(cfg: Any) -> ODriveAdapter:
    """The ODrive adapter for ``cfg.drives`` (axes in the configured order)."""
    d = cfg.drives
    o = d.odrive
    wd = None
    if o.watchdog_endpoints:
        wd = WatchdogEndpoints(
            o.watchdog_endpoints["enable_watchdog"], o.watchdog_endpoints["watchdog_timeout"]
        )
    return ODriveAdapter(
        axes_from_config(cfg),
        cfg.limits.max_current_a,
        codec=ODriveCodec(DEFAULT_DBC),
        arm_grace_s=o.arm_grace_s,
        watchdog=wd,
    )


def axes_from_config(cfg: Any) -> tuple[AxisSpec, ...]:
    """The configured axes as AxisSpecs, in the order x, y, yaw."""
    order = ("x", "y", "yaw")
    axes = cfg.drives.axes
    return tuple(
        AxisSpec(
            name=n,
            node_id=axes[n].node_id,
            torque_constant_nm_per_a=axes[n].torque_constant_nm_per_a,
            gear_ratio=axes[n].gear_ratio,
            direction=axes[n].direction,
            encoder_counts_per_rev=axes[n].encoder_counts_per_rev,
        )
        for n in order
        if n in axes
    )


UNREAD = "not read back"


def watchdog_problems(report: Mapping[str, Any], cfg: Any) -> list[str]:
    """What is wrong with the drives' own watchdogs in a :meth:`ODriveAdapter.bring_up`
    report: off, an implausible timeout, or (ending in :data:`UNREAD`) unknown."""
    out = []
    limit_s = cfg.drive.watchdog_s if cfg.drives.profile == "native" else 0.1
    for name, e in report.items():
        en, to = e.get("watchdog_enabled"), e.get("watchdog_timeout_s")
        if en is None or to is None:
            out.append(f"{name}: watchdog configuration {UNREAD}")
            continue
        if en != 1:
            out.append(f"{name}: the drive's own watchdog is off (enable_watchdog = {en})")
        elif not (0.0 < to <= limit_s):
            out.append(f"{name}: watchdog_timeout = {to:g} s, expected 0 < t ≤ {limit_s:g} s")
    return out


def bus_load(codec: Any, cfg: Any, rate_hz: float | None = None) -> dict[str, Any]:
    """Bus load of the ODrive profile's cycle (docs/DESIGN.md §4.5 formula, §9.3 frames).

    Per cycle: the project's SYNC and IMU answers, per axis a remote request (no data
    field), its 8-byte encoder answer and the 8-byte torque command; per second: the
    controller's and the IMU's heartbeats and every board's 8-byte heartbeat.
    """
    from ..busload import frame_entry, profile_bus_load

    sched = codec.schedule
    rate = cfg.control.rate_hz if rate_hz is None else rate_hz
    axes = axes_from_config(cfg)
    frames = [frame_entry(sched.sync, codec[sched.sync].dlc)]
    for name, node in zip(sched.answers, sched.answer_nodes, strict=True):
        if not node.startswith("drive_"):
            frames.append(frame_entry(name, codec[name].dlc))
    for a in axes:
        # a remote frame has no data field
        frames.append(frame_entry(f"Get_Encoder_Estimates RTR {a.name}", 8, dlc_wire=0))
        frames.append(frame_entry(f"Get_Encoder_Estimates {a.name}", 8))
        frames.append(frame_entry(f"Set_Input_Torque {a.name}", 8))
    own_nodes = [n for n in cfg.can.nodes if not n.startswith("drive_")]
    hb_dlc = codec[sched.heartbeats["controller"]].dlc
    heartbeats = [
        (len(own_nodes) / cfg.can.heartbeat_period_s, hb_dlc),
        (len(axes) / cfg.drives.odrive.heartbeat_period_s, 8),
    ]
    return profile_bus_load("odrive", rate, cfg.can.bitrate, frames, heartbeats)


def board_rx_ids(cfg: Any) -> list[int]:
    """Every id the configured boards receive (kernel filters of a simulated board)."""
    return sorted(frame_id(a.node_id, cmd) for a in axes_from_config(cfg) for cmd in Cmd)
