"""Trajectory optimisation (paper §IV–V, docs/DESIGN.md §2): ``exact`` and ``nelder-mead``.

Both plan the two planes together with a shared duration t_f (the paper's 3-D planner).

``exact`` (default)
    For a given t_f each plane's terminal conditions are two equations in its two sech
    amplitudes, solved by Newton's method with the analytic Jacobian (Eq. 12 is linear in
    the amplitudes, Eq. 8 is differentiated by hand, the ball comes from the fixed-grid
    quadrature of :mod:`.ball`). The terminal map is nearly linear for small tilts, so
    Newton converges in 2–4 steps to round-off. The remaining freedom, t_f, minimises

        J = w3 · t_f + w4 · ∫ (τ_x² + τ_y²) dt                            (Eq. 10/13)

    subject to the limits (tilt, current via Eq. 14, floor speed). Once t_f is chosen it is
    rounded to a whole number of control periods and the amplitudes are solved again on
    the plan's own output grid, so the *written plan* meets the goal to round-off.

``nelder-mead``
    The paper's method, kept to reproduce and compare: the penalty objective of Eq. 10/13
    (large w1, w2 in place of the terminal constraints), scipy's Nelder–Mead with MATLAB
    ``fminsearch`` defaults, and the ball from an adaptive RK45 solve at MATLAB ``ode45``
    default tolerances (rtol 1e-3, atol 1e-6).

Effort term: τ is Eq. 14 *without* the friction part. Coulomb friction adds an almost
constant D_c² per plane for every second the ball rolls (a hidden time weight) and is
discontinuous where θ̇ changes sign, which would make J non-smooth in the parameters.
The current limit is checked with the full Eq. 14 torque, friction included.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import HwConfig, Limits, config_to_dict
from ..errors import PlanError
from ..model import ModelParams, ball_acceleration_array
from .ball import Quadrature, ball_on_grid, dot, terminal_state
from .planfile import PLAN_FRAME, SCHEMA, Plan
from .trajectory import K_SECH, Eq12, basis

ProgressFn = Callable[[int, float, float], None]  # (iteration, objective, residual)

INNER_INTERVALS = 64  # quadrature intervals per segment inside the optimiser
CHECK_INTERVALS = 256  # grid on which limits are checked inside the optimiser
LIMIT_MARGIN = 0.98  # the optimiser keeps this fraction of each limit (output-grid slack)
NEWTON_TOL_M = 1e-13  # Newton stops when both residuals (m, m/s) are below this
NEWTON_MAX_ITER = 30
AT_REST_RADPS = 1e-6  # |θ̇| below this counts as at rest: no Coulomb torque in τ_ff
# MATLAB ode45 defaults. MaxStep (0.1 of the span) matters: without it RK45 takes huge
# steps over the flat start and never sees the first sech bump.
ODE45_RTOL, ODE45_ATOL, ODE45_MAX_STEP_FRACTION = 1e-3, 1e-6, 0.1
METHODS = ("exact", "nelder-mead")


@dataclass(frozen=True)
class Weights:
    """Objective weights (Eq. 10/13).

    w1 [1/rad²], w2 [s²/rad²]: terminal penalties (``nelder-mead`` only; ``exact`` meets
    the terminal conditions as equalities). w3 [1/s]: time. w4 [1/(N²·m²·s)]: effort.
    With the defaults the optimal duration grows like √distance and the peak tilt is
    about 1° whatever the distance (1 m per plane: t_f ≈ 14 s, the paper found 19.5 s).
    """

    w1: float = 1.0e3
    w2: float = 1.0e3
    w3: float = 1.0
    w4: float = 0.5

    def as_dict(self) -> dict[str, float]:
        """The weights w1..w4 by name (units in the class docstring)."""
        return {"w1": self.w1, "w2": self.w2, "w3": self.w3, "w4": self.w4}


DEFAULT_WEIGHTS = Weights()


@dataclass(frozen=True)
class Boundary:
    """Floor state and body angle state of both planes at a segment end (columns x, y)."""

    pos_m: tuple[float, float]
    vel_mps: tuple[float, float] = (0.0, 0.0)
    phi_rad: tuple[float, float] = (0.0, 0.0)
    dphi_radps: tuple[float, float] = (0.0, 0.0)

    def theta(self, r_m: float, i: int) -> tuple[float, float]:
        """Ball angle and rate (relative to the body) that this state implies: x = r(θ+φ)."""
        return (
            self.pos_m[i] / r_m - self.phi_rad[i],
            self.vel_mps[i] / r_m - self.dphi_radps[i],
        )


@dataclass(frozen=True)
class Segment:
    """One planned segment: its duration and one Eq. 12 trajectory per plane."""

    t_f_s: float
    planes: tuple[Eq12, Eq12]

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form: t_f_s [s] and each plane's Eq. 12 parameters (units in the keys)."""
        return {
            "t_f_s": self.t_f_s,
            "planes": [
                {
                    "a1_rad": tr.a1_rad,
                    "a2_rad": tr.a2_rad,
                    "phi0_rad": tr.phi0_rad,
                    "dphi0_radps": tr.dphi0_radps,
                    "phif_rad": tr.phif_rad,
                    "dphif_radps": tr.dphif_radps,
                    "k": tr.k,
                    "cubic": list(tr.cubic_coefficients()),
                }
                for tr in self.planes
            ],
        }


