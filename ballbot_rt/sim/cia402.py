"""The simulated CiA 402 drives of a :class:`~.nodes.SimulatedRobot` (docs/DESIGN.md §9.2).

One :class:`~.cia402_drive.SimulatedCia402Drive` (``canopen.LocalNode`` on
``hw_config/cia402_drive.eds``) per configured axis, on the robot's bus handle and plant:
the robot routes every frame on a drive's ids here (no thread, no notifier: lockstep
stays bit-reproducible) and hands each SYNC on after the plant has advanced and the IMU
has answered, so the TPDOs carry the state at the SYNC instant. The torque a drive
applies reaches the plant like a native drive's current: at t_k + ``sim.command_delay_s``
in lockstep (RPDO transmission type 255, applied on reception).

Faults (sim/faults.py): ``emcy`` (FAULT with an EMCY code), ``drop_out`` (leaves
Operation enabled), ``heartbeat_loss`` (its heartbeat stops), ``sdo_abort`` (a start-up
write aborted), ``consumer_off`` (0x1016:01 reads 0), and the generic ``silent``.
"""

from __future__ import annotations

from typing import Any

import can

from ..protocol.cia402 import COB_ID_SYNC, Cia402Ids, Od
from ..protocol.profiles.odrive import axes_from_config
from .cia402_drive import SimulatedCia402Drive

__all__ = ["KINDS", "Cia402Sim"]

#: fault kinds the CiA 402 drives model
KINDS = ("silent", "emcy", "drop_out", "heartbeat_loss", "sdo_abort", "consumer_off", "push")


class _RobotPort:
    """:class:`~.cia402_drive.AxisPort` over the robot's plant, with its command delay."""

    def __init__(self, robot: Any) -> None:
        self.robot = robot
        self._kt = robot.plant.spec.torque_per_amp_nm

    def set_ball_torque_nm(self, axis: int, torque_nm: float) -> None:
        """τ / k_t [A] on the plant's drive: at t_k + d in lockstep (like the native drive)."""
        r = self.robot
        current_a = torque_nm / self._kt
        if r.lockstep and r._delay_steps and r.sync_count > 0:
            r._pending_a[axis] = current_a
        else:
            r.plant.set_current(axis, current_a)

    def ball_angle_rad(self, axis: int) -> float:
        """Encoder angle θ [rad]."""
        return self.robot.plant.encoder_angle_rad(axis)

    def ball_rate_radps(self, axis: int) -> float:
        """Encoder rate θ̇ [rad/s]."""
        return self.robot.plant.encoder_rate_radps(axis)


class _SilentBus:
    """The robot's bus as the drives' canopen network sees it: a silent fault drops sends."""

    def __init__(self, sim: Cia402Sim, name: str) -> None:
        self._sim = sim
        self._name = name

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send unless the drive is silenced."""
        r = self._sim.robot
        for f in r._active.get(self._name, ()):
            if f.kind == "silent":
                return
        r._transmit(msg)

    def recv(self, timeout: float | None = None) -> None:
        """The robot reads the bus; the drives are fed by :meth:`Cia402Sim.handle`."""
        return None


class Cia402Sim:
    """The CiA 402 drives of a robot (its plant, bus and clock)."""

    def __init__(self, robot: Any, cfg: Any) -> None:
        self.robot = robot
        port = _RobotPort(robot)
        specs = axes_from_config(cfg)
        self.names = tuple(f"drive_{s.name}" for s in specs)
        self.drives = tuple(
            SimulatedCia402Drive(
                _SilentBus(self, name),  # type: ignore[arg-type]
                s.node_id,
                i,
                port,
                counts_per_motor_rev=s.encoder_counts_per_rev,
                gear_ratio=s.gear_ratio,
                clock=self.now,
            )
            for i, (s, name) in enumerate(zip(specs, self.names, strict=True))
        )
        self._dir = tuple(s.direction for s in specs)
        ctrl = cfg.drives.cia402.controller_node_id
        ids = {0x000, 0x700 + ctrl}
        for s in specs:
            d = Cia402Ids.for_node(s.node_id)
            ids |= {d.rpdo1, d.sdo_rx}
        self.ids = frozenset(ids)
        self._latched: set[int] = set()
        for k, f in enumerate(robot.faults):  # configuration faults act from power-on
            if f.kind in ("sdo_abort", "consumer_off"):
                self._apply_fault(k, f)

    def now(self) -> float:
        """The drives' clock: simulated time (lockstep) or the robot's clock."""
        r = self.robot
        return r.plant.t_s if r.lockstep else r._clock()

    def handle(self, msg: can.Message) -> None:
        """A frame on one of the drives' ids (NMT, RPDO, SDO request, controller heartbeat)."""
        r = self.robot
        if not r.lockstep:
            r._advance_to_mono(r._clock())
        for d in self.drives:
            d.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def on_sync(self, data: bytes | bytearray) -> None:
        """The CiA SYNC (after the plant advanced and the IMU answered): TPDOs."""
        self.tick()
        for d in self.drives:
            d.network.notify(COB_ID_SYNC, data, 0.0)

    def tick(self) -> None:
        """Latched faults due, heartbeats and heartbeat consumers."""
        r = self.robot
        t = r.plant.t_s
        for k, f in enumerate(r.faults):
            if k not in self._latched and f.kind in ("emcy", "drop_out") and t >= f.at_s:
                self._apply_fault(k, f)
        for name, d in zip(self.names, self.drives, strict=True):
            d.heartbeat_silent = any(f.kind == "heartbeat_loss" for f in r._active.get(name, ()))
            d.service()

    def _apply_fault(self, k: int, f: Any) -> None:
        self._latched.add(k)
        for name, d in zip(self.names, self.drives, strict=True):
            if name not in f.nodes:
                continue
            if f.kind == "emcy":
                d.inject_fault(int(f.args["code"]), persistent=True)
            elif f.kind == "drop_out":
                d.drop_out()
            elif f.kind == "sdo_abort":
                d.reject_write(int(f.args["index"]), int(f.args["code"]))
            elif f.kind == "consumer_off":
                _consumer_stuck_off(d)


def _consumer_stuck_off(d: SimulatedCia402Drive) -> None:
    """A drive that accepts 0x1016:01 but keeps its heartbeat consumer off (reads 0)."""
    set_consumer = d._set_consumer
    d._set_consumer = lambda _value: set_consumer(0)  # type: ignore[method-assign]
    d._set_consumer(0)
    d.node.add_read_callback(
        lambda index, subindex, od: (
            0 if (index, subindex) == (Od.CONSUMER_HEARTBEAT_TIME, 1) else None
        )
    )
