"""Model (Eqs. 1–8, 14) against independent references."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from ballbot_rt.model import (
    ModelParams,
    accelerations,
    ball_acceleration,
    coriolis,
    energy,
    feedforward_torque,
    gravity,
    mass_matrix,
)

P = ModelParams()
angles = st.floats(-1.5, 1.5)
rates = st.floats(-5.0, 5.0)


@given(phi=st.floats(-math.pi, math.pi))
def test_mass_matrix_symmetric_positive_definite(phi: float) -> None:
    M = mass_matrix(P, phi)
    assert np.array_equal(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0.0)


def test_energy_conserved_without_friction_and_torque() -> None:
    p = P.frictionless()

    def rhs(_t: float, y: np.ndarray) -> list[float]:
        _theta, phi, dtheta, dphi = y
        ddtheta, ddphi = accelerations(p, phi, dtheta, dphi, 0.0, 0.0)
        return [dtheta, dphi, ddtheta, ddphi]

    # From a 20° lean with some spin the body falls and swings through large angles.
    y0 = [0.0, math.radians(20.0), 1.0, -0.5]
    sol = solve_ivp(rhs, (0.0, 5.0), y0, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
    e = [energy(p, y[1], y[2], y[3]) for y in sol.sol(np.linspace(0.0, 5.0, 200)).T]
    assert max(abs(np.degrees(sol.y[1]))) > 60.0  # the test exercises the nonlinearity
    assert np.ptp(e) < 1e-8 * abs(e[0])


@given(phi=angles, dphi=rates, ddphi=st.floats(-20.0, 20.0))
def test_unactuated_row_is_eq8(phi: float, dphi: float, ddphi: float) -> None:
    """Second row of M q̈ + C + G = [τ, 0]ᵀ with θ̈ from Eq. 8 vanishes."""
    ddtheta = ball_acceleration(P, phi, dphi, ddphi)
    row2 = mass_matrix(P, phi)[1] @ [ddtheta, ddphi] + coriolis(P, phi, dphi)[1]
    row2 += gravity(P, phi)[1]
    scale = abs(P.beta * P.g_mps2 / P.r_ball_m) + abs(P.gamma * ddphi) + 1.0
    assert abs(row2) < 1e-12 * scale


@given(phi=angles, dphi=rates, dtheta=rates, tau=st.floats(-50.0, 50.0))
def test_full_model_solution_satisfies_eq8_and_eq14(
    phi: float, dphi: float, dtheta: float, tau: float
) -> None:
    """The 2×2 solve of Eq. 1 agrees with Eq. 8 (row 2) and Eq. 14 (row 1, friction)."""
    fric = P.d_coulomb_nm * math.copysign(1.0, dtheta) + P.d_viscous_nms * dtheta
    ddtheta, ddphi = accelerations(P, phi, dtheta, dphi, tau, fric if dtheta else 0.0)
    assert math.isclose(ddtheta, ball_acceleration(P, phi, dphi, ddphi), rel_tol=1e-9, abs_tol=1e-9)
    tau_back = feedforward_torque(P, phi, dphi, ddphi, ddtheta, dtheta)
    assert math.isclose(float(tau_back), tau, rel_tol=1e-9, abs_tol=1e-9)
