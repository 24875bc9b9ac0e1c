"""The discrete closed loop of the control laws: numpy only, no scipy (docs/DESIGN.md §3.8).

The linearised plant per plane (``model.linearize``) discretised by zero-order hold at the
loop period, with the drive's first-order current lag and ``delay_cycles`` of pure delay,
and the cascade of ``laws.py`` as the discrete LTI system it implements. The config loader
checks a robot's gains against it (a config whose closed loop is unstable is refused);
:mod:`ballbot_rt.gains.design` builds margins and the LQR design on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model import ModelParams, linearize
from .laws import ControlParams

# State order of the physical plant (model.linearize) and of the controller's input y.
STATE_NAMES = ("theta", "phi", "dtheta", "dphi")


@dataclass(frozen=True)
class DiscretePlant:
    """x_{k+1} = A x_k + B u_k, y_k = C x_k with y = [θ, φ, θ̇, φ̇] and u the commanded τ.

    State: the four physical states, the drive's torque (if ``current_lag_s`` > 0), then the
    delay line (oldest command first). ``delay_s`` is the command delay [s]; the delay line
    holds ``delay_cycles`` = ⌈delay_s / T⌉ commands.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    dt_s: float
    delay_cycles: int
    current_lag_s: float
    delay_s: float = math.nan  # NaN only for a hand-built plant

    @property
    def n(self) -> int:
        """State dimension (rows of A)."""
        return self.A.shape[0]


def discrete_plant(
    model: ModelParams,
    rate_hz: float,
    *,
    delay_cycles: int = 1,
    delay_s: float | None = None,
    current_lag_s: float = 0.0,
    with_viscous: bool = True,
) -> DiscretePlant:
    """ZOH discretisation of ``model.linearize`` with a current lag and a command delay.

    The delay is ``delay_s`` [s] if given (any value ≥ 0), else ``delay_cycles`` periods.
    A delay D = (m − 1) T + d, d ∈ (0, T], m = ⌈D/T⌉: over [t_k, t_k + d) the command of
    cycle k − m still acts, from t_k + d on that of cycle k − m + 1, so (ZOH with input delay)

        x[k+1] = A_d x[k] + B1 u[k−m] + B0 u[k−m+1],
        B0 = ∫_0^{T−d} e^{As} ds B,   B1 = e^{A(T−d)} ∫_0^{d} e^{As} ds B.

    For a whole number of cycles (d = T) B0 = 0 and B1 = ∫_0^T e^{As} ds B exactly: the
    plain delay line of ``delay_cycles``.
    """
    dt = 1.0 / rate_hz
    if delay_s is None:
        if delay_cycles < 0:
            raise ValueError("delay_cycles must be ≥ 0")
        m, frac = delay_cycles, dt  # whole cycles: d = T exactly (B0 = 0, B1 = B_d)
        total_s = delay_cycles * dt
    else:
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f"delay_s must be finite and ≥ 0, got {delay_s!r}")
        # Within a ppb of a whole number of periods it *is* that number: d = T exactly.
        cycles = delay_s * rate_hz
        whole = round(cycles)
        if abs(cycles - whole) <= 1e-9 * max(1.0, cycles):
            m, frac = whole, dt
        else:
            m = math.ceil(cycles)
            frac = delay_s - (m - 1) * dt
        total_s = delay_s
    A, B = linearize(model, with_viscous=with_viscous)
    if current_lag_s > 0.0:
        # τ̇_act = (τ_cmd − τ_act)/T_lag: a first-order current loop.
        Ac = np.zeros((5, 5))
        Ac[:4, :4] = A
        Ac[:4, 4] = B[:, 0]
        Ac[4, 4] = -1.0 / current_lag_s
        Bc = np.zeros((5, 1))
        Bc[4, 0] = 1.0 / current_lag_s
    else:
        Ac, Bc = A, B
    nc = Ac.shape[0]
    Ad, Bd = _zoh(Ac, Bc, dt)
    n = nc + m
    Af = np.zeros((n, n))
    Bf = np.zeros((n, 1))
    Af[:nc, :nc] = Ad
    if m == 0:
        Bf[:nc] = Bd
    else:
        if frac == dt:
            B0 = np.zeros_like(Bd)
            B1 = Bd
        else:
            E_rest, B0 = _zoh(Ac, Bc, dt - frac)  # e^{A(T−d)}, ∫_0^{T−d} e^{As} ds B
            B1 = E_rest @ _zoh(Ac, Bc, frac)[1]
        Af[:nc, nc : nc + 1] = B1  # the oldest buffered command acts first
        if m == 1:
            Bf[:nc] = B0  # … then the new one, from t_k + d
        else:
            Af[:nc, nc + 1 : nc + 2] = B0
        for i in range(m - 1):  # shift the delay line
            Af[nc + i, nc + i + 1] = 1.0
        Bf[n - 1, 0] = 1.0  # the new command enters the newest slot
    C = np.zeros((4, n))
    C[:, :4] = np.eye(4)
    return DiscretePlant(Af, Bf, C, dt, m, current_lag_s, total_s)


