"""Quiet rest: an event-based balance law for a stuck drive joint (docs/DESIGN.md §3.5).

While the drive's Coulomb friction holds the joint, ball and body are one rigid inverted
pendulum: the drive torque is internal, so any torque below break-away leaves the motion
unchanged and the robot falls, e^{λ_s t} with λ_s² = m_body g ℓ / (α + γ + 2β) (§1.2's
second row with θ̈ = 0). The continuous law answers that with a stick–slip limit cycle
(current reversals of ≈ 3.4 A). This law instead

* holds a constant torque ``hold_nm`` *below* break-away in the direction the robot falls
  (the joint stays stuck; a constant current is effort, not buzz), and
* once the stuck robot's unstable mode u = φ̇ + λ_s φ reaches ``trigger_radps``, fires one
  short push of ``pulse_nm`` above the hold, then a brake of ``brake_nm`` below it, so that
  the joint slides by just the Δθ that puts the robot back next to its balance point.

The slide is computed from angular momentum about the contact point, which the joint
torque cannot change (§1.2 second row): ψ = φ + c θ, c = (α + β)/(α + γ + 2β), obeys
ψ̈ = λ_s² (ψ − c θ) whether the joint sticks or slides. An observer of (ψ, ψ̇) from the IMU
and the encoder gives u = ψ̇ + λ_s (ψ − c θ); a slide of Δθ changes it by −λ_s c Δθ, so the
slide that leaves u = u* is θ* = (ψ̇ + λ_s ψ − u*)/(λ_s c). The push ends when the predicted
stop under the brake, θ + θ̇|θ̇| / (2 a_b), reaches θ*; the brake ends when the joint sticks.

u* = ±``reset_radps`` is chosen so the next fall goes the same way (the hold need not
reverse: each event moves the ball a fraction of a millimetre that way) until the ball is
``band_m`` from the station; then u* changes sign, and once the fall shows it has turned
(|u| over half the trigger) the hold ramps over at ``ramp_nm_per_s``. Anything unusual — the plan moving, |u| over ``abort_radps``, the ball
beyond ``exit_band_m``, a slip while holding, a push that does not break away at the pulse's
limit — hands back to the continuous law (:mod:`.laws`), which runs every cycle underneath.

The law keeps an estimate D̂ of the joint's friction (from ``breakaway_nm``; it survives
hand-backs). Each brake measures it: sliding, θ̈ = a (|τ_brake| − D_c), so the brake's mean
deceleration gives D_c, and D̂ moves ``D_GAIN`` of the way there — the brake's predicted
stop uses D̂. A hold |h| that slips shows D_c < |h|: D̂ ≤ |h|, and the hold drops to |h| less
the configured margin (``breakaway_nm`` − ``hold_nm``) for good. A push still stuck after
``PUSH_STUCK_N`` cycles shows D_c > |h| + pulse: D̂ is raised to that, and the push goes on
with a larger pulse (up to ``PULSE_MAX_FACTOR`` × ``pulse_nm``, then it hands back). Without
these a joint 10 % weaker than the hold, or stronger than the push, chatters between
take-over and hand-back.

Pure: plain floats and ints, no clock (dt = 1/rate_hz), no I/O, nothing allocated in ``step``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import HwConfig
from ..model import mass_matrix

__all__ = ["BRAKE", "HOLD", "OFF", "PUSH", "QuietParams", "QuietRest"]

OFF, HOLD, PUSH, BRAKE = 0, 1, 2, 3  # mode: continuous law; holding; pushing; braking
ARM_FRACTION = 0.5  # |u| over this × trigger turns the hold towards the fall
LATE_FACTOR = 3.0  # |u| over this × trigger fires even if the hold has not finished turning
HOLD_MIN_FRACTION = 0.5  # a slipping hold is lowered, but not below this × hold_nm
PULSE_MAX_FACTOR = 4.0  # a push that does not break away is raised, up to this × pulse_nm
PUSH_STUCK_N = 10  # a push still stuck after this many cycles did not break away
BRAKE_MIN_N = 5  # brakes at least this many cycles long measure the friction
D_GAIN = 0.3  # the estimate D̂ moves this fraction of the way to each brake's measure
D_RANGE = (0.5, 2.0)  # D̂ stays within this × breakaway_nm


@dataclass(frozen=True, slots=True)
class QuietParams:
    """Model constants and settings of the quiet-rest law (module docstring), SI units."""

    rate_hz: float
    lambda_sq_per_s2: float  # λ_s²: stuck robot's m_body g ℓ / (α + γ + 2β)
    c_ratio: float  # c = (α + β) / (α + γ + 2β): body tilt per joint slide (momentum)
    accel_radps2_per_nm: float  # θ̈ per net joint torque while sliding: (α + γ + 2β)/det M
    r_ball_m: float
    breakaway_nm: float  # D̂_c, for the brake's predicted stop
    hold_nm: float
    pulse_nm: float
    brake_nm: float
    trigger_radps: float
    reset_radps: float
    reverse_radps: float
    abort_radps: float
    band_m: float
    exit_band_m: float
    ramp_nm_per_s: float
    observer_hz: float
    stuck_speed_radps: float  # |θ̇| below this: the joint is stuck
    enter_s: float  # stuck this long (plan at rest) before the law takes over

    @classmethod
    def from_config(cls, cfg: HwConfig, rate_hz: float | None = None) -> QuietParams:
        """From a validated HwConfig (``control.quiet`` and the model's Table I)."""
        m = cfg.model
        q = cfg.control.quiet
        mm = mass_matrix(m, 0.0)  # Eq. 1's M at φ = 0
        a, j_theta_phi, j_phi = float(mm[0, 0]), float(mm[0, 1]), float(mm[1, 1])
        det = a * j_phi - j_theta_phi**2
        return cls(
            rate_hz=cfg.control.rate_hz if rate_hz is None else float(rate_hz),
            lambda_sq_per_s2=m.m_body_kg * m.g_mps2 * m.l_com_m / j_phi,
            c_ratio=j_theta_phi / j_phi,
            accel_radps2_per_nm=j_phi / det,
            r_ball_m=m.r_ball_m,
            breakaway_nm=q.breakaway_nm,
            hold_nm=q.hold_nm,
            pulse_nm=q.pulse_nm,
            brake_nm=q.brake_nm,
            trigger_radps=q.trigger_radps,
            reset_radps=q.reset_radps,
            reverse_radps=q.reverse_radps,
            abort_radps=q.abort_radps,
            band_m=q.band_m,
            exit_band_m=q.exit_band_m,
            ramp_nm_per_s=q.ramp_nm_per_s,
            observer_hz=q.observer_hz,
            stuck_speed_radps=q.stuck_speed_radps,
            enter_s=q.enter_s,
        )


class QuietRest:
    """One plane's quiet-rest law (module docstring). ``mode`` is OFF/HOLD/PUSH/BRAKE."""

    __slots__ = (
        "_a_brake",
        "_abort",
        "_accel",
        "_band",
        "_brake",
        "_c",
        "_d_max",
        "_d_min",
        "_dt",
        "_enter_n",
        "_excess",
        "_exit_band",
        "_hold",
        "_hold0",
        "_hold_min",
        "_k_obs",
        "_lam",
        "_lam_sq",
        "_late",
        "_margin",
        "_pulse",
        "_pulse_max",
        "_ramp",
        "_reset_u",
        "_reverse_u",
        "_stuck_v",
        "_trigger",
        "_u_arm",
        "brake_n",
        "brake_v0",
        "breakaway_nm",
        "dpsi",
        "hold_cap_nm",
        "hold_dir",
        "hold_nm",
        "mode",
        "primed",
        "psi",
        "pulse_nm",
        "stuck_n",
        "target_u",
        "tau_nm",
        "timer_n",
        "u",
        "walk",
    )

    def __init__(self, p: QuietParams) -> None:
        self._dt = 1.0 / p.rate_hz
        self._lam_sq = p.lambda_sq_per_s2
        self._lam = math.sqrt(p.lambda_sq_per_s2)
        self._c = p.c_ratio
        self._accel = p.accel_radps2_per_nm
        self._brake = p.brake_nm
        self._margin = max(p.breakaway_nm - p.hold_nm, 0.0)
        self._excess = max(p.pulse_nm - self._margin, 0.5 * p.pulse_nm)
        self._hold0 = p.hold_nm
        self._hold_min = HOLD_MIN_FRACTION * p.hold_nm
        self._pulse_max = PULSE_MAX_FACTOR * p.pulse_nm
        # What the law knows of the joint's friction (module docstring): kept over hand-backs.
        self._d_min = D_RANGE[0] * p.breakaway_nm
        self._d_max = D_RANGE[1] * p.breakaway_nm
        self.breakaway_nm = p.breakaway_nm
        self.brake_v0 = 0.0
        self.brake_n = 0
        self.hold_cap_nm = math.inf  # lowered by a hold that slips
        self.pulse_nm = p.pulse_nm
        self._set_brake()
        self._trigger = p.trigger_radps
        self._u_arm = ARM_FRACTION * p.trigger_radps
        self._late = LATE_FACTOR * p.trigger_radps
        self._reset_u = p.reset_radps
        self._reverse_u = p.reverse_radps
        self._abort = p.abort_radps
        self._band = p.band_m / p.r_ball_m  # as ball angle θ + φ [rad]
        self._exit_band = p.exit_band_m / p.r_ball_m
        self._ramp = p.ramp_nm_per_s * self._dt
        self._k_obs = 1.0 - math.exp(-2.0 * math.pi * p.observer_hz * self._dt)
        self._stuck_v = p.stuck_speed_radps
        self._enter_n = max(1, round(p.enter_s * p.rate_hz))
        self.reset()

    def _set_brake(self) -> None:
        """The hold (``hold_nm``, lowered by slips); the brake's deceleration from D̂."""
        self._hold = max(self._hold_min, min(self._hold0, self.hold_cap_nm))
        self._pulse = self.pulse_nm
        net_nm = max(self.breakaway_nm - self._hold + self._brake, 1e-3)
        self._a_brake = self._accel * net_nm

    def reset(self) -> None:
        """Back to the continuous law; the observer restarts from the next sample."""
        self.mode = OFF
        self.primed = False
        self.psi = 0.0
        self.dpsi = 0.0
        self.u = 0.0
        self.hold_nm = 0.0
        self.hold_dir = 1.0
        self.walk = 1.0
        self.target_u = 0.0
        self.stuck_n = 0
        self.timer_n = 0
        self.tau_nm = 0.0

    def step(
        self,
        phi: float,
        dphi: float,
        theta: float,
        dtheta: float,
        pos_err_rad: float,
        at_rest: bool,
        tau_law_nm: float,
    ) -> float:
        """One cycle: the torque to command [N·m] (``tau_law_nm``, the continuous law's, when OFF).

        ``pos_err_rad`` is the ball's floor position from the station as ball angle
        (θ + φ − θ_p); ``at_rest`` says the plan is at rest.
        """
        c = self._c
        lam = self._lam
        dt = self._dt
        # Observer of ψ = φ + c θ (momentum about the contact; unaffected by the joint torque).
        if not self.primed:
            self.psi = phi + c * theta
            self.dpsi = dphi + c * dtheta
            self.primed = True
        else:
            self.dpsi += self._lam_sq * (self.psi - c * theta) * dt
            self.psi += self.dpsi * dt
            k = self._k_obs
            self.psi += k * (phi + c * theta - self.psi)
            self.dpsi += k * (dphi + c * dtheta - self.dpsi)
        u = self.dpsi + lam * (self.psi - c * theta)
        self.u = u
        stuck = abs(dtheta) < self._stuck_v
        self.stuck_n = self.stuck_n + 1 if stuck else 0
        mode = self.mode
        if mode != OFF and (
            not at_rest or abs(u) > self._abort or abs(pos_err_rad) > self._exit_band
        ):
            mode = OFF
        elif mode == OFF and (
            at_rest
            and self.stuck_n >= self._enter_n
            and abs(u) < self._trigger
            and abs(pos_err_rad) < self._exit_band
            and abs(tau_law_nm) < self._hold + self._pulse
        ):
            mode = HOLD
            self.hold_nm = tau_law_nm
            self.hold_dir = 0.0  # undecided until the fall shows its direction
            self.walk = 0.0  # undecided: the first fall's direction
        if mode == HOLD:
            if not stuck and self.stuck_n == 0 and self.timer_n > 2:
                mode = OFF  # the hold itself slides: it is above the real break-away
                h = abs(self.hold_nm)
                if h >= self._hold_min:  # near the hold: evidence that D_c < |h|
                    self.breakaway_nm = min(self.breakaway_nm, h)
                    self.hold_cap_nm = min(self.hold_cap_nm, h - self._margin)
                    self._set_brake()
            else:
                self.timer_n += 1
                if abs(u) > self._u_arm:
                    self.hold_dir = 1.0 if u > 0.0 else -1.0
                if abs(pos_err_rad) > self._band:
                    # Walk back: aim the next falls towards the station.
                    self.walk = -1.0 if pos_err_rad > 0.0 else 1.0
                goal = self.hold_dir * self._hold
                h = self.hold_nm
                step = self._ramp
                # mutate: equivalent[> → >=] — at equality both branches give goal
                if h < goal - step:
                    h += step
                elif h > goal + step:
                    h -= step
                else:
                    h = goal
                self.hold_nm = h
                if (abs(u) >= self._trigger and h == goal) or abs(u) >= self._late:
                    mode = PUSH
                    if self.walk == 0.0:
                        self.walk = self.hold_dir
                    # Keep falling the same way; to turn back, leave less so that the
                    # fall is slow enough for the hold to ramp over.
                    same = self.walk == self.hold_dir
                    self.target_u = self.walk * (self._reset_u if same else self._reverse_u)
                    self.timer_n = 0
        if mode in (PUSH, BRAKE):
            self.timer_n += 1
            s = self.hold_dir  # the fall's direction is the slide's
            if mode == PUSH:
                theta_goal = (self.dpsi + lam * self.psi - self.target_u) / (lam * c)
                theta_stop = theta + dtheta * abs(dtheta) / (2.0 * self._a_brake)
                if s * (theta_stop - theta_goal) >= 0.0 and self.timer_n > 1:
                    mode = BRAKE
                    self.brake_v0 = abs(dtheta)
                    self.brake_n = 0
                elif self.timer_n > PUSH_STUCK_N and stuck:
                    # No break-away: the hold + pulse is below the friction. Push harder
                    # (D̂ is at least this); hand back once the pulse is at its limit.
                    self.breakaway_nm = max(self.breakaway_nm, self._hold + self._pulse)
                    if self._pulse >= self._pulse_max:
                        mode = OFF
                    else:
                        self.pulse_nm = min(self._pulse_max, self._pulse + self._excess)
                        self.timer_n = 1
                    self._set_brake()
            if mode == BRAKE:
                self.brake_n += 1
            if mode == BRAKE and (s * dtheta <= 0.0 or stuck):
                mode = HOLD
                self.timer_n = 0
                if self.brake_n >= BRAKE_MIN_N:
                    # The slide's deceleration measures the friction: θ̈ = a (|τ_b| − D_c).
                    decel = (self.brake_v0 - abs(dtheta)) / (self.brake_n * dt)
                    d_meas = self._hold - self._brake + decel / self._accel
                    d = self.breakaway_nm + D_GAIN * (d_meas - self.breakaway_nm)
                    self.breakaway_nm = min(max(d, self._d_min), self._d_max)
                    self._set_brake()
                # Keep holding this way until the next fall shows its direction.
        if mode == OFF:
            self.timer_n = 0
            self.mode = OFF
            self.tau_nm = tau_law_nm
            return tau_law_nm
        self.mode = mode
        if mode == HOLD:
            tau = self.hold_nm
        elif mode == PUSH:
            tau = self.hold_dir * (self._hold + self._pulse)
        else:
            tau = self.hold_dir * (self._hold - self._brake)
        self.tau_nm = tau
        return tau
