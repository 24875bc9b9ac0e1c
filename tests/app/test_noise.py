"""Quiet at rest (docs/DESIGN.md §3.5): current noise and station keeping of BALANCE.

The committed config (friction, IMU noise, command delay, friction compensation) in
lockstep, plan-free: the measured noise and the plant's position are physics, not wall
clock. 20 s here; ``tools/bench_noise.py [--plant mujoco]`` prints the 60 s numbers. The
planar plant meets the target from its exactly upright start; the MuJoCo plant (needs
``mujoco``) is checked against its measured limit cycle, the target kept as a strict xfail
(issue 10 item 5 is open there).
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
# There the resting ball does not stay at rest. The drive's stick is exact (the noslip pass,
# §8.3), but a stuck robot is one rigid inverted pendulum (the drive torque is internal): its
# pitch grows from the solver's rounding at ≈ 2.2 /s until the feedback breaks the joint away
# (≈ 5 s), and the slide overshoots into the next stick — a stick–slip limit cycle of ±5 mm
# with ~0.35 A rms. The planar plant is quiet only because its upright stuck robot is exactly
# at its equilibrium (a 1e-6° start cycles too). These bounds are what it is today (a
# regression guard); the item's target is the strict xfail below.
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
    reason="issue 10 item 5 open: the stuck robot falls into a stick–slip limit cycle "
    "(docs/DESIGN.md §3.5)",
)
def test_mujoco_balance_is_quiet_and_keeps_station(mj_noise) -> None:
    r = mj_noise
    assert max(r.noise_rms_a) <= MAX_NOISE_A, r
    assert r.station_max_m <= MAX_STATION_M and r.station_final_m <= MAX_STATION_M, r


@pytest.fixture(scope="module")
def planar_off_upright(hw: HwConfig, tmp_path_factory):
    """The planar plant started a millionth of a degree off upright in x (y exactly upright)."""
    sim = dataclasses.replace(hw.sim, plant="planar", initial_tilt_deg=[1e-6, 0.0])
    return balance_noise(
        dataclasses.replace(hw, sim=sim), MJ_SECONDS, tmp_path_factory.mktemp("planar_off")
    )


@pytest.mark.slow
def test_the_planar_plant_is_quiet_only_at_its_exact_equilibrium(planar_off_upright) -> None:
    """docs/DESIGN.md §3.5: 1e-6° off upright the stuck robot falls and x runs into the same
    limit cycle as MuJoCo; y, exactly upright, stays quiet. (When a law fixes the cycle, this
    and the strict xfail above change together.)"""
    r = planar_off_upright
    assert r.end == "completed"
    assert r.noise_rms_a[1] <= MAX_NOISE_A, r
    assert MAX_NOISE_A < r.noise_rms_a[0] <= MJ_MAX_NOISE_A, r
    assert r.station_max_m <= MJ_MAX_STATION_M, r