def _zoh(Ac: np.ndarray, Bc: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A t}, ∫_0^t e^{As} ds B) by one exponential: expm([[A, B], [0, 0]] t)."""
    nc = Ac.shape[0]
    big = np.zeros((nc + 1, nc + 1))
    big[:nc, :nc] = Ac
    big[:nc, nc:] = Bc
    e = _expm(big * t_s)
    return e[:nc, :nc], e[:nc, nc:]


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential, numpy only: degree-18 Taylor polynomial with scaling and squaring.

    The ZOH matrix here is small (≤ 6×6) with ‖M‖₁ of a few units; scaled to ‖M‖₁ ≤ ½ the
    truncation error is < 0.5¹⁹/19! ≈ 2e-23, so the result matches scipy's Padé ``expm`` to
    round-off (tests/control/test_design.py). numpy only: the config loader checks the
    closed loop with it, and the runtime does not import scipy.
    """
    norm = float(np.linalg.norm(m, 1))
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    a = m / 2.0**squarings
    term = np.eye(m.shape[0])
    out = term.copy()
    for k in range(1, 19):
        term = term @ a / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


# --- discrete controller (the cascade, linearised) -------------------------------------


@dataclass(frozen=True)
class DiscreteController:
    """c_{k+1} = A c_k + B y_k,  τ_k = C c_k + D y_k,  y = [θ, φ, θ̇, φ̇] (deviations)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_names: tuple[str, ...]


def _filter_alpha(f_hz: float, dt: float) -> float:
    return 1.0 - math.exp(-2.0 * math.pi * f_hz * dt) if f_hz > 0.0 else 1.0


def cascade_controller(params: ControlParams) -> DiscreteController:
    """The cascade of ``laws.PlaneController`` linearised about upright, as an LTI system.

    Mirrors ``pid.Pid`` step by step (regulation, so θ_p = φ_p = 0 and both derivative modes
    coincide): post-update filtered rates D = (1 − a) F + a d, post-update integrators
    I' = I + ki T e; the next state takes the post-update values.
    """
    dt = params.dt_s
    l_m = params.l_com_m
    bt, bb = params.tracking, params.balance
    a_t = _filter_alpha(bt.derivative_filter_hz, dt)
    a_b = _filter_alpha(bb.derivative_filter_hz, dt)
    names: list[str] = []
    if bt.ki != 0.0:
        names.append("I_tracking")
    if a_t < 1.0 and bt.kd != 0.0:
        names.append("F_tracking")
    if bb.ki != 0.0:
        names.append("I_balance")
    if a_b < 1.0 and bb.kd != 0.0:
        names.append("F_balance")
    nc = len(names)
    idx = {name: i for i, name in enumerate(names)}

    # Every quantity is a row vector over [c (nc), y (4)].
    def unit_c(name: str) -> np.ndarray:
        v = np.zeros(nc + 4)
        v[idx[name]] = 1.0
        return v

    def unit_y(i: int) -> np.ndarray:
        v = np.zeros(nc + 4)
        v[nc + i] = 1.0
        return v

    theta, phi, dtheta, dphi = (unit_y(i) for i in range(4))
    e_t = -theta  # θ_p − θ
    d_t = -dtheta  # θ̇_p − θ̇ (or −θ̇)
    D_t = (1.0 - a_t) * unit_c("F_tracking") + a_t * d_t if "F_tracking" in idx else d_t
    I_t = unit_c("I_tracking") + bt.ki * dt * e_t if "I_tracking" in idx else np.zeros(nc + 4)
    phi_c = bt.kp * e_t + I_t + bt.kd * D_t
    e_b = l_m * (phi_c - phi)  # ℓ sin φ_d − ℓ sin φ, linearised
    d_b = -l_m * dphi  # the inner derivative signal (φ̇_c deliberately excluded)
    D_b = (1.0 - a_b) * unit_c("F_balance") + a_b * d_b if "F_balance" in idx else d_b
    I_b = unit_c("I_balance") + bb.ki * dt * e_b if "I_balance" in idx else np.zeros(nc + 4)
    tau = -(bb.kp * e_b + I_b + bb.kd * D_b)

    next_rows = {"I_tracking": I_t, "F_tracking": D_t, "I_balance": I_b, "F_balance": D_b}
    rows = np.array([next_rows[name] for name in names]).reshape(nc, nc + 4)
    return DiscreteController(
        A=rows[:, :nc],
        B=rows[:, nc:],
        C=tau[:nc].reshape(1, nc),
        D=tau[nc:].reshape(1, 4),
        state_names=tuple(names),
    )


# --- closed loop -----------------------------------------------------------------------


def closed_loop_matrix(
    plant: DiscretePlant, ctrl: DiscreteController, input_gain: complex = 1.0
) -> np.ndarray:
    """Closed-loop transition matrix with a (possibly complex) gain at the plant input."""
    Ap, Bp, Cp = plant.A, plant.B, plant.C
    g = input_gain
    top = np.hstack([Ap + g * Bp @ ctrl.D @ Cp, g * Bp @ ctrl.C])
    bottom = np.hstack([ctrl.B @ Cp, ctrl.A])
    return np.vstack([top, bottom])


def closed_loop_eigenvalues(
    plant: DiscretePlant, ctrl: DiscreteController, input_gain: complex = 1.0
) -> np.ndarray:
    """Eigenvalues of closed_loop_matrix (stable: all |λ| < 1)."""
    return np.linalg.eigvals(closed_loop_matrix(plant, ctrl, input_gain))


def spectral_radius(
    plant: DiscretePlant, ctrl: DiscreteController, input_gain: complex = 1.0
) -> float:
    """max |z| of the closed-loop eigenvalues (< 1: asymptotically stable)."""
    return float(np.max(np.abs(closed_loop_eigenvalues(plant, ctrl, input_gain))))