@dataclass
class SolveInfo:
    """What the optimiser reports (goes into the plan's meta.planner)."""

    method: str
    objective: float = math.nan
    iterations: int = 0
    evaluations: int = 0
    newton_iterations: int = 0
    extra: dict[str, object] = field(default_factory=dict)


# --- Eq. 8 and its partial derivatives (analytic Jacobian of the terminal map) --------


def _eq8_with_partials(
    p: ModelParams, phi: np.ndarray, dphi: np.ndarray, ddphi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """θ̈ = F(φ, φ̇, φ̈) of Eq. 8 and ∂F/∂φ, ∂F/∂φ̇, ∂F/∂φ̈."""
    a, b, g = p.alpha, p.beta, p.gamma
    s, c = np.sin(phi), np.cos(phi)
    den = a + b * c
    num = b * (p.g_mps2 / p.r_ball_m) * s + b * s * dphi * dphi - (a + g + 2.0 * b * c) * ddphi
    f = num / den
    dnum_dphi = b * (p.g_mps2 / p.r_ball_m) * c + b * c * dphi * dphi + 2.0 * b * s * ddphi
    f_phi = dnum_dphi / den + num * b * s / (den * den)
    f_dphi = 2.0 * b * s * dphi / den
    f_ddphi = -(a + g + 2.0 * b * c) / den
    return f, f_phi, f_dphi, f_ddphi


def _inertial_torque(
    p: ModelParams, phi: np.ndarray, dphi: np.ndarray, ddphi: np.ndarray, ddtheta: np.ndarray
) -> np.ndarray:
    """Eq. 14 without friction: α θ̈ + (α + β cos φ) φ̈ − β sin φ φ̇²."""
    a, b = p.alpha, p.beta
    return a * ddtheta + (a + b * np.cos(phi)) * ddphi - b * np.sin(phi) * dphi * dphi


def plan_torque(
    p: ModelParams,
    phi: np.ndarray,
    dphi: np.ndarray,
    ddphi: np.ndarray,
    ddtheta: np.ndarray,
    dtheta: np.ndarray,
) -> np.ndarray:
    """Full Eq. 14 feedforward torque; a ball at rest (|θ̇| < AT_REST) gets no Coulomb part."""
    moving = np.abs(dtheta) > AT_REST_RADPS
    coulomb = p.d_coulomb_nm * np.where(moving, np.sign(dtheta), 0.0)
    return _inertial_torque(p, phi, dphi, ddphi, ddtheta) + coulomb + p.d_viscous_nms * dtheta


class _SegmentBasis:
    """Eq. 12's basis sampled at a quadrature's nodes for one duration (cached per call)."""

    def __init__(self, quad: Quadrature, t_f_s: float) -> None:
        self.quad = quad
        self.t_f_s = t_f_s
        self.B, self.dB, self.ddB = basis(t_f_s * quad.xi, t_f_s)


def solve_plane(
    p: ModelParams,
    sb: _SegmentBasis,
    start: tuple[float, float, float, float],
    end: tuple[float, float, float, float],
    a_init: tuple[float, float] = (0.0, 0.0),
) -> tuple[float, float, float, float, int]:
    """Newton on (a1, a2) so that x(t_f) and ẋ(t_f) hit ``end``'s floor state.

    ``start``/``end`` are (pos_m, vel_mps, phi_rad, dphi_radps) of one plane. Returns
    (a1, a2, pos residual m, vel residual m/s, iterations).
    """
    r = p.r_ball_m
    x0, v0, phi0, dphi0 = start
    xf, vf, phif, dphif = end
    theta0, dtheta0 = x0 / r - phi0, v0 / r - dphi0
    target = np.array([xf / r - phif, vf / r - dphif])
    T, quad = sb.t_f_s, sb.quad
    a = np.array(a_init, dtype=float)
    res_m = np.array([math.inf, math.inf])
    for it in range(1, NEWTON_MAX_ITER + 1):
        w = np.array([a[0], a[1], phi0, dphi0, phif, dphif])
        phi = np.einsum("i,ij->j", w, sb.B)  # Eq. 12 is linear in w
        dphi = np.einsum("i,ij->j", w, sb.dB)
        ddphi = np.einsum("i,ij->j", w, sb.ddB)
        f, f_phi, f_dphi, f_ddphi = _eq8_with_partials(p, phi, dphi, ddphi)
        th_f, dth_f = terminal_state(p, quad, T, f, theta0, dtheta0)
        res = np.array([th_f, dth_f]) - target
        res_m = r * res
        if abs(res_m[0]) < NEWTON_TOL_M and abs(res_m[1]) < NEWTON_TOL_M:
            return float(a[0]), float(a[1]), float(res_m[0]), float(res_m[1]), it - 1
        # ∂θ̈/∂a_i at the nodes, then the same two quadratures as the terminal state
        dd_da = f_phi * sb.B[:2] + f_dphi * sb.dB[:2] + f_ddphi * sb.ddB[:2]
        J = np.array(
            [
                T * T * np.einsum("ij,j->i", dd_da, quad.w_pos),
                T * np.einsum("ij,j->i", dd_da, quad.w),
            ]
        )
        try:
            step = np.linalg.solve(J, res)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(step)):
            break
        a = a - step
    raise PlanError(
        f"Newton did not converge for t_f = {T:.4g} s (residual {abs(res_m[0]):.3g} m): "
        "the move is too aggressive for this duration"
    )


