"""The heading PID of a yaw drive (control/heading.py, docs/DESIGN.md §8.8)."""

from __future__ import annotations

import math

import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.control.heading import HeadingController, wrap_rad
from ballbot_rt.sim import faults as sim_faults
from ballbot_rt.sim.plant import Plant

YAW_WIRE_DEG = 180.0 / 2**14  # the IMU's Yaw resolution (DBC)


def test_the_error_is_taken_the_short_way_round(hw: HwConfig) -> None:
    hc = HeadingController(hw)
    # at +179° wanting −179°: 2° to turn *positively*, not 358° back
    i = hc.update(math.radians(-179.0), math.radians(179.0), 0.0, 0.0)
    assert i > 0.0
    assert wrap_rad(math.pi) == -math.pi and wrap_rad(3 * math.pi / 2) == pytest.approx(
        -math.pi / 2
    )


def test_current_stays_within_limit_and_slew_and_nan_holds(hw: HwConfig) -> None:
    hc = HeadingController(hw)
    lim = hw.control.current_headroom * hw.limits.max_current_a
    step = hw.control.current_slew_a_per_s * hw.control.period_s
    prev = 0.0
    for _ in range(100):
        i = hc.update(3.0, 0.0, 0.0, 0.0)  # a huge error: saturates
        assert abs(i) <= lim and abs(i - prev) <= step + 1e-12
        prev = i
    assert prev == pytest.approx(lim)
    assert hc.update(math.nan, 0.0, 0.0, 0.0) == prev  # invalid input: held


def test_yaw_drive_holds_the_heading_within_2_degrees_against_a_spin(hw: HwConfig) -> None:
    """The plant with a yaw drive, the spin fault's disturbance (spin@2:rate=1,duration=8),
    the IMU's yaw resolution and one cycle of command delay: |ψ| ≤ 2° throughout."""
    plant = Plant.from_config(hw)
    hc = HeadingController(hw)
    dt = hw.control.period_s
    n_sub = hw.sim.substeps
    i_yaw = plant.spec.i_yaw_kgm2
    worst = 0.0
    cmd = 0.0
    for k in range(round(12.0 / dt)):
        t = k * dt
        quant = math.radians(YAW_WIRE_DEG)
        yaw_meas = round(math.degrees(plant.yaw) / YAW_WIRE_DEG) * quant
        plant.set_current(2, cmd)  # last cycle's command acts now (one cycle late)
        cmd = hc.update(0.0, yaw_meas, 0.0, plant.dyaw)
        for _ in range(n_sub):
            active = 2.0 <= plant.t_s < 10.0
            tau = i_yaw * (1.0 - plant.dyaw) / sim_faults.SPIN_SERVO_S if active else 0.0
            lim = sim_faults.SPIN_MAX_TORQUE_NM
            plant.set_body_torque(2, max(-lim, min(lim, tau)))
            plant.step()
        worst = max(worst, abs(plant.yaw))
        if 3.0 <= t < 10.0:
            assert hc.tau_nm < 0.0  # the drive is holding against the spin
    assert math.degrees(worst) <= 2.0
    assert math.degrees(abs(plant.yaw)) < 0.1  # back on heading after the disturbance
