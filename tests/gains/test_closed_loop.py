"""Nonlinear closed-loop checks of the committed gains (gains/verify.py harness).

Planar nonlinear model (Eq. 1, model.accelerations), RK4, zero-order-hold current applied
one cycle late, the drive's current lag, Coulomb friction smoothed as D_c tanh(θ̇/ε) with
the simulator's ε, viscous friction, IMU noise as configured for the simulator.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ballbot_rt.config import HwConfig, PidGains
from ballbot_rt.control.laws import ControlParams
from ballbot_rt.gains import verify
from ballbot_rt.model import (
    accelerations,
    ball_acceleration,
    ball_acceleration_array,
    feedforward_torque,
)


def run_kwargs(hw: HwConfig, noise: bool = True) -> dict:
    kw = {
        "current_lag_s": hw.drive.current_lag_s,
        "coulomb_smoothing_radps": hw.sim.coulomb_smoothing_radps,
    }
    if noise:
        kw["imu_noise_rad"] = math.radians(hw.sim.imu_noise_deg)
        kw["rate_noise_radps"] = math.radians(hw.sim.imu_rate_noise_dps)
    return kw


@pytest.fixture(scope="module")
def reference(hw: HwConfig) -> verify.PlaneReference:
    return verify.sech_reference(hw.model, hw.control.rate_hz, t_end_s=verify.PAPER_T_F_S + 5.0)


# --- the harness itself ----------------------------------------------------------------


def test_harness_integrates_like_solve_ivp(hw: HwConfig) -> None:
    """Zero gains → zero torque: the free fall must match scipy's adaptive reference."""
    zero = PidGains(kp=0.0)
    p = dataclasses.replace(
        ControlParams.from_config(hw).with_gains(zero, zero), friction_comp_nm=0.0
    )
    phi0 = math.radians(1.0)
    run = verify.simulate_plane(hw.model, p, 0.6, phi0_rad=phi0, friction=False)

    def rhs(_t: float, y: np.ndarray) -> list[float]:
        ddth, ddph = accelerations(hw.model, y[1], y[2], y[3], 0.0, 0.0)  # friction off
        return [y[2], y[3], ddth, ddph]

    sol = solve_ivp(
        rhs, (0.0, run.t_s[-1]), [0.0, phi0, 0.0, 0.0], t_eval=run.t_s, rtol=1e-11, atol=1e-13
    )
    np.testing.assert_allclose(run.phi, sol.y[1], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(run.theta, sol.y[0], rtol=1e-7, atol=1e-12)
    assert run.phi[-1] > 2.0 * phi0  # and it does fall


def test_sech_reference_obeys_eq8_and_reaches_the_papers_goal(
    hw: HwConfig, reference: verify.PlaneReference
) -> None:
    ref = reference
    dt = 1.0 / ref.rate_hz
    moving = slice(1, round(verify.PAPER_T_F_S * ref.rate_hz) - 1)
    ddtheta_fd = (ref.dtheta[2:] - ref.dtheta[:-2]) / (2.0 * dt)
    eq8 = np.array(
        [
            ball_acceleration(hw.model, a, b, c)
            for a, b, c in zip(ref.phi, ref.dphi, ref.ddphi, strict=True)
        ]
    )
    np.testing.assert_allclose(
        ddtheta_fd[moving.start - 1 : moving.stop - 1], eq8[moving], atol=1e-4
    )
    # Paper §V: these amplitudes move the ball ≈ 1 m (θ_df = 1/r = 9.45 rad).
    assert ref.position_m(hw.model)[-1] == pytest.approx(1.0, abs=0.02)
    assert math.degrees(np.abs(ref.phi).max()) == pytest.approx(0.4087, rel=1e-3)


# --- the committed gains on the nonlinear plant ----------------------------------------


@pytest.mark.parametrize("tilt_deg", [2.0, -2.0])
def test_recovers_from_2deg_tilt_well_within_the_current_limit(
    hw: HwConfig, tilt_deg: float
) -> None:
    p = ControlParams.from_config(hw)
    run = verify.simulate_plane(
        hw.model, p, 6.0, phi0_rad=math.radians(tilt_deg), **run_kwargs(hw, noise=False)
    )
    assert np.all(np.abs(run.current_a) <= p.current_limit_a)
    assert run.peak_current_a <= 0.85 * p.current_limit_a  # 13.6 A of 16 A (20 A drive)
    settled = np.abs(run.phi[round(4.0 * p.rate_hz) :])
    assert math.degrees(settled.max()) < 0.3


def test_balance_60s_with_imu_noise_stays_within_1cm(hw: HwConfig) -> None:
    p = ControlParams.from_config(hw)
    run = verify.simulate_plane(hw.model, p, 60.0, seed=11, **run_kwargs(hw))
    assert np.abs(run.pos_m).max() <= 0.01
    assert np.all(np.abs(run.current_a) <= p.current_limit_a)


@pytest.mark.parametrize(
    ("mass", "inertia", "final_m"),
    [(1.0, 1.0, 0.01), (0.8, 1.2, 0.03), (1.2, 0.8, 0.03)],
)
def test_tracks_the_papers_1m_plan(
    hw: HwConfig, reference: verify.PlaneReference, mass: float, inertia: float, final_m: float
) -> None:
    """Feedback only (feedforward off, as on hardware), Coulomb friction on."""
    p = ControlParams.from_config(hw)
    plant = hw.model.scaled(mass=mass, inertia=inertia)
    duration = verify.PAPER_T_F_S + 5.0
    run = verify.simulate_plane(plant, p, duration, reference=reference, **run_kwargs(hw))
    err = np.abs(run.tracking_error_m)
    assert err[-1] <= final_m  # 5 s after t_f
    assert err.max() <= 0.03
    plan_peak_deg = math.degrees(np.abs(reference.phi).max())
    assert math.degrees(np.abs(run.phi).max()) <= plan_peak_deg + 1.0
    assert np.all(np.abs(run.current_a) <= p.current_limit_a)
    assert abs(run.pos_m[-1] - 1.0) < 0.03  # it really moved the metre


def test_feedforward_path_cancels_the_plans_torque(
    hw: HwConfig, reference: verify.PlaneReference
) -> None:
    """Frictionless plant, τ_ff = Eq. 14's inertial part: feedforward removes most of the lag.

    (With Coulomb friction the plan's D_c sgn(θ̇_p) term acts while the ball is still stuck
    at the start of a plan; feedforward stays off by default — see the report.)
    """
    ddtheta = ball_acceleration_array(hw.model, reference.phi, reference.dphi, reference.ddphi)
    tau = feedforward_torque(
        hw.model, reference.phi, reference.dphi, reference.ddphi, ddtheta, reference.dtheta,
        with_friction=False,
    )  # fmt: skip
    ref = dataclasses.replace(
        reference, tau_ff=np.where(reference.t_s <= verify.PAPER_T_F_S, tau, 0.0)
    )
    errors = {}
    for ff in (False, True):
        p = dataclasses.replace(ControlParams.from_config(hw, feedforward=ff), friction_comp_nm=0.0)
        run = verify.simulate_plane(
            hw.model, p, verify.PAPER_T_F_S, reference=ref, friction=False,
            current_lag_s=hw.drive.current_lag_s,
        )  # fmt: skip
        errors[ff] = float(np.abs(run.tracking_error_m).max())
    assert errors[True] < 0.2 * errors[False]
    assert errors[True] < 0.001