# --- limits ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Peaks:
    """Peaks along a segment: tilt [rad], current per axis [A], floor speed [m/s]."""

    tilt_rad: float  # max of the tilt norm √(φx² + φy²)
    current_a: tuple[float, float]  # max |τ| / torque_per_amp per axis, Eq. 14
    speed_mps: float  # max floor speed norm

    def ratio(self, limits: Limits, margin: float = 1.0) -> float:
        """Largest peak / limit ratio (≤ 1 is feasible)."""
        return (
            max(
                self.tilt_rad / math.radians(limits.max_tilt_deg),
                max(self.current_a) / limits.max_current_a,
                self.speed_mps / limits.max_speed_mps,
            )
            / margin
        )


def peaks_of(phi: np.ndarray, vel: np.ndarray, tau: np.ndarray, limits: Limits) -> Peaks:
    """Peaks of (N, 2) columns."""
    return Peaks(
        tilt_rad=float(np.max(np.hypot(phi[:, 0], phi[:, 1]))),
        current_a=tuple(float(v) for v in np.max(np.abs(tau), axis=0) / limits.torque_per_amp_nm),
        speed_mps=float(np.max(np.hypot(vel[:, 0], vel[:, 1]))),
    )


# --- sampling a chain of segments onto the control-rate grid -------------------------


@dataclass(frozen=True)
class Sampled:
    """A plan's columns on the output grid (one row per control cycle)."""

    t: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    ddphi: np.ndarray
    theta: np.ndarray
    dtheta: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    tau_ff: np.ndarray
    junction_rows: tuple[int, ...]  # row index of every segment end


