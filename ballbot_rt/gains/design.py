"""Gain design and verification of the control cascade on the discrete closed loop.

docs/DESIGN.md §3.8: gains are justified by the *discrete-time* closed loop at the loop rate with
its one-cycle delay, not only by trial. This module builds that loop from
``model.linearize`` (per plane, about upright rest) and the cascade of ``laws.py``:

* :func:`discrete_plant` — ZOH discretisation at the loop period, an optional first-order
  current lag of the drive, and ``delay_cycles`` of pure delay: the current computed from
  the samples of cycle k is applied from cycle k+1 on (one state per delayed cycle).
* :func:`cascade_controller` — the cascade linearised about upright as a discrete LTI system
  y = [θ, φ, θ̇, φ̇] → τ, *exactly* as ``pid.Pid`` implements it (backward-Euler
  integrators, optional derivative filters; rates are measured, not differentiated).
* :func:`closed_loop_eigenvalues`, :func:`loop_transfer`, :func:`loop_margins`,
  :func:`stable_gain_interval` — stability and margins of the loop broken at the plant
  input.
* :func:`design_lqr` — LQR on the discretised, delay-augmented model, then restricted to
  the structure the cascade can realise, and :func:`cascade_from_state_feedback` — the exact
  map onto the PID gains.

Margins of an open-loop unstable loop
-------------------------------------
L(z) = −K(z) P(z) is the loop transfer at the plant input (K the controller, P the plant
including the delay); the closed loop is the set of roots of 1 + g·L(z) = 0 for the
nominal gain g = 1. The upright robot has one open-loop pole outside the unit circle
(z = e^{λT}, λ ≈ 2.9 1/s), so by the Nyquist criterion the plot of L(e^{jωT}) must encircle
−1 once counter-clockwise: *lowering* the loop gain destabilises it as surely as raising
it. There is a lower and an upper gain margin. Their exact values follow without counting
encirclements: a closed-loop eigenvalue can only cross the unit circle at z = e^{jωT} where
1 + g L = 0, i.e. for a real gain g = −1/L(e^{jωT}) at a frequency where L is real and
negative (a phase crossover, including ω = π/T). The stable interval of g around 1 is
bounded by the nearest such critical gains below and above 1 — provided g = 1 is stable,
which the eigenvalues decide (and which :func:`stable_gain_interval` cross-checks by
bisection on the spectral radius). Likewise the phase margin is the smallest phase
rotation e^{±jψ} that moves a gain crossover (|L| = 1) onto −1, and the delay margin the
smallest extra delay ψ/ω_c doing so.

The *disk margin* (Seiler, Packard & Gahinet, 2020, balanced σ = 0) is reported too: the
largest α such that the loop stays stable for every simultaneous gain-and-phase
perturbation f = (1 + δ/2)/(1 − δ/2), |δ| < α, at the plant input; α = 1/max_ω |S − ½|,
S = 1/(1 + L). It implies the gain margins [(1 − α/2)/(1 + α/2), (1 + α/2)/(1 − α/2)] and the
phase margin 2·atan(α/2) *simultaneously* — a stricter statement than the classical ones.
The frequency-domain quantities are computed on a log grid from 1e-3 rad/s to π/T with
crossings refined by root finding; the grid maximum for the disk margin is refined likewise.

How the committed gains were chosen
-----------------------------------
``tools/design_gains.py`` reproduces them (``--write`` puts them in the YAML):

1. Plant: ``model.linearize`` (Table I), ZOH at 500 Hz, the drive's 0.5 ms current lag and
   the one-cycle command delay as states. Integral action on the ball angle: Coulomb
   friction (4.39 N·m on the ball–body joint, ≈ 0.72° of gravity torque m g ℓ) is a constant
   disturbance while the ball rolls and an IMU bias needs a φ_c offset; with proportional
   feedback alone both leave a position error (D_c/k_θ ≈ 3 cm here).
2. Discrete LQR with Bryson sizes :data:`COMMITTED_WEIGHTS` (position 3 mm, tilt 5°, speed
   0.2 m/s, tilt rate 20°/s, ∫position 4 mm·s, torque 0.25 N·m). The full LQR gain also
   feeds back the delayed command and the drive's torque state, which a PID cascade
   cannot; the gain is re-optimised over the five cascade gains for the same cost, summed
   over the nominal plant and the four ±20 % mass/inertia corners (static-output-feedback
   LQR with exact gradient, Levine & Athans 1970). The corners matter: the cascade needs
   m₁₂ k_φ̇ > m₂₂ k_θ̇ and m₁₂ k_φ > α m g ℓ + m₂₂ k_θ (Routh, with m₁₂ = α + β,
   m₂₂ = α + γ + 2β, m₂₂/m₁₂ ≈ 16 nominal but 20 at mass −20 %, inertia +20 %), which the
   nominal LQR gains violated at that corner.
3. The torque size sets k_φ, and k_φ alone sets the current the instant the controller
   takes over a tilted robot (k_φ φ₀): 2° → 12.7 A peak, 80 % of the 16 A the controller
   may use (current_headroom · 20 A), 64 % of the drive's 20 A. Higher gains track better
   but saturate the current for a 2° start (the lead's placeholders asked for 18.4 A), and
   a saturated balancing loop is how balancing robots fall. Position 3 mm rather than
   4 mm (11.6 A) was taken for the runtime's 1 m diagonal plan (1.1° tilt, t_f 11.9 s):
   max tracking error 1.9 cm instead of 2.5 cm of the 3 cm allowed.
4. Checked (tests/control): stable at 500 Hz and 1 kHz with the one-cycle delay (and with
   0 or 2 cycles), gain margins −11.6 dB / +26.8 dB, phase margin 75°, disk margin ±60°,
   stable on the whole ±20 % mass/inertia grid; nonlinear: 2° recovery, 60 s balance and
   the paper's 1 m plan with Coulomb friction (and the friction compensation of laws.py,
   without which the ball hunts in stick–slip cycles of 2–3 cm at these gains).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..config import PidGains
from ..control.discrete import (
    DiscreteController,
    DiscretePlant,
    cascade_controller,
    closed_loop_eigenvalues,
    closed_loop_matrix,
    discrete_plant,
    spectral_radius,
)
from ..control.laws import ControlParams
from ..model import ModelParams

# --- state feedback <-> cascade ---------------------------------------------------------


@dataclass(frozen=True)
class StateFeedback:
    """τ = k_theta θ + k_phi φ + k_dtheta θ̇ + k_dphi φ̇ + k_int w (about upright rest).

    Units N·m per rad, rad, rad/s, rad/s, rad·s. ``w_k = T Σ_{i≤k} θ_i`` is the integral of
    the ball angle *including* the current sample (the PID's backward-Euler integrator). In
    tracking the same gains act on the deviations from the plan (θ − θ_p, …).
    """

    k_theta: float
    k_phi: float
    k_dtheta: float
    k_dphi: float
    k_int: float = 0.0

    def as_array(self) -> np.ndarray:
        """[k_theta, k_phi, k_dtheta, k_dphi, k_int] (units as in the class docstring)."""
        return np.array([self.k_theta, self.k_phi, self.k_dtheta, self.k_dphi, self.k_int])


def cascade_from_state_feedback(
    sf: StateFeedback,
    l_com_m: float,
    balance: PidGains | None = None,
    tracking: PidGains | None = None,
) -> tuple[PidGains, PidGains]:
    """The PID cascade gains that realise ``sf`` exactly (module ``laws`` docstring).

    Linearised, e = ℓ sin φ_d − ℓ sin φ ≈ ℓ (φ_c − φ) and τ = −(kp_b e + kd_b ė_m), with
    φ_c = kp_t (−θ) + kd_t (−θ̇) + ki_t (−w):
    τ = ℓ kp_b φ + ℓ kd_b φ̇ + ℓ kp_b (kp_t θ + kd_t θ̇ + ki_t w). Hence
    kp_b = k_φ/ℓ, kd_b = k_φ̇/ℓ, kp_t = k_θ/k_φ, kd_t = k_θ̇/k_φ, ki_t = k_int/k_φ.
    The remaining fields (limits, filters, derivative mode) come from the templates; the
    inner integrator must be off (it has no counterpart in the state feedback).
    """
    if not sf.k_phi > 0.0:
        raise ValueError(f"k_phi must be > 0 for a cascade realisation, got {sf.k_phi!r}")
    balance = balance if balance is not None else PidGains(kp=0.0)
    tracking = tracking if tracking is not None else PidGains(kp=0.0)
    inner = dataclasses.replace(balance, kp=sf.k_phi / l_com_m, ki=0.0, kd=sf.k_dphi / l_com_m)
    outer = dataclasses.replace(
        tracking,
        kp=sf.k_theta / sf.k_phi,
        ki=sf.k_int / sf.k_phi,
        kd=sf.k_dtheta / sf.k_phi,
    )
    return inner, outer


def state_feedback_from_cascade(
    balance: PidGains, tracking: PidGains, l_com_m: float
) -> StateFeedback:
    """The inverse map (requires no inner integrator)."""
    if balance.ki != 0.0:
        raise ValueError("an inner integrator has no state-feedback equivalent")
    k_phi = l_com_m * balance.kp
    return StateFeedback(
        k_theta=k_phi * tracking.kp,
        k_phi=k_phi,
        k_dtheta=k_phi * tracking.kd,
        k_dphi=l_com_m * balance.kd,
        k_int=k_phi * tracking.ki,
    )


# --- discrete plant --------------------------------------------------------------------


def loop_transfer(
    plant: DiscretePlant, ctrl: DiscreteController, omega_radps: np.ndarray | float
) -> np.ndarray:
    """L(e^{jωT}) = −K(z) P(z), the loop broken at the plant input (negative-feedback form)."""
    w = np.atleast_1d(np.asarray(omega_radps, dtype=float))
    z = np.exp(1j * w * plant.dt_s)
    n_p, n_c = plant.n, ctrl.A.shape[0]
    eye_p, eye_c = np.eye(n_p), np.eye(n_c)
    out = np.empty(w.shape, dtype=complex)
    for i, zi in enumerate(z):
        p = plant.C @ np.linalg.solve(zi * eye_p - plant.A, plant.B)  # 4×1
        k = ctrl.D + (ctrl.C @ np.linalg.solve(zi * eye_c - ctrl.A, ctrl.B) if n_c else 0.0)
        out[i] = -(k @ p)[0, 0]
    return out


@dataclass(frozen=True)
class Margins:
    """Stability margins of the loop broken at the plant input (module docstring)."""

    stable: bool
    spectral_radius: float
    open_loop_unstable_poles: int  # poles of L outside the unit circle
    gain_margin_low: float  # factor < 1 (0 if none): instability when the gain drops below
    gain_margin_high: float  # factor > 1 (inf if none)
    phase_margin_deg: float
    gain_crossovers_radps: tuple[float, ...]
    phase_crossovers_radps: tuple[float, ...]
    delay_margin_s: float
    disk_alpha: float
    disk_gain_low: float
    disk_gain_high: float
    disk_phase_margin_deg: float

    @property
    def gain_margin_low_db(self) -> float:
        """Lower gain margin [dB] (−inf if there is none)."""
        return 20.0 * math.log10(self.gain_margin_low) if self.gain_margin_low > 0 else -math.inf

    @property
    def gain_margin_high_db(self) -> float:
        """Upper gain margin [dB] (inf if there is none)."""
        return 20.0 * math.log10(self.gain_margin_high)

    def as_dict(self) -> dict[str, object]:
        """The fields as a dict, plus both gain margins in dB."""
        d = dataclasses.asdict(self)
        d["gain_margin_low_db"] = self.gain_margin_low_db
        d["gain_margin_high_db"] = self.gain_margin_high_db
        return d


def _dc_gain(plant: DiscretePlant, ctrl: DiscreteController) -> float | None:
    """L(1), or None when the loop has a pole at z = 1 (integrator) or close to it."""
    try:
        with np.errstate(all="ignore"):
            cond = max(
                np.linalg.cond(np.eye(plant.n) - plant.A),
                np.linalg.cond(np.eye(ctrl.A.shape[0]) - ctrl.A) if ctrl.A.size else 1.0,
            )
            if not cond < 1e12:
                return None
            value = loop_transfer(plant, ctrl, 0.0)[0]
    except np.linalg.LinAlgError:
        return None
    return float(value.real) if np.isfinite(value) else None


def _refine(f, a: float, b: float) -> float:
    import scipy.optimize as sopt  # design-time only: the runtime never needs scipy

    return float(sopt.brentq(f, a, b, xtol=1e-12, rtol=1e-12, maxiter=200))


def loop_margins(plant: DiscretePlant, ctrl: DiscreteController, *, n_grid: int = 4000) -> Margins:
    """Gain (lower and upper), phase, delay and disk margins at the plant input."""
    import scipy.optimize as sopt  # design-time only

    dt = plant.dt_s
    w_nyq = math.pi / dt
    w = np.concatenate([np.logspace(-3.0, math.log10(w_nyq), n_grid)[:-1], [w_nyq]])
    L = loop_transfer(plant, ctrl, w)
    rho = spectral_radius(plant, ctrl)
    ol = np.concatenate([np.linalg.eigvals(plant.A), np.linalg.eigvals(ctrl.A)])
    n_unstable = int(np.sum(np.abs(ol) > 1.0 + 1e-9))

    def im_l(x: float) -> float:
        return float(loop_transfer(plant, ctrl, x)[0].imag)

    def logmag_l(x: float) -> float:
        return float(np.log(np.abs(loop_transfer(plant, ctrl, x)[0])))

    # Phase crossovers: L real and negative → critical real gain −1/L.
    crit: list[float] = []
    phase_x: list[float] = []
    im = L.imag
    for i in np.nonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0)[0]:
        wc = _refine(im_l, w[i], w[i + 1])
        lc = loop_transfer(plant, ctrl, wc)[0]
        if lc.real < 0.0:
            phase_x.append(wc)
            crit.append(-1.0 / lc.real)
    if L[-1].real < 0.0:  # ω = π/T: z = −1, L is real there
        phase_x.append(w_nyq)
        crit.append(-1.0 / L[-1].real)
    # ω = 0: z = 1, L is real there too unless the loop has a pole at z = 1 (an integrator:
    # then L → ∞ and the critical gain is 0, which the lower bound 0 already covers).
    l_dc = _dc_gain(plant, ctrl)
    if l_dc is not None and l_dc < 0.0:
        phase_x.append(0.0)
        crit.append(-1.0 / l_dc)
    below = [k for k in crit if k < 1.0]
    above = [k for k in crit if k > 1.0]
    gm_low = max(below) if below else 0.0
    gm_high = min(above) if above else math.inf

    # Gain crossovers: |L| = 1.
    lm = np.log(np.abs(L))
    gain_x: list[float] = []
    pm = math.inf
    dm = math.inf
    for i in np.nonzero(np.sign(lm[:-1]) * np.sign(lm[1:]) < 0)[0]:
        wc = _refine(logmag_l, w[i], w[i + 1])
        gain_x.append(wc)
        ang = float(np.angle(loop_transfer(plant, ctrl, wc)[0]))
        lag = (ang + math.pi) % (2.0 * math.pi)  # phase lag that moves L onto −1
        pm = min(pm, lag, 2.0 * math.pi - lag)
        dm = min(dm, lag / wc)

    # Disk margin (σ = 0): α = 1 / max |S − ½|.
    s_half = np.abs(1.0 / (1.0 + L) - 0.5)
    i_max = int(np.argmax(s_half))
    lo_i, hi_i = max(i_max - 1, 0), min(i_max + 1, len(w) - 1)
    res = sopt.minimize_scalar(
        lambda x: -abs(1.0 / (1.0 + loop_transfer(plant, ctrl, x)[0]) - 0.5),
        bounds=(w[lo_i], w[hi_i]),
        method="bounded",
        options={"xatol": 1e-10},
    )
    peak = max(float(s_half[i_max]), -float(res.fun))
    alpha = 1.0 / peak
    if alpha < 2.0:
        d_low = (1.0 - alpha / 2.0) / (1.0 + alpha / 2.0)
        d_high = (1.0 + alpha / 2.0) / (1.0 - alpha / 2.0)
    else:
        d_low, d_high = 0.0, math.inf
    return Margins(
        stable=rho < 1.0,
        spectral_radius=rho,
        open_loop_unstable_poles=n_unstable,
        gain_margin_low=gm_low,
        gain_margin_high=gm_high,
        phase_margin_deg=math.degrees(pm),
        gain_crossovers_radps=tuple(gain_x),
        phase_crossovers_radps=tuple(phase_x),
        delay_margin_s=dm,
        disk_alpha=alpha,
        disk_gain_low=d_low,
        disk_gain_high=d_high,
        disk_phase_margin_deg=math.degrees(2.0 * math.atan(alpha / 2.0)),
    )


def stable_gain_interval(
    plant: DiscretePlant,
    ctrl: DiscreteController,
    *,
    k_min: float = 1e-3,
    k_max: float = 1e3,
    n_scan: int = 400,
) -> tuple[float, float]:
    """The interval of real input gains around 1 with a stable closed loop, by eigenvalues.

    Independent of the frequency response: scans log-spaced gains outwards from 1 and
    bisects the first loss of stability on each side. Returns (k_min or the lower edge,
    upper edge or inf). Raises ValueError when the nominal loop is unstable.
    """
    if spectral_radius(plant, ctrl, 1.0) >= 1.0:
        raise ValueError("the nominal closed loop is unstable")

    def stable(k: float) -> bool:
        return spectral_radius(plant, ctrl, k) < 1.0

    def edge(k_far: float) -> float:
        ks = np.logspace(0.0, math.log10(k_far), n_scan)
        prev = 1.0
        for k in ks[1:]:
            if not stable(float(k)):
                a, b = prev, float(k)
                for _ in range(60):
                    m = math.sqrt(a * b)
                    a, b = (m, b) if stable(m) else (a, m)
                return math.sqrt(a * b)
            prev = float(k)
        return math.nan

    lo = edge(k_min)
    hi = edge(k_max)
    return (0.0 if math.isnan(lo) else lo, math.inf if math.isnan(hi) else hi)


def linear_initial_response(
    plant: DiscretePlant,
    ctrl: DiscreteController,
    x0: np.ndarray,
    n_steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop linear response from the physical state ``x0`` = [θ, φ, θ̇, φ̇].

    Returns (physical states (n_steps, 4), commanded torque (n_steps,)).
    """
    Acl = closed_loop_matrix(plant, ctrl)
    xi = np.zeros(Acl.shape[0])
    xi[:4] = x0
    xs = np.empty((n_steps, 4))
    taus = np.empty(n_steps)
    n_p = plant.n
    for k in range(n_steps):
        xs[k] = xi[:4]
        taus[k] = float((ctrl.C @ xi[n_p:] + ctrl.D @ (plant.C @ xi[:n_p]))[0])
        xi = Acl @ xi
    return xs, taus


# --- gain design -----------------------------------------------------------------------


@dataclass(frozen=True)
class LqrWeights:
    """Bryson-style sizes: each quantity at this size costs as much as the others.

    pos_m: floor position r(θ + φ); tilt_rad: φ; vel_mps: r(θ̇ + φ̇); tilt_rate_radps: φ̇;
    int_ms: the integral of the ball-angle error expressed in metres·seconds (r ∫θ dt;
    ``None`` = no integral action); torque_nm: τ.
    """

    pos_m: float
    tilt_rad: float
    vel_mps: float
    tilt_rate_radps: float
    int_ms: float | None
    torque_nm: float


# The committed design (see the module docstring and tools/design_gains.py).
COMMITTED_WEIGHTS = LqrWeights(
    pos_m=0.003,
    tilt_rad=math.radians(5.0),
    vel_mps=0.2,
    tilt_rate_radps=math.radians(20.0),
    int_ms=0.004,
    torque_nm=0.25,
)
MISMATCH_FRACTION = 0.2  # ±20 % mass and inertia: the plants the design must also stabilise


def mismatch_corners(model: ModelParams, fraction: float = MISMATCH_FRACTION) -> list[ModelParams]:
    """The four corners (mass, inertia) ∈ {1 ± fraction}² of a mismatched robot."""
    return [
        model.scaled(mass=1.0 + a * fraction, inertia=1.0 + b * fraction)
        for a in (-1.0, 1.0)
        for b in (-1.0, 1.0)
    ]


@dataclass(frozen=True)
class LqrDesign:
    """Result of :func:`design_lqr`."""

    state_feedback: StateFeedback
    full_gain: np.ndarray  # u = full_gain @ [plant state, s]: the unconstrained LQR
    cost_full: float  # J = tr(P X0) of the unconstrained nominal LQR (a lower bound)
    cost_structured: float  # nominal-plant J of the cascade-realisable gain
    rate_hz: float
    delay_cycles: int
    current_lag_s: float
    weights: LqrWeights
    n_models: int = 1  # plants the structured gain was optimised over
    delay_s: float = math.nan  # the command delay designed for [s]


def _design_model(
    model: ModelParams, plant: DiscretePlant, w: LqrWeights
) -> tuple[
    np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float
]:
    """Plant + integrator s_{k+1} = s_k + T θ_k, in scaled coordinates.

    Returns (A, B, Q, R, X0, M, S, s_u): the scaled model with u = s_u ũ, ξ = diag(S) ξ̃, the
    selection M of the measured states (u = F M ξ), and the scales.
    """
    n_p = plant.n
    integral = w.int_ms is not None
    n = n_p + (1 if integral else 0)
    A = np.zeros((n, n))
    A[:n_p, :n_p] = plant.A
    B = np.zeros((n, 1))
    B[:n_p] = plant.B
    r = model.r_ball_m
    outputs = [
        (np.array([r, r, 0.0, 0.0]), w.pos_m),
        (np.array([0.0, 1.0, 0.0, 0.0]), w.tilt_rad),
        (np.array([0.0, 0.0, r, r]), w.vel_mps),
        (np.array([0.0, 0.0, 0.0, 1.0]), w.tilt_rate_radps),
    ]
    Q = np.zeros((n, n))
    for row, size in outputs:
        c = np.zeros(n)
        c[:4] = row
        Q += np.outer(c, c) / size**2
    # Initial-state spread for the structured cost: the same sizes (and one torque for
    # each delayed/lagging command slot).
    x0 = [w.pos_m / r, w.tilt_rad, w.vel_mps / r, w.tilt_rate_radps]
    x0 += [w.torque_nm] * (n_p - 4)
    M = np.zeros((5 if integral else 4, n))
    M[:4, :4] = np.eye(4)
    if integral:
        A[n_p, n_p] = 1.0
        A[n_p, 0] = plant.dt_s
        Q[n_p, n_p] = (r / w.int_ms) ** 2  # type: ignore[operator]
        x0.append(w.int_ms / r)  # type: ignore[operator]
        M[4, n_p] = 1.0
    R = np.array([[1.0 / w.torque_nm**2]])
    # Work in coordinates scaled by these sizes (ξ = S ξ̃, u = s_u ũ): the raw states span
    # ~10 decades (rad vs N·m of delayed command), which ruins the Lyapunov solves.
    S = np.array(x0)
    s_u = w.torque_nm
    A_s = A * (1.0 / S)[:, None] * S[None, :]
    B_s = B * (s_u / S)[:, None]
    Q_s = Q * S[:, None] * S[None, :]
    R_s = R * s_u**2
    X0_s = np.eye(n)
    return A_s, B_s, Q_s, R_s, X0_s, M, S, s_u


def _structured_cost(
    F: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    X0: np.ndarray,
    M: np.ndarray,
) -> tuple[float, np.ndarray]:
    """J(F) = tr(P X0) for u = F M ξ and its exact gradient 2 (Bᵀ P A_cl + R F M) Λ Mᵀ."""
    import scipy.linalg as sla  # design-time only

    Fm = F.reshape(1, -1)
    Acl = A + B @ Fm @ M
    if np.max(np.abs(np.linalg.eigvals(Acl))) >= 1.0:
        return 1e30, np.zeros(F.size)
    K = Fm @ M
    P = sla.solve_discrete_lyapunov(Acl.T, Q + K.T @ R @ K)
    Lam = sla.solve_discrete_lyapunov(Acl, X0)
    J = float(np.trace(P @ X0))
    grad = 2.0 * (B.T @ P @ Acl + R @ K) @ Lam @ M.T
    return J, grad.ravel()


def design_lqr(
    model: ModelParams,
    rate_hz: float,
    weights: LqrWeights = COMMITTED_WEIGHTS,
    *,
    delay_cycles: int = 1,
    delay_s: float | None = None,
    current_lag_s: float = 0.0,
    robust_models: Sequence[ModelParams] = (),
) -> LqrDesign:
    """LQR on the discretised, delay-augmented plant, restricted to the cascade structure.

    1. ``solve_discrete_are`` on [plant (+ lag, + delay line), s] gives the full optimum
       u = −K ξ, which also feeds back the delayed command(s) and the drive's torque state.
    2. The cascade measures only [θ, φ, θ̇, φ̇] and s: starting from −K restricted to
       those, minimise the same cost over the five gains (exact gradient). With
       ``robust_models`` the cost is the sum of the costs on the nominal and those plants
       (multi-model LQR): finite only where the gain stabilises every one of them, so the
       result is a simultaneous stabiliser. If the restricted LQR gain does not stabilise
       them all, the start is the LQR gain of a cheaper design (torque weight halved until
       it does) — a low-gain balancer is the robust one here.
    3. Convert the pre-update integral s_k = T Σ_{i<k} θ_i used by the design model to the
       PID's post-update w_k = s_k + T θ_k: k_int = F_s, k_θ = F_θ − T F_s.
    """
    import scipy.linalg as sla  # design-time only: the runtime never needs scipy
    import scipy.optimize as sopt

    plants = [
        discrete_plant(
            m, rate_hz, delay_cycles=delay_cycles, delay_s=delay_s, current_lag_s=current_lag_s
        )
        for m in (model, *robust_models)
    ]
    mats = [
        _design_model(m, pl, weights) for m, pl in zip((model, *robust_models), plants, strict=True)
    ]
    A, B, Q, R, X0, M, S, s_u = mats[0]

    def lqr(A_: np.ndarray, B_: np.ndarray, Q_: np.ndarray, R_: np.ndarray) -> np.ndarray:
        P = sla.solve_discrete_are(A_, B_, Q_, R_)
        return np.linalg.solve(R_ + B_.T @ P @ B_, B_.T @ P @ A_)

    K = lqr(A, B, Q, R)
    cost_full = float(np.trace(sla.solve_discrete_lyapunov((A - B @ K).T, Q + K.T @ R @ K) @ X0))

    def total(F: np.ndarray) -> tuple[float, np.ndarray]:
        J = 0.0
        g = np.zeros(F.size)
        for A_, B_, Q_, R_, X0_, M_, *_ in mats:
            Ji, gi = _structured_cost(F, A_, B_, Q_, R_, X0_, M_)
            if Ji >= 1e30:
                return 1e30, np.zeros(F.size)
            J += Ji
            g += gi
        return J, g

    # Start: the full gain on the measured states only (M selects them).
    F0 = -(K @ M.T).ravel()
    J0, _ = total(F0)
    cheaper = 1.0
    while J0 >= 1e30 and cheaper > 1e-3:
        # A cheaper control (R scaled up) gives a lower-gain, more robust start.
        cheaper *= 0.5
        F0 = -(lqr(A, B, Q, R / cheaper**2) @ M.T).ravel()
        J0, _ = total(F0)
    if J0 >= 1e30:
        raise ValueError("no stabilising start found for the cascade-structured design")
    scale = np.abs(F0) + 1e-9  # optimise in relative units: gains span 4 decades

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        J, g = total(x * scale)
        return J / J0, g * scale / J0

    res = sopt.minimize(fun, np.ones_like(F0), jac=True, method="BFGS", options={"gtol": 1e-9})
    F = res.x * scale
    J, _ = total(F)
    if J > J0:  # never worse than the starting point
        F, J = F0, J0
    J_nominal, _ = _structured_cost(F, A, B, Q, R, X0, M)
    # Back to physical units: ũ = F̃ M ξ̃ ⇔ u = (s_u F̃ / S_measured) M ξ.
    F = s_u * F / (M @ S)
    dt = plants[0].dt_s
    k_int = float(F[4]) if weights.int_ms is not None else 0.0
    sf = StateFeedback(
        k_theta=float(F[0]) - dt * k_int,
        k_phi=float(F[1]),
        k_dtheta=float(F[2]),
        k_dphi=float(F[3]),
        k_int=k_int,
    )
    return LqrDesign(
        state_feedback=sf,
        full_gain=-(s_u * K / S[None, :]).ravel(),
        cost_full=cost_full,
        cost_structured=J_nominal,
        rate_hz=rate_hz,
        delay_cycles=plants[0].delay_cycles,
        current_lag_s=current_lag_s,
        weights=weights,
        n_models=len(plants),
        delay_s=plants[0].delay_s,
    )


# --- evaluation of a gain set ----------------------------------------------------------


@dataclass(frozen=True)
class LoopReport:
    """The discrete closed loop of one gain set at one rate (see :func:`evaluate_loop`)."""

    rate_hz: float
    delay_cycles: int  # length of the delay line (⌈delay_s · rate⌉)
    margins: Margins
    eigenvalues: np.ndarray  # closed-loop z-plane eigenvalues (nominal plant)
    mismatch_spectral_radius: float  # worst over (mass, inertia) ∈ {1 − f, 1, 1 + f}²
    mismatch_fraction: float
    delay_s: float = math.nan  # the command delay evaluated [s]

    @property
    def s_plane_eigenvalues(self) -> np.ndarray:
        """ln(z)/T of the non-zero eigenvalues (continuous-time equivalents, 1/s)."""
        z = self.eigenvalues[np.abs(self.eigenvalues) > 1e-12].astype(complex)
        return np.sort_complex(np.log(z) * self.rate_hz)

    @property
    def slowest_decay_per_s(self) -> float:
        """−max Re(ln z)/T: the slowest closed-loop decay rate (> 0 when stable)."""
        return float(
            -np.max(np.log(np.abs(self.eigenvalues[np.abs(self.eigenvalues) > 0]))) * self.rate_hz
        )


def evaluate_loop(
    params: ControlParams,
    model: ModelParams,
    *,
    delay_cycles: int = 1,
    delay_s: float | None = None,
    current_lag_s: float = 0.0,
    mismatch_fraction: float = MISMATCH_FRACTION,
) -> LoopReport:
    """Margins, eigenvalues and mismatch robustness of ``params`` on ``model``'s plant.

    The command delay is ``delay_s`` [s] if given, else ``delay_cycles`` periods. The
    controller keeps its gains; the *plant* is varied for the mismatch check.
    """
    ctrl = cascade_controller(params)
    plant = discrete_plant(
        model,
        params.rate_hz,
        delay_cycles=delay_cycles,
        delay_s=delay_s,
        current_lag_s=current_lag_s,
    )
    f = mismatch_fraction
    worst = 0.0
    for mass in (1.0 - f, 1.0, 1.0 + f):
        for inertia in (1.0 - f, 1.0, 1.0 + f):
            p = discrete_plant(
                model.scaled(mass=mass, inertia=inertia),
                params.rate_hz,
                delay_cycles=delay_cycles,
                delay_s=delay_s,
                current_lag_s=current_lag_s,
            )
            worst = max(worst, spectral_radius(p, ctrl))
    return LoopReport(
        rate_hz=params.rate_hz,
        delay_cycles=plant.delay_cycles,
        margins=loop_margins(plant, ctrl),
        eigenvalues=closed_loop_eigenvalues(plant, ctrl),
        mismatch_spectral_radius=worst,
        mismatch_fraction=f,
        delay_s=plant.delay_s,
    )
