"""Independent references for the simulator tests: scipy integration of model.py's Eq. 1.

Nothing here uses the simulator's own equations: the right-hand side is built from
``model.mass_matrix``, ``model.coriolis`` and ``model.gravity`` with ``numpy.linalg.solve``
and the drive lag is an ODE state (the plant solves it in closed form).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

from ballbot_rt.model import ModelParams, coriolis, gravity, mass_matrix

# The test controller of the closed-loop tests: τ = K · [θ, φ, θ̇, φ̇] (N·m, rad), per plane.
# Stable in discrete time at 500 Hz with the one-cycle delay (checked in test_closed_loop.py).
K_TEST = (21.2, 1316.0, 26.7, 567.0)


def eq1_accelerations(
    p: ModelParams,
    phi: float,
    dtheta: float,
    dphi: float,
    tau: float,
    friction: float,
    tau_body: float,
) -> tuple[float, float]:
    """(θ̈, φ̈) from Eq. 1 transcribed from docs/DESIGN.md §1.2 (Cramer's rule on the 2×2 M).

    M q̈ = [τ − D, τ_body] − C − G, with the body torque as the generalised force on φ.
    ``test_reference_equals_model_matrices`` ties it to model.mass_matrix & co.
    """
    alpha = p.i_ball_kgm2 + (p.m_ball_kg + p.m_body_kg) * p.r_ball_m**2
    beta = p.m_body_kg * p.r_ball_m * p.l_com_m
    gamma = p.i_body_kgm2 + p.m_body_kg * p.l_com_m**2
    c, s = math.cos(phi), math.sin(phi)
    m11, m12, m22 = alpha, alpha + beta * c, alpha + gamma + 2.0 * beta * c
    c_term = -beta * s * dphi**2  # both rows of C
    g2 = -(beta * p.g_mps2 / p.r_ball_m) * s
    b1 = tau - friction - c_term
    b2 = tau_body - c_term - g2
    det = m11 * m22 - m12 * m12
    return (b1 * m22 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det


def plane_rhs(
    p: ModelParams,
    y: np.ndarray,
    current_a: float,
    tau_body_nm: float,
    *,
    torque_per_amp_nm: float,
    coulomb_eps_radps: float | None = None,
) -> list[float]:
    """d/dt [θ, φ, θ̇, φ̇] of one plane; Coulomb as D_c tanh(θ̇/ε) if ε is given."""
    _theta, phi, dtheta, dphi = (float(v) for v in y)
    friction = p.d_viscous_nms * dtheta
    if coulomb_eps_radps is not None:
        friction += p.d_coulomb_nm * math.tanh(dtheta / coulomb_eps_radps)
    ddtheta, ddphi = eq1_accelerations(
        p, phi, dtheta, dphi, torque_per_amp_nm * current_a, friction, tau_body_nm
    )
    return [dtheta, dphi, ddtheta, ddphi]


def model_accelerations(
    p: ModelParams,
    phi: float,
    dtheta: float,
    dphi: float,
    tau: float,
    friction: float,
    tau_body: float,
) -> tuple[float, float]:
    """The same from model.py's matrices with numpy.linalg.solve (slow; spot checks)."""
    rhs = np.array([tau - friction, tau_body]) - coriolis(p, phi, dphi) - gravity(p, phi)
    ddtheta, ddphi = np.linalg.solve(mass_matrix(p, phi), rhs)
    return float(ddtheta), float(ddphi)


def drive_current_a(i0_a: float, target_a: float, lag_s: float, t_s: float) -> float:
    """Solution of the drive's first-order lag T di/dt = i* − i (T = 0: i = i* at once)."""
    if lag_s <= 0.0:
        return target_a
    return target_a + (i0_a - target_a) * math.exp(-t_s / lag_s)


def integrate_period(
    p: ModelParams,
    state: np.ndarray,
    targets_a: tuple[float, float],
    body_nm: tuple[float, float],
    period_s: float,
    *,
    torque_per_amp_nm: float,
    current_lag_s: float,
    coulomb_eps_radps: float | None = None,
    method: str = "DOP853",
    rtol: float = 1e-10,
    atol: float = 1e-12,
) -> np.ndarray:
    """Both planes (10 states: θ, φ, θ̇, φ̇, i of x, then of y) over one ZOH period.

    The drive current is the closed-form solution of its lag ODE (it is linear and
    decoupled), so the adaptive solver only sees the smooth mechanical states.
    """
    i0 = (float(state[4]), float(state[9]))

    def rhs(t: float, y: np.ndarray) -> list[float]:
        out = []
        for k in (0, 1):
            out += plane_rhs(
                p,
                y[4 * k : 4 * k + 4],
                drive_current_a(i0[k], targets_a[k], current_lag_s, t),
                body_nm[k],
                torque_per_amp_nm=torque_per_amp_nm,
                coulomb_eps_radps=coulomb_eps_radps,
            )
        return out

    y0 = np.concatenate([state[0:4], state[5:9]])
    sol = solve_ivp(rhs, (0.0, period_s), y0, method=method, rtol=rtol, atol=atol)
    assert sol.success, sol.message
    y = sol.y[:, -1]
    i1 = [drive_current_a(i0[k], targets_a[k], current_lag_s, period_s) for k in (0, 1)]
    return np.concatenate([y[0:4], [i1[0]], y[4:8], [i1[1]]])


def feedback_current_a(
    theta: float, phi: float, dtheta: float, dphi: float, torque_per_amp_nm: float, limit_a: float
) -> float:
    """The test controller's current command (clamped like the drive does)."""
    k = K_TEST
    i = (k[0] * theta + k[1] * phi + k[2] * dtheta + k[3] * dphi) / torque_per_amp_nm
    return max(-limit_a, min(limit_a, i))


def closed_loop_reference(
    p: ModelParams,
    initial: np.ndarray,
    n_periods: int,
    period_s: float,
    push: Callable[[int], tuple[float, float]],
    *,
    torque_per_amp_nm: float,
    limit_a: float,
    current_lag_s: float,
) -> np.ndarray:
    """Sampled-data closed loop on the scipy plant: rows = the 10 states at each SYNC."""
    y = np.array(initial, dtype=float)
    out = np.empty((n_periods + 1, 10))
    out[0] = y
    for k in range(n_periods):
        targets = tuple(
            feedback_current_a(*y[5 * a : 5 * a + 4], torque_per_amp_nm, limit_a) for a in (0, 1)
        )
        y = integrate_period(
            p,
            y,
            targets,
            push(k),
            period_s,
            torque_per_amp_nm=torque_per_amp_nm,
            current_lag_s=current_lag_s,
        )
        out[k + 1] = y
    return out
