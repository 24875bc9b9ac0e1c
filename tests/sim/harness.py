"""A minimal controller node for the simulator tests: SYNC, collect, commands.

It talks to the simulator only through the bus and the real codec (the runtime is not
used), and keeps every received frame so tests can check the wire behaviour.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from typing import Any

import can

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.sim.nodes import SimulatedRobot

from .reference import K_TEST


def with_sim(cfg: HwConfig, **changes: Any) -> HwConfig:
    """A copy of ``cfg`` with ``cfg.sim`` fields changed."""
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, **changes))


def quiet(cfg: HwConfig, **changes: Any) -> HwConfig:
    """No sensor noise (exact comparisons with the plant truth)."""
    return with_sim(cfg, **({"imu_noise_deg": 0.0, "imu_rate_noise_dps": 0.0} | changes))


class Frame:
    """One received frame with the cycle it arrived in."""

    __slots__ = ("cycle", "data", "frame_id", "name")

    def __init__(self, cycle: int, frame_id: int, data: bytes, name: str | None) -> None:
        self.cycle = cycle
        self.frame_id = frame_id
        self.data = data
        self.name = name


class Controller:
    """Test-side controller node on its own bus instance of the virtual channel."""

    def __init__(self, cfg: HwConfig, channel: str, codec: Codec | None = None) -> None:
        self.cfg = cfg
        self.codec = codec if codec is not None else Codec.from_config(cfg)
        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self.node_id = cfg.can.nodes["controller"]
        self.k = 0  # next SYNC index
        self.frames: list[Frame] = []
        self.cpr = cfg.drive.encoder_counts_per_rev
        self.init_unwrap()

    def init_unwrap(self) -> None:
        """Position unwrap state (also for subclasses with their own ``__init__``)."""
        # the drives' Position wraps at its field's width (docs/DESIGN.md §4.5): unwrapped here
        pos = next(s for s in self.codec["DRIVE_X_STATUS"].signals if s.name == "Position")
        self._pos_mod = 1 << pos.length_bits
        self._pos_last = [0, 0]
        self._pos_counts = [0, 0]

    def close(self) -> None:
        self.bus.shutdown()

    def send(self, name: str, counter: int, *values: Any, sender: int | None = None) -> None:
        mc = self.codec[name]
        data = mc.encode(counter, self.node_id if sender is None else sender, *values)
        self.bus.send(mc.message(data))

    def send_raw(self, frame_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, is_extended_id=False, data=data))

    def sync(self) -> int:
        k = self.k
        self.send("SYNC", k)
        self.k += 1
        return k

    def collect(self) -> list[Frame]:
        """Every frame pending on the controller's bus (this cycle's answers)."""
        out = []
        cycle = self.k - 1
        while (msg := self.bus.recv(0.0)) is not None:
            mc = self.codec.by_id.get(msg.arbitration_id)
            f = Frame(cycle, msg.arbitration_id, bytes(msg.data), mc.name if mc else None)
            out.append(f)
        self.frames.extend(out)
        return out

    def command(self, counter: int, currents_a: Iterable[float], enable: int = 1) -> None:
        x, y = currents_a  # the group command: each drive's field
        self.send("DRIVE_CMD", counter, x, y, enable)

    def unwrap(self, axis: int, raw: int) -> int:
        """Encoder counts from successive wrapped Positions (the shortest step)."""
        mod = self._pos_mod
        step = (raw - self._pos_last[axis] + mod // 2) % mod - mod // 2
        self._pos_last[axis] = raw
        self._pos_counts[axis] += step
        return self._pos_counts[axis]

    def decode(self, frame: Frame) -> tuple[Any, ...]:
        return self.codec[frame.name].decode(frame.data)

    def cycle(self, robot: SimulatedRobot, currents_a=(0.0, 0.0), enable: int = 1) -> list[Frame]:
        """One lockstep cycle: SYNC → poll → collect → commands → poll."""
        k = self.sync()
        robot.poll()
        frames = self.collect()
        if currents_a is not None:
            self.command(k, currents_a, enable)
            robot.poll()
        return frames

    def named(self, name: str) -> list[Frame]:
        return [f for f in self.frames if f.name == name]


def measure(ctl: Controller, frames: list[Frame]) -> dict[str, tuple[float, float, float, float]]:
    """Per-plane (θ, φ, θ̇, φ̇) [rad, rad/s] from one cycle's frames (valid CRC only)."""
    phi = [0.0, 0.0]
    dphi = [0.0, 0.0]
    theta = [0.0, 0.0]
    dtheta = [0.0, 0.0]
    for f in frames:
        if f.name is None:
            continue
        v = ctl.decode(f)
        if not v[0]:
            continue
        if f.name == "IMU_ANGLES":
            phi = [math.radians(v[3]), math.radians(v[4])]
        elif f.name == "IMU_RATES":
            dphi = [math.radians(v[3]), math.radians(v[4])]
        elif f.name in ("DRIVE_X_STATUS", "DRIVE_Y_STATUS"):
            axis = 0 if f.name == "DRIVE_X_STATUS" else 1
            theta[axis] = ctl.unwrap(axis, v[3]) * 2.0 * math.pi / ctl.cpr
            dtheta[axis] = v[4]
    return {
        "x": (theta[0], phi[0], dtheta[0], dphi[0]),
        "y": (theta[1], phi[1], dtheta[1], dphi[1]),
    }


def state_feedback_currents(m: dict[str, tuple[float, float, float, float]], kt: float):
    """The test controller: τ = K · [θ, φ, θ̇, φ̇] per plane, current = τ / k_t."""
    return tuple(sum(k * s for k, s in zip(K_TEST, m[p], strict=True)) / kt for p in ("x", "y"))
