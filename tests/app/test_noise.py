"""Quiet at rest (docs/DESIGN.md §3.5): current noise and station keeping of BALANCE.

The committed config (friction, IMU noise, command delay, friction compensation) in
lockstep, plan-free: the measured noise and the plant's position are physics, not wall
clock. ``tools/bench_noise.py [--plant mujoco]`` prints the same numbers. The quiet-rest law
(control/quiet.py) is what keeps a stuck, falling robot out of the stick–slip limit cycle:
the MuJoCo plant (needs ``mujoco``) is checked on issue 10 item 5's own 60 s measure, the
planar plant started off its exact equilibrium with the law on and off.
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
    # (Quiet-rest law off: this compares the compensation's filter.)
    loud = dataclasses.replace(
        hw.control,
        friction_comp_filter_hz=0.0,
        friction_comp_torque_nm=1.0,
        quiet=dataclasses.replace(hw.control.quiet, enabled=False),
    )
    r_loud = balance_noise(dataclasses.replace(hw, control=loud), 8.0, tmp_path)
    assert min(r_loud.noise_rms_a) > 2.0 * max(r.noise_rms_a), r_loud


# --- The MuJoCo plant (docs/DESIGN.md §3.5 "On the MuJoCo plant", issue 10 item 5) ---
# There the resting ball does not stay at rest by itself: a stuck robot is one rigid inverted
# pendulum (the drive torque is internal) whose pitch grows from the solver's rounding; the
# continuous law answers with a stick–slip limit cycle (±5 mm, ~0.37 A rms). The quiet-rest
# law holds the joint stuck and corrects the fall with rare, short, computed pushes. The
# target is a 60 s measure (the take-over transient is amortised over it): 60 s here.
MJ_SECONDS = 60.0
PLANAR_SECONDS = 20.0


@pytest.fixture(scope="module")
def mj_noise(hw: HwConfig, tmp_path_factory):
    pytest.importorskip("mujoco")
    mj = dataclasses.replace(hw, sim=dataclasses.replace(hw.sim, plant="mujoco"))
    return balance_noise(mj, MJ_SECONDS, tmp_path_factory.mktemp("mj_noise"))


@pytest.mark.slow
def test_mujoco_balance_is_quiet_and_keeps_station(hw: HwConfig, mj_noise) -> None:
    assert hw.control.quiet.enabled
    r = mj_noise
    assert r.end == "completed"
    assert max(r.noise_rms_a) <= MAX_NOISE_A, r
    assert r.station_max_m <= MAX_STATION_M and r.station_final_m <= MAX_STATION_M, r


def _planar_off_upright(hw: HwConfig, tmp_path, *, quiet: bool):
    """The planar plant started a millionth of a degree off upright in x (y exactly upright)."""
    sim = dataclasses.replace(hw.sim, plant="planar", initial_tilt_deg=[1e-6, 0.0])
    ctl = dataclasses.replace(
        hw.control, quiet=dataclasses.replace(hw.control.quiet, enabled=quiet)
    )
    return balance_noise(dataclasses.replace(hw, sim=sim, control=ctl), PLANAR_SECONDS, tmp_path)


@pytest.mark.slow
def test_off_its_exact_equilibrium_the_planar_plant_needs_the_quiet_law(
    hw: HwConfig, tmp_path
) -> None:
    """docs/DESIGN.md §3.5: 1e-6° off upright the stuck robot falls; the continuous law alone
    runs into the limit cycle in x (y, exactly upright, stays quiet), the quiet law does not."""
    loud = _planar_off_upright(hw, tmp_path / "off", quiet=False)
    assert loud.end == "completed"
    assert loud.noise_rms_a[1] <= MAX_NOISE_A, loud
    assert loud.noise_rms_a[0] > MAX_NOISE_A, loud
    r = _planar_off_upright(hw, tmp_path / "on", quiet=True)
    assert r.end == "completed"
    assert max(r.noise_rms_a) <= MAX_NOISE_A, r
    assert r.station_max_m <= MAX_STATION_M and r.station_final_m <= MAX_STATION_M, r


@pytest.mark.slow
@pytest.mark.parametrize("friction_scale", [0.9, 1.1])
def test_mujoco_drive_friction_off_breakaway_nm_degrades_gracefully(
    hw: HwConfig, tmp_path, friction_scale: float
) -> None:
    """docs/DESIGN.md §3.5: the plant's joint ±10 % off the law's ``breakaway_nm`` (settings
    unchanged) — the law learns D̂ from its brakes and slips: no fault, station within 1 cm."""
    pytest.importorskip("mujoco")
    sim = dataclasses.replace(hw.sim, plant="mujoco", friction_scale=friction_scale)
    r = balance_noise(dataclasses.replace(hw, sim=sim), PLANAR_SECONDS, tmp_path)
    assert r.end == "completed", r
    assert r.station_max_m <= 0.01 and r.station_final_m <= 0.01, r
    if friction_scale > 1.0:
        assert max(r.noise_rms_a) <= 0.3, r  # 0.2 A nominal; here not the stick–slip cycle
    # 0.9 ×: an axis whose hold slipped may stay with the continuous law (its ≈ 0.8 A cycle,
    # docs/DESIGN.md §3.5 "what is left"): graceful (station kept, no fault), not quiet.