def sample_segments(
    p: ModelParams, segments: list[Segment], rate_hz: float, start: Boundary
) -> Sampled:
    """Evaluate a chain on t = i / rate_hz. Segment durations must be whole periods.

    θ, θ̇ are carried across the junctions from the quadrature itself (continuous by
    construction); φ̈ and τ_ff at a junction row come from the segment that starts there.
    """
    r = p.r_ball_m
    counts = [round(s.t_f_s * rate_hz) for s in segments]
    n_rows = sum(counts) + 1
    cols = {k: np.empty((n_rows, 2)) for k in ("phi", "dphi", "ddphi", "theta", "dtheta")}
    theta0 = [start.theta(r, i)[0] for i in range(2)]
    dtheta0 = [start.theta(r, i)[1] for i in range(2)]
    row = 0
    junctions = []
    for seg, n in zip(segments, counts, strict=True):
        t_local = np.arange(n + 1) / rate_hz
        for i, tr in enumerate(seg.planes):
            phi, dphi, ddphi = tr.evaluate(t_local)
            theta, dtheta = ball_on_grid(p, t_local, tr.evaluate, theta0[i], dtheta0[i])
            sl = slice(row, row + n + 1)
            cols["phi"][sl, i] = phi
            cols["dphi"][sl, i] = dphi
            cols["ddphi"][sl, i] = ddphi
            cols["theta"][sl, i] = theta
            cols["dtheta"][sl, i] = dtheta
            theta0[i], dtheta0[i] = float(theta[-1]), float(dtheta[-1])
        row += n
        junctions.append(row)
    t = np.arange(n_rows) / rate_hz
    phi, dphi, ddphi = cols["phi"], cols["dphi"], cols["ddphi"]
    theta, dtheta = cols["theta"], cols["dtheta"]
    ddtheta = ball_acceleration_array(p, phi, dphi, ddphi)  # Eq. 8
    tau = plan_torque(p, phi, dphi, ddphi, ddtheta, dtheta)  # Eq. 14
    return Sampled(
        t=t,
        phi=phi,
        dphi=dphi,
        ddphi=ddphi,
        theta=theta,
        dtheta=dtheta,
        pos=r * (theta + phi),  # relative to where the plan starts (start.pos_m = 0)
        vel=r * (dtheta + dphi),
        tau_ff=tau,
        junction_rows=tuple(junctions),
    )


# --- exact method ----------------------------------------------------------------------


