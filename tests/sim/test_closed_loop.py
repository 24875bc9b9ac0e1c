"""THE end-to-end proof before the runtime exists: a few lines of state feedback balance the
simulated robot over the python-can ``virtual`` bus through the real codec, in lockstep."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from scipy.signal import cont2discrete

from ballbot_rt.config import HwConfig
from ballbot_rt.model import linearize
from ballbot_rt.protocol.constants import DriveState
from ballbot_rt.protocol.e2e import E2EStatus, check_echo
from ballbot_rt.sim.nodes import SimulatedRobot

from .harness import Controller, measure, state_feedback_currents, with_sim
from .reference import K_TEST


def test_test_controller_is_stable_in_discrete_time(hw: HwConfig):
    """K_TEST on the linearised plant, ZOH at the loop rate: stable with no delay (the
    lockstep timing) and with a one-cycle delay (a real bus); the slowest pole ≈ 1.8 1/s."""
    A, B = linearize(hw.model)
    T = hw.control.period_s
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(4), np.zeros((4, 1))), T)
    K = np.array([K_TEST])
    direct = np.abs(np.linalg.eigvals(Ad + Bd @ K))
    delayed = np.abs(np.linalg.eigvals(np.block([[Ad, Bd], [K, np.zeros((1, 1))]])))
    assert direct.max() < 1.0 and delayed.max() < 1.0
    assert -math.log(direct.max()) / T > 1.0  # decays faster than 1/s
    assert np.abs(np.linalg.eigvals(Ad)).max() > 1.0  # while the open loop is unstable


@pytest.mark.parametrize(
    "sim_changes",
    [
        {},  # the committed config: friction, IMU noise, drive lag, quantisation
        {"mass_scale": 1.15, "inertia_scale": 0.9, "friction_scale": 1.5},  # model mismatch
    ],
    ids=["nominal", "mismatch"],
)
def test_state_feedback_balances_over_the_virtual_bus(
    hw: HwConfig, virtual_channel: str, codec, sim_changes
):
    cfg = with_sim(hw, initial_tilt_deg=[1.0, -1.0], **sim_changes)
    nodes = cfg.can.nodes
    kt = cfg.limits.torque_per_amp_nm
    ctl = Controller(cfg, virtual_channel, codec)
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=codec)
    senders = {
        "IMU_ANGLES": nodes["imu"],
        "IMU_RATES": nodes["imu"],
        "DRIVE_X_STATUS": nodes["drive_x"],
        "DRIVE_Y_STATUS": nodes["drive_y"],
    }
    n_cycles = round(10.0 * cfg.control.rate_hz)
    max_tilt = 0.0
    try:
        for _ in range(n_cycles):
            k = ctl.sync()
            robot.poll()
            frames = ctl.collect()
            cyclic = [f for f in frames if f.name in senders]
            assert len(cyclic) == 4
            for f in cyclic:
                crc_ok, counter, sender, *values = ctl.decode(f)
                assert check_echo(crc_ok, counter, sender, senders[f.name], k % 16) == E2EStatus.OK
                if f.name.startswith("DRIVE"):
                    assert values[2] != DriveState.FAULT
            currents = state_feedback_currents(measure(ctl, frames), kt)
            ctl.command(k, currents)
            robot.poll()
            max_tilt = max(max_tilt, robot.plant.tilt_rad())
    finally:
        ctl.close()
        rbus.shutdown()
    r = cfg.model.r_ball_m
    assert robot.t_s == pytest.approx(10.0 - cfg.control.period_s)
    assert not robot.fallen
    assert all(d.enabled for d in robot.drives)
    assert robot.stats["cmd_ok"] == 2 * n_cycles  # every command accepted
    assert robot.stats["cmd_bad_counter"] == robot.stats["cmd_bad_crc"] == 0
    assert math.degrees(max_tilt) < 1.5  # never more than a little past the start
    assert math.degrees(robot.plant.tilt_rad()) < 0.3  # ends upright …
    for pl in robot.plant.planes:
        assert abs(pl.position_m(r)) < 0.1  # … near where it started
    # heartbeats of every simulated node at 10 Hz alongside
    for name in ("HEARTBEAT_IMU", "HEARTBEAT_DRIVE_X", "HEARTBEAT_DRIVE_Y"):
        assert len(ctl.named(name)) == round(10.0 / cfg.can.heartbeat_period_s)


def test_without_feedback_the_same_robot_falls(hw: HwConfig, virtual_channel: str, codec):
    """Control experiment: same start, zero current: it falls within a few seconds."""
    cfg = with_sim(hw, initial_tilt_deg=[1.0, -1.0])
    ctl = Controller(cfg, virtual_channel, codec)
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=codec)
    try:
        for _ in range(round(5.0 * cfg.control.rate_hz)):
            ctl.cycle(robot, currents_a=(0.0, 0.0))
            if robot.fallen:
                break
    finally:
        ctl.close()
        rbus.shutdown()
    assert robot.fallen and robot.t_s < 5.0
    assert robot.plant.planes[0].phi > 0.0 and robot.plant.planes[1].phi < 0.0
