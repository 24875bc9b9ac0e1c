"""What the node layer needs from a plant: one interface, planar or 3-D behind it.

The simulated nodes (IMU, drives, watchdog, faults — :mod:`.nodes`) read and drive the
plant only through :class:`PlantBackend`, so the same node layer serves every plant
(docs/DESIGN.md §8 for the frames and signs):

* axes: 0 = body x (pitch plane), 1 = body y (roll plane), 2 = the vertical (yaw), where
  a plant has a yaw drive or takes a yaw disturbance;
* ``encoder_*``: the ball's rotation relative to the body, about the body axis — what a
  drive's encoder measures (§8: the drives act about the body's x and y axes);
* ``imu_truth``: the true attitude (ZYX yaw, pitch, roll) and body gyro rates, before the
  IMU model adds bias, noise and latency;
* ``world_position_m``: where the ball is on the floor, world frame (the truth the run's
  ``summary.json`` ``sim_truth`` reports).

:func:`make_plant` builds the backend the config names (``sim.plant``: ``planar`` =
:class:`~.plant.Plant`, ``mujoco`` = :class:`~.mujoco_plant.MujocoPlant`).
"""

from __future__ import annotations

from typing import Protocol

from ..config import HwConfig
from .plant import ImuSample, Plant, PlantSpec

__all__ = ["PlantBackend", "make_plant"]


class PlantBackend(Protocol):
    """The plant as the simulated nodes see it (inputs, integration, sensor truth)."""

    spec: PlantSpec
    steps: int
    fallen: bool
    fall_time_s: float | None

    @property
    def t_s(self) -> float:
        """Simulated time [s]."""
        ...

    @property
    def substep_s(self) -> float:
        """Integration sub-step [s]."""
        ...

    def set_current(self, axis: int, current_a: float) -> None:
        """Drive current setpoint [A] of an axis (the drive clamps it)."""
        ...

    def set_body_torque(self, axis: int, tau_nm: float) -> None:
        """External torque on the body about an axis [N·m] (a push), held until changed."""
        ...

    def step(self) -> None:
        """Integrate one sub-step."""
        ...

    def advance(self, n_substeps: int) -> None:
        """Integrate ``n_substeps`` sub-steps."""
        ...

    def tilt_rad(self) -> float:
        """Largest body lean of the two planes [rad]."""
        ...

    def encoder_angle_rad(self, axis: int) -> float:
        """Ball angle relative to the body about a body axis [rad] (the drive encoder)."""
        ...

    def encoder_rate_radps(self, axis: int) -> float:
        """Rate of :meth:`encoder_angle_rad` [rad/s]."""
        ...

    def imu_truth(self, out: ImuSample) -> None:
        """Fill ``out`` with the true attitude [rad] and body rates [rad/s]."""
        ...

    def world_position_m(self) -> tuple[float, float]:
        """Ball position on the floor, world frame [m]."""
        ...


def make_plant(cfg: HwConfig) -> PlantBackend:
    """The plant backend ``cfg.sim.plant`` names: planar (Eq. 1 per plane) or mujoco (3-D)."""
    if cfg.sim.plant == "mujoco":
        # Imported here: only a MuJoCo run pays for importing mujoco (§8.1).
        from .mujoco_plant import MujocoPlant

        return MujocoPlant.from_config(cfg)
    return Plant.from_config(cfg)
