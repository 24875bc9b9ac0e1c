"""Quiet at rest (docs/DESIGN.md §3.5): current noise and station keeping of BALANCE.

The committed config (friction, IMU noise, command delay, friction compensation) in
lockstep, plan-free: the measured noise and the plant's position are physics, not wall
clock. 20 s here; ``tools/bench_noise.py [--plant mujoco]`` prints the 60 s numbers. The
planar plant meets the target; the MuJoCo plant (needs ``mujoco``) is checked against its
measured limit cycle, the target kept as a strict xfail (issue 10 item 5 is open there).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ballbot_rt.app.noise import balance_noise, current_noise_rms_a
from ballbot_rt.config import HwConfig

MAX_NOISE_A = 0.2  # rms about the 1 s moving mean, per axis
MAX_STATION_M = 0.005


def test_noise_is_measured_about_the_moving_mean() -> None:
    rate = 500.0
    t = np.arange(20000) / rate
    rng = np.random.default_rng(3)
    white = rng.normal(0.0, 0.3, t.size)
    slow = 2.0 * np.sin(2.0 * math.pi * 0.05 * t) + 1.5  # effort, not buzz
    assert current_noise_rms_a(white + slow, rate) == pytest.approx(0.3, rel=0.03)
    assert current_noise_rms_a(slow, rate) < 0.01
    buzz = np.sign(np.sin(2.0 * math.pi * 50.0 * t))  # a ±1 A square wave at 50 Hz
    assert current_noise_rms_a(buzz, rate) == pytest.approx(1.0, rel=0.01)
    with pytest.raises(ValueError, match="samples"):
        current_noise_rms_a(white[:100], rate)


@pytest.mark.slow
def test_balance_is_quiet_and_keeps_station(hw: HwConfig, tmp_path) -> None:
    r = balance_noise(hw, 20.0, tmp_path)
    assert r.end == "completed"
    assert max(r.noise_rms_a) <= MAX_NOISE_A, r
    assert r.station_max_m <= MAX_STATION_M and r.station_final_m <= MAX_STATION_M, r
    # The same run with the unfiltered feedback sign (the old law) is the loud one.
    loud = dataclasses.replace(hw.control, friction_comp_filter_hz=0.0, friction_comp_torque_nm=1.0)
    r_loud = balance_noise(dataclasses.replace(hw, control=loud), 8.0, tmp_path)
    assert min(r_loud.noise_rms_a) > 2.0 * max(r.noise_rms_a), r_loud


# --- The MuJoCo plant (docs/DESIGN.md §3.5 "On the MuJoCo plant", issue 10 item 5) ---
# There the resting ball does not stay at rest: the soft frictionloss stick creeps, the joint
# sticks with the robot slightly off balance, the stuck robot (ball and body one rigid
# inverted pendulum: the drive torque is internal) falls until the feedback breaks the joint
# away, and the slide overshoots into the next stick — a stick–slip limit cycle of ±5 mm with
# ~0.35 A rms. These bounds are what it is today (a regression guard); the item's target is
# the strict xfail below.
MJ_SECONDS = 20.0
MJ_MAX_NOISE_A = 0.5
MJ_MAX_STATION_M = 0.01  # issue 10: station keeping ≤ 1 cm on MuJoCo


@pytest.fixture(scope="module")
def mj_noise(hw: HwConfig, tmp_path_factory):
    pytest.importorskip("mujoco")
    mj = dataclasses.replace(hw, sim=dataclasses.replace(hw.sim, plant="mujoco"))
    return balance_noise(mj, MJ_SECONDS, tmp_path_factory.mktemp("mj_noise"))


@pytest.mark.slow
def test_mujoco_balance_keeps_station_within_the_limit_cycle(mj_noise) -> None:
    r = mj_noise
    assert r.end == "completed"
    assert max(r.noise_rms_a) <= MJ_MAX_NOISE_A, r
    assert r.station_max_m <= MJ_MAX_STATION_M and r.station_final_m <= MJ_MAX_STATION_M, r


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue 10 item 5 open: stick–slip limit cycle on MuJoCo (docs/DESIGN.md §3.5)",
)
def test_mujoco_balance_is_quiet_and_keeps_station(mj_noise) -> None:
    r = mj_noise
    assert max(r.noise_rms_a) <= MAX_NOISE_A, r
    assert r.station_max_m <= MAX_STATION_M and r.station_final_m <= MAX_STATION_M, r
