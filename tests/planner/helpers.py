"""Independent references for the planner tests (scipy, not the planner's quadrature)."""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from ballbot_rt.model import ModelParams, ball_acceleration
from ballbot_rt.planner.trajectory import Eq12


def reference_ball(
    p: ModelParams, trajectory, t_f_s: float, theta0: float, dtheta0: float, t_eval=None
) -> np.ndarray:
    """θ, θ̇ of Eq. 8 from a tight adaptive DOP853 solve (rows: θ, θ̇)."""

    def rhs(t: float, y: np.ndarray) -> list[float]:
        phi, dphi, ddphi = trajectory(t)
        return [y[1], ball_acceleration(p, float(phi), float(dphi), float(ddphi))]

    sol = solve_ivp(
        rhs,
        (0.0, t_f_s),
        [theta0, dtheta0],
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        max_step=t_f_s / 200.0,
        t_eval=t_eval,
    )
    assert sol.success
    return sol.y


def segments_of(plan) -> list[tuple[float, tuple[Eq12, Eq12]]]:
    """Rebuild the Eq. 12 trajectories from a plan's metadata."""
    out = []
    for seg in plan.meta["planner"]["parameters"]["segments"]:
        planes = tuple(
            Eq12(
                seg["t_f_s"], pl["a1_rad"], pl["a2_rad"], pl["phi0_rad"], pl["dphi0_radps"],
                pl["phif_rad"], pl["dphif_radps"], pl["k"],
            )
            for pl in seg["planes"]
        )  # fmt: skip
        out.append((seg["t_f_s"], planes))
    return out


def reference_plan_ball(plan, p: ModelParams) -> np.ndarray:
    """θ (N, 2) at the plan rows by integrating every segment with DOP853, chaining θ, θ̇."""
    theta = np.empty_like(plan.theta)
    state = [[0.0, 0.0], [0.0, 0.0]]
    row = 0
    for T, planes in segments_of(plan):
        n = round(T * plan.rate_hz)
        t_local = plan.t[row : row + n + 1] - plan.t[row]
        t_local[-1] = T
        for i, tr in enumerate(planes):
            y = reference_ball(p, tr.evaluate, T, *state[i], t_eval=t_local)
            theta[row : row + n + 1, i] = y[0]
            state[i] = [float(y[0, -1]), float(y[1, -1])]
        row += n
    assert math.isclose(plan.t[-1], plan.t[row])
    return theta
