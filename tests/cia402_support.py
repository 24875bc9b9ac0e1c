"""Test rig for the CiA 402 profile: a simulated drive and a controller end on one virtual bus.

The configuration runs as real SDO transfers (canopen's client on the controller's handle,
the drive's LocalNode SDO server polled on a thread); the cyclic part then runs on the
test's thread with a hand-moved clock: the test sends RPDO/SYNC, ``poll`` lets the drive
answer, the controller's frames are collected — deterministic, no sleeps.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import can

from ballbot_rt.protocol import cia402 as c
from ballbot_rt.protocol.cia402_setup import configure_drive, sdo_network, start_drives
from ballbot_rt.sim.cia402_drive import SimulatedCia402Drive

SETTINGS = c.Cia402Settings(
    rated_torque_mnm=800, max_torque_permille=1500, cycle_period_us=2000, sync_overflow=16
)


class FakeClock:
    """A clock the test moves [s]."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@dataclass
class RecordingPort:
    """AxisPort that records the torque and serves a set ball angle/rate."""

    angle_rad: float = 0.25
    rate_radps: float = -1.5
    torque_nm: dict[int, float] = field(default_factory=dict)

    def set_ball_torque_nm(self, axis: int, torque_nm: float) -> None:
        self.torque_nm[axis] = torque_nm

    def ball_angle_rad(self, axis: int) -> float:
        return self.angle_rad

    def ball_rate_radps(self, axis: int) -> float:
        return self.rate_radps


def _bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, ignore_config=True)


@contextmanager
def serving(drives: list[SimulatedCia402Drive]) -> Iterator[None]:
    """The drives' buses served on a thread (for blocking SDO transfers)."""
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            for d in drives:
                d.poll(0.001)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(5.0)


class Rig:
    """Controller handle + simulated drives on a fresh virtual channel."""

    def __init__(
        self,
        channel: str,
        node_ids: tuple[int, ...] = c.DEFAULT_DRIVE_NODE_IDS,
        *,
        gear_ratio: float = 4.0,
        counts_per_motor_rev: int = 4096,
    ) -> None:
        self.channel = channel
        self.clock = FakeClock()
        self.port = RecordingPort()
        self.ctrl = _bus(channel)
        self.node_ids = node_ids
        self.drives = [
            SimulatedCia402Drive(
                _bus(channel),
                node,
                axis,
                self.port,
                gear_ratio=gear_ratio,
                counts_per_motor_rev=counts_per_motor_rev,
                clock=self.clock,
            )
            for axis, node in enumerate(node_ids)
        ]
        self.sync = c.SyncEncoder(SETTINGS.sync_overflow)
        self.cmd = c.CommandCodec(SETTINGS.max_torque_permille)
        self.tpdo1 = c.PdoCodec(c.TPDO1)
        self.tpdo2 = c.PdoCodec(c.TPDO2)
        self.frames: list[can.Message] = []

    def configure(self, settings: c.Cia402Settings = SETTINGS, *, start: bool = True) -> None:
        """Configure every drive over SDO (and NMT start them)."""
        with serving(self.drives), sdo_network(self.ctrl) as net:
            for k, node in enumerate(self.node_ids):
                configure_drive(net, node, settings, axis_name="xy"[k])
            if start:
                start_drives(net, self.node_ids)
        self.settle()

    def settle(self) -> list[can.Message]:
        """Let the drives take every pending frame; the controller's new frames."""
        for d in self.drives:
            d.poll(0.0)
        return self.collect()

    def collect(self) -> list[can.Message]:
        """Frames that reached the controller since the last call."""
        got = []
        while (m := self.ctrl.recv(0.0)) is not None:
            got.append(m)
        self.frames.extend(got)
        return got

    def send(self, can_id: int, data: bytes) -> None:
        """One frame from the controller."""
        self.ctrl.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def heartbeat(self) -> None:
        """The controller's CiA 301 heartbeat (operational)."""
        self.send(0x700 + c.CONTROLLER_NODE_ID, bytes((c.NmtState.OPERATIONAL,)))

    def cycle(
        self, cw: int | dict[int, int], torque_permille: float = 0.0
    ) -> dict[int, tuple[int, ...]]:
        """RPDO1 to every drive, then SYNC; returns node → (sw, pos, vel, torque) answered."""
        for node in self.node_ids:
            word = cw[node] if isinstance(cw, dict) else cw
            self.send(c.Cia402Ids.for_node(node).rpdo1, self.cmd.encode(word, torque_permille))
        self.send(c.COB_ID_SYNC, self.sync.next())
        return self.answers(self.settle())

    def answers(self, frames: list[can.Message] | None = None) -> dict[int, tuple[int, ...]]:
        """The last TPDO1 + TPDO2 of each drive among ``frames`` (default: all collected)."""
        frames = self.frames if frames is None else frames
        out: dict[int, tuple[int, ...]] = {}
        for node in self.node_ids:
            ids = c.Cia402Ids.for_node(node)
            t1 = [m for m in frames if m.arbitration_id == ids.tpdo1]
            t2 = [m for m in frames if m.arbitration_id == ids.tpdo2]
            if t1 and t2:
                out[node] = self.tpdo1.decode(t1[-1].data) + self.tpdo2.decode(t2[-1].data)
        return out

    def of(self, can_id: int) -> list[can.Message]:
        """Collected frames with ``can_id``."""
        return [m for m in self.frames if m.arbitration_id == can_id]

    def enable(self, max_cycles: int = 8) -> int:
        """Run the enable sequence with the pure sequencer; returns the cycles it took."""
        cw = dict.fromkeys(self.node_ids, 0)
        sw = {n: d.statusword for n, d in zip(self.node_ids, self.drives, strict=True)}
        for k in range(1, max_cycles + 1):
            cw = {n: c.enable_controlword(sw[n], cw[n]) for n in self.node_ids}
            ans = self.cycle(cw)
            sw = {n: a[0] for n, a in ans.items()}
            if all(c.check_status(s) is None for s in sw.values()):
                return k
        raise AssertionError(f"not enabled after {max_cycles} cycles: {sw}")

    def close(self) -> None:
        """Shut every handle."""
        for d in self.drives:
            d.bus.shutdown()
        self.ctrl.shutdown()
