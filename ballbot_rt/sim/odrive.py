"""Simulated ODrive boards (CANSimple 0.6.x) on the plant: one per configured axis.

What a real ODrive does that the controller relies on (docs/DESIGN.md §9.3): answers a
remote ``Get_Encoder_Estimates`` with position [rev] and velocity [rev/s] of the motor;
applies ``Set_Input_Torque`` [N·m at the motor] only in ``CLOSED_LOOP_CONTROL`` with
torque control; enters / leaves it on ``Set_Axis_State``; ``Estop`` disarms with
``ESTOP_REQUESTED``; ``Clear_Errors`` clears; the heartbeat (error, state) every
``drives.odrive.heartbeat_period_s``; the **watchdog**: in closed loop, no frame addressed
to the axis for ``watchdog_timeout_s`` → ``WATCHDOG_TIMER_EXPIRED``, IDLE (any frame feeds
it, RTR requests included — the 0.5.x behaviour, assumed for 0.6, the worst case for the
safety case). Endpoint reads (0x004 → 0x005) answer the two watchdog settings. The
project's ``ESTOP`` frame is not part of CANSimple: an ODrive ignores it.

Faults (sim/faults.py): ``axis_error`` (latched error bits, axis disarmed), ``disarm``
(IDLE without an error), ``heartbeat_loss``, ``deaf`` (the board hears nothing: its
watchdog expires), ``watchdog_off`` (watchdog disabled in the board's config), and the
generic ``silent`` / ``drop``.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import can

from ..protocol.profiles import odrive as od
from .plant import encoder_counts

__all__ = ["ODriveBoard", "ODriveSim"]

_TIME_EPS_S = 1e-9
_CL = int(od.AxisState.CLOSED_LOOP_CONTROL)
_IDLE = int(od.AxisState.IDLE)
_TORQUE = int(od.ControlMode.TORQUE_CONTROL)

#: the native drive_fault bits → the ODrive error the board raises instead
DRIVE_FAULT_ERRORS = {
    "overcurrent": od.ODriveError.DC_BUS_OVER_CURRENT,
    "overtemp": od.ODriveError.MOTOR_OVER_TEMP,
    "encoder": od.ODriveError.MISSING_ESTIMATE,
    "undervoltage": od.ODriveError.DC_BUS_UNDER_VOLTAGE,
}
#: fault kinds the ODrive boards model
KINDS = (
    "silent",
    "drop",
    "axis_error",
    "disarm",
    "heartbeat_loss",
    "deaf",
    "watchdog_off",
    "drive_fault",
    "push",
)


class ODriveBoard:
    """One simulated ODrive axis (read by tests)."""

    def __init__(self, axis: int, name: str, spec: od.AxisSpec, watchdog_timeout_s: float) -> None:
        self.axis = axis
        self.name = name  # "drive_x"
        self.spec = spec
        self.node_id = spec.node_id
        self.state = _IDLE
        self.error = 0
        self.disarm_reason = 0
        self.control_mode = int(od.ControlMode.VOLTAGE_CONTROL)
        self.input_mode = int(od.InputMode.INACTIVE)
        self.torque_nm = 0.0
        self.last_rx_s = 0.0
        self.watchdog_enabled = True
        self.watchdog_timeout_s = watchdog_timeout_s
        self.frames_rx = 0
        self.estops = 0

    def disarm(self, error: int) -> None:
        """Leave closed loop (IDLE) with ``error`` bits added."""
        self.error |= error
        if error:
            self.disarm_reason |= error
        self.state = _IDLE
        self.torque_nm = 0.0

    @property
    def current_a(self) -> float:
        """Motor current the board drives into the plant [A] (the project's current)."""
        if self.state != _CL or self.control_mode != _TORQUE or self.error:
            return 0.0
        return self.torque_nm / (self.spec.direction * self.spec.torque_constant_nm_per_a)


class ODriveSim:
    """The ODrive boards of a :class:`~.nodes.SimulatedRobot` (its plant, bus and clock)."""

    def __init__(self, robot: Any, cfg: Any) -> None:
        self.robot = robot
        o = cfg.drives.odrive
        self.codec = od.ODriveCodec(od.DEFAULT_DBC)
        specs = od.axes_from_config(cfg)
        self.boards = tuple(
            ODriveBoard(i, f"drive_{s.name}", s, o.watchdog_timeout_s) for i, s in enumerate(specs)
        )
        self.by_node = {b.node_id: b for b in self.boards}
        self.ids = {od.frame_id(b.node_id, cmd): (b, cmd) for b in self.boards for cmd in od.Cmd}
        self.hb_period_s = o.heartbeat_period_s
        self.endpoints = dict(o.watchdog_endpoints)
        self._cpr = cfg.drive.encoder_counts_per_rev
        self._next_hb_s: float | None = None
        self._hb_n = 0
        self._st_enc = self.codec["Get_Encoder_Estimates"].st
        self._st_hb = self.codec["Heartbeat"].st
        for f in robot.faults:  # a configuration from power-on: readable before any SYNC
            if f.kind == "watchdog_off" and f.at_s <= 0.0:
                for b in self.boards:
                    if b.name in f.nodes:
                        b.watchdog_enabled = False
        self.stats = {"rtr": 0, "torque": 0, "state": 0, "estop": 0, "ignored": 0}

    # --- time ---------------------------------------------------------------------------

    def now(self) -> float:
        """The boards' clock: simulated time (lockstep) or the robot's monotonic clock."""
        r = self.robot
        return r.plant.t_s if r.lockstep else r._clock()

    def _active(self, board: ODriveBoard, kind: str) -> Any:
        for f in self.robot._active.get(board.name, ()):
            if f.kind == kind:
                return f
        return None

    def tick(self, now: float) -> None:
        """Watchdogs, latched faults and heartbeats due at ``now``."""
        r = self.robot
        t = r.plant.t_s
        for i, f in enumerate(r.faults):
            if f.kind in ("axis_error", "disarm", "watchdog_off", "drive_fault") and t >= f.at_s:
                key = ("odrive", i)
                if key in r._fault_state:
                    continue
                r._fault_state[key] = True
                for b in self.boards:
                    if b.name not in f.nodes:
                        continue
                    if f.kind == "axis_error":
                        b.disarm(int(od.ODriveError[f.args["error"].upper()]))
                    elif f.kind == "drive_fault":
                        b.disarm(int(DRIVE_FAULT_ERRORS[f.args["bit"]]))
                    elif f.kind == "disarm":
                        b.disarm(0)
                    else:
                        b.watchdog_enabled = False
                    self._apply(b)
        for b in self.boards:
            if (
                b.state == _CL
                and b.watchdog_enabled
                and now - b.last_rx_s >= b.watchdog_timeout_s - _TIME_EPS_S
            ):
                b.disarm(int(od.ODriveError.WATCHDOG_TIMER_EXPIRED))
                self._apply(b)
        if self._next_hb_s is None:
            self._hb_base = now
            self._next_hb_s = now
        if now >= self._next_hb_s - _TIME_EPS_S:
            self._heartbeats()
            self._hb_n += 1
            nxt = self._hb_base + self._hb_n * self.hb_period_s
            if nxt <= now:  # after a stall: skip, never burst
                self._hb_n = math.floor((now - self._hb_base) / self.hb_period_s) + 1
                nxt = self._hb_base + self._hb_n * self.hb_period_s
            self._next_hb_s = nxt

    def next_timer(self) -> float:
        """The next time :meth:`tick` has something to do (real time)."""
        due = self._next_hb_s if self._next_hb_s is not None else self.now()
        for b in self.boards:
            if b.state == _CL and b.watchdog_enabled:
                due = min(due, b.last_rx_s + b.watchdog_timeout_s)
        return due

    # --- receiving ----------------------------------------------------------------------

    def handle(self, msg: can.Message) -> None:
        """One frame on one of the boards' ids."""
        b, cmd = self.ids[msg.arbitration_id]
        r = self.robot
        if self._active(b, "deaf") is not None:
            return
        now = self.now()
        if not r.lockstep:
            r._advance_to_mono(now)
        if cmd in (od.Cmd.HEARTBEAT, od.Cmd.TX_SDO) or (
            cmd in (od.Cmd.GET_ENCODER_ESTIMATES, od.Cmd.GET_ERROR) and not msg.is_remote_frame
        ):
            self.stats["ignored"] += 1  # the boards' own answers (or another board's)
            return
        b.frames_rx += 1
        b.last_rx_s = now  # any frame addressed to the axis feeds its watchdog
        if cmd == od.Cmd.GET_ENCODER_ESTIMATES:
            self.stats["rtr"] += 1
            self._send_encoder(b)
        elif cmd == od.Cmd.GET_ERROR:
            self._send(
                b, od.Cmd.GET_ERROR, self.codec.encode("Get_Error", b.error, b.disarm_reason)
            )
        elif len(msg.data) != self.codec[od.CMD_MESSAGES[cmd]].dlc:
            self.stats["ignored"] += 1
        elif cmd == od.Cmd.SET_INPUT_TORQUE:
            self.stats["torque"] += 1
            (b.torque_nm,) = self.codec.decode("Set_Input_Torque", msg.data)
            self._apply(b)
        elif cmd == od.Cmd.SET_AXIS_STATE:
            self.stats["state"] += 1
            (req,) = self.codec.decode("Set_Axis_State", msg.data)
            if req == _CL and not b.error:
                b.state = _CL
            elif req == _IDLE:
                b.state = _IDLE
                b.torque_nm = 0.0
            self._apply(b)
        elif cmd == od.Cmd.SET_CONTROLLER_MODE:
            b.control_mode, b.input_mode = self.codec.decode("Set_Controller_Mode", msg.data)
        elif cmd == od.Cmd.CLEAR_ERRORS:
            b.error = 0
            b.disarm_reason = 0
        elif cmd == od.Cmd.ESTOP:
            self.stats["estop"] += 1
            b.estops += 1
            b.disarm(int(od.ODriveError.ESTOP_REQUESTED))
            self._apply(b)
        elif cmd == od.Cmd.RX_SDO:
            opcode, endpoint, _res, _value = self.codec.decode("RxSdo", msg.data)
            if opcode == od.SDO_READ:
                value = self._endpoint(b, endpoint)
                if value is not None:
                    self._send(b, od.Cmd.TX_SDO, self.codec.encode("TxSdo", 0, endpoint, 0, value))

    def _endpoint(self, b: ODriveBoard, endpoint: int) -> int | None:
        if endpoint == self.endpoints.get("enable_watchdog"):
            return 1 if b.watchdog_enabled else 0
        if endpoint == self.endpoints.get("watchdog_timeout"):
            return struct.unpack("<I", struct.pack("<f", b.watchdog_timeout_s))[0]
        return None

    def _apply(self, b: ODriveBoard) -> None:
        self.robot.plant.set_current(b.axis, b.current_a)

    # --- sending ------------------------------------------------------------------------

    def _send_encoder(self, b: ODriveBoard) -> None:
        plant = self.robot.plant
        s = b.spec
        # the encoder quantises the ball angle like the native drive's (counts per ball
        # revolution), then the board reports motor turns
        theta = plant.encoder_angle_rad(b.axis)
        theta_q = encoder_counts(theta, self._cpr) * 2.0 * math.pi / self._cpr
        k = s.direction * s.gear_ratio / (2.0 * math.pi)
        rate = plant.encoder_rate_radps(b.axis)
        self._send(b, od.Cmd.GET_ENCODER_ESTIMATES, self._st_enc.pack(theta_q * k, rate * k))

    def _heartbeats(self) -> None:
        for b in self.boards:
            if self._active(b, "heartbeat_loss") is not None:
                continue
            self._send(b, od.Cmd.HEARTBEAT, self._st_hb.pack(b.error, b.state, 0, 0))

    def _send(self, b: ODriveBoard, cmd: od.Cmd, data: bytes) -> None:
        r = self.robot
        for f in r._active.get(b.name, ()):
            if f.kind == "silent":
                return
            if f.kind == "drop":
                rate = f.args["rate"]
                if rate >= 1.0 or r._fault_rng[id(f)].random() < rate:
                    return
        r._transmit(
            can.Message(arbitration_id=od.frame_id(b.node_id, cmd), is_extended_id=False, data=data)
        )
