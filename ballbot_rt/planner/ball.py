"""Ball trajectory from a body-angle trajectory: fixed-grid double quadrature of Eq. 8.

Given φ(t) the dynamic constraint (Eq. 8) is an explicit function of time,
θ̈(t) = F(φ, φ̇, φ̈), so

    θ̇(t1) = θ̇(t0) + ∫ θ̈ ds,        θ(t1) = θ(t0) + θ̇(t0)(t1 − t0) + ∫ (t1 − s) θ̈(s) ds

over [t0, t1]. Both integrals are taken with composite Gauss–Legendre rules on a fixed
grid (4 nodes per interval by default: exact for polynomials of degree 7 per interval).
No adaptive step control means the result is a smooth, deterministic function of the
trajectory parameters — which is what the optimiser's Newton iteration needs — and it
costs a few vectorised numpy operations instead of an ODE solve.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..model import ModelParams, ball_acceleration_array

TrajectoryFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]

GAUSS_ORDER = 4


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """Σ a·b without BLAS: einsum's own loop is single-threaded (no OpenBLAS thread
    start-up or spinning on a loaded machine) and sums in a fixed order (reproducible)."""
    return float(np.einsum("i,i->", a, b))


@dataclass(frozen=True)
class Quadrature:
    """Composite Gauss–Legendre rule on [0, 1] with ``n_intervals`` equal intervals.

    ``xi`` are the nodes, ``w`` their weights (Σw = 1), ``w_pos`` = w (1 − ξ): the kernel of
    the second integral. For a segment of duration T the nodes are at T·ξ.
    """

    n_intervals: int
    order: int = GAUSS_ORDER
    xi: np.ndarray = field(init=False, repr=False)
    w: np.ndarray = field(init=False, repr=False)
    w_pos: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        x, wt = np.polynomial.legendre.leggauss(self.order)
        x01, w01 = 0.5 * (x + 1.0), 0.5 * wt
        edges = np.arange(self.n_intervals, dtype=float)[:, None]
        xi = ((edges + x01[None, :]) / self.n_intervals).ravel()
        w = np.tile(w01 / self.n_intervals, self.n_intervals)
        object.__setattr__(self, "xi", xi)
        object.__setattr__(self, "w", w)
        object.__setattr__(self, "w_pos", w * (1.0 - xi))


def terminal_state(
    p: ModelParams,
    quad: Quadrature,
    t_f_s: float,
    ddtheta: np.ndarray,
    theta0_rad: float,
    dtheta0_radps: float,
) -> tuple[float, float]:
    """θ(t_f), θ̇(t_f) from θ̈ sampled at the quadrature nodes ``t_f_s · quad.xi``."""
    dtheta_f = dtheta0_radps + t_f_s * dot(quad.w, ddtheta)
    theta_f = theta0_rad + dtheta0_radps * t_f_s + t_f_s * t_f_s * dot(quad.w_pos, ddtheta)
    return theta_f, dtheta_f


def ball_on_grid(
    p: ModelParams,
    t_s: np.ndarray,
    trajectory: TrajectoryFn,
    theta0_rad: float,
    dtheta0_radps: float,
    order: int = GAUSS_ORDER,
) -> tuple[np.ndarray, np.ndarray]:
    """θ, θ̇ at the times ``t_s`` (increasing; ``t_s[0]`` is where θ0, θ̇0 hold).

    One Gauss–Legendre rule per grid interval; the values are accumulated interval by
    interval, so θ at the last grid point equals what :func:`terminal_state` gives on the
    same intervals (up to summation order).
    """
    t_s = np.asarray(t_s, dtype=float)
    x, wt = np.polynomial.legendre.leggauss(order)
    x01, w01 = 0.5 * (x + 1.0), 0.5 * wt
    h = np.diff(t_s)
    nodes = t_s[:-1, None] + h[:, None] * x01[None, :]
    phi, dphi, ddphi = trajectory(nodes.ravel())
    dd = ball_acceleration_array(p, phi, dphi, ddphi).reshape(nodes.shape)
    dv = h * np.einsum("ij,j->i", dd, w01)  # ∫ θ̈ over each interval
    dtheta = np.empty_like(t_s)
    dtheta[0] = dtheta0_radps
    dtheta[1:] = dtheta0_radps + np.cumsum(dv)
    # θ_{i+1} = θ_i + h θ̇_i + h² Σ_j w_j (1 − ξ_j) θ̈_ij
    dp = h * dtheta[:-1] + h * h * np.einsum("ij,j->i", dd, w01 * (1.0 - x01))
    theta = np.empty_like(t_s)
    theta[0] = theta0_rad
    theta[1:] = theta0_rad + np.cumsum(dp)
    return theta, dtheta
