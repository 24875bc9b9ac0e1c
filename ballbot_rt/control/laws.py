"""Per-plane balancing + tracking control law (paper §VI, Fig. 4/5; docs/DESIGN.md §3).

Per plane (x uses pitch, y uses roll), at cycle k, from the measured body angle φ, rate φ̇,
ball angle θ (encoder, *relative to the body*) and rate θ̇, and the plan's φ_p, φ̇_p, θ_p,
θ̇_p and τ_ff:

1. Tracking (outer) PID on the ball angle — Fig. 5:
   φ_c = sat(PID_t(θ_p − θ), ±phi_c_limit)  (derivative: θ̇_p − θ̇ or −θ̇)
   φ_d = φ_p + φ_c                                                        (Eq. 15)
2. Balancing (inner) PID on the centre-of-mass projection — Fig. 4:
   e = ℓ sin φ_d − ℓ sin φ;   τ = τ_ff − PID_b(e)  (derivative: ℓ cos φ_d φ̇_p − ℓ cos φ φ̇,
   or −ℓ cos φ φ̇). The minus sign: a positive τ accelerates the ball forward and pitches the
   body *back* (model.linearize), so a body leaning forward of φ_d (e < 0) needs τ > 0.
   τ_ff is the plan's Eq. 14 torque, used only when ``feedforward`` is on.
3. Coulomb friction compensation (optional, ``friction_comp_nm`` = D̂_c > 0): τ += D̂_c σ with
   σ = w sgn(θ̇) + (1 − w) sat(τ̄_fb/τ_s), w = min(|θ̇|/v_s, 1), τ̄_fb the previous cycle's
   feedback torque low-passed at ``friction_comp_filter_hz`` (first order; 0 = unfiltered).
   The filter keeps it quiet at rest (docs/DESIGN.md §3.5): raw, the IMU noise in τ_fb came
   out × D̂_c/τ_s as motor current. Rolling, it cancels the D_c sgn(θ̇) term of Eq. 5; near rest the
   joint sticks (a dead band of ±D_c ≈ ±0.72° of gravity torque) and the compensation
   pushes in the direction the feedback asks for, so the balancing loop does not have to
   fall through the dead band first — without it the ball hunts in stick–slip cycles of
   the order of D_c/k_θ (2–3 cm peak to peak at the committed gains; with D̂_c it shrinks
   with the residual D_c − D̂_c). Keep D̂_c ≤ D_c: at rest the surplus ±D̂_c is then held
   by the friction itself. With feedforward on, the plan's τ_ff already has D_c sgn(θ̇_p)
   (Eq. 14), so the compensation only acts while the plan is at rest (θ̇_p = 0).
4. Current i = τ / torque_per_amp, limited to ±current_headroom·max_current_a and to a slew
   of current_slew_a_per_s·dt per cycle.

Anti-windup: the inner PID receives the cycle's current/slew window (in its own output
units) so its integrator stops when the current saturates; the outer PID's output is
limited to ±phi_c_limit (its integrator stops there) and its integrator is also frozen
while the current was saturated in the previous cycle (the plant cannot follow φ_c then).

The φ̇_c term is deliberately left out of the inner derivative: with it the outer D-gain
would act on θ̈. Without it, linearised about the plan, the cascade is exactly the state
feedback τ = k_φ Δφ + k_φ̇ Δφ̇ + k_θ Δθ + k_θ̇ Δθ̇ + k_int ∫Δθ with k_φ = ℓ kp_b,
k_φ̇ = ℓ kd_b, k_θ = k_φ kp_t, k_θ̇ = k_φ kd_t, k_int = k_φ ki_t (derivative on error; on
measurement the same holds about a fixed set point) — see design.py, which designs the
gains in that form and checks them on the discrete closed loop (friction and its
compensation are nonlinear and left to the nonlinear checks in verify.py).

Invalid input (any NaN/inf, or values so large the law overflows): the previous current is
held (within both limits), the PID states are untouched and ``valid`` is False. The safety
monitor is what reacts to bad sensors; this only guarantees the output invariants.

Pure: no clock (dt = 1/rate_hz), no I/O, plain floats, no numpy in ``update``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from ..config import HwConfig, PidGains
from .pid import Pid
from .quiet import OFF, QuietParams, QuietRest


@dataclass(frozen=True, slots=True)
class ControlParams:
    """Everything the per-plane law needs, in SI units (radians inside)."""

    rate_hz: float
    l_com_m: float  # ℓ: centre of mass height above the ball centre
    torque_per_amp_nm: float
    current_limit_a: float  # current_headroom · max_current_a
    current_slew_a_per_s: float
    phi_c_limit_rad: float
    balance: PidGains  # inner: e [m] → τ [N·m]
    tracking: PidGains  # outer: θ_p − θ [rad] → φ_c [rad]
    feedforward: bool = False
    friction_comp_nm: float = 0.0  # D̂_c, 0 = off
    # mutate: equivalent — from_config sets it; unused with the default friction_comp_nm = 0
    friction_comp_speed_radps: float = 0.05  # v_s: above it the compensation is sgn(θ̇)
    # mutate: equivalent — from_config sets it; unused with the default friction_comp_nm = 0
    friction_comp_torque_nm: float = 1.0  # τ_s: near rest, ramp of sat(τ_fb/τ_s)
    friction_comp_filter_hz: float = 0.0  # near rest: τ_fb low-passed at this cutoff, 0 = raw
    quiet: QuietParams | None = None  # event-based law of a stuck joint at rest, None = off

    def __post_init__(self) -> None:
        for name in (
            "rate_hz",
            "l_com_m",
            "torque_per_amp_nm",
            "current_limit_a",
            "current_slew_a_per_s",
            "phi_c_limit_rad",
            "friction_comp_speed_radps",
            "friction_comp_torque_nm",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ControlParams.{name} must be positive and finite, got {value!r}")
        for name in ("friction_comp_nm", "friction_comp_filter_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"ControlParams.{name} must be ≥ 0, got {value!r}")

    @property
    def dt_s(self) -> float:
        """Control period [s] (1 / rate_hz)."""
        return 1.0 / self.rate_hz

    @property
    def torque_limit_nm(self) -> float:
        """Torque at the current limit [N·m] (current_limit_a · torque_per_amp_nm)."""
        return self.current_limit_a * self.torque_per_amp_nm

    @classmethod
    def from_config(
        cls,
        cfg: HwConfig,
        *,
        feedforward: bool | None = None,
        rate_hz: float | None = None,
    ) -> ControlParams:
        """From a validated HwConfig; ``feedforward``/``rate_hz`` override the YAML per run."""
        c = cfg.control
        return cls(
            rate_hz=c.rate_hz if rate_hz is None else float(rate_hz),
            l_com_m=cfg.model.l_com_m,
            torque_per_amp_nm=cfg.limits.torque_per_amp_nm,
            current_limit_a=c.current_headroom * cfg.limits.max_current_a,
            current_slew_a_per_s=c.current_slew_a_per_s,
            phi_c_limit_rad=math.radians(c.phi_c_limit_deg),
            balance=c.balance,
            tracking=c.tracking,
            feedforward=c.feedforward if feedforward is None else bool(feedforward),
            friction_comp_nm=c.friction_comp_nm,
            friction_comp_speed_radps=c.friction_comp_speed_radps,
            friction_comp_torque_nm=c.friction_comp_torque_nm,
            friction_comp_filter_hz=c.friction_comp_filter_hz,
            quiet=QuietParams.from_config(cfg, rate_hz) if c.quiet.enabled else None,
        )

    def with_gains(self, balance: PidGains, tracking: PidGains) -> ControlParams:
        """A copy with other balance and tracking PID gains."""
        return dataclasses.replace(self, balance=balance, tracking=tracking)


class PlaneController:
    """Balancing + tracking cascade for one vertical plane (module docstring).

    Readable after each ``update`` (telemetry): ``phi_c``, ``phi_d``, ``tau_nm`` (total
    commanded), ``tau_ff_nm`` (feedforward used), ``tau_fc_nm`` (friction compensation),
    ``tau_fb_nm`` (feedback part), ``tau_fb_lp_nm`` (it low-passed, for the compensation), ``current_a``, ``saturated`` (current or slew limit active
    this cycle), ``phi_c_saturated``, ``valid``.
    """

    __slots__ = (
        "_di_max_a",
        "_fc_alpha",
        "_fc_nm",
        "_ff",
        "_inv_fc_speed",
        "_inv_fc_torque",
        "_inv_kt",
        "_kt",
        "_l",
        "_limit_a",
        "_quiet_law",
        "current_a",
        "inner",
        "outer",
        "params",
        "phi_c",
        "phi_c_saturated",
        "phi_d",
        "quiet",
        "saturated",
        "tau_fb_lp_nm",
        "tau_fb_nm",
        "tau_fc_nm",
        "tau_ff_nm",
        "tau_nm",
        "valid",
    )

    def __init__(self, params: ControlParams) -> None:
        # mutate: equivalent — kept for callers; nothing in the package reads it
        self.params = params
        dt = params.dt_s
        self.outer = Pid(params.tracking, dt, output_limit=params.phi_c_limit_rad)
        # The inner PID's window is set every cycle from the current and slew limits.
        self.inner = Pid(params.balance, dt, output_limit=math.inf)
        self._l = params.l_com_m
        self._kt = params.torque_per_amp_nm
        self._inv_kt = 1.0 / params.torque_per_amp_nm
        self._limit_a = params.current_limit_a
        self._di_max_a = params.current_slew_a_per_s * dt
        self._ff = params.feedforward
        self._fc_nm = params.friction_comp_nm
        self._inv_fc_speed = 1.0 / params.friction_comp_speed_radps
        self._inv_fc_torque = 1.0 / params.friction_comp_torque_nm
        f_hz = params.friction_comp_filter_hz
        self._fc_alpha = 1.0 - math.exp(-2.0 * math.pi * f_hz * dt) if f_hz > 0.0 else 1.0
        self._quiet_law = QuietRest(params.quiet) if params.quiet is not None else None
        self.quiet = self._quiet_law  # None while released (release_quiet) or off
        self.reset()

    def reset(self, current_a: float = 0.0) -> None:
        """Integrators to zero, derivative state primed by the next sample.

        ``current_a`` is the current the drive is applying now (0 after enabling): the slew
        limit starts from it. It is clamped into the current limit.
        """
        self.outer.reset()
        self.inner.reset()
        self.quiet = self._quiet_law  # a released quiet law is back (release_quiet)
        if self.quiet is not None:
            self.quiet.reset()
        lim = self._limit_a
        c = float(current_a) if math.isfinite(current_a) else 0.0
        # mutate: equivalent[> → >=; < → <=] — clamping at equality gives the same value
        self.current_a = lim if c > lim else (-lim if c < -lim else c)
        self.phi_c = 0.0
        self.phi_d = 0.0
        self.tau_nm = self.current_a * self._kt
        self.tau_ff_nm = 0.0
        self.tau_fc_nm = 0.0
        self.tau_fb_nm = 0.0
        self.tau_fb_lp_nm = 0.0
        self.saturated = False
        self.phi_c_saturated = False
        self.valid = True

    def release_quiet(self) -> None:
        """The continuous law alone until the next :meth:`reset` (the STOP ramp).

        The ramp scales the command; the quiet law's pushes and what it learns from them
        (docs/DESIGN.md §3.5) assume they act in full, so it hands back for good.
        """
        if self.quiet is not None:
            self.quiet.reset()
            self.quiet = None

    def update(
        self,
        phi: float,
        dphi: float,
        theta: float,
        dtheta: float,
        phi_p: float = 0.0,
        dphi_p: float = 0.0,
        theta_p: float = 0.0,
        dtheta_p: float = 0.0,
        tau_ff: float = 0.0,
    ) -> float:
        """One control cycle; returns the current command [A] (also ``self.current_a``)."""
        prev = self.current_a
        # One finiteness test for all inputs: a NaN/inf anywhere makes the sum non-finite.
        if not math.isfinite(
            # mutate: equivalent[+ → -] — only its finiteness is read: a sign keeps NaN/inf
            phi + dphi + theta + dtheta + phi_p + dphi_p + theta_p + dtheta_p + tau_ff
        ):
            self.valid = False
            return prev
        tau_ff_used = tau_ff if self._ff else 0.0
        # Friction compensation (module docstring, item 3), from last cycle's feedback torque
        # (near rest low-passed: tau_fb_lp_nm, updated at the end of the cycle).
        tau_fc = 0.0
        # mutate: equivalent[> → >=] — with D̂_c = 0 the branch gives 0·σ (σ ∈ [−1, 1]) = 0 too
        if self._fc_nm > 0.0 and not (self._ff and dtheta_p != 0.0):
            w = abs(dtheta) * self._inv_fc_speed
            # mutate: equivalent[> → >=] — at θ̇ = 0, w = 0: the sign has weight 0
            sgn_v = 1.0 if dtheta > 0.0 else -1.0
            # mutate: equivalent[>= → >] — at w = 1 the blend is exactly sgn(θ̇)
            if w >= 1.0:
                sigma = sgn_v
            else:
                s_tau = self.tau_fb_lp_nm * self._inv_fc_torque
                # mutate: equivalent[> → >=; < → <=] — clamping at equality gives the same value
                s_tau = 1.0 if s_tau > 1.0 else (-1.0 if s_tau < -1.0 else s_tau)
                # mutate: equivalent[* → /] — sgn_v is ±1.0: w / ±1 = w · ±1 exactly
                sigma = w * sgn_v + (1.0 - w) * s_tau
            tau_fc = self._fc_nm * sigma
        tau_off = tau_ff_used + tau_fc

        # This cycle's current window: limit ∩ slew around the previous command.
        lim = self._limit_a
        lo_a = prev - self._di_max_a
        hi_a = prev + self._di_max_a
        # mutate: equivalent[< → <=] — clamping at equality gives the same value
        if lo_a < -lim:
            lo_a = -lim
        # mutate: equivalent[> → >=] — clamping at equality gives the same value
        if hi_a > lim:
            hi_a = lim

        # Outer loop (Fig. 5, Eq. 15); integrator frozen while the current saturated.
        quiet = self.quiet
        # While the quiet-rest law holds the robot the outer integrator is frozen (it would
        # wind up on the millimetres the law leaves).
        integrate = not self.saturated and (quiet is None or quiet.mode == OFF)
        phi_c = self.outer.update(theta_p, theta, dtheta_p, dtheta, integrate=integrate)
        phi_d = phi_p + phi_c

        # Inner loop (Fig. 4) on the centre-of-mass projection. τ = τ_off − u (τ_off =
        # τ_ff + τ_fc), so the current window [lo_a, hi_a] maps onto
        # u ∈ [τ_off − hi_a·kt, τ_off − lo_a·kt].
        l_m = self._l
        kt = self._kt
        cos_phi_d = math.cos(phi_d)
        u = self.inner.update(
            l_m * math.sin(phi_d),
            l_m * math.sin(phi),
            l_m * cos_phi_d * dphi_p,
            l_m * math.cos(phi) * dphi,
            out_min=tau_off - hi_a * kt,
            out_max=tau_off - lo_a * kt,
        )
        tau = tau_off - u
        if quiet is not None:
            at_rest = phi_p == 0.0 and dphi_p == 0.0 and dtheta_p == 0.0
            tau_q = quiet.step(phi, dphi, theta, dtheta, theta + phi - theta_p, at_rest, tau)
            if quiet.mode != OFF:
                tau_fc = tau_q - tau_ff_used + u  # so that τ = τ_ff + τ_fc + τ_fb still holds
                tau = tau_q
        current = tau * self._inv_kt
        if not math.isfinite(current):  # overflow of finite but absurd inputs
            # Unreachable for finite inputs (u is clamped to τ_off ± lim·kt); kept as a guard.
            self.valid = False  # mutate: equivalent — unreachable (see above)
            return prev  # mutate: equivalent — unreachable (see above)
        # Exact invariants despite float rounding in the τ ↔ current mapping.
        # mutate: equivalent[> → >=] — clamping at equality gives the same value
        if current > hi_a:
            current = hi_a
        # mutate: equivalent[< → <=] — clamping at equality gives the same value
        elif current < lo_a:
            current = lo_a
        self.phi_c = phi_c
        self.phi_d = phi_d
        self.tau_ff_nm = tau_ff_used
        self.tau_fc_nm = tau_fc
        self.tau_fb_nm = -u
        # τ̄_fb for the next cycle's compensation (one float of state: no allocation).
        a = self._fc_alpha
        # mutate: equivalent[1.0 → 2.0] — a = 1 (no filter) then takes τ̄ + 1·(τ_fb − τ̄) = τ_fb
        # (to rounding); the branch only keeps the unfiltered law bit-identical
        self.tau_fb_lp_nm = -u if a == 1.0 else self.tau_fb_lp_nm + a * (-u - self.tau_fb_lp_nm)
        self.tau_nm = current * kt
        self.current_a = current
        self.saturated = self.inner.saturated
        self.phi_c_saturated = self.outer.saturated
        self.valid = self.inner.valid and self.outer.valid
        return current


class BallbotController:
    """The two decoupled planes (paper §II assumption): ``x`` uses pitch, ``y`` uses roll."""

    __slots__ = ("params", "planes", "x", "y")

    def __init__(self, params: ControlParams) -> None:
        # mutate: equivalent — kept for callers; nothing in the package reads it
        self.params = params
        self.x = PlaneController(params)
        self.y = PlaneController(params)
        self.planes = (self.x, self.y)

    def reset(self, current_x_a: float = 0.0, current_y_a: float = 0.0) -> None:
        """Reset both planes; each slew limit starts from its drive's current [A]."""
        self.x.reset(current_x_a)
        self.y.reset(current_y_a)

    def release_quiet(self) -> None:
        """Both planes on the continuous law until the next reset (the STOP ramp)."""
        self.x.release_quiet()
        self.y.release_quiet()
