"""Plant physics of the simulator: both planes of the model, drives and sensors.

Per plane (docs/DESIGN.md §1; the paper assumes the x–z and y–z planes decoupled and
identical) the state is q = [θ, φ], q̇ and the drive current. Equation of motion (Eq. 1):

    M(φ) q̈ + C(φ, φ̇) + G(φ) + D(θ̇) = [τ, τ_ext]ᵀ

τ = k_t · i is the ball–body torque of the drive (k_t = ``limits.torque_per_amp_nm``,
gearing included), i the drive current; τ_ext an external torque on the body (a push —
the body's absolute angle is φ, so a body torque is the generalised force on φ).

Integrator: classic fixed-step RK4 at ``h = period / cfg.sim.substeps`` (0.5 ms at
500 Hz × 4). The drive current's first-order lag is solved exactly over each sub-step
(i(t) = i* + (i₀ − i*) e^{−t/T}) and sampled at the RK4 stage times, so a lag shorter
than the sub-step cannot make the integration stiff. ``tests/sim/test_plant.py`` shows
the result matches scipy ``solve_ivp`` (rtol 1e-10) over 10 s.

Coulomb friction is a stick–slip (Karnopp-style) model, not a smoothed ``sgn``: a
``D_c sgn(θ̇)`` at a fixed step chatters (the sign flips every step at rest) and a
``tanh(θ̇/ε)`` with a small ε is too stiff for the step (D_c/ε ≈ 4400 N·m·s/rad at
ε = 1e-3 rad/s against a joint inertia < 1 kg·m²). Instead, per sub-step:

* **stick** (θ̇ = 0): the friction torque is whatever keeps θ̈ = 0, as long as that is
  within ±D_c; the robot then moves as one rigid body (only φ integrates);
* **slip**: the friction is ``D_c σ + D_v θ̇`` with σ fixed over the sub-step (the sign of
  θ̇, or of the impending motion when breaking away from stick);
* a sign change of θ̇ inside a sub-step is located (regula falsi on θ̇, each trial a fresh
  RK4 step from the sub-step's start), θ̇ is set to exactly 0 there and the rest of the
  sub-step continues in whichever mode the new state calls for;
* break-away from stick inside a sub-step is located likewise (where the holding torque,
  linear in t, crosses ±D_c): stick up to there, slip for the rest;
* ``cfg.sim.coulomb_smoothing_radps`` is the Karnopp stick band: a θ̇ smaller than it at
  the start of a sub-step snaps to stick if the holding torque is within ±D_c (catches
  asymptotic approaches to rest that never cross zero). Snapping is an internal impulse
  on the joint that keeps the body's generalised momentum, so it dissipates energy.

``tests/sim/test_plant.py`` shows that scipy solutions with a smooth ``D_c tanh(θ̇/ε)``
converge to this model as ε → 0 (the Filippov limit of the discontinuous friction).

At rest with |τ| < D_c nothing moves and the friction torque exactly balances τ — no
high-frequency sign flipping.

Yaw (docs/DESIGN.md §8.4): the body also turns about the vertical, ψ, ψ̇ with inertia
``model.i_body_yaw_kgm2``, driven by the yaw disturbance ``set_body_torque(2, ·)`` and an
optional yaw drive ``set_current(2, ·)`` (k_t · i, the same lag as the ball drives). The
ball's own yaw is held by the floor's torsional grip (no-spin contact): the yaw drive's
reaction goes through the ball into the floor, and the body–ball joint is otherwise free in
yaw — this plant assumes the grip always suffices (the MuJoCo plant models its limit). The
two planes live in the **body frame**: θ per body axis is what the encoders measure; φ,
φ̇ and θ̇ are the body-axis components of world-fixed vectors (the lean, the lean rate and
the rolling rate), so when the body turns by Δψ in a sub-step they are rotated by −Δψ
(gyroscopic terms are neglected, §8). The world position integrates the body-frame ball
displacement rotated by ψ: ``p = r (Θ_w + R(ψ) φ)``, Θ_w += R(ψ) Δθ per sub-step, kept as
θ plus a correction that is exactly 0 while ψ ≡ 0 (so without yaw every number is the
planar model's, bit for bit).

Falling: once |φ| of either plane reaches ``cfg.sim.fall_tilt_deg`` the robot has fallen:
``Plant.fallen`` is set, the velocities are zeroed and the state no longer integrates
(the robot lies where it fell); time keeps running.

The hot path (``step``) uses plain floats and no allocation; the model constants are
precomputed from :class:`~ballbot_rt.model.ModelParams` and the fast 2×2 solve is tested
against :func:`ballbot_rt.model.accelerations`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..config import HwConfig
from ..model import ModelParams
from ..model import energy as model_energy

if TYPE_CHECKING:
    from .backend import PlantBackend

_CROSSING_ITERATIONS = 4  # regula-falsi steps locating a zero of θ̇ inside a sub-step
_CROSSING_TOL_RADPS = 1e-9  # |θ̇| below this counts as the crossing (then set to 0)

__all__ = [
    "ImuModel",
    "ImuSample",
    "Plane",
    "Plant",
    "PlantSpec",
    "encoder_counts",
    "wrap_angle",
]


@dataclass(frozen=True, slots=True)
class PlantSpec:
    """Everything the physics needs, resolved from the config (mismatch applied)."""

    model: ModelParams  # the *plant's* parameters (possibly scaled, friction off)
    substep_s: float
    torque_per_amp_nm: float
    max_current_a: float
    current_lag_s: float = 0.0
    stick_band_radps: float = 1e-3
    fall_tilt_rad: float = math.radians(30.0)
    i_yaw_kgm2: float = 2.0  # body inertia about the vertical (model.i_body_yaw_kgm2, scaled)

    @classmethod
    def from_config(cls, cfg: HwConfig) -> PlantSpec:
        """From the config: mass/inertia/friction scaled, sub-step period_s / substeps [s]."""
        sim = cfg.sim
        model = cfg.model.scaled(
            mass=sim.mass_scale, inertia=sim.inertia_scale, friction=sim.friction_scale
        )
        if not sim.friction:
            model = model.frictionless()
        return cls(
            model=model,
            substep_s=cfg.control.period_s / sim.substeps,
            torque_per_amp_nm=cfg.limits.torque_per_amp_nm,
            max_current_a=cfg.limits.max_current_a,
            current_lag_s=cfg.drive.current_lag_s,
            stick_band_radps=sim.coulomb_smoothing_radps,
            fall_tilt_rad=math.radians(sim.fall_tilt_deg),
            i_yaw_kgm2=model.i_body_yaw_kgm2,
        )


class Plane:
    """Truth state of one plane (tests read it; only :class:`Plant` writes it)."""

    __slots__ = (
        "current_a",
        "current_target_a",
        "dphi",
        "dtheta",
        "friction_nm",
        "phi",
        "stuck",
        "tau_body_nm",
        "theta",
    )

    def __init__(self, phi: float = 0.0) -> None:
        self.theta = 0.0  # ball angle relative to the body [rad] (what the encoder measures)
        self.phi = phi  # body angle from vertical [rad]
        self.dtheta = 0.0
        self.dphi = 0.0
        self.current_a = 0.0  # actual drive current (after the lag)
        self.current_target_a = 0.0  # drive current setpoint, clamped at the drive limit
        self.tau_body_nm = 0.0  # external torque on the body (push)
        self.friction_nm = 0.0  # first row of D applied in the last sub-step (for tests)
        self.stuck = False  # Coulomb stick in the last sub-step

    def position_m(self, r_ball_m: float) -> float:
        """Floor position of the ball, x = r (θ + φ)."""
        return r_ball_m * (self.theta + self.phi)


class Plant:
    """Both planes, integrated in fixed sub-steps. Index 0 = x (pitch), 1 = y (roll)."""

    def __init__(
        self,
        spec: PlantSpec,
        initial_tilt_rad: Sequence[float] = (0.0, 0.0),
        initial_yaw_rad: float = 0.0,
    ) -> None:
        if len(initial_tilt_rad) != 2:
            raise ValueError("initial_tilt_rad needs (x, y)")
        self.spec = spec
        p = spec.model
        self.planes = (Plane(float(initial_tilt_rad[0])), Plane(float(initial_tilt_rad[1])))
        # Yaw (module docstring): ψ, ψ̇, the yaw drive's current and the disturbance torque.
        self.yaw = float(initial_yaw_rad)
        self.dyaw = 0.0
        self.yaw_current_a = 0.0
        self.yaw_current_target_a = 0.0
        self.tau_yaw_nm = 0.0  # external torque on the body about the vertical
        self._inv_iyaw = 1.0 / spec.i_yaw_kgm2
        # Θ_w − θ per axis: the world-frame ball angle's correction (0.0 while ψ ≡ 0)
        self._cw_x = self._cw_y = 0.0
        self.steps = 0  # sub-steps integrated (t = steps · h, no float drift)
        self.fallen = False
        self.fall_time_s: float | None = None
        # Constants of Eq. 1 (α, β, γ, β g / r), friction, drive, step.
        self._a = p.alpha
        self._b = p.beta
        self._b2 = 2.0 * p.beta  # 2β (exact): m22 = α + γ + 2β cos φ
        self._ag = p.alpha + p.gamma
        self._k = p.beta * p.g_mps2 / p.r_ball_m
        self._dc = p.d_coulomb_nm
        self._dv = p.d_viscous_nms
        self._h = spec.substep_s
        self._kt = spec.torque_per_amp_nm
        self._imax = spec.max_current_a
        self._lag = spec.current_lag_s
        self._e_half = math.exp(-0.5 * self._h / self._lag) if self._lag > 0.0 else 0.0
        self._e_full = math.exp(-self._h / self._lag) if self._lag > 0.0 else 0.0
        self._band = spec.stick_band_radps
        self._fall = spec.fall_tilt_rad

    @classmethod
    def from_config(cls, cfg: HwConfig) -> Plant:
        """A plant per the config, starting at ``sim.initial_tilt_deg``."""
        tilt = [math.radians(v) for v in cfg.sim.initial_tilt_deg]
        return cls(PlantSpec.from_config(cfg), tilt, math.radians(cfg.sim.initial_yaw_deg))

    # --- inputs ---------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time [s]: sub-steps integrated × h."""
        return self.steps * self._h

    @property
    def substep_s(self) -> float:
        """Integration sub-step h [s]."""
        return self._h

    def set_current(self, axis: int, current_a: float) -> None:
        """Drive current setpoint [A]; the drive clamps it at ±limits.max_current_a."""
        imax = self._imax
        if current_a != current_a:  # NaN: a drive never applies it
            current_a = 0.0
        i = imax if current_a > imax else (-imax if current_a < -imax else current_a)
        if axis == 2:
            self.yaw_current_target_a = i
        else:
            self.planes[axis].current_target_a = i

    def set_body_torque(self, axis: int, tau_nm: float) -> None:
        """External torque on the body [N·m] (a push; axis 2: about the vertical), held."""
        if axis == 2:
            self.tau_yaw_nm = tau_nm
        else:
            self.planes[axis].tau_body_nm = tau_nm

    # --- integration ----------------------------------------------------------------

    def advance(self, n_substeps: int) -> None:
        """Integrate ``n_substeps`` sub-steps of h [s] each."""
        if self.fallen or self._yaw_active():
            step = self.step
            for _ in range(n_substeps):
                step()
            return
        # Planar and upright (the common case): :meth:`step` without the yaw terms, which
        # stay exactly 0 over these sub-steps (nothing turns the body between two inputs).
        h, e_half, e_full = self._h, self._e_half, self._e_full
        step_plane = self._step_plane
        px, py = self.planes
        fall = self._fall
        for i in range(n_substeps):
            step_plane(px, h, e_half, e_full)
            step_plane(py, h, e_half, e_full)
            self.steps += 1
            if px.phi >= fall or px.phi <= -fall or py.phi >= fall or py.phi <= -fall:
                self._fall_over()
                self.steps += n_substeps - 1 - i  # a fallen robot lies still; time runs
                return

    def _yaw_active(self) -> bool:
        """True if the body yaws (or has turned): :meth:`step` must do its yaw terms."""
        return (
            self.yaw != 0.0
            or self.dyaw != 0.0
            or self.tau_yaw_nm != 0.0
            or self.yaw_current_target_a != 0.0
            or self.yaw_current_a != 0.0
        )

    def step(self) -> None:
        """Integrate both planes by one sub-step h (a fallen robot lies still; time runs)."""
        if self.fallen:
            self.steps += 1
            return
        h = self._h
        px, py = self.planes
        yawing = (
            self.dyaw != 0.0
            or self.tau_yaw_nm != 0.0
            or self.yaw_current_target_a != 0.0
            or self.yaw_current_a != 0.0
        )
        if yawing or self.yaw != 0.0:
            th_x0, th_y0 = px.theta, py.theta
        self._step_plane(px, h, self._e_half, self._e_full)
        self._step_plane(py, h, self._e_half, self._e_full)
        if yawing:
            self._step_yaw(h, px, py, th_x0, th_y0)
        elif self.yaw != 0.0:  # turned but still: Θ_w += (R(ψ) − I) Δθ
            self._world_ball(self.yaw, px.theta - th_x0, py.theta - th_y0)
        self.steps += 1
        fall = self._fall
        if px.phi >= fall or px.phi <= -fall or py.phi >= fall or py.phi <= -fall:
            self._fall_over()

    def _fall_over(self) -> None:
        self.fallen = True
        self.fall_time_s = self.t_s
        for pl in self.planes:
            pl.dtheta = pl.dphi = 0.0
            pl.current_a = 0.0
        self.dyaw = 0.0
        self.yaw_current_a = 0.0

    def _step_yaw(self, h: float, px: Plane, py: Plane, th_x0: float, th_y0: float) -> None:
        """ψ over one sub-step (torque constant at its mid-step value: exact for the lag's
        mean to O(h²)), the world ball angle, then the body-frame vectors rotated by −Δψ."""
        i0 = self.yaw_current_a
        it = self.yaw_current_target_a
        if self._lag > 0.0:
            di = i0 - it
            i_half = it + di * self._e_half
            self.yaw_current_a = it + di * self._e_full
        else:
            i_half = self.yaw_current_a = it
        ddyaw = (self.tau_yaw_nm + self._kt * i_half) * self._inv_iyaw
        psi0 = self.yaw
        dpsi = h * (self.dyaw + 0.5 * h * ddyaw)
        self.yaw = psi0 + dpsi
        self.dyaw += h * ddyaw
        self._world_ball(psi0 + 0.5 * dpsi, px.theta - th_x0, py.theta - th_y0)
        if dpsi != 0.0:
            c = math.cos(dpsi)
            s = math.sin(dpsi)
            # A world-fixed vector's body components turn by −Δψ: (x, y) → (c x + s y, −s x + c y)
            px.phi, py.phi = c * px.phi + s * py.phi, c * py.phi - s * px.phi
            px.dphi, py.dphi = c * px.dphi + s * py.dphi, c * py.dphi - s * px.dphi
            px.dtheta, py.dtheta = c * px.dtheta + s * py.dtheta, c * py.dtheta - s * px.dtheta

    def _world_ball(self, psi: float, d_x: float, d_y: float) -> None:
        """Θ_w − θ += (R(ψ) − I) Δθ: the body-frame ball rotation Δθ turned into the world."""
        c = math.cos(psi)
        s = math.sin(psi)
        self._cw_x += (c - 1.0) * d_x - s * d_y
        self._cw_y += s * d_x + (c - 1.0) * d_y

    def _hold_torque(self, pl: Plane, tau: float) -> float:
        """Friction torque that keeps θ̈ = 0 (first row of Eq. 1 with θ̈ = 0)."""
        s = math.sin(pl.phi)
        c = math.cos(pl.phi)
        b = self._b
        bs2 = b * s * pl.dphi * pl.dphi
        ddphi = (bs2 + self._k * s + pl.tau_body_nm) / (self._ag + 2.0 * b * c)
        return tau + bs2 - (self._a + b * c) * ddphi

    def _step_plane(self, pl: Plane, h: float, e_half: float, e_full: float) -> None:
        i0 = pl.current_a
        it = pl.current_target_a
        if self._lag > 0.0:
            di = i0 - it
            i_half = it + di * e_half
            i_full = it + di * e_full
        else:
            i0 = i_half = i_full = it
        kt = self._kt
        dc = self._dc
        if dc > 0.0:
            dth = pl.dtheta
            band = self._band
            if dth == 0.0 or (-band < dth < band):
                hold_torque = self._hold_torque
                f_hold = hold_torque(pl, kt * i0)
                if -dc <= f_hold <= dc:
                    if dth != 0.0:
                        self._lock(pl)
                    ph0, dph0 = pl.phi, pl.dphi
                    self._stick(pl, h)
                    pl.current_a = i_full
                    f_end = hold_torque(pl, kt * i_full)
                    if -dc <= f_end <= dc:
                        pl.friction_nm = f_hold
                        pl.stuck = True
                        return
                    # Breaks away inside the sub-step: where the holding torque crosses
                    # ±D_c (linear in t), then slip for the rest of the sub-step.
                    sigma = 1.0 if f_end > 0.0 else -1.0
                    frac = (sigma * dc - f_hold) / (f_end - f_hold)
                    h1 = frac * h
                    pl.phi, pl.dphi = ph0, dph0
                    self._stick(pl, h1)
                    h2 = h - h1
                    self._slip(
                        pl,
                        h2,
                        kt * self._current_at(i0, it, h1),
                        kt * self._current_at(i0, it, h1 + 0.5 * h2),
                        kt * i_full,
                        dc * sigma,
                    )
                    if pl.dtheta * sigma < 0.0:  # (not seen in practice) straight back
                        self._lock(pl)
                    pl.friction_nm = dc * sigma
                    pl.stuck = False
                    return
                sigma = 1.0 if f_hold > 0.0 else -1.0  # breaks away in this direction
            else:
                sigma = 1.0 if dth > 0.0 else -1.0
            th0, ph0, dth0, dph0 = pl.theta, pl.phi, pl.dtheta, pl.dphi
            self._slip(pl, h, kt * i0, kt * i_half, kt * i_full, dc * sigma)
            pl.stuck = False
            pl.friction_nm = dc * sigma + self._dv * dth0
            dth1 = pl.dtheta
            if dth1 * sigma <= 0.0:  # θ̇ reached zero inside the sub-step
                self._slip_to_zero(pl, h, th0, ph0, dth0, dph0, i0, it, sigma)
        else:
            self._slip(pl, h, kt * i0, kt * i_half, kt * i_full, 0.0)
            pl.friction_nm = self._dv * pl.dtheta
        pl.current_a = i_full

    def _current_at(self, i0: float, it: float, t: float) -> float:
        return it + (i0 - it) * math.exp(-t / self._lag) if self._lag > 0.0 else it

    def _slip_to_zero(
        self,
        pl: Plane,
        h: float,
        th0: float,
        ph0: float,
        dth0: float,
        dph0: float,
        i0: float,
        it: float,
        sigma: float,
    ) -> None:
        """Redo the sub-step up to the zero crossing of θ̇, then continue from θ̇ = 0."""
        dth1 = pl.dtheta
        if dth0 * sigma <= 0.0:
            # Broke away from (near) rest and θ̇ came back against σ within one sub-step:
            # the joint is effectively stuck; keep the integrated pose, stop the joint.
            self._lock(pl)
            return
        # Regula falsi on the bracket [0, h] of θ̇(t) (σ θ̇(0) > 0 ≥ σ θ̇(h)); every
        # evaluation redoes the RK4 step from the start of the sub-step. θ̇ need not be
        # monotonic inside the bracket (the torque may still exceed D_c at first).
        kt = self._kt
        lo, f_lo, hi, f_hi = 0.0, dth0, 1.0, dth1
        frac = 1.0
        for _ in range(_CROSSING_ITERATIONS):
            frac = lo + (hi - lo) * f_lo / (f_lo - f_hi)
            h1 = frac * h
            pl.theta, pl.phi, pl.dtheta, pl.dphi = th0, ph0, dth0, dph0
            self._slip(
                pl,
                h1,
                kt * i0,
                kt * self._current_at(i0, it, 0.5 * h1),
                kt * self._current_at(i0, it, h1),
                self._dc * sigma,
            )
            d = pl.dtheta
            if -_CROSSING_TOL_RADPS < d < _CROSSING_TOL_RADPS:
                break
            if d * sigma > 0.0:
                lo, f_lo = frac, d
            else:
                hi, f_hi = frac, d
        self._lock(pl)  # removes the tiny residual θ̇ of the root finding
        h1 = frac * h
        h2 = h - h1
        if h2 <= 0.0:
            return
        i1 = self._current_at(i0, it, h1)
        f_hold = self._hold_torque(pl, kt * i1)
        if -self._dc <= f_hold <= self._dc:
            self._stick(pl, h2)
            pl.stuck = True
            pl.friction_nm = f_hold
            return
        sigma2 = 1.0 if f_hold > 0.0 else -1.0
        self._slip(
            pl,
            h2,
            kt * i1,
            kt * self._current_at(i0, it, h1 + 0.5 * h2),
            kt * self._current_at(i0, it, h),
            self._dc * sigma2,
        )
        if pl.dtheta * sigma2 < 0.0:  # reversed again within the same sub-step: stop
            self._lock(pl)

    def _lock(self, pl: Plane) -> None:
        """Stick the joint now: θ̇ → 0 by an internal impulse (Coulomb lock-up).

        The impulse acts on θ only (M Δq̇ = [J, 0]ᵀ), so the second row keeps the body's
        generalised momentum: Δφ̇ = −(m12/m22) Δθ̇. That makes the lock-up dissipative
        (ΔE = −½ θ̇² det M / m22) instead of creating energy from the cross term.
        """
        w = pl.dtheta
        if w != 0.0:
            c = math.cos(pl.phi)
            pl.dphi += (self._a + self._b * c) / (self._ag + 2.0 * self._b * c) * w
            pl.dtheta = 0.0

    def _slip(
        self, pl: Plane, h: float, tau0: float, tau_half: float, tau_full: float, f_c: float
    ) -> None:
        """One RK4 step of the full plane (Eq. 1) with Coulomb part ``f_c`` held fixed."""
        a = self._a
        b = self._b
        b2 = self._b2
        ag = self._ag
        k = self._k
        dv = self._dv
        tb = pl.tau_body_nm
        sin = math.sin
        cos = math.cos
        th, ph, w, v = pl.theta, pl.phi, pl.dtheta, pl.dphi

        # Stage 1 at (th, ph, w, v), t
        s = sin(ph)
        c = cos(ph)
        m12 = a + b * c
        m22 = ag + b2 * c
        cor = b * s * v * v
        r1 = tau0 + cor - f_c - dv * w
        r2 = cor + k * s + tb
        inv = 1.0 / (a * m22 - m12 * m12)
        k1w = (m22 * r1 - m12 * r2) * inv
        k1v = (a * r2 - m12 * r1) * inv
        k1t, k1p = w, v
        # Stage 2 at t + h/2
        hh = 0.5 * h
        w2 = w + hh * k1w
        v2 = v + hh * k1v
        ph2 = ph + hh * k1p
        s = sin(ph2)
        c = cos(ph2)
        m12 = a + b * c
        m22 = ag + b2 * c
        cor = b * s * v2 * v2
        r1 = tau_half + cor - f_c - dv * w2
        r2 = cor + k * s + tb
        inv = 1.0 / (a * m22 - m12 * m12)
        k2w = (m22 * r1 - m12 * r2) * inv
        k2v = (a * r2 - m12 * r1) * inv
        k2t, k2p = w2, v2
        # Stage 3 at t + h/2
        w3 = w + hh * k2w
        v3 = v + hh * k2v
        ph3 = ph + hh * k2p
        s = sin(ph3)
        c = cos(ph3)
        m12 = a + b * c
        m22 = ag + b2 * c
        cor = b * s * v3 * v3
        r1 = tau_half + cor - f_c - dv * w3
        r2 = cor + k * s + tb
        inv = 1.0 / (a * m22 - m12 * m12)
        k3w = (m22 * r1 - m12 * r2) * inv
        k3v = (a * r2 - m12 * r1) * inv
        k3t, k3p = w3, v3
        # Stage 4 at t + h
        w4 = w + h * k3w
        v4 = v + h * k3v
        ph4 = ph + h * k3p
        s = sin(ph4)
        c = cos(ph4)
        m12 = a + b * c
        m22 = ag + b2 * c
        cor = b * s * v4 * v4
        r1 = tau_full + cor - f_c - dv * w4
        r2 = cor + k * s + tb
        inv = 1.0 / (a * m22 - m12 * m12)
        k4w = (m22 * r1 - m12 * r2) * inv
        k4v = (a * r2 - m12 * r1) * inv

        h6 = h / 6.0
        pl.theta = th + h6 * (k1t + 2.0 * k2t + 2.0 * k3t + w4)
        pl.phi = ph + h6 * (k1p + 2.0 * k2p + 2.0 * k3p + v4)
        pl.dtheta = w + h6 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
        pl.dphi = v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)

    def _stick(self, pl: Plane, h: float) -> None:
        """One RK4 step with the joint stuck (θ̇ = θ̈ = 0): the robot pivots as one body.

        Second row of Eq. 1 with θ̈ = 0: m22(φ) φ̈ = β sin φ φ̇² + (β g / r) sin φ + τ_ext.
        """
        b = self._b
        b2 = self._b2
        ag = self._ag
        k = self._k
        tb = pl.tau_body_nm
        sin = math.sin
        cos = math.cos
        ph, v = pl.phi, pl.dphi
        hh = 0.5 * h

        s = sin(ph)
        k1v = (b * s * v * v + k * s + tb) / (ag + b2 * cos(ph))
        v2 = v + hh * k1v
        ph2 = ph + hh * v
        s = sin(ph2)
        k2v = (b * s * v2 * v2 + k * s + tb) / (ag + b2 * cos(ph2))
        v3 = v + hh * k2v
        ph3 = ph + hh * v2
        s = sin(ph3)
        k3v = (b * s * v3 * v3 + k * s + tb) / (ag + b2 * cos(ph3))
        v4 = v + h * k3v
        ph4 = ph + h * v3
        s = sin(ph4)
        k4v = (b * s * v4 * v4 + k * s + tb) / (ag + b2 * cos(ph4))
        h6 = h / 6.0
        pl.phi = ph + h6 * (v + 2.0 * v2 + 2.0 * v3 + v4)
        pl.dphi = v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)

    # --- observation (tests, sensors) ---------------------------------------------------

    def accelerations(self, axis: int) -> tuple[float, float]:
        """(θ̈, φ̈) of a plane now, with the friction of the last sub-step (for tests)."""
        pl = self.planes[axis]
        a, b, ag, k = self._a, self._b, self._ag, self._k
        s, c = math.sin(pl.phi), math.cos(pl.phi)
        m12 = a + b * c
        m22 = ag + 2.0 * b * c
        cor = b * s * pl.dphi * pl.dphi
        r1 = self._kt * pl.current_a + cor - pl.friction_nm
        r2 = cor + k * s + pl.tau_body_nm
        det = a * m22 - m12 * m12
        return (m22 * r1 - m12 * r2) / det, (a * r2 - m12 * r1) / det

    def energy_j(self, axis: int) -> float:
        """Mechanical energy of a plane (model.energy)."""
        pl = self.planes[axis]
        return model_energy(self.spec.model, pl.phi, pl.dtheta, pl.dphi)

    def tilt_rad(self) -> float:
        """Largest body angle of the two planes [rad]."""
        return max(abs(self.planes[0].phi), abs(self.planes[1].phi))

    # --- the node layer's view (sim/backend.py PlantBackend) ----------------------------

    def encoder_angle_rad(self, axis: int) -> float:
        """Ball angle θ relative to the body of a plane [rad] (what the encoder measures);
        axis 2: the body's yaw relative to the ball (= ψ: the floor holds the ball's yaw)."""
        return self.yaw if axis == 2 else self.planes[axis].theta

    def encoder_rate_radps(self, axis: int) -> float:
        """θ̇ of a plane [rad/s]; axis 2: ψ̇."""
        return self.dyaw if axis == 2 else self.planes[axis].dtheta

    def imu_truth(self, out: ImuSample) -> None:
        """True pitch = φ_x, roll = φ_y, body rates φ̇ (gyro, §8), yaw ψ in [−π, π) and ψ̇."""
        px, py = self.planes
        out.pitch_rad = px.phi
        out.roll_rad = py.phi
        out.pitch_rate_radps = px.dphi
        out.roll_rate_radps = py.dphi
        out.yaw_rad = wrap_angle(self.yaw)
        out.yaw_rate_radps = self.dyaw

    def yaw_rad(self) -> float:
        """Body yaw ψ [rad], unwrapped (it counts whole turns)."""
        return self.yaw

    def world_position_m(self) -> tuple[float, float]:
        """Ball position on the floor, world frame [m]: r (Θ_w + R(ψ) φ) (module docstring);
        without yaw r (θ + φ) per plane."""
        r = self.spec.model.r_ball_m
        px, py = self.planes
        if self.yaw == 0.0:
            return r * (px.theta + self._cw_x + px.phi), r * (py.theta + self._cw_y + py.phi)
        c = math.cos(self.yaw)
        s = math.sin(self.yaw)
        ax = c * px.phi - s * py.phi
        ay = s * px.phi + c * py.phi
        return r * (px.theta + self._cw_x + ax), r * (py.theta + self._cw_y + ay)


