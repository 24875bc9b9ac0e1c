"""Nonlinear closed-loop checks of the control law, independent of the simulator package.

Used by ``tools/design_gains.py --check`` and ``tests/control``: the planar nonlinear
model (``model.accelerations``, Eq. 1) integrated with fixed-step RK4, Coulomb friction
smoothed as D_c tanh(θ̇/ε) plus viscous friction, a zero-order-hold current with a
``delay_cycles`` command delay (the current computed from the samples of cycle k is applied
from cycle k + 1), an optional first-order current lag, under :class:`laws.PlaneController`.

:func:`sech_reference` builds a plan without the planner package (on purpose, so the gain
design does not depend on it): φ_p from the sech formula (Eq. 9) with analytic
derivatives, θ_p by integrating the dynamic constraint (Eq. 8) with ``solve_ivp``, τ_ff
from Eq. 14. After t_f the plan holds θ_p(t_f) with φ_p = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from ..control.laws import ControlParams, PlaneController
from ..model import ModelParams, accelerations, ball_acceleration, feedforward_torque

# Paper §V, 1 m experiment (docs/DESIGN.md §2.8): amplitudes in degrees, t_f in seconds.
PAPER_PHI_A1_DEG = 0.4062
PAPER_PHI_A2_DEG = -0.4087
PAPER_T_F_S = 19.54


@dataclass(frozen=True)
class PlaneReference:
    """A per-plane plan sampled at the control rate (one row per cycle from t = 0)."""

    rate_hz: float
    t_s: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    ddphi: np.ndarray
    theta: np.ndarray
    dtheta: np.ndarray
    tau_ff: np.ndarray

    def position_m(self, model: ModelParams) -> np.ndarray:
        """Planned floor position per row, r (θ + φ) [m]."""
        return model.r_ball_m * (self.theta + self.phi)


def sech_phi(
    t: np.ndarray, a1: float, a2: float, t0: float, t_f: float, k: float = 9.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 9 and its first two time derivatives (analytic)."""
    t_m = 0.5 * (t0 + t_f)
    phi = np.zeros_like(t)
    dphi = np.zeros_like(t)
    ddphi = np.zeros_like(t)
    for amp, centre_num, width in ((a1, t0 + t_m, t_m - t0), (a2, t_m + t_f, t_f - t_m)):
        u = k * (2.0 * t - centre_num) / width
        du = 2.0 * k / width
        sech = 1.0 / np.cosh(u)
        tanh = np.tanh(u)
        phi += amp * sech
        dphi += -amp * sech * tanh * du
        ddphi += amp * sech * (tanh * tanh - sech * sech) * du * du
    return phi, dphi, ddphi


def sech_reference(
    model: ModelParams,
    rate_hz: float,
    a1_rad: float = math.radians(PAPER_PHI_A1_DEG),
    a2_rad: float = math.radians(PAPER_PHI_A2_DEG),
    t_f_s: float = PAPER_T_F_S,
    *,
    t0_s: float = 0.0,
    k: float = 9.0,
    t_end_s: float | None = None,
) -> PlaneReference:
    """The Eq. 9 plan with θ_p from Eq. 8 (``solve_ivp``, tight tolerances) and τ_ff (Eq. 14)."""
    t_end = t_f_s if t_end_s is None else max(t_end_s, t_f_s)
    n = round(t_end * rate_hz) + 1
    t = np.arange(n) / rate_hz
    moving = t <= t_f_s
    tm = t[moving]

    def rhs(tt: float, y: np.ndarray) -> list[float]:
        ph, dph, ddph = sech_phi(np.array([tt]), a1_rad, a2_rad, t0_s, t_f_s, k)
        return [y[1], ball_acceleration(model, float(ph[0]), float(dph[0]), float(ddph[0]))]

    sol = solve_ivp(
        rhs, (0.0, float(tm[-1])), [0.0, 0.0], t_eval=tm, rtol=1e-10, atol=1e-12, method="DOP853"
    )
    if not sol.success:  # pragma: no cover - smooth right-hand side
        raise RuntimeError(f"Eq. 8 integration failed: {sol.message}")
    phi = np.zeros(n)
    dphi = np.zeros(n)
    ddphi = np.zeros(n)
    theta = np.full(n, sol.y[0, -1])
    dtheta = np.zeros(n)
    phi[moving], dphi[moving], ddphi[moving] = sech_phi(tm, a1_rad, a2_rad, t0_s, t_f_s, k)
    theta[moving] = sol.y[0]
    dtheta[moving] = sol.y[1]
    ddtheta = np.zeros(n)
    ddtheta[moving] = [
        ball_acceleration(model, p, dp, ddp)
        for p, dp, ddp in zip(phi[moving], dphi[moving], ddphi[moving], strict=True)
    ]
    tau = np.asarray(feedforward_torque(model, phi, dphi, ddphi, ddtheta, dtheta), dtype=float)
    tau[~moving] = 0.0
    return PlaneReference(rate_hz, t, phi, dphi, ddphi, theta, dtheta, tau)


@dataclass(frozen=True)
class PlaneRun:
    """Samples of a closed-loop run, one row per control cycle (state at the sample)."""

    t_s: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    theta: np.ndarray
    dtheta: np.ndarray
    current_a: np.ndarray  # command computed at the cycle
    phi_c: np.ndarray
    pos_m: np.ndarray
    pos_ref_m: np.ndarray

    @property
    def peak_current_a(self) -> float:
        """Peak |current command| along the run [A]."""
        return float(np.max(np.abs(self.current_a)))

    @property
    def tracking_error_m(self) -> np.ndarray:
        """Position minus planned position per row [m]."""
        return self.pos_m - self.pos_ref_m


