"""A simulated CiA 402 servo drive (cyclic synchronous torque) on ``canopen.LocalNode``.

The object dictionary and the SDO server are the ``canopen`` library's, loaded from
``hw_config/cia402_drive.eds``; this module adds what a drive's firmware does
(docs/DESIGN.md §9.2): the CiA 402 power state machine driven by the controlword, the
torque output into the plant in Operation enabled, TPDO1 (statusword, position actual)
and TPDO2 (velocity actual, torque actual) on every SYNC, RPDO1 (controlword, target
torque) applied at the next SYNC (transmission type 0–240) or on reception (254/255),
its heartbeat, EMCY, and a heartbeat consumer watching the controller that reacts per
0x6007. It checks what a drive checks (mode 10 only, 0x1019 only while 0x1006 = 0, PDO
mapping only while the PDO is disabled, the SYNC length). Fault injection: an SDO write
aborted with a given code, an EMCY fault, a drop out of Operation enabled, a silent
heartbeat.

Time comes from ``clock`` (simulated time in lockstep); frames are taken from the bus by
:meth:`SimulatedCia402Drive.poll` on the caller's thread (no notifier thread), so a run
is reproducible. The library's heartbeat producer (a wall-clock thread) is replaced by
one on that clock.
"""

from __future__ import annotations

import dataclasses
import logging
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import can
import canopen
from canopen.nmt import NMT_STATES
from canopen.sdo.exceptions import SdoAbortedError

from ..protocol.cia402 import (
    COB_ID_SYNC,
    EDS_PATH,
    EMCY_HEARTBEAT_ERROR,
    EMCY_PDO_LENGTH,
    EMCY_SYNC_LENGTH,
    MODE_CYCLIC_SYNCHRONOUS_TORQUE,
    OBJECT_FORMAT,
    PDO_COB_ID_INVALID,
    PDOS,
    SYNC_OVERFLOW_MAX,
    AbortConnection,
    Command,
    DriveScaling,
    NmtCommand,
    NmtState,
    Od,
    PowerState,
    next_power_state,
    quick_stop_stays_active,
    statusword,
)
from .backend import PlantBackend

log = logging.getLogger(__name__)

__all__ = ["AxisPort", "PlantPort", "SimulatedCia402Drive"]

_NMT_CODE = {name: code for code, name in NMT_STATES.items()}
# SDO abort codes (CiA 301 §7.2.4.3.17) the drive's own checks use.
ABORT_VALUE_RANGE = 0x0609_0030
ABORT_DEVICE_STATE = 0x0800_0022
ABORT_NOT_MAPPABLE = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
# Error register 0x1001 bits.
ERR_GENERIC = 0x01
ERR_CURRENT = 0x02
ERR_COMMUNICATION = 0x10
EMCY_COMMUNICATION = 0x8100  # communication, generic (NMT left operational while enabled)
_MAPPING_TO_COMMUNICATION = {p.mapping: p.communication for p in PDOS}


class AxisPort(Protocol):
    """What a simulated drive needs from the plant: torque in, ball angle and rate out."""

    def set_ball_torque_nm(self, axis: int, torque_nm: float) -> None:
        """Apply the ball–body torque τ [N·m] of ``axis`` (0 = x, 1 = y) until changed."""

    def ball_angle_rad(self, axis: int) -> float:
        """Ball angle relative to the body θ [rad] (what the motor encoder measures)."""

    def ball_rate_radps(self, axis: int) -> float:
        """θ̇ [rad/s]."""


class PlantPort:
    """:class:`AxisPort` over the simulator's plant (:class:`.backend.PlantBackend`).

    τ → drive current setpoint τ / k_t (the plant's drive lag and current limit apply);
    θ, θ̇ are the plant's encoder truth about the body axis.
    """

    def __init__(self, plant: PlantBackend) -> None:
        self.plant = plant
        self._kt = plant.spec.torque_per_amp_nm  # ball–body torque per drive ampere

    def set_ball_torque_nm(self, axis: int, torque_nm: float) -> None:
        """Current setpoint τ / k_t [A] on the plant's drive of ``axis``."""
        self.plant.set_current(axis, torque_nm / self._kt)

    def ball_angle_rad(self, axis: int) -> float:
        """Encoder angle θ of ``axis`` [rad]."""
        return self.plant.encoder_angle_rad(axis)

    def ball_rate_radps(self, axis: int) -> float:
        """Encoder rate θ̇ of ``axis`` [rad/s]."""
        return self.plant.encoder_rate_radps(axis)