class ExactSegment:
    """Solve one segment for both planes for any duration; evaluate cost and limit peaks."""

    def __init__(
        self,
        p: ModelParams,
        start: Boundary,
        end: Boundary,
        info: SolveInfo,
        quad: Quadrature | None = None,
    ) -> None:
        self.p = p
        self.start = start
        self.end = end
        self.info = info
        self.quad = quad or Quadrature(INNER_INTERVALS)
        self.reached: Boundary = end  # floor state actually reached by the last solve
        self.last_a: list[tuple[float, float]] = [(0.0, 0.0), (0.0, 0.0)]  # warm start

    def _ends(self, i: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        s, e = self.start, self.end
        return (
            (s.pos_m[i], s.vel_mps[i], s.phi_rad[i], s.dphi_radps[i]),
            (e.pos_m[i], e.vel_mps[i], e.phi_rad[i], e.dphi_radps[i]),
        )

    def solve(self, t_f_s: float, quad: Quadrature | None = None) -> tuple[Segment, float]:
        """Amplitudes for this duration; returns the segment and the worst residual [m]."""
        sb = _SegmentBasis(quad or self.quad, t_f_s)
        planes = []
        worst = 0.0
        pos, vel = [0.0, 0.0], [0.0, 0.0]
        for i in range(2):
            st, en = self._ends(i)
            a1, a2, rp, rv, its = solve_plane(self.p, sb, st, en, self.last_a[i])
            self.last_a[i] = (a1, a2)
            self.info.newton_iterations += its
            worst = max(worst, abs(rp), abs(rv))
            pos[i], vel[i] = en[0] + rp, en[1] + rv
            planes.append(Eq12(t_f_s, a1, a2, st[2], st[3], en[2], en[3]))
        self.info.evaluations += 1
        self.reached = Boundary(
            (pos[0], pos[1]), (vel[0], vel[1]), self.end.phi_rad, self.end.dphi_radps
        )
        return Segment(t_f_s, (planes[0], planes[1])), worst

    def effort(self, seg: Segment) -> float:
        """∫ (τx² + τy²) dt, τ = Eq. 14 without friction, on the inner quadrature."""
        t = seg.t_f_s * self.quad.xi
        total = 0.0
        for tr in seg.planes:
            phi, dphi, ddphi = tr.evaluate(t)
            dd = ball_acceleration_array(self.p, phi, dphi, ddphi)
            tau = _inertial_torque(self.p, phi, dphi, ddphi, dd)
            total += seg.t_f_s * dot(self.quad.w, tau * tau)
        return total

    def peaks(self, seg: Segment, limits: Limits) -> Peaks:
        """Peaks of ``seg`` on CHECK_INTERVALS + 1 uniform samples of [0, t_f]."""
        t = np.linspace(0.0, seg.t_f_s, CHECK_INTERVALS + 1)
        return peaks_on(self.p, seg, t, self.start, limits)


def peaks_on(p: ModelParams, seg: Segment, t: np.ndarray, start: Boundary, limits: Limits) -> Peaks:
    """Peaks of ``seg`` from ``start``, sampled at the times ``t`` [s]."""
    phi = np.empty((t.size, 2))
    vel = np.empty((t.size, 2))
    tau = np.empty((t.size, 2))
    for i, tr in enumerate(seg.planes):
        th0, dth0 = start.theta(p.r_ball_m, i)
        f, df, ddf = tr.evaluate(t)
        _, dth = ball_on_grid(p, t, tr.evaluate, th0, dth0)
        dd = ball_acceleration_array(p, f, df, ddf)
        phi[:, i] = f
        vel[:, i] = p.r_ball_m * (dth + df)
        tau[:, i] = plan_torque(p, f, df, ddf, dd, dth)
    return peaks_of(phi, vel, tau, limits)


def quantize_duration(t_f_s: float, rate_hz: float) -> float:
    """Round a duration to a whole number (≥ 1) of control periods."""
    return max(1, round(t_f_s * rate_hz)) / rate_hz


def finalize_segment(ex: ExactSegment, t_f_s: float, rate_hz: float) -> tuple[Segment, float]:
    """Re-solve on the output grid's own intervals so the written plan meets the goal."""
    n = round(t_f_s * rate_hz)
    return ex.solve(n / rate_hz, Quadrature(n))


def plan_static_exact(
    cfg: HwConfig,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    *,
    t_f_s: float | None = None,
    weights: Weights = DEFAULT_WEIGHTS,
    progress: ProgressFn | None = None,
) -> tuple[list[Segment], SolveInfo]:
    """Static → static with terminal equalities; t_f minimises J under the limits."""
    p, limits, rate = cfg.model, cfg.limits, cfg.control.rate_hz
    info = SolveInfo("exact")
    start = Boundary((0.0, 0.0))
    end = Boundary((goal_xy[0] - start_xy[0], goal_xy[1] - start_xy[1]))
    ex = ExactSegment(p, start, end, info)
    it = [0]

    def cost(T: float) -> float:
        seg, res = ex.solve(T)
        j = weights.w3 * T + weights.w4 * ex.effort(seg)
        it[0] += 1
        if progress is not None:
            progress(it[0], j, res)
        return j

    if t_f_s is None:
        if weights.w3 <= 0.0:
            raise PlanError("weight w3 must be > 0 for a free t_f (use a fixed --tf)")
        T_opt = _optimal_duration(ex, cost, weights)
        T_opt = _respect_limits(ex, T_opt, limits)
    else:
        T_opt = t_f_s
    T_q = quantize_duration(T_opt, rate)
    seg, _ = finalize_segment(ex, T_q, rate)
    info.objective = weights.w3 * T_q + weights.w4 * ex.effort(seg)
    info.iterations = it[0]
    return [seg], info


def _optimal_duration(ex: ExactSegment, cost: Callable[[float], float], weights: Weights) -> float:
    """Minimise J(t_f). Effort ∝ 1/t_f³ for small tilts, so J ≈ w3 T + w4 C/T³ has its
    minimum at T* = (3 w4 C / w3)^¼; a bounded Brent search on log T refines it."""
    T_ref = 10.0
    seg, _ = ex.solve(T_ref)
    C = ex.effort(seg) * T_ref**3
    if C <= 0.0:
        raise PlanError("goal equals start: nothing to plan")
    T_star = (3.0 * weights.w4 * C / weights.w3) ** 0.25
    x = minimize_bounded(
        lambda lt: cost(math.exp(lt)),
        math.log(T_star / 2.0),
        math.log(T_star * 2.0),
        xatol=1e-5,
    )
    return math.exp(x)


def minimize_bounded(
    f: Callable[[float], float], lo: float, hi: float, *, xatol: float = 1e-5, maxiter: int = 500
) -> float:
    """Bounded Brent minimisation of ``f`` on [lo, hi]: the argument of the minimum.

    Step for step scipy's ``minimize_scalar(method="bounded")`` (``fminbound``, Brent's
    golden-section/parabolic search; scipy/optimize/_optimize.py, BSD licence), in plain
    floats so the exact planner starts without importing scipy.optimize (README
    "Start-up"); tests/planner/test_minimize_bounded.py holds them equal bit for bit.
    """
    sqrt_eps = math.sqrt(2.2e-16)
    golden_mean = 0.5 * (3.0 - math.sqrt(5.0))
    a, b = lo, hi
    fulc = a + golden_mean * (b - a)
    nfc, xf = fulc, fulc
    rat = e = 0.0
    x = xf
    fx = f(x)
    num = 1
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = sqrt_eps * abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    while abs(xf - xm) > (tol2 - 0.5 * (b - a)):
        golden = True
        if abs(e) > tol1:  # try a parabolic fit
            golden = False
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            r = e
            e = rat
            if abs(p) < abs(0.5 * q * r) and p > q * (a - xf) and p < q * (b - xf):
                rat = (p + 0.0) / q
                x = xf + rat
                if (x - a) < tol2 or (b - x) < tol2:
                    rat = tol1 * (_sign(xm - xf) + (1.0 if xm - xf == 0 else 0.0))
            else:
                golden = True
        if golden:
            e = (a - xf) if xf >= xm else (b - xf)
            rat = golden_mean * e
        si = _sign(rat) + (1.0 if rat == 0 else 0.0)
        x = xf + si * max(abs(rat), tol1)
        fu = f(x)
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if fu <= fnfc or nfc == xf:
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif fu <= ffulc or fulc == xf or fulc == nfc:  # noqa: SIM109 - as scipy (NaN)
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= maxiter:
            break
    return float(xf)


def _sign(v: float) -> float:
    """numpy's sign for a float: −1, 0 or +1 (NaN stays NaN)."""
    return 1.0 if v > 0 else -1.0 if v < 0 else (0.0 if v == 0 else v)


def _respect_limits(ex: ExactSegment, T: float, limits: Limits) -> float:
    """Lengthen t_f until every peak is within LIMIT_MARGIN of its limit."""

    def excess(T_: float) -> float:
        try:
            seg, _ = ex.solve(T_)
        except PlanError:
            return 1.0
        return ex.peaks(seg, limits).ratio(limits, LIMIT_MARGIN) - 1.0

    if excess(T) <= 0.0:
        return T
    T_hi = T
    for _ in range(40):
        T_hi *= 1.5
        if excess(T_hi) <= 0.0:
            break
    else:
        raise PlanError("no duration meets the limits (check limits in the hardware config)")
    from scipy.optimize import brentq  # only when the limits lengthen t_f

    return float(brentq(excess, T, T_hi, xtol=1e-4)) + 1e-4


def limit_message(pk: Peaks, limits: Limits, T: float) -> str:
    """Error text for duration ``T`` [s]: peak tilt [°], current [A], speed [m/s] vs limits."""
    return (
        f"t_f = {T:.3f} s violates the limits: peak tilt {math.degrees(pk.tilt_rad):.2f}° "
        f"(limits.max_tilt_deg {limits.max_tilt_deg}), peak current "
        f"{max(pk.current_a):.2f} A (limits.max_current_a {limits.max_current_a}), "
        f"peak speed {pk.speed_mps:.3f} m/s (limits.max_speed_mps {limits.max_speed_mps})"
    )


# --- nelder-mead (the paper's method) -------------------------------------------------


def _nm_rhs(p: ModelParams, tr: tuple[Eq12, Eq12], w3: float, w4: float):
    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        out = np.empty(5)
        tau_sq = 0.0
        for i in range(2):
            phi, dphi, ddphi = tr[i].evaluate(t)
            dd = float(ball_acceleration_array(p, phi, dphi, ddphi))
            tau = float(_inertial_torque(p, phi, dphi, ddphi, dd))
            out[2 * i] = y[2 * i + 1]
            out[2 * i + 1] = dd
            tau_sq += tau * tau
        out[4] = w3 + w4 * tau_sq  # running cost of Eq. 10/13
        return out

    return rhs


def nm_objective(
    p: ModelParams, x: np.ndarray, target_rad: tuple[float, float], weights: Weights
) -> tuple[float, np.ndarray]:
    """Eq. 13 for parameters x = (a1x°, a2x°, a1y°, a2y°, t_f s) via RK45 at ode45 tolerances.

    Returns J and the terminal [θx, θ̇x, θy, θ̇y].
    """
    T = float(x[4])
    if not math.isfinite(T) or T <= 0.1:
        return math.inf, np.full(4, math.nan)
    tr = (
        Eq12(T, math.radians(x[0]), math.radians(x[1])),
        Eq12(T, math.radians(x[2]), math.radians(x[3])),
    )
    from scipy.integrate import solve_ivp  # the paper's method only: ode45's RK45

    sol = solve_ivp(
        _nm_rhs(p, tr, weights.w3, weights.w4),
        (0.0, T),
        np.zeros(5),
        method="RK45",
        rtol=ODE45_RTOL,
        atol=ODE45_ATOL,
        max_step=ODE45_MAX_STEP_FRACTION * T,
    )
    y = sol.y[:, -1]
    j = float(y[4])
    for i in range(2):
        j += weights.w1 * (y[2 * i] - target_rad[i]) ** 2 + weights.w2 * y[2 * i + 1] ** 2
    return j, y[:4]


PAPER_START = (0.35, -0.35, 15.0)  # (φ_a1°, φ_a2°, t_f s) the paper started from, 1 m move


def plan_static_nelder_mead(
    cfg: HwConfig,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    *,
    t_f_s: float | None = None,
    weights: Weights = DEFAULT_WEIGHTS,
    progress: ProgressFn | None = None,
    x0: tuple[float, ...] | None = None,
) -> tuple[list[Segment], SolveInfo]:
    """The paper's penalty + Nelder–Mead planner (5 parameters; 4 with a fixed t_f).

    The default start scales the paper's (0.35°, −0.35°, 15 s) by each plane's distance.
    """
    p, rate = cfg.model, cfg.control.rate_hz
    d = (goal_xy[0] - start_xy[0], goal_xy[1] - start_xy[1])
    if d == (0.0, 0.0):
        raise PlanError("goal equals start: nothing to plan")
    target = (d[0] / p.r_ball_m, d[1] / p.r_ball_m)
    a1, a2, T0 = PAPER_START
    if x0 is None:
        x0 = (a1 * d[0], a2 * d[0], a1 * d[1], a2 * d[1], T0 if t_f_s is None else t_f_s)
    # A plane that does not move keeps zero amplitudes (its optimum, by symmetry): the
    # paper's 1-D experiment is then exactly its 3-parameter search.
    moving = [i for i in range(2) if d[i] != 0.0]
    free = [j for i in moving for j in (2 * i, 2 * i + 1)] + ([4] if t_f_s is None else [])
    full0 = np.array(x0, dtype=float)
    if t_f_s is not None:
        full0[4] = t_f_s
    info = SolveInfo("nelder-mead")
    it = [0]

    def expand(z: np.ndarray) -> np.ndarray:
        full = np.zeros(5)
        full[4] = full0[4]
        full[free] = z
        return full

    def f(z: np.ndarray) -> float:
        j, _ = nm_objective(p, expand(z), target, weights)
        info.evaluations += 1
        return j

    def cb(zk: np.ndarray) -> None:
        it[0] += 1
        if progress is not None:
            j, y = nm_objective(p, expand(zk), target, weights)
            res = max(abs(y[0] - target[0]), abs(y[2] - target[1])) * p.r_ball_m
            progress(it[0], j, res)

    n = len(free)
    from scipy.optimize import minimize  # the paper's method only: fminsearch

    res = minimize(
        f,
        full0[free],
        method="Nelder-Mead",
        callback=cb,
        # MATLAB fminsearch defaults
        options={"xatol": 1e-4, "fatol": 1e-4, "maxiter": 200 * n, "maxfev": 200 * n},
    )
    x = expand(res.x)
    T_q = quantize_duration(float(x[4]), rate)
    seg = Segment(
        T_q,
        (
            Eq12(T_q, math.radians(x[0]), math.radians(x[1])),
            Eq12(T_q, math.radians(x[2]), math.radians(x[3])),
        ),
    )
    info.objective = float(res.fun)
    info.iterations = int(res.nit)
    info.extra = {
        "x_deg_s": [float(v) for v in x],
        "x0_deg_s": [float(v) for v in x0],
        "converged": bool(res.success),
        "message": str(res.message),
        "ode": {
            "method": "RK45",
            "rtol": ODE45_RTOL,
            "atol": ODE45_ATOL,
            "max_step_fraction": ODE45_MAX_STEP_FRACTION,
        },
    }
    return [seg], info


# --- plans ------------------------------------------------------------------------------


def build_plan(
    cfg: HwConfig,
    segments: list[Segment],
    info: SolveInfo,
    *,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    vias: list[Boundary] | None = None,
    weights: Weights,
) -> Plan:
    """Sample the segments at the control rate and attach the docs/DESIGN.md §6.1 metadata.

    ``vias`` are the middle configurations in floor coordinates (like ``start_xy`` and
    ``goal_xy``); the plan's ``pos`` is relative to the start.
    """
    p, rate = cfg.model, cfg.control.rate_hz
    vias = vias or []
    s = sample_segments(p, segments, rate, Boundary((0.0, 0.0)))
    goal_rel = np.array(goal_xy) - np.array(start_xy)
    pos_err = s.pos[-1] - goal_rel
    vel_err = s.vel[-1]
    via_res = []
    for via, row in zip(vias, s.junction_rows[:-1], strict=True):
        via_res.append(
            {
                "t_s": float(s.t[row]),
                "pos_m": (s.pos[row] - (np.array(via.pos_m) - np.array(start_xy))).tolist(),
                "vel_mps": (s.vel[row] - np.array(via.vel_mps)).tolist(),
            }
        )
    worst_pos = max([float(np.abs(pos_err).max())] + [max(map(abs, v["pos_m"])) for v in via_res])
    worst_vel = max([float(np.abs(vel_err).max())] + [max(map(abs, v["vel_mps"])) for v in via_res])
    pk = peaks_of(s.phi, s.vel, s.tau_ff, cfg.limits)
    if pk.ratio(cfg.limits) > 1.0:  # on the plan's own rows, before anything is written
        raise PlanError(limit_message(pk, cfg.limits, float(s.t[-1])))
    meta = {
        "schema": SCHEMA,
        "rate_hz": rate,
        "model": p.planar_dict(),  # what the plan depends on (Table I)
        "limits": config_to_dict(cfg.limits),
        "planner": {
            "method": info.method,
            "parameters": {
                "k": K_SECH,
                "weights": weights.as_dict(),
                "segments": [seg.as_dict() for seg in segments],
                **info.extra,
            },
            "objective": info.objective,
            "iterations": info.iterations,
            "evaluations": info.evaluations,
            "newton_iterations": info.newton_iterations,
            "residuals": {
                "pos_m": pos_err.tolist(),
                "vel_mps": vel_err.tolist(),
                "vias": via_res,
                "max_pos_m": worst_pos,
                "max_vel_mps": worst_vel,
            },
        },
        "start": {"pos_m": list(start_xy), "vel_mps": [0.0, 0.0]},
        "vias": [
            {"pos_m": list(v.pos_m), "vel_mps": list(v.vel_mps), "t_s": r["t_s"]}
            for v, r in zip(vias, via_res, strict=True)
        ],
        "goal": {"pos_m": list(goal_xy), "vel_mps": [0.0, 0.0]},
        "t_f": float(s.t[-1]),
        "peaks": {
            "tilt_deg": math.degrees(pk.tilt_rad),
            "current_a": list(pk.current_a),
            "speed_mps": pk.speed_mps,
        },
        "source_config": Path(cfg.source).name,
        "frame": PLAN_FRAME,
    }
    return Plan(
        t=s.t,
        phi=s.phi,
        dphi=s.dphi,
        ddphi=s.ddphi,
        theta=s.theta,
        dtheta=s.dtheta,
        pos=s.pos,
        vel=s.vel,
        tau_ff=s.tau_ff,
        meta=meta,
    )


def plan_static(
    cfg: HwConfig,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    *,
    method: str = "exact",
    t_f_s: float | None = None,
    weights: Weights = DEFAULT_WEIGHTS,
    progress: ProgressFn | None = None,
) -> Plan:
    """Static start → static goal (floor coordinates [m]); both planes, shared t_f."""
    if method not in METHODS:
        raise PlanError(f"unknown method {method!r} (expected one of: {', '.join(METHODS)})")
    if t_f_s is not None and not (math.isfinite(t_f_s) and t_f_s > 0.0):
        raise PlanError(f"t_f must be a positive number of seconds, got {t_f_s!r}")
    fn = plan_static_exact if method == "exact" else plan_static_nelder_mead
    segments, info = fn(cfg, start_xy, goal_xy, t_f_s=t_f_s, weights=weights, progress=progress)
    return build_plan(cfg, segments, info, start_xy=start_xy, goal_xy=goal_xy, weights=weights)


__all__ = [
    "DEFAULT_WEIGHTS",
    "K_SECH",
    "METHODS",
    "Boundary",
    "Peaks",
    "Sampled",
    "Segment",
    "SolveInfo",
    "Weights",
    "build_plan",
    "nm_objective",
    "plan_static",
    "plan_static_exact",
    "plan_static_nelder_mead",
    "plan_torque",
    "quantize_duration",
    "sample_segments",
    "solve_plane",
]
