"""Controller side of one CiA 402 drive on the loop thread: TPDOs in, RPDO out, faults named.

What a profile adapter calls per cycle (docs/DESIGN.md §9.2): :meth:`Cia402DriveLink.begin_cycle`
when the SYNC goes out, :meth:`~Cia402DriveLink.on_frame` for every received frame (it
takes the drive's TPDO1, TPDO2, EMCY and heartbeat), then :meth:`~Cia402DriveLink.fault_reason`,
the ball angle/rate, and :meth:`~Cia402DriveLink.command` (or
:meth:`~Cia402DriveLink.safe_command` on FAULT) for the RPDO1 payload. Precompiled
structs, no logging, no allocation beyond the decoded tuples and the frame; a reason
string is built only when there is a fault.
"""

from __future__ import annotations

from .cia402 import (
    CW_FAULT_RESET_BIT,
    EMCY_FRAME,
    RPDO1,
    TPDO1,
    TPDO2,
    Cia402Ids,
    Command,
    DriveScaling,
    PdoCodec,
    PowerState,
    check_status,
    decode_power_state,
    emcy_reason,
    enable_controlword,
    status_reason,
)

__all__ = ["Cia402DriveLink"]

_TPDO1 = PdoCodec(TPDO1).frame  # statusword, position actual
_TPDO2 = PdoCodec(TPDO2).frame  # velocity actual, torque actual
_RPDO1 = PdoCodec(RPDO1).frame  # controlword, target torque
_EMCY = EMCY_FRAME


class Cia402DriveLink:
    """Cyclic state of one drive as the controller sees it (one per axis)."""

    __slots__ = (
        "_emcy_id",
        "_hb_id",
        "_k_rad",
        "_k_torque",
        "_t1",
        "_t2",
        "axis_name",
        "bad_frames",
        "cw",
        "emcy_code",
        "emcy_register",
        "fresh_status",
        "fresh_velocity",
        "heartbeat_ns",
        "ids",
        "max_permille",
        "nmt_state",
        "position_inc",
        "scaling",
        "statusword",
        "torque_actual_permille",
        "velocity_incps",
    )

    def __init__(
        self, node_id: int, scaling: DriveScaling, max_torque_permille: int, axis_name: str = ""
    ) -> None:
        self.ids = Cia402Ids.for_node(node_id)
        self.scaling = scaling
        self.max_permille = max_torque_permille
        self.axis_name = axis_name
        self._t1, self._t2 = self.ids.tpdo1, self.ids.tpdo2
        self._emcy_id, self._hb_id = self.ids.emcy, self.ids.heartbeat
        self._k_rad = scaling.ball_angle_rad(1)  # rad per increment
        self._k_torque = 1.0 / scaling.ball_torque_nm(1)  # ‰ per N·m at the ball
        self.statusword = 0
        self.position_inc = 0
        self.velocity_incps = 0
        self.torque_actual_permille = 0
        self.fresh_status = False
        self.fresh_velocity = False
        self.emcy_code: int | None = None  # latched until an EMCY error reset (code 0x00xx)
        self.emcy_register = 0
        self.heartbeat_ns: int | None = None
        self.nmt_state: int | None = None
        self.cw = 0
        self.bad_frames = 0

    # --- in --------------------------------------------------------------------------

    def begin_cycle(self) -> None:
        """A SYNC went out: this cycle's TPDOs are not in yet."""
        self.fresh_status = False
        self.fresh_velocity = False

    def on_frame(self, can_id: int, data: bytes | bytearray, t_ns: int) -> bool:
        """Take a received frame if it is this drive's (True); a wrong length counts as bad."""
        if can_id == self._t1:
            if len(data) != _TPDO1.size:
                self.bad_frames += 1
            else:
                self.statusword, self.position_inc = _TPDO1.unpack(data)
                self.fresh_status = True
        elif can_id == self._t2:
            if len(data) != _TPDO2.size:
                self.bad_frames += 1
            else:
                self.velocity_incps, self.torque_actual_permille = _TPDO2.unpack(data)
                self.fresh_velocity = True
        elif can_id == self._emcy_id:
            if len(data) != _EMCY.size:
                self.bad_frames += 1
            else:
                code, register, _ = _EMCY.unpack(data)
                if code & 0xFF00 == 0:
                    self.emcy_code = None  # error reset / no error
                else:
                    self.emcy_code = code
                self.emcy_register = register
        elif can_id == self._hb_id:
            if len(data) >= 1:
                self.nmt_state = data[0] & 0x7F
                self.heartbeat_ns = t_ns
        else:
            return False
        return True

    @property
    def fresh(self) -> bool:
        """Both TPDOs of this cycle arrived."""
        return self.fresh_status and self.fresh_velocity

    @property
    def theta_rad(self) -> float:
        """Ball angle relative to the body [rad] from position actual."""
        return self.position_inc * self._k_rad

    @property
    def dtheta_radps(self) -> float:
        """θ̇ [rad/s] from velocity actual."""
        return self.velocity_incps * self._k_rad

    @property
    def enabled(self) -> bool:
        """The last statusword says Operation enabled."""
        return decode_power_state(self.statusword) is PowerState.OPERATION_ENABLED

    def fault_reason(self, armed: bool) -> str | None:
        """None, or the named reason: an EMCY (with its error code) or the statusword's fault."""
        if self.emcy_code is not None:
            return emcy_reason(self.emcy_code, self.emcy_register, self.axis_name)
        fault = check_status(self.statusword, armed=armed)
        if fault is not None:
            return status_reason(fault, self.statusword, self.axis_name)
        return None

    # --- out -------------------------------------------------------------------------

    def command(self, enable: bool, torque_nm: float) -> bytes:
        """RPDO1 payload: towards Operation enabled (torque only once there) or disable voltage."""
        if torque_nm != torque_nm:  # NaN: something upstream is broken, never a motor value
            cw, t = Command.QUICK_STOP, 0.0
        elif enable:
            cw = enable_controlword(self.statusword, self.cw)
            t = torque_nm * self._k_torque if cw == Command.ENABLE_OPERATION else 0.0
        else:
            cw, t = Command.DISABLE_VOLTAGE, 0.0
        m = self.max_permille
        self.cw = cw
        return _RPDO1.pack(cw, m if t >= m else (-m if t <= -m else round(t)))

    def safe_command(self, *, quick_stop: bool = True) -> bytes:
        """RPDO1 payload of a FAULT: quick stop (or disable voltage), zero torque."""
        cw = Command.QUICK_STOP if quick_stop else Command.DISABLE_VOLTAGE
        self.cw = cw & ~CW_FAULT_RESET_BIT
        return _RPDO1.pack(cw, 0)
