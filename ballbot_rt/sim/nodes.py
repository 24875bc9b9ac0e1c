"""The simulated robot on a CAN bus: it *is* the IMU node and both drive nodes.

Protocol (docs/ARCHITECTURE.md, hw_config/ballbot.dbc). Per SYNC from the controller
(valid CRC and Sender, else ignored) the robot

1. advances the plant to the SYNC instant (lockstep: exactly one control period, the
   plant's sub-steps — ``sim.substeps`` planar, ``sim.mujoco_substeps`` MuJoCo; real
   time: to the wall-clock time since the first SYNC);
2. runs the drives' checks (watchdog, fall, injected drive faults);
3. answers ``IMU_ANGLES``, ``IMU_RATES``, ``DRIVE_X_STATUS``, ``DRIVE_Y_STATUS``, each
   echoing the SYNC counter with a valid E2E CRC (over its node id: the drive status
   carries it implicitly, the IMU frames as the Sender nibble; docs/DESIGN.md §4.5);
4. sends the heartbeats that are due (every ``can.heartbeat_period_s``; lockstep: in
   simulated time, real time: on the monotonic clock).

``DRIVE_CMD`` (the x and y drives' group command: each drive takes its own field) and
``DRIVE_Z_CMD`` are applied only with a valid CRC over the controller's node id and the
counter of the last SYNC; anything else is counted in :attr:`SimulatedRobot.stats` and dropped.
**Latency** (docs/DESIGN.md §4.7): a drive applies a command when it arrives. In real time
that is when the frame is received. In lockstep the frame is handled at the SYNC instant
t_k (one thread, program order), so its current is applied ``sim.command_delay_s`` later,
at t_k + d, inside the next period's integration — d rounded to a whole number of plant
sub-steps (exact for the committed 0.5 ms at 500 Hz × 4); the drive's bookkeeping
(enable, watchdog time) is still done at t_k.
A drive is enabled by ``Enable = 1``; its **watchdog** (armed while enabled) disables it
with ``FaultWatchdog`` when no valid command arrived for ``drive.watchdog_s`` (simulated
time in lockstep, monotonic time in real time); a valid command with ``Enable = 0``
clears a watchdog fault. ``ESTOP`` (valid CRC, any sender) disables both drives with
``FaultEstop`` until the simulator is restarted. A fallen robot's drives disable
themselves (DriveState FAULT, heartbeat FAULT); the IMU keeps reporting the fallen pose.

Time starts with the first SYNC: before it the robot stands still at its initial pose
(as if held on its stand), so a simulator may be started long before the controller.
Heartbeats before that report PRE_OPERATIONAL (real time only; lockstep time does not
run before the first SYNC).

Sensors: IMU = :class:`~.plant.ImuModel` (noise, bias, latency), pitch = φ_x, roll = φ_y;
drive position = encoder counts of θ (floor, wrapped at the Position field's 12 bits),
velocity = θ̇ of the plant.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, cast

import can
import numpy as np

from ..config import HwConfig
from ..errors import BusError, ProtocolError
from ..protocol.codec import Codec, MessageCodec
from ..protocol.constants import (
    IMU_STATUS_VALID,
    DriveFault,
    DriveState,
    NodeState,
    fault_bits,
)
from ..protocol.schedule import (
    COMMAND_ENABLE_SIGNAL,
    CONTROLLER,
    counter_delta,
    position_wrap_counts,
)
from . import faults as _faults
from .backend import PlantBackend, make_plant
from .faults import Fault
from .plant import ImuModel, ImuSample, encoder_counts

__all__ = ["DriveNode", "SimulatedRobot"]

log = logging.getLogger(__name__)

_DEG = 180.0 / math.pi
_TIME_EPS_S = 1e-9  # comparisons of times that are sums of periods
_WATCHDOG = int(DriveFault.WATCHDOG)
_ESTOP = int(DriveFault.ESTOP)
# members as module constants (an enum member lookup ≈ 0.1 µs; read per drive per SYNC)
_DS_FAULT, _DS_ENABLED, _DS_DISABLED = DriveState.FAULT, DriveState.ENABLED, DriveState.DISABLED


class DriveNode:
    """State of one simulated drive (x or y). Read by tests; written by the robot."""

    __slots__ = (
        "axis",
        "current_cmd_a",
        "enabled",
        "fallen",
        "faults",
        "hb_counter",
        "last_valid_s",
        "name",
        "node_id",
    )

    def __init__(self, axis: int, name: str, node_id: int) -> None:
        self.axis = axis
        self.name = name
        self.node_id = node_id
        self.enabled = False
        self.faults = 0  # DriveFault bits as a plain int (hot path); see fault_flags
        self.fallen = False  # the robot fell: the drive stopped itself
        self.current_cmd_a = 0.0  # last accepted setpoint
        self.last_valid_s = 0.0  # time of the last valid command (drive's clock)
        self.hb_counter = 0

    @property
    def fault_flags(self) -> DriveFault:
        """The fault bits as DriveFault flags."""
        return DriveFault(self.faults)

    @property
    def state(self) -> DriveState:
        """FAULT on any fault bit or a fall, else ENABLED or DISABLED."""
        if self.faults or self.fallen:
            return _DS_FAULT
        return _DS_ENABLED if self.enabled else _DS_DISABLED

    @property
    def node_state(self) -> NodeState:
        """Heartbeat node state: FAULT if the drive is in FAULT, else OPERATIONAL."""
        return NodeState.FAULT if self.state == DriveState.FAULT else NodeState.OPERATIONAL


class SimulatedRobot:
    """IMU + x/y drive nodes of the ballbot, simulated on ``bus``.

    ``lockstep=True``: simulated time advances exactly one control period per SYNC
    (deterministic, bit for bit). ``lockstep=False``: the plant follows ``clock`` [s]
    from the first SYNC, integrating in the same fixed sub-steps — the monotonic clock in
    its own process, the shared simulated time (``SimTimeClock`` view) in-process.
    ``faults``: :class:`~.faults.Fault` objects or CLI strings (``"drop@2:rate=0.1"``),
    applied in addition to ``cfg.sim.faults``. ``seed`` overrides ``cfg.sim.seed``.
    """

    def __init__(
        self,
        bus: can.BusABC,
        cfg: HwConfig,
        *,
        lockstep: bool,
        faults: Iterable[Fault | str] = (),
        seed: int | None = None,
        codec: Codec | None = None,
        clock: Callable[[], float] = time.monotonic,
        truth_rows: int = 0,
    ) -> None:
        self.bus = bus
        self.cfg = cfg
        self.lockstep = lockstep
        self.codec = codec if codec is not None else Codec.from_config(cfg)
        self._clock = clock
        self.seed = cfg.sim.seed if seed is None else int(seed)
        self.faults: tuple[Fault, ...] = _faults.faults_from_config(cfg) + _faults.as_faults(
            faults, cfg
        )
        seeds = np.random.SeedSequence(self.seed)
        streams = seeds.spawn(1 + len(self.faults))
        (yaw_stream,) = seeds.spawn(1)  # spawned after the others: their draws are unchanged
        self.plant: PlantBackend = make_plant(cfg)
        self.imu = ImuModel.from_config(
            cfg, np.random.default_rng(streams[0]), np.random.default_rng(yaw_stream)
        )
        # one RNG stream per fault (by identity: two equal faults still draw independently)
        self._fault_rng = {
            id(f): np.random.default_rng(s) for f, s in zip(self.faults, streams[1:], strict=True)
        }

        nodes = cfg.can.nodes
        c = self.codec
        sched = c.schedule
        # the nodes played: IMU, x/y drives and, when scheduled, the yaw drive (§8.8)
        self.node_names: tuple[str, ...] = (*_faults.SIM_NODES, *sched.optional_nodes)
        for name in (CONTROLLER, *self.node_names):
            if name not in nodes:
                raise ProtocolError(f"{cfg.source}: can.nodes: missing node {name!r}")
        self.controller_id = nodes[CONTROLLER]
        self.imu_id = nodes["imu"]
        self._m_sync = c[sched.sync]
        self._m_estop = c[sched.estop]
        angles, rates, *status = sched.answers  # order validated by the schedule
        self._m_angles = c[angles]
        self._m_rates = c[rates]
        self._m_status = tuple(c[n] for n in status)  # by axis: x, y[, yaw]
        self._m_cmd = tuple(c[n] for n in sched.commands)
        self._m_hb = {n: c[sched.heartbeats[n]] for n in self.node_names}
        self.drives = tuple(
            DriveNode(axis, node, nodes[node]) for axis, node in enumerate(sched.command_nodes)
        )
        # The encoder count wraps like a real one, at the Position field's width (DBC).
        self._pos_mod = position_wrap_counts(c)
        self._pos_half = self._pos_mod // 2
        # command frame id → (index in _m_cmd, ((axis, current index, enable index), …)):
        # each drive takes the current of its own field of a group command (§4.5)
        fields: dict[str, list[tuple[int, int, int]]] = {}
        for axis, (name, i_current, i_enable) in enumerate(sched.command_fields):
            fields.setdefault(name, []).append((axis, i_current, i_enable))
        self._cmd_axis = {
            mc.frame_id: (k, tuple(fields[mc.name])) for k, mc in enumerate(self._m_cmd)
        }
        self._sync_id = self._m_sync.frame_id
        self._estop_id = self._m_estop.frame_id
        # One reusable frame per message we send (python-can copies on send).
        self._tx: dict[str, can.Message] = {}
        for mc in (self._m_angles, self._m_rates, *self._m_status, *self._m_hb.values()):
            self._tx[mc.name] = can.Message(
                arbitration_id=mc.frame_id, is_extended_id=False, data=bytes(mc.dlc)
            )
        self._period_s = cfg.control.period_s
        # Plant steps per control period: the plant's own step (planar: sim.substeps,
        # MuJoCo: sim.mujoco_substeps per period).
        self._substeps = max(1, round(cfg.control.period_s / self.plant.substep_s))
        # Lockstep: the command delay in whole sub-steps. Whole, not a split sub-step: every
        # plant integrates on its own fixed grid (RK4 with the exact current lag here, a
        # fixed timestep in MuJoCo), which a split step would break; the rounding error is
        # at most half a sub-step (0.25 ms at 500 Hz × 4; 0 for the committed 0.5 ms).
        delay_s = cfg.command_delay_s
        self._delay_steps = min(self._substeps, round(delay_s * self._substeps / self._period_s))
        if abs(self._delay_steps * self._period_s / self._substeps - delay_s) > 1e-12:
            log.info(
                "sim.command_delay_s %.6g s applied as %d of %d sub-steps (%.6g s)",
                delay_s,
                self._delay_steps,
                self._substeps,
                self._delay_steps * self._period_s / self._substeps,
            )
        # Commands taken at the SYNC instant, applied at t_k + d (lockstep, d > 0).
        self._pending_a: list[float | None] = [None] * len(self.drives)  # by drive axis
        self._cpr = cfg.drive.encoder_counts_per_rev
        self._watchdog_s = cfg.drive.watchdog_s
        self._hb_period_s = cfg.can.heartbeat_period_s

        # Cycle state
        self.sync_count = 0  # valid SYNCs handled
        self.sync_counter = -1  # counter of the last valid SYNC (−1: none yet)
        self.estopped = False
        self.imu_hb_counter = 0
        self._t0_mono: float | None = None  # real time: clock at the first SYNC
        self._boot_mono = clock()
        # Heartbeat n is due at base + n · period (sim time from 0, or monotonic from boot):
        # a multiple, not a running sum, so float error cannot shift it by a cycle.
        self._hb_base_s = 0.0 if lockstep else self._boot_mono
        self._hb_n = 0
        self._next_hb_s = self._hb_base_s
        self.stats: dict[str, int] = dict.fromkeys(
            (
                "sync",
                "sync_rejected",
                "cmd_ok",
                "cmd_bad_crc",
                "cmd_bad_sender",
                "cmd_bad_counter",
                "estop",
                "foreign",
                "undecodable",
                "sent",
                "send_failed",
            ),
            0,
        )
        _faults.check_fault_targets(self.faults, self.codec)
        self._pushes = [f for f in self.faults if f.kind == "push"]
        self._spins = [f for f in self.faults if f.kind == "spin"]
        self._yaw_truth = ImuSample()  # scratch for the spin servo's yaw rate (no allocation)
        self._has_faults = bool(self.faults)
        self._active: dict[str, list[Fault]] = {n: [] for n in self.node_names}
        self._bus_faults: list[Fault] = []  # spoof, flood (not tied to a node)
        self._fault_state: dict[Any, Any] = {}  # per-fault memory (latched, captured frames)
        self._last_frame: dict[str, bytes] = {}
        self._keep_last = any(f.kind == "stale" for f in self.faults)
        self._delayed: list[tuple[float, can.Message]] = []  # (due, frame): latency fault
        self._frozen: dict[str, tuple[float, ...]] = {}
        # The drive profile (docs/DESIGN.md §9): native drives above, or ODrive boards
        self.odrive = None
        self.cia402 = None
        if cfg.drives.profile == "cia402":
            from .cia402 import KINDS as CIA_KINDS
            from .cia402 import Cia402Sim

            for f in self.faults:
                if f.nodes & set(_faults.DRIVE_NODES) and f.kind not in CIA_KINDS:
                    raise f.error(f"fault kind {f.kind} is not modelled for CiA 402 drives")
            self.cia402 = Cia402Sim(self, cfg)
        elif cfg.drives.profile == "odrive":
            from .odrive import KINDS, ODriveSim

            for f in self.faults:
                if f.nodes & set(_faults.DRIVE_NODES) and f.kind not in KINDS:
                    raise f.error(f"fault kind {f.kind} is not modelled for ODrive drives")
            self.odrive = ODriveSim(self, cfg)
        elif any(f.kind in _faults.ODRIVE_KINDS for f in self.faults):
            bad = next(f for f in self.faults if f.kind in _faults.ODRIVE_KINDS)
            raise bad.error(f"fault kind {bad.kind} needs drives.profile: odrive")
        if self.cia402 is None and any(
            f.kind in _faults.CIA402_KINDS and f.kind not in _faults.ODRIVE_KINDS
            for f in self.faults
        ):
            bad = next(f for f in self.faults if f.kind in _faults.CIA402_KINDS)
            raise bad.error(f"fault kind {bad.kind} needs drives.profile: cia402")
        # The simulated drive train is the profile's (not the native drive nodes) when set
        self._profile_drives = self.odrive is not None or self.cia402 is not None
        # The plant's world position at each SYNC (row = SYNC index), preallocated: the
        # run's summary judges tracking by it (``summary.json`` ``sim_truth``).
        self.truth_pos_m = np.zeros((max(0, int(truth_rows)), 2))
        self._truth_rows = self.truth_pos_m.shape[0]
        self._truth_flat: Any = memoryview(self.truth_pos_m.reshape(-1))  # type: ignore[arg-type]  # row i: [2i], [2i + 1]
        # fault bits → the status frame's fault signals (one tuple per bit pattern seen)
        self._fault_values: dict[int, tuple[int, ...]] = {0: fault_bits(0)}

    # --- public API ---------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time since the first SYNC [s]."""
        return self.plant.t_s

    @property
    def fallen(self) -> bool:
        """True once a body angle has reached ±``sim.fall_tilt_deg`` (the robot fell)."""
        return self.plant.fallen

    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle every pending frame (waiting up to ``timeout_s`` for the first).

        Lockstep, in-process: the controller sends SYNC, calls ``poll()``, reads the
        answers, sends its commands and calls ``poll()`` again. Returns the frames handled.
        """
        if not self.lockstep:
            self._service_realtime()
            if timeout_s > 0.0:
                timeout_s = min(timeout_s, max(0.0, self._next_timer_mono() - self._clock()))
        recv = self.bus.recv
        handle = self._handle
        n = 0
        try:
            msg = recv(timeout_s)
            while msg is not None:
                handle(msg)
                n += 1
                msg = recv(0.0)
        except can.CanError as exc:
            raise BusError(f"simulator: CAN receive failed: {exc}") from None
        if not self.lockstep:
            self._service_realtime()
        return n

    def run(self, stop: threading.Event, *, max_wait_s: float = 0.05) -> None:
        """Serve the bus until ``stop`` is set (own thread or process).

        Blocks in the bus's receive with a timeout (never spins): until the next
        heartbeat / watchdog deadline / delayed frame in real time, ``max_wait_s`` at
        most so ``stop`` is noticed promptly.
        """
        while not stop.is_set():
            self.poll(max_wait_s)

    # --- frame handling -----------------------------------------------------------------

    def _handle(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        od = self.odrive
        if od is not None and fid in od.ids and not msg.is_extended_id:
            od.handle(msg)
            return
        cia = self.cia402
        if cia is not None and not msg.is_extended_id and not msg.is_remote_frame:
            if fid in cia.ids:
                cia.handle(msg)
                return
            if fid == self._sync_id:
                self._on_cia_sync(cast(Any, msg).data)  # bytes or bytearray
                return
        # python-can types ``data`` as bytearray; a lockstep Frame's is bytes (not checked)
        data: bytes | bytearray = cast(Any, msg).data
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.stats["foreign"] += 1
        elif fid == self._sync_id:
            self._on_sync(data)
        elif fid in self._cmd_axis:
            self._on_command(*self._cmd_axis[fid], data)
        elif fid == self._estop_id:
            self._on_estop(data)
        else:
            self.stats["foreign"] += 1  # our own answers (receive_own_messages), others

    def _on_cia_sync(self, data: bytes | bytearray) -> None:
        """CiA 301 SYNC (DLC 1, counter 1..16): the IMU echoes counter − 1 (§9.2)."""
        if len(data) != 1 or not 1 <= data[0] <= 16:
            self.stats["sync_rejected"] += 1
            return
        self._on_sync(data, counter=data[0] - 1)
        assert self.cia402 is not None
        self.cia402.on_sync(data)

    def _on_sync(self, data: bytes | bytearray, counter: int | None = None) -> None:
        if counter is None:
            try:
                crc_ok, counter, sender = self._m_sync.decode(data)
            except ProtocolError:
                self.stats["undecodable"] += 1
                return
            if not crc_ok or sender != self.controller_id:
                self.stats["sync_rejected"] += 1
                return
        self.stats["sync"] += 1
        if self.lockstep:
            if self.sync_count > 0:
                n_d = self._delay_steps
                if n_d:  # the last commands arrive d after the last SYNC
                    self._advance(n_d)
                    self._apply_pending()
                self._advance(self._substeps - n_d)
            now = self.plant.t_s
        else:
            mono = self._clock()
            if self._t0_mono is None:
                self._t0_mono = mono
            self._advance_to_mono(mono)
            now = mono
        i = self.sync_count
        if i < self._truth_rows:
            flat = self._truth_flat
            flat[2 * i], flat[2 * i + 1] = self.plant.world_position_m()
        self.sync_count += 1
        self.sync_counter = counter
        t = now if self.lockstep else self.plant.t_s
        if self._has_faults:
            self._update_faults(t)
        if self.odrive is not None:
            self.odrive.tick(now)
        elif self.cia402 is None:
            self._check_drives(now)
        if self._delayed and self.lockstep:
            self._release_delayed(float(self.sync_count))
        self._answer(counter, t)
        if self._bus_faults:
            self._bus_fault_frames(counter)
        if self.lockstep and now >= self._next_hb_s - _TIME_EPS_S:
            self._heartbeats()
            self._schedule_heartbeat(now)

    def _on_command(
        self, k: int, axes: tuple[tuple[int, int, int], ...], data: bytes | bytearray
    ) -> None:
        mc = self._m_cmd[k]
        try:
            values = mc.decode(data, self.controller_id)
        except ProtocolError:
            self.stats["undecodable"] += 1
            return
        st = self.stats
        crc_ok, counter = values[0], values[1]
        if not crc_ok:
            # the controller's node id is in the CRC: another node's frame fails it
            if mc.sender_of(data, range(16)) is not None:
                st["cmd_bad_sender"] += len(axes)
            else:
                st["cmd_bad_crc"] += len(axes)
            return
        if counter != self.sync_counter:
            st["cmd_bad_counter"] += len(axes)
            return
        for axis, i_current, i_enable in axes:
            st["cmd_ok"] += 1
            self._apply_command(axis, values[3 + i_current], values[3 + i_enable])

    def _apply_command(self, axis: int, current_a: float, enable: int) -> None:
        d = self.drives[axis]
        if self.lockstep:
            d.last_valid_s = self.plant.t_s
        else:
            mono = self._clock()
            self._advance_to_mono(mono)  # the new current acts from now on
            d.last_valid_s = mono
        if not enable:
            d.enabled = False
            d.current_cmd_a = 0.0
            if d.faults == _WATCHDOG:
                d.faults = 0  # fault reset: a valid command with Enable = 0
        elif not (d.faults or d.fallen):
            d.enabled = True
            d.current_cmd_a = current_a
        value = d.current_cmd_a if d.enabled else 0.0
        if self.lockstep and self._delay_steps:
            self._pending_a[axis] = value  # acts at t_k + d (see _on_sync)
        else:
            self.plant.set_current(axis, value)

    def _apply_pending(self) -> None:
        """Lockstep: the commands taken at the last SYNC reach the plant (t_k + d)."""
        pending = self._pending_a
        for axis in range(len(pending)):
            value = pending[axis]
            if value is not None:
                self.plant.set_current(axis, value)
                pending[axis] = None

    def _on_estop(self, data: bytes | bytearray) -> None:
        if self._profile_drives:  # not CANSimple / CANopen: the drives do not read it
            self.stats["estop"] += 1
            return
        try:
            crc_ok, _counter, _sender, _reason = self._m_estop.decode(data)
        except ProtocolError:
            self.stats["undecodable"] += 1
            return
        if not crc_ok:
            return
        self.stats["estop"] += 1
        if not self.lockstep:
            self._advance_to_mono(self._clock())
        self.estopped = True
        for d in self.drives:
            d.faults |= _ESTOP
            self._disable(d)

    def _disable(self, d: DriveNode) -> None:
        d.enabled = False
        d.current_cmd_a = 0.0
        self._pending_a[d.axis] = None  # a disabled drive applies nothing it had taken
        self.plant.set_current(d.axis, 0.0)

    def _check_drives(self, now: float) -> None:
        """Watchdog and fall at a SYNC (lockstep: simulated time; real time: monotonic)."""
        fallen = self.plant.fallen
        limit = self._watchdog_s - _TIME_EPS_S
        for d in self.drives:
            if d.enabled and now - d.last_valid_s >= limit:
                d.faults |= _WATCHDOG
                self._disable(d)
            if fallen and not d.fallen:
                d.fallen = True
                self._disable(d)

    # --- answers ------------------------------------------------------------------------

    def _answer(self, counter: int, t: float) -> None:
        imu_id = self.imu_id
        s = self.imu.sample(self.plant)
        pitch = s.pitch_rad * _DEG
        roll = s.roll_rad * _DEG
        yaw = s.yaw_rad * _DEG  # in [−180°, 180°): the wire's binary angle wraps there
        dpitch = s.pitch_rate_radps * _DEG
        droll = s.roll_rate_radps * _DEG
        dyaw = s.yaw_rate_radps * _DEG
        if self._has_faults and self._active["imu"]:
            pitch, roll, yaw, dpitch, droll, dyaw = self._frozen_values(
                "imu", (pitch, roll, yaw, dpitch, droll, dyaw)
            )
            self._emit_faulty("imu", self._m_angles, counter, (pitch, roll, yaw, IMU_STATUS_VALID))
            self._emit_faulty("imu", self._m_rates, counter, (dpitch, droll, dyaw))
        else:
            self._send(
                self._m_angles,
                self._m_angles.encode(counter, imu_id, pitch, roll, yaw, IMU_STATUS_VALID),
            )
            self._send(self._m_rates, self._m_rates.encode(counter, imu_id, dpitch, droll, dyaw))
        if self._profile_drives:  # the profile's drives answer (remote requests / TPDOs)
            return
        cpr = self._cpr
        pos_half, pos_mod = self._pos_half, self._pos_mod
        plant = self.plant
        fault_values = self._fault_values
        send = self._send
        for d in self.drives:
            pos = (encoder_counts(plant.encoder_angle_rad(d.axis), cpr) + pos_half) % pos_mod
            pos -= pos_half
            vel = plant.encoder_rate_radps(d.axis)
            f = d.faults
            fv = fault_values.get(f)
            if fv is None:
                fv = fault_values[f] = fault_bits(f)
            mc = self._m_status[d.axis]
            if self._has_faults and self._active[d.name]:
                pos, vel = self._frozen_values(d.name, (pos, vel))
                values = (pos, vel, d.state, *fv)
                self._emit_faulty(d.name, mc, counter, values, node_id=d.node_id)
            else:
                send(mc, mc.encode(counter, d.node_id, pos, vel, d.state, *fv))

    def _heartbeats(self) -> None:
        started = self.sync_count > 0
        imu_state = NodeState.OPERATIONAL if started else NodeState.PRE_OPERATIONAL
        mc = self._m_hb["imu"]
        self._emit_hb("imu", mc, self.imu_hb_counter, self.imu_id, imu_state)
        self.imu_hb_counter += 1
        if self._profile_drives:  # the boards send their own heartbeats (tick)
            return
        for d in self.drives:
            state = d.node_state if self.sync_count else NodeState.PRE_OPERATIONAL
            if d.state == DriveState.FAULT:
                state = NodeState.FAULT
            self._emit_hb(d.name, self._m_hb[d.name], d.hb_counter, d.node_id, state)
            d.hb_counter += 1

    def _emit_hb(self, node: str, mc: MessageCodec, counter: int, sender: int, state: int) -> None:
        data = mc.encode(counter, sender, state)
        if self._has_faults and self._active[node]:
            out = self._tx_faults(node, mc, data, cyclic=False)
            if out is None:
                return
            assert not isinstance(out, tuple)  # latency delays cyclic frames only
            data = out
        self._send(mc, data)

    def _send(self, mc: MessageCodec, data: bytes) -> None:
        msg = self._tx[mc.name]
        msg.data = data  # type: ignore[assignment]  # bytes: python-can takes any buffer
        if self._keep_last:  # a stale fault will repeat the last frame before its T
            self._last_frame[mc.name] = data
        try:
            self.bus.send(msg)
            self.stats["sent"] += 1
        except can.CanError:
            self.stats["send_failed"] += 1

    def _transmit(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
            self.stats["sent"] += 1
        except can.CanError:
            # A full TX queue (flooded bus, no receiver on vcan) drops the frame, as a
            # real node's CAN controller would; the controller sees it as lost.
            self.stats["send_failed"] += 1

    # --- real time --------------------------------------------------------------------

    def _advance(self, n: int) -> None:
        if self._pushes or self._spins:
            plant = self.plant
            for _ in range(n):
                t = plant.t_s
                if self._pushes:
                    tau = [0.0, 0.0]
                    for f in self._pushes:
                        if f.active(t):
                            tau[0 if f.args["axis"] == "x" else 1] += f.args["torque"]
                    plant.set_body_torque(0, tau[0])
                    plant.set_body_torque(1, tau[1])
                if self._spins:
                    plant.set_body_torque(2, self._spin_torque(t))
                plant.step()
        else:
            self.plant.advance(n)

    def _spin_torque(self, t: float) -> float:
        """Yaw disturbance of the active ``spin`` faults: a torque servo on the plant's yaw
        rate, τ = I_yaw (rate − ψ̇) / SPIN_SERVO_S, bounded by ``SPIN_MAX_TORQUE_NM``."""
        tau = 0.0
        truth = self._yaw_truth
        for f in self._spins:
            if f.active(t):
                self.plant.imu_truth(truth)
                i_yaw = self.plant.spec.i_yaw_kgm2
                tau += i_yaw * (f.args["rate"] - truth.yaw_rate_radps) / _faults.SPIN_SERVO_S
        lim = _faults.SPIN_MAX_TORQUE_NM
        return lim if tau > lim else (-lim if tau < -lim else tau)

    def _advance_to_mono(self, mono: float) -> None:
        """Real time: integrate whole sub-steps up to the wall-clock time (after 1st SYNC)."""
        if self._t0_mono is None:
            return  # held still until the first SYNC
        target = int((mono - self._t0_mono) / self.plant.substep_s)
        n = target - self.plant.steps
        if n > 0:
            self._advance(n)

    def _service_realtime(self) -> None:
        now = self._clock()
        self._advance_to_mono(now)
        if self._t0_mono is not None:
            if self._has_faults:
                self._update_faults(self.plant.t_s)
            if not self._profile_drives:
                self._check_drives(now)
        if self.odrive is not None:  # a board heartbeats from power-on, SYNC or not
            self.odrive.tick(now)
        if self.cia402 is not None:
            self.cia402.tick()
        if self._delayed:
            self._release_delayed(now)
        if now >= self._next_hb_s - _TIME_EPS_S:
            self._heartbeats()
            self._schedule_heartbeat(now)

    def _schedule_heartbeat(self, now: float) -> None:
        self._hb_n += 1
        nxt = self._hb_base_s + self._hb_n * self._hb_period_s
        if nxt <= now - _TIME_EPS_S:  # after a long stall: skip, never burst
            self._hb_n = math.floor((now - self._hb_base_s) / self._hb_period_s) + 1
            nxt = self._hb_base_s + self._hb_n * self._hb_period_s
        self._next_hb_s = nxt

    def _next_timer_mono(self) -> float:
        due = self._next_hb_s
        if self._delayed:
            due = min(due, self._delayed[0][0])
        for d in self.drives:
            if d.enabled:
                due = min(due, d.last_valid_s + self._watchdog_s)
        if self.odrive is not None:
            due = min(due, self.odrive.next_timer())
        return due

    # --- fault injection (only while a fault is active) -----------------------------------

    def _update_faults(self, t: float) -> None:
        for n in self._active:
            self._active[n] = []
        bus_faults = []
        for i, f in enumerate(self.faults):
            if f.kind == "push" or f.kind == "spin":  # physical: applied per sub-step
                continue
            if f.kind in _faults.CIA402_LATCHED:
                continue  # latched: applied by the CiA 402 drives (sim/cia402.py, tick)
            if f.kind in _faults.ODRIVE_LATCHED or (
                f.kind == "drive_fault" and self.odrive is not None
            ):
                continue  # latched: applied by the ODrive boards (sim/odrive.py, tick)
            if f.kind == "drive_fault":
                if t >= f.at_s and i not in self._fault_state:
                    self._fault_state[i] = True
                    d = self.drives[0 if "drive_x" in f.nodes else 1]
                    d.faults |= int(DriveFault[f.args["bit"].upper()])
                    self._disable(d)
                continue
            if not f.active(t):
                continue
            if f.kind in ("spoof", "flood"):
                bus_faults.append(f)
            for n in f.nodes:
                self._active[n].append(f)
        for lst in self._active.values():
            lst.sort(key=_tx_rank)  # silent, nan, corrupt, drop, latency: a fixed order
        self._bus_faults = bus_faults
        # forget per-fault memory of faults that ended (a later window starts afresh)
        for n in self._frozen.copy():
            if not any(f.kind == "freeze" for f in self._active[n]):
                del self._frozen[n]

    def _frozen_values(self, node: str, values: tuple[Any, ...]) -> tuple[Any, ...]:
        if any(f.kind == "freeze" for f in self._active[node]):
            return self._frozen.setdefault(node, values)
        return values

    def _emit_faulty(
        self,
        node: str,
        mc: MessageCodec,
        counter: int,
        values: tuple[Any, ...],
        *,
        node_id: int | None = None,
    ) -> None:
        sender = self.imu_id if node_id is None else node_id
        active = self._active[node]
        data: bytes | None = None
        for f in active:
            if f.kind == "stale":
                lag = f.args["lag"]
                if lag == 0:
                    key = (id(f), mc.name)
                    if key not in self._fault_state:
                        last = self._last_frame.get(mc.name)
                        self._fault_state[key] = (
                            last if last is not None else mc.encode(counter, sender, *values)
                        )
                    data = self._fault_state[key]
                else:
                    data = mc.encode(counter_delta(counter, lag), sender, *values)
        if data is None:
            data = mc.encode(counter, sender, *values)
        out = self._tx_faults(node, mc, data, cyclic=True)
        if out is None:
            return
        if isinstance(out, tuple):  # latency: (due, data)
            due, late = out
            frame = can.Message(arbitration_id=mc.frame_id, is_extended_id=False, data=late)
            self._delayed.append((due, frame))
            self._delayed.sort(key=lambda e: e[0])
            return
        msg = self._tx[mc.name]
        msg.data = out  # type: ignore[assignment]  # bytes: python-can takes any buffer
        if not any(f.kind == "stale" and f.args["lag"] == 0 for f in active):
            self._last_frame[mc.name] = data
        self._transmit(msg)

    def _tx_faults(
        self, node: str, mc: MessageCodec, data: bytes, *, cyclic: bool
    ) -> bytes | tuple[float, bytes] | None:
        """Apply the active transmit faults of ``node`` to one frame (None: not sent)."""
        delay: float | None = None
        for f in self._active[node]:
            k = f.kind
            rng = self._fault_rng[id(f)]
            if k == "silent":
                return None
            if k == "nan" and cyclic:
                data = self._nan(f, node, mc, data)
            elif k == "corrupt" and self._msg_match(f, mc):
                if f.args["rate"] >= 1.0 or rng.random() < f.args["rate"]:
                    data = _faults.corrupt_crc(data, int(rng.integers(1, 256)))
            elif k == "drop" and self._msg_match(f, mc):
                if f.args["rate"] >= 1.0 or rng.random() < f.args["rate"]:
                    return None
            elif k == "latency" and cyclic:
                if "ms" in f.args:
                    if self.lockstep:
                        cycles = math.ceil(f.args["ms"] / 1000.0 / self._period_s - 1e-9)
                        delay = float(max(cycles, 1))
                    else:
                        delay = f.args["ms"] / 1000.0
                else:
                    delay = (
                        float(f.args["cycles"])
                        if self.lockstep
                        else f.args["cycles"] * self._period_s
                    )
        if delay is not None:
            base = float(self.sync_count) if self.lockstep else self._clock()
            return (base + delay, data)
        return data

    @staticmethod
    def _msg_match(f: Fault, mc: MessageCodec) -> bool:
        m = f.args.get("msg")
        return m is None or m.upper() == mc.name

    def _nan(self, f: Fault, node: str, mc: MessageCodec, data: bytes) -> bytes:
        sig = f.args.get("signal")
        targets = [sig.lower()] if sig else [s.lower() for s in _faults.MEASUREMENTS[node]]
        value = f.args["value"]
        changed = False
        for s in mc.signals:
            if s.name.lower() not in targets:
                continue
            if value == "max":
                raw = s.raw_max
            elif value == "min":
                raw = s.raw_min
            else:
                raw = round((value - s.offset) / s.scale)
            data = _faults.set_raw_field(data, s.start_bit, s.length_bits, raw)
            changed = True
        return mc.with_crc(data) if changed else data

    def _release_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now + 1e-9:
            _, frame = self._delayed.pop(0)
            self._transmit(frame)

    def _bus_fault_frames(self, counter: int) -> None:
        for f in self._bus_faults:
            rng = self._fault_rng[id(f)]
            if f.kind == "spoof":
                which = f.args["msg"]
                for mc in self._m_cmd:
                    if which in ("both", mc.name.lower()):
                        a = f.args
                        values = [
                            a["enable"] if n == COMMAND_ENABLE_SIGNAL else a["current"]
                            for n in mc.signal_names
                        ]
                        data = mc.encode(counter, a["sender"], *values)
                        self._transmit(mc.message(data))
            elif f.kind == "flood":
                n, dlc, fid = f.args["count"], f.args["dlc"], f.args["id"]
                junk = rng.integers(0, 256, size=(n, dlc), dtype=np.uint8)
                for row in junk:
                    self._transmit(
                        can.Message(arbitration_id=fid, is_extended_id=False, data=row.tobytes())
                    )


_TX_RANK = {"silent": 0, "stale": 1, "freeze": 1, "nan": 2, "corrupt": 3, "drop": 4}


def _tx_rank(f: Fault) -> int:
    """Order of the transmit faults on one frame: nan before corrupt (its re-CRC would
    undo a corrupted CRC), latency last (it delays the finished frame)."""
    return _TX_RANK.get(f.kind, 5)