def _u(fmt: str, data: bytes | bytearray) -> int:
    return struct.unpack(fmt, bytes(data))[0]


class SimulatedCia402Drive:
    """One CiA 402 drive node on ``bus`` driving axis ``axis`` of the plant through ``port``."""

    def __init__(
        self,
        bus: can.BusABC,
        node_id: int,
        axis: int,
        port: AxisPort,
        *,
        counts_per_motor_rev: int = 4096,
        gear_ratio: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        eds_path: Path | str = EDS_PATH,
    ) -> None:
        self.bus = bus
        self.axis = axis
        self.port = port
        self.clock = clock
        self.network = canopen.Network(bus)  # no notifier: poll() feeds it
        self.node = canopen.LocalNode(node_id, str(eds_path))
        self.network.add_node(self.node)
        self.node_id = node_id
        # The library's heartbeat timer is a wall-clock thread: substitute one on `clock`.
        self.node.nmt.start_heartbeat = self._start_heartbeat  # type: ignore[method-assign]
        self.node.nmt.stop_heartbeat = self._stop_heartbeat  # type: ignore[method-assign]
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.network.subscribe(0, self._on_nmt)  # after the library's NMT slave
        self.network.subscribe(COB_ID_SYNC, self._on_sync)
        for pdo_map in self.node.rpdo.map.values():
            pdo_map.add_callback(self._on_rpdo)
        self._scaling0 = DriveScaling(
            counts_per_motor_rev, gear_ratio, self._od(Od.MOTOR_RATED_TORQUE)
        )
        self.scaling = self._scaling0
        # Fault injection.
        self.rejected_writes: dict[tuple[int, int | None], int] = {}
        self.heartbeat_silent = False
        self._persistent_fault = False
        # Counters for tests.
        self.stats = {"sync": 0, "sync_bad_length": 0, "tpdo": 0, "rpdo": 0, "emcy": 0}
        self._reset_application()
        self._reset_communication()
        self._boot()

    # --- state -----------------------------------------------------------------------

    def _reset_application(self) -> None:
        self.state = PowerState.SWITCH_ON_DISABLED  # transitions 0 and 1 are automatic
        self._cw = 0
        self.torque_permille = 0
        self.error_code = 0
        self.error_register = 0
        self._persistent_fault = False

    def _reset_communication(self) -> None:
        self._nmt = NmtState.BOOT_UP
        self._hb_period_s = 0.0
        self._hb_next_s = 0.0
        self._consumer_id: int | None = None
        self._consumer_timeout_s = 0.0
        self._consumer_last_s: float | None = None  # None: not yet heard (not monitoring)
        self.heartbeat_lost = False
        self._rpdo_pending: list[tuple[canopen.pdo.PdoMap, bytes]] = []
        self._sync_seen = 0
        self._sync_length_reported = False

    def _boot(self) -> None:
        self.network.send_message(0x700 + self.node_id, bytes((NmtState.BOOT_UP,)))
        self.node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)  # autonomous (CiA 301)
        self._nmt = NmtState.PRE_OPERATIONAL
        self._load_consumer()

    @property
    def nmt_state(self) -> NmtState:
        """The node's NMT state (its heartbeat byte)."""
        return NmtState(_NMT_CODE.get(self.node.nmt.state, NmtState.PRE_OPERATIONAL))

    @property
    def statusword(self) -> int:
        """0x6041 as the drive reports it now."""
        return statusword(self.state)

    def _od(self, index: int, sub: int = 0) -> int:
        """A value of the local object dictionary (stored, else the EDS default)."""
        return _u(OBJECT_FORMAT.get(index, "<I"), self.node.get_data(index, sub))

    # --- the bus ---------------------------------------------------------------------

    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle the frames waiting on the bus (the first one waited for up to ``timeout_s``)."""
        n = 0
        msg = self.bus.recv(timeout_s)
        while msg is not None:
            if not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id):
                self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
            n += 1
            msg = self.bus.recv(0.0)
        self.service()
        return n

    def run(self, stop: threading.Event, *, max_wait_s: float = 0.005) -> None:
        """Serve the bus until ``stop`` is set (a thread of its own, for real-time tests)."""
        while not stop.is_set():
            self.poll(max_wait_s)

    def service(self) -> None:
        """Timers at ``clock()``: own heartbeat, heartbeat-consumer timeout."""
        now = self.clock()
        if self._hb_period_s > 0.0 and not self.heartbeat_silent and now >= self._hb_next_s:
            self.network.send_message(0x700 + self.node_id, bytes((self.nmt_state,)))
            self._hb_next_s = max(self._hb_next_s + self._hb_period_s, now)
        last = self._consumer_last_s
        if (
            last is not None
            and not self.heartbeat_lost
            and self._consumer_timeout_s > 0.0
            and now - last > self._consumer_timeout_s
        ):
            self.heartbeat_lost = True
            log.info("node 0x%02X: controller heartbeat lost", self.node_id)
            self._emcy(EMCY_HEARTBEAT_ERROR, ERR_GENERIC | ERR_COMMUNICATION)
            self._abort_connection(EMCY_HEARTBEAT_ERROR, emcy_sent=True)

    def _emcy(self, code: int, register: int) -> None:
        self.stats["emcy"] += 1
        self.node.emcy.send(code, register)

    def _start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self._hb_period_s = heartbeat_time_ms / 1000.0
        self._hb_next_s = self.clock()

    def _stop_heartbeat(self) -> None:
        self._hb_period_s = 0.0

    # --- NMT -------------------------------------------------------------------------

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        new = self.nmt_state
        old = self._nmt
        if (
            len(data) >= 2
            and data[1] in (0, self.node_id)
            and data[0]
            in (
                NmtCommand.RESET_NODE,
                NmtCommand.RESET_COMMUNICATION,
            )
        ):
            self._unsubscribe_pdos()
            if data[0] == NmtCommand.RESET_NODE:
                self.node.data_store.clear()
                self._reset_application()
                self.scaling = self._scaling0
                self._apply_torque()
            else:
                for index in [i for i in self.node.data_store if i < 0x2000]:
                    del self.node.data_store[index]
            self._reset_communication()
            self._boot()
            return
        if new == old:
            return
        self._nmt = new
        if new == NmtState.OPERATIONAL:
            self.node.rpdo.read(from_od=False)  # the SDO-configured mapping (data store)
            self.node.tpdo.read(from_od=False)
        elif old == NmtState.OPERATIONAL:
            self._unsubscribe_pdos()
            if self.state is PowerState.OPERATION_ENABLED:
                self._abort_connection(EMCY_COMMUNICATION, emcy_sent=False)

    def _unsubscribe_pdos(self) -> None:
        for pdo_map in [*self.node.rpdo.map.values(), *self.node.tpdo.map.values()]:
            if pdo_map.enabled and pdo_map.cob_id in self.network.subscribers:
                subs = self.network.subscribers[pdo_map.cob_id]
                if pdo_map.on_message in subs:
                    self.network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
            pdo_map.enabled = False
        self._rpdo_pending.clear()

    # --- heartbeat consumer (0x1016) -------------------------------------------------

    def _load_consumer(self) -> None:
        value = self._od(Od.CONSUMER_HEARTBEAT_TIME, 1)
        self._set_consumer(value)

    def _set_consumer(self, value: int) -> None:
        if self._consumer_id is not None:
            self.network.unsubscribe(self._consumer_id, self._on_consumer_heartbeat)
            self._consumer_id = None
        node, ms = (value >> 16) & 0x7F, value & 0xFFFF
        self._consumer_timeout_s = ms / 1000.0
        self._consumer_last_s = None  # monitoring starts with the first heartbeat
        self.heartbeat_lost = False
        if node and ms:
            self._consumer_id = 0x700 + node
            self.network.subscribe(self._consumer_id, self._on_consumer_heartbeat)

    def _on_consumer_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._consumer_last_s = self.clock()
        self.heartbeat_lost = False

    # --- SYNC and PDOs ---------------------------------------------------------------

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._nmt != NmtState.OPERATIONAL:
            return
        expected = 1 if self._od(Od.SYNC_COUNTER_OVERFLOW) > 0 else 0
        if len(data) != expected:
            self.stats["sync_bad_length"] += 1
            if not self._sync_length_reported:
                self._sync_length_reported = True
                self._emcy(EMCY_SYNC_LENGTH, ERR_GENERIC | ERR_COMMUNICATION)
            return
        self.stats["sync"] += 1
        self._sync_seen += 1
        pending, self._rpdo_pending = self._rpdo_pending, []
        for pdo_map, frame in pending:
            self._apply_rpdo(pdo_map, frame)
        for pdo_map in self.node.tpdo.map.values():
            ttype = pdo_map.trans_type or 0
            if not pdo_map.enabled or not 1 <= ttype <= 240 or self._sync_seen % ttype:
                continue
            for var in pdo_map.map:
                if var.length:
                    var.set_data(self.node.get_data(var.index, var.subindex))
            pdo_map.transmit()
            self.stats["tpdo"] += 1

    def _on_rpdo(self, pdo_map: canopen.pdo.PdoMap) -> None:
        if self._nmt != NmtState.OPERATIONAL:
            return
        frame = bytes(pdo_map.data)
        if 8 * len(frame) < pdo_map.length:
            self._emcy(EMCY_PDO_LENGTH, ERR_GENERIC | ERR_COMMUNICATION)
            return
        self.stats["rpdo"] += 1
        if (pdo_map.trans_type or 0) >= 254:
            self._apply_rpdo(pdo_map, frame)
        else:
            self._rpdo_pending.append((pdo_map, frame))  # actuated at the next SYNC

    def _apply_rpdo(self, pdo_map: canopen.pdo.PdoMap, frame: bytes) -> None:
        pdo_map.data = bytearray(frame)
        for var in pdo_map.map:
            if var.length:
                self.node.set_data(var.index, var.subindex, var.get_data())

    # --- object dictionary hooks -----------------------------------------------------

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        if index == Od.STATUSWORD:
            return self.statusword
        if index == Od.MODES_OF_OPERATION_DISPLAY:
            return self._od(Od.MODES_OF_OPERATION)
        if index == Od.POSITION_ACTUAL:
            return self.scaling.position_inc(self.port.ball_angle_rad(self.axis))
        if index == Od.VELOCITY_ACTUAL:
            return self.scaling.velocity_incps(self.port.ball_rate_radps(self.axis))
        if index in (Od.TORQUE_ACTUAL, Od.CURRENT_ACTUAL):
            return self.torque_permille  # rated current ↔ rated torque (a linear motor)
        if index == Od.ERROR_CODE:
            return self.error_code
        if index == Od.ERROR_REGISTER:
            return self.error_register
        return None

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        code = self.rejected_writes.get((index, subindex), self.rejected_writes.get((index, None)))
        if code is not None:
            raise SdoAbortedError(code)
        fmt = OBJECT_FORMAT.get(index, "<I")
        if index in _MAPPING_TO_COMMUNICATION:
            self._check_mapping(index, subindex, data)
            return
        if index in (Od.RPDO1_COMMUNICATION, Od.TPDO1_COMMUNICATION, Od.TPDO2_COMMUNICATION):
            return
        value = _u(fmt, data) if struct.calcsize(fmt) == len(data) else None
        if value is None:
            return
        if index == Od.MODES_OF_OPERATION and value not in (0, MODE_CYCLIC_SYNCHRONOUS_TORQUE):
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # this drive only does CST
        if index == Od.ABORT_CONNECTION_OPTION and not 0 <= value <= 3:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == Od.QUICK_STOP_OPTION and not 0 <= value <= 8:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == Od.COB_ID_SYNC and value & 0x7FF != COB_ID_SYNC:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # SYNC consumed on 0x080 only
        if index == Od.SYNC_COUNTER_OVERFLOW:
            if value == 1 or value > SYNC_OVERFLOW_MAX:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if self._od(Od.COMMUNICATION_CYCLE_PERIOD) != 0:
                raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301 §7.5.2.22
        if index == Od.MOTOR_RATED_TORQUE:
            if value == 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.scaling = dataclasses.replace(self.scaling, rated_torque_mnm=value)
        if index == Od.CONSUMER_HEARTBEAT_TIME and subindex == 1:
            self._set_consumer(value)
        if index == Od.CONTROLWORD:
            self._controlword(value)
        elif index in (Od.TARGET_TORQUE, Od.MAX_TORQUE, Od.MODES_OF_OPERATION):
            self.node.data_store.setdefault(index, {})[subindex] = bytes(data)
            self._apply_torque()

    def _check_mapping(self, index: int, subindex: int, data: bytes) -> None:
        cob = self._od(_MAPPING_TO_COMMUNICATION[index], 1)
        if not cob & PDO_COB_ID_INVALID:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # map only a disabled PDO
        if subindex == 0:
            n = data[0]
            total = sum((self._od(index, k) & 0xFF) for k in range(1, n + 1)) if n <= 8 else 65
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            return
        entry = _u("<I", data)
        obj, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if entry == 0:
            return
        try:
            var = self.node.object_dictionary[obj]
            if not isinstance(var, canopen.objectdictionary.ODVariable):
                var = var[sub]
        except KeyError:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
        if not var.pdo_mappable or len(var) != bits:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    # --- power state machine and torque ----------------------------------------------

    def _controlword(self, cw: int) -> None:
        qso = self._od(Od.QUICK_STOP_OPTION)
        before = self.state
        after = next_power_state(before, cw, self._cw, qso)
        self._cw = cw
        if before is PowerState.FAULT and after is not PowerState.FAULT:
            if self._persistent_fault:
                after = PowerState.FAULT  # the cause is still there
            else:
                self.error_code = 0
                self.error_register = 0
                self._emcy(0x0000, 0)  # error reset
        if after is PowerState.QUICK_STOP_ACTIVE and not quick_stop_stays_active(qso):
            after = PowerState.SWITCH_ON_DISABLED  # the torque-mode stop is immediate
        self.state = after
        self._apply_torque()

    def _apply_torque(self) -> None:
        t = 0
        if (
            self.state is PowerState.OPERATION_ENABLED
            and self._od(Od.MODES_OF_OPERATION) == MODE_CYCLIC_SYNCHRONOUS_TORQUE
        ):
            target = self._od(Od.TARGET_TORQUE)
            limit = self._od(Od.MAX_TORQUE)
            t = limit if target > limit else (-limit if target < -limit else target)
        self.torque_permille = t
        self.port.set_ball_torque_nm(self.axis, self.scaling.ball_torque_nm(t))

    def _abort_connection(self, code: int, *, emcy_sent: bool) -> None:
        """The 0x6007 reaction to a lost connection (heartbeat loss, NMT leaving operational)."""
        option = self._od(Od.ABORT_CONNECTION_OPTION)
        if option == AbortConnection.FAULT:
            self._enter_fault(code, ERR_COMMUNICATION, emcy=not emcy_sent)
        elif option == AbortConnection.DISABLE_VOLTAGE:
            self._controlword(Command.DISABLE_VOLTAGE)
        elif option == AbortConnection.QUICK_STOP:
            self._controlword(Command.QUICK_STOP)

    def _enter_fault(self, code: int, register: int, *, emcy: bool = True) -> None:
        # Fault reaction active is passed through at once (the torque stop is immediate).
        self.state = PowerState.FAULT
        self.error_code = code
        self.error_register = register | ERR_GENERIC
        if emcy:
            self._emcy(code, self.error_register)
        self._apply_torque()

    # --- fault injection -------------------------------------------------------------

    def inject_fault(
        self, code: int = 0x2310, register: int = ERR_CURRENT, *, persistent: bool = False
    ) -> None:
        """A drive fault: FAULT, torque off, EMCY with ``code`` (0x2310: continuous over-current)."""
        self._persistent_fault = persistent
        self._enter_fault(code, register)

    def clear_fault_cause(self) -> None:
        """The cause of a persistent fault is gone: the next fault reset clears it."""
        self._persistent_fault = False

    def drop_out(self, to: PowerState = PowerState.SWITCH_ON_DISABLED) -> None:
        """Leave Operation enabled without a fault or EMCY (e.g. the enable input opened)."""
        self.state = to
        self._apply_torque()

    def reject_write(self, index: int, abort_code: int, subindex: int | None = None) -> None:
        """Abort every SDO write to ``index`` (``subindex``: only that one) with ``abort_code``."""
        self.rejected_writes[(index, subindex)] = abort_code
