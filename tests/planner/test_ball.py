"""Ball trajectory by fixed-grid quadrature of Eq. 8 vs scipy, and the paper's result."""

from __future__ import annotations

import math

import numpy as np

from ballbot_rt.model import ModelParams, ball_acceleration_array
from ballbot_rt.planner.ball import Quadrature, ball_on_grid, terminal_state
from ballbot_rt.planner.trajectory import Eq12, sech_trajectory

from .helpers import reference_ball

P = ModelParams()

# Paper §VII-A: φ_a1 = 0.4062°, φ_a2 = −0.4087°, t_f = 19.54 s, Eq. 9, Table I.
PAPER_A1 = math.radians(0.4062)
PAPER_A2 = math.radians(-0.4087)
PAPER_TF = 19.54
PAPER_THETA_DF = 9.45


def test_quadrature_matches_tight_scipy_integration() -> None:
    tr = Eq12(12.0, 0.02, -0.025, 0.001, -0.002, 0.003, 0.001)
    t = np.arange(0, 6001) / 500.0
    theta, dtheta = ball_on_grid(P, t, tr.evaluate, 0.3, -0.1)
    ref = reference_ball(P, tr.evaluate, 12.0, 0.3, -0.1, t_eval=t)
    assert np.abs(theta - ref[0]).max() < 1e-9
    assert np.abs(dtheta - ref[1]).max() < 1e-9


def test_terminal_state_equals_grid_end() -> None:
    tr = Eq12(8.0, 0.03, -0.03)
    quad = Quadrature(4000)
    phi, dphi, ddphi = tr.evaluate(8.0 * quad.xi)
    th_f, dth_f = terminal_state(
        P, quad, 8.0, ball_acceleration_array(P, phi, dphi, ddphi), 0.0, 0.0
    )
    theta, dtheta = ball_on_grid(P, np.arange(4001) / 500.0, tr.evaluate, 0.0, 0.0)
    assert abs(th_f - theta[-1]) < 1e-12 and abs(dth_f - dtheta[-1]) < 1e-12


def paper_trajectory(t):
    return sech_trajectory(t, PAPER_TF, PAPER_A1, PAPER_A2)


def test_paper_result_reproduces_with_quadrature() -> None:
    t = np.linspace(0.0, PAPER_TF, 9771)
    theta, dtheta = ball_on_grid(P, t, paper_trajectory, 0.0, 0.0)
    assert abs(theta[-1] - PAPER_THETA_DF) / PAPER_THETA_DF < 0.01
    assert abs(dtheta[-1]) < 0.01  # rad/s: the ball rolls < 1 mm/s at t_f
    # The independent tight integration agrees: the 0.85 % shortfall is the paper's own
    # (penalty objective + ode45 + 4-digit rounding), not this quadrature's.
    ref = reference_ball(P, paper_trajectory, PAPER_TF, 0.0, 0.0)
    assert abs(theta[-1] - ref[0, -1]) < 1e-9
    assert abs(dtheta[-1] - ref[1, -1]) < 1e-9
