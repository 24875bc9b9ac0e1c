"""The node layer's plant interface: the planar plant provides all of it, consistently."""

from __future__ import annotations

import inspect
import math

from ballbot_rt.config import load_config
from ballbot_rt.sim.backend import PlantBackend, make_plant
from ballbot_rt.sim.plant import ImuSample, Plant


def _protocol_members() -> set[str]:
    return {name for name, _ in inspect.getmembers(PlantBackend) if not name.startswith("_")} | set(
        PlantBackend.__annotations__
    )


def test_planar_plant_has_every_backend_member() -> None:
    plant = make_plant(load_config("hw_config/ballbot.yaml"))
    assert isinstance(plant, Plant)
    missing = {m for m in _protocol_members() if not hasattr(plant, m)}
    assert not missing


def test_planar_views_are_the_plane_states() -> None:
    cfg = load_config("hw_config/ballbot.yaml")
    plant = make_plant(cfg)
    assert isinstance(plant, Plant)
    plant.planes[0].phi, plant.planes[1].phi = 0.01, -0.02
    plant.set_current(0, 3.0)
    plant.set_current(1, -2.0)
    plant.advance(200)
    px, py = plant.planes
    assert plant.encoder_angle_rad(0) == px.theta and plant.encoder_rate_radps(1) == py.dtheta
    s = ImuSample()
    plant.imu_truth(s)
    assert (s.pitch_rad, s.roll_rad, s.pitch_rate_radps, s.roll_rate_radps) == (
        px.phi,
        py.phi,
        px.dphi,
        py.dphi,
    )
    assert s.yaw_rad == 0.0 and s.yaw_rate_radps == 0.0
    r = cfg.model.r_ball_m
    x, y = plant.world_position_m()
    assert math.isclose(x, r * (px.theta + px.phi)) and math.isclose(y, r * (py.theta + py.phi))
    assert x != 0.0 and y != 0.0