def auto_substeps(model: ModelParams, rate_hz: float, coulomb_smoothing_radps: float) -> int:
    """RK4 sub-steps that keep the stiff smoothed-Coulomb term stable (|h λ| ≤ 1.5)."""
    _, b_theta = _input_gain(model)
    lam = b_theta * model.d_coulomb_nm / coulomb_smoothing_radps  # ∂θ̈/∂θ̇ of the tanh term
    return max(2, math.ceil(lam / rate_hz / 1.5))


def _input_gain(model: ModelParams) -> tuple[float, float]:
    """(∂φ̈/∂τ, ∂θ̈/∂τ) upright."""
    dd_theta, dd_phi = accelerations(model, 0.0, 0.0, 0.0, 1.0, 0.0)
    return dd_phi, dd_theta


def simulate_plane(
    model: ModelParams,
    params: ControlParams,
    duration_s: float,
    *,
    phi0_rad: float = 0.0,
    reference: PlaneReference | None = None,
    delay_cycles: int = 1,
    current_lag_s: float = 0.0,
    friction: bool = True,
    coulomb_smoothing_radps: float = 1e-3,
    substeps: int | None = None,
    imu_noise_rad: float = 0.0,
    rate_noise_radps: float = 0.0,
    seed: int = 0,
) -> PlaneRun:
    """Run ``PlaneController`` on the nonlinear planar plant (module docstring).

    ``model`` is the *plant* (pass ``model.scaled(...)`` for a mismatched robot; the
    controller's gains come from ``params`` alone). Raises RuntimeError if the body falls
    past 30°.
    """
    rate = params.rate_hz
    dt = 1.0 / rate
    n = round(duration_s * rate)
    if substeps is None:
        substeps = auto_substeps(model, rate, coulomb_smoothing_radps)
    h = dt / substeps
    dc = model.d_coulomb_nm if friction else 0.0
    dv = model.d_viscous_nms if friction else 0.0
    inv_eps = 1.0 / coulomb_smoothing_radps
    kt = params.torque_per_amp_nm
    lag = current_lag_s
    rng = np.random.default_rng(seed)
    noise_phi = rng.normal(0.0, imu_noise_rad, n) if imu_noise_rad > 0 else np.zeros(n)
    noise_dphi = rng.normal(0.0, rate_noise_radps, n) if rate_noise_radps > 0 else np.zeros(n)

    def deriv(
        phi: float, dtheta: float, dphi: float, tau_act: float, tau_cmd: float
    ) -> tuple[float, float, float, float, float]:
        fr = dc * math.tanh(dtheta * inv_eps) + dv * dtheta
        ddth, ddph = accelerations(model, phi, dtheta, dphi, tau_act, fr)
        dtau = (tau_cmd - tau_act) / lag if lag > 0.0 else 0.0
        return dtheta, dphi, ddth, ddph, dtau

    ctrl = PlaneController(params)
    th, ph, dth, dph = 0.0, phi0_rad, 0.0, 0.0
    tau_act = 0.0
    pending = [0.0] * delay_cycles  # commands computed but not yet applied (oldest first)
    out = {key: np.empty(n) for key in ("phi", "dphi", "theta", "dtheta", "cur", "phic", "pref")}
    ref = reference
    n_ref = 0 if ref is None else len(ref.t_s)
    for k in range(n):
        if ref is not None:
            j = k if k < n_ref else n_ref - 1
            php, dphp, thp, dthp, tff = (
                float(ref.phi[j]),
                float(ref.dphi[j]),
                float(ref.theta[j]),
                float(ref.dtheta[j]),
                float(ref.tau_ff[j]),
            )
        else:
            php = dphp = thp = dthp = tff = 0.0
        cur = ctrl.update(
            ph + noise_phi[k], dph + noise_dphi[k], th, dth, php, dphp, thp, dthp, tff
        )
        out["phi"][k], out["dphi"][k], out["theta"][k], out["dtheta"][k] = ph, dph, th, dth
        out["cur"][k], out["phic"][k] = cur, ctrl.phi_c
        out["pref"][k] = model.r_ball_m * (thp + php)
        if delay_cycles:
            pending.append(cur)
            applied = pending.pop(0)
        else:
            applied = cur
        tau_cmd = applied * kt
        if lag <= 0.0:
            tau_act = tau_cmd
        for _ in range(substeps):  # classic RK4 on (θ, φ, θ̇, φ̇, τ_act)
            k1 = deriv(ph, dth, dph, tau_act, tau_cmd)
            k2 = deriv(
                ph + 0.5 * h * k1[1], dth + 0.5 * h * k1[2], dph + 0.5 * h * k1[3],
                tau_act + 0.5 * h * k1[4], tau_cmd,
            )  # fmt: skip
            k3 = deriv(
                ph + 0.5 * h * k2[1], dth + 0.5 * h * k2[2], dph + 0.5 * h * k2[3],
                tau_act + 0.5 * h * k2[4], tau_cmd,
            )  # fmt: skip
            k4 = deriv(
                ph + h * k3[1], dth + h * k3[2], dph + h * k3[3], tau_act + h * k3[4], tau_cmd
            )
            s6 = h / 6.0
            th += s6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
            ph += s6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
            dth += s6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
            dph += s6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
            tau_act += s6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
        if not abs(ph) < math.radians(30.0):
            raise RuntimeError(f"the body fell (|φ| ≥ 30°) at t = {(k + 1) * dt:.3f} s")
    t = np.arange(n) * dt
    pos = model.r_ball_m * (out["theta"] + out["phi"])
    return PlaneRun(
        t, out["phi"], out["dphi"], out["theta"], out["dtheta"], out["cur"], out["phic"], pos,
        out["pref"],
    )  # fmt: skip