def wrap_angle(a_rad: float) -> float:
    """``a_rad`` wrapped into [−π, π) [rad]."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def encoder_counts(theta_rad: float, counts_per_rev: int) -> int:
    """Incremental-encoder reading of the ball angle: whole counts, floor (no rounding up)."""
    return math.floor(theta_rad * counts_per_rev / (2.0 * math.pi))


class ImuSample:
    """One IMU measurement: pitch = φ_x, roll = φ_y, yaw ψ and their rates [rad, rad/s]."""

    __slots__ = (
        "pitch_rad",
        "pitch_rate_radps",
        "roll_rad",
        "roll_rate_radps",
        "yaw_rad",
        "yaw_rate_radps",
    )

    def __init__(self) -> None:
        self.pitch_rad = 0.0
        self.roll_rad = 0.0
        self.pitch_rate_radps = 0.0
        self.roll_rate_radps = 0.0
        self.yaw_rad = 0.0
        self.yaw_rate_radps = 0.0


class ImuModel:
    """Body-angle sensor: truth + constant bias + white noise, ``latency_cycles`` late.

    Noise is drawn from a seeded numpy ``Generator`` in blocks (refilled every
    ``block`` samples) so a cycle costs list indexing, not a numpy call. Latency: the
    sample returned at cycle k is the one taken at cycle k − latency_cycles (the first
    samples repeat the initial one).
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        noise_rad: float = 0.0,
        rate_noise_radps: float = 0.0,
        bias_rad: float = 0.0,
        latency_cycles: int = 0,
        block: int = 1024,
        yaw_rng: np.random.Generator | None = None,
        yaw_noise_rad: float = 0.0,
        yaw_rate_noise_radps: float = 0.0,
    ) -> None:
        self._rng = rng
        self._noise = noise_rad
        self._rate_noise = rate_noise_radps
        self._bias = bias_rad
        self._block = block
        self._z: list[float] = []
        self._zi = 0
        # Yaw noise draws from its own stream, so the pitch/roll sequence stays the same.
        self._yaw_rng = yaw_rng if yaw_rng is not None else np.random.default_rng(0)
        self._yaw_noise = yaw_noise_rad
        self._yaw_rate_noise = yaw_rate_noise_radps
        self._zy: list[float] = []
        self._zyi = 0
        n = latency_cycles + 1
        self._ring = [ImuSample() for _ in range(n)]
        self._head = 0  # next slot to write
        self._filled = 0

    @classmethod
    def from_config(
        cls, cfg: HwConfig, rng: np.random.Generator, yaw_rng: np.random.Generator | None = None
    ) -> ImuModel:
        """IMU noise and bias [rad, rad/s], latency [cycles] from ``sim:``, drawing on ``rng``
        (yaw noise on ``yaw_rng``)."""
        sim = cfg.sim
        return cls(
            rng,
            noise_rad=math.radians(sim.imu_noise_deg),
            rate_noise_radps=math.radians(sim.imu_rate_noise_dps),
            bias_rad=math.radians(sim.imu_bias_deg),
            latency_cycles=sim.imu_latency_cycles,
            yaw_rng=yaw_rng,
            yaw_noise_rad=math.radians(sim.imu_yaw_noise_deg),
            yaw_rate_noise_radps=math.radians(sim.imu_yaw_rate_noise_dps),
        )

    def _normal_yaw(self) -> float:
        if self._zyi >= len(self._zy):
            self._zy = self._yaw_rng.standard_normal(self._block).tolist()
            self._zyi = 0
        z = self._zy[self._zyi]
        self._zyi += 1
        return z

    def _normal(self) -> float:
        if self._zi >= len(self._z):
            self._z = self._rng.standard_normal(self._block).tolist()
            self._zi = 0
        z = self._z[self._zi]
        self._zi += 1
        return z

    def sample(self, plant: PlantBackend) -> ImuSample:
        """Measure now; returns the (possibly delayed) sample to report this cycle."""
        slot = self._ring[self._head]
        plant.imu_truth(slot)
        n, nr, bias = self._noise, self._rate_noise, self._bias
        i = self._zi
        if n > 0.0 and nr > 0.0 and i + 4 <= len(self._z):
            # the four draws of the block at once (the same numbers as four _normal calls)
            z0, z1, z2, z3 = self._z[i : i + 4]
            self._zi = i + 4
            slot.pitch_rad = slot.pitch_rad + bias + n * z0
            slot.roll_rad = slot.roll_rad + bias + n * z1
            slot.pitch_rate_radps += nr * z2
            slot.roll_rate_radps += nr * z3
        else:
            # (truth + bias) + noise, in this order: the sums are bit-for-bit those of before
            slot.pitch_rad = slot.pitch_rad + bias + (n * self._normal() if n > 0.0 else 0.0)
            slot.roll_rad = slot.roll_rad + bias + (n * self._normal() if n > 0.0 else 0.0)
            slot.pitch_rate_radps += nr * self._normal() if nr > 0.0 else 0.0
            slot.roll_rate_radps += nr * self._normal() if nr > 0.0 else 0.0
        ny, nyr = self._yaw_noise, self._yaw_rate_noise
        if ny > 0.0:
            slot.yaw_rad = wrap_angle(slot.yaw_rad + ny * self._normal_yaw())
        if nyr > 0.0:
            slot.yaw_rate_radps += nyr * self._normal_yaw()
        size = len(self._ring)
        self._head = (self._head + 1) % size
        if self._filled < size:
            self._filled += 1
        if self._filled < size:  # not enough history yet: the oldest sample there is
            return self._ring[0]
        return self._ring[self._head]  # the oldest = latency_cycles ago
