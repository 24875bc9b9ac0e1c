"""Heading-aware control on a plant with yaw (docs/DESIGN.md §8.4–§8.7), judged by the plant.

Lockstep runs of the committed 1 m diagonal with the body turned or spinning; the numbers
come from ``summary.json`` ``sim_truth`` (the plant's world position), not from the
controller's own estimate. ``plant`` is a fixture so that every plant backend the config
offers runs the same checks (today the planar plant with yaw).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.planner.planfile import Plan

from .conftest import session, tweak

pytestmark = pytest.mark.slow

PLANTS = ("planar", "mujoco")  # every plant backend (sim.plant)


@pytest.fixture(params=PLANTS)
def plant_cfg(request: pytest.FixtureRequest, hw: HwConfig) -> HwConfig:
    """The robot's config on one plant backend."""
    if request.param != "planar":
        return tweak(hw, sim={"plant": request.param})
    return hw


def _truth(res) -> dict:
    t = res.summary["sim_truth"]
    assert res.summary["end"] == "completed" and not t["fallen"]
    return t


def test_body_turned_45_degrees_still_reaches_the_world_goal(
    plant_cfg: HwConfig, plan_1m: Plan, tmp_path: Path
) -> None:
    """Issue 10: without heading awareness the robot ended ~1.08 m off; now ≤ 1 cm, ≤ 3 cm."""
    cfg = tweak(plant_cfg, sim={"initial_yaw_deg": 45.0})
    res = session(cfg, tmp_path, plan=plan_1m)
    t = _truth(res)
    assert t["final_position_error_m"] <= 0.01
    assert t["max_tracking_error_m"] <= 0.03
    assert math.hypot(t["position_m"][0] - 1.0, t["position_m"][1] - 1.0) <= 0.01
    assert t["yaw_deg"] == pytest.approx(45.0, abs=0.5)  # no yaw drive: nothing turns it back
    a = res.telemetry.arrays()
    assert np.degrees(a["yaw"][-1]) == pytest.approx(45.0, abs=0.5)  # the IMU says so too


def test_spinning_body_reaches_the_goal_and_odometry_agrees_with_the_plant(
    plant_cfg: HwConfig, plan_1m: Plan, tmp_path: Path
) -> None:
    """spin@2:rate=1,duration=8, no yaw drive: final ≤ 2 cm by the plant, and the world
    odometry (encoders in body axes turned by the IMU yaw) within a few mm of the plant."""
    res = session(plant_cfg, tmp_path, plan=plan_1m, faults=("spin@2:rate=1,duration=8",))
    t = _truth(res)
    assert t["final_position_error_m"] <= 0.02
    assert t["max_tracking_error_m"] <= 0.03
    a = res.telemetry.arrays()
    dt = plant_cfg.control.period_s
    # it did spin at about 1 rad/s (the servo is proportional: joint friction, as in the
    # MuJoCo plant, leaves it below the rate: 0.78 rad/s there) and turned most of a turn
    assert np.count_nonzero(a["dyaw"] > 0.5) * dt > 7.0
    assert a["dyaw"].sum() * dt > 5.0  # rad (8 s at ≥ 0.6 rad/s)
    assert -180.0 <= t["yaw_deg"] < 180.0
    origin = np.array(t["origin_m"])
    odometry_vs_plant = np.hypot(*(a["pos"][-1] - (np.array(t["position_m"]) - origin)))
    assert odometry_vs_plant <= 0.003


def test_sim_truth_of_a_yaw_free_run_matches_the_controller(
    plant_cfg: HwConfig, plan_1m: Plan, tmp_path: Path
) -> None:
    """Without yaw the controller's odometry is the plant's position (same frame, same
    origin): the truth and the controller agree to the encoder's quantisation."""
    res = session(plant_cfg, tmp_path, plan=plan_1m)
    t = _truth(res)
    s = res.summary
    if plant_cfg.sim.plant == "planar":
        assert t["yaw_deg"] == 0.0  # the planar plant: nothing turns it
    else:
        assert abs(t["yaw_deg"]) < 0.5  # 3-D: a diagonal move yaws the body a little
    assert t["final_position_error_m"] == pytest.approx(s["final_position_error_m"], abs=1e-3)
    assert t["max_tracking_error_m"] == pytest.approx(s["max_tracking_error_m"], abs=1e-3)


def with_yaw_drive(cfg: HwConfig) -> HwConfig:
    """``cfg`` with ``drive.yaw: true`` and the yaw drive's node id."""
    return tweak(cfg, drive={"yaw": True}, can={"nodes": {**cfg.can.nodes, "drive_z": 5}})


def test_yaw_drive_holds_the_heading_within_2_degrees_through_a_spin(
    plant_cfg: HwConfig, plan_1m: Plan, tmp_path: Path
) -> None:
    """drive.yaw: the third drive node on the wire, the heading PID holds the plan's heading
    (the world frame's yaw 0) against spin@2:rate=1,duration=8 while the robot moves."""
    if plant_cfg.sim.plant == "mujoco":
        # The yaw drive reacts on the ball; MuJoCo's floor holds the ball's yaw only up to
        # its torsional grip (sim.floor_friction[1] = 0.01 m · ≈ 530 N ≈ 5 N·m), below the
        # spin servo's 20 N·m: the ball spins under the drive and its encoder rate trips
        # sensor_invalid_value. The planar plant assumes the grip suffices (§8.4).
        pytest.skip("MuJoCo floor torsional grip < the spin disturbance (see comment)")
    cfg = with_yaw_drive(plant_cfg)
    res = session(cfg, tmp_path, plan=plan_1m, faults=("spin@2:rate=1,duration=8",))
    t = _truth(res)
    assert t["final_position_error_m"] <= 0.01 and t["max_tracking_error_m"] <= 0.03
    a = res.telemetry.arrays()
    balancing = (a["state"] >= 2) & (a["state"] <= 4)
    assert np.degrees(np.abs(a["yaw"][balancing])).max() <= 2.0
    assert abs(t["yaw_deg"]) <= 2.0
    assert np.abs(a["current_cmd_yaw"]).max() > 1.0  # the yaw drive did the holding
    assert set(np.unique(a["drive_state_yaw"][balancing])) == {1}  # enabled throughout
    assert res.summary["bus_load"]["frames_per_cycle"] == 8  # SYNC, 5 answers, 2 commands
