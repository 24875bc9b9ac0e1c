"""Waypoint chains (paper §V, Fig. 11): static start → non-static middles → static goal.

Each middle configuration fixes the floor position and velocity of both planes; the
body angle φ_m and rate φ̇_m there are free (the paper finds them by optimisation too).
Segment j runs from configuration j to j + 1 with its own duration T_j, shared by both
planes. Inside a segment the sech amplitudes of each plane are found by the exact
Newton solve of :mod:`.optimize` (x = r(θ + φ), ẋ = r(θ̇ + φ̇) at the segment end); the
outer problem

    minimise  Σ_j  w3 T_j + w4 ∫ (τx² + τy²) dt     over  T_j, φ_m, φ̇_m

subject to the tilt/current/speed limits is solved by SLSQP. Continuity across a junction
holds by construction: φ, φ̇ are the shared φ_m, φ̇_m (Eq. 12 meets them exactly) and the
next segment's ball starts from the θ, θ̇ the previous segment reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import HwConfig
from ..errors import PlanError
from .ball import Quadrature
from .optimize import (
    DEFAULT_WEIGHTS,
    INNER_INTERVALS,
    LIMIT_MARGIN,
    Boundary,
    ExactSegment,
    ProgressFn,
    Segment,
    SolveInfo,
    Weights,
    build_plan,
    finalize_segment,
    quantize_duration,
)
from .planfile import Plan

PHI_SCALE = 100.0  # optimiser variables are 0.01 rad (and 0.01 rad/s) for good scaling
T_PER_SQRT_M = 10.0  # initial segment duration ≈ 10 s · √(distance / 1 m)


@dataclass(frozen=True)
class Via:
    """A non-static middle configuration in floor coordinates: position and velocity."""

    pos_m: tuple[float, float]
    vel_mps: tuple[float, float]


def quarter_arc_via(
    start_xy: tuple[float, float], goal_xy: tuple[float, float], speed_mps: float
) -> Via:
    """Midpoint of the quarter circle from start to goal, with its tangent velocity.

    The circle's centre is the chord's midpoint moved by half the chord length along the
    chord's right-hand normal, so the arc bulges to the left of the chord: for
    (0, 0) → (1, 1) the centre is (1, 0), the radius 1 m and the midpoint
    (1 − √½, √½) ≈ (0.293, 0.707), where the tangent is parallel to the chord.
    """
    sx, sy = start_xy
    gx, gy = goal_xy
    cx, cy = (sx + gx) / 2.0, (sy + gy) / 2.0
    dx, dy = gx - sx, gy - sy
    chord = math.hypot(dx, dy)
    if chord == 0.0:
        raise PlanError("arc: start and goal coincide")
    nx, ny = dy / chord, -dx / chord  # right-hand normal of the chord
    centre = (cx + nx * chord / 2.0, cy + ny * chord / 2.0)
    radius = chord / math.sqrt(2.0)
    mid = (centre[0] - nx * radius, centre[1] - ny * radius)
    # At the arc midpoint the tangent is parallel to the chord.
    return Via(mid, (speed_mps * dx / chord, speed_mps * dy / chord))


def plan_waypoints(
    cfg: HwConfig,
    vias: list[Via],
    goal_xy: tuple[float, float],
    *,
    start_xy: tuple[float, float] = (0.0, 0.0),
    weights: Weights = DEFAULT_WEIGHTS,
    progress: ProgressFn | None = None,
) -> Plan:
    """Plan a chain through ``vias`` (floor coordinates) to a static goal."""
    if not vias:
        raise PlanError("waypoints: give at least one --via")
    if weights.w3 <= 0.0:
        raise PlanError("weight w3 must be > 0")
    p, limits, rate = cfg.model, cfg.limits, cfg.control.rate_hz
    sx, sy = start_xy
    points = [(0.0, 0.0)] + [(v.pos_m[0] - sx, v.pos_m[1] - sy) for v in vias]
    points.append((goal_xy[0] - sx, goal_xy[1] - sy))
    vels = [(0.0, 0.0)] + [v.vel_mps for v in vias] + [(0.0, 0.0)]
    n_seg = len(points) - 1
    for j in range(n_seg):
        if points[j] == points[j + 1] and vels[j] == vels[j + 1] == (0.0, 0.0):
            raise PlanError(f"waypoints: configuration {j + 1} repeats the previous one")
    info = SolveInfo("exact")
    quad = Quadrature(INNER_INTERVALS)

    def boundaries(z: np.ndarray) -> list[Boundary]:
        out = [Boundary(points[0])]
        for m in range(len(vias)):
            q = z[n_seg + 4 * m : n_seg + 4 * m + 4] / PHI_SCALE
            out.append(Boundary(points[m + 1], vels[m + 1], (q[0], q[1]), (q[2], q[3])))
        out.append(Boundary(points[-1]))
        return out

    cache: dict[bytes, tuple[float, np.ndarray]] = {}

    def evaluate(z: np.ndarray) -> tuple[float, np.ndarray]:
        key = z.tobytes()
        if key in cache:
            return cache[key]
        b = boundaries(z)
        total = 0.0
        slack = np.empty(n_seg)
        try:
            for j in range(n_seg):
                T = math.exp(z[j])
                ex = ExactSegment(p, b[j], b[j + 1], info, quad)
                seg, _ = ex.solve(T)
                total += weights.w3 * T + weights.w4 * ex.effort(seg)
                slack[j] = 1.0 - ex.peaks(seg, limits).ratio(limits, LIMIT_MARGIN)
        except PlanError:
            total, slack = 1e9, np.full(n_seg, -1.0)
        cache.clear()
        cache[key] = (total, slack)
        return total, slack

    it = [0]

    def callback(zk: np.ndarray) -> None:
        it[0] += 1
        if progress is not None:
            progress(it[0], evaluate(zk)[0], 0.0)

    z0 = np.zeros(n_seg + 4 * len(vias))
    for j in range(n_seg):
        d = math.dist(points[j], points[j + 1])
        z0[j] = math.log(max(1.0, T_PER_SQRT_M * math.sqrt(max(d, 1e-3))))
    from scipy.optimize import minimize  # SLSQP over the segment durations (not for static)

    res = minimize(
        lambda z: evaluate(z)[0],
        z0,
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda z: evaluate(z)[1]}],
        bounds=[(math.log(0.2), math.log(600.0))] * n_seg + [(-20.0, 20.0)] * (4 * len(vias)),
        callback=callback,
        options={"ftol": 1e-10, "maxiter": 200},
    )
    if evaluate(res.x)[0] >= 1e9:
        raise PlanError(f"waypoints: no feasible chain found ({res.message})")

    # Final pass on the control-rate grid, segment by segment, carrying the reached state.
    b = boundaries(res.x)
    segments: list[Segment] = []
    start = b[0]
    for j in range(n_seg):
        T_q = quantize_duration(math.exp(res.x[j]), rate)
        ex = ExactSegment(p, start, b[j + 1], info)
        seg, _ = finalize_segment(ex, T_q, rate)
        segments.append(seg)
        start = ex.reached
    info.objective = float(res.fun)
    info.iterations = int(res.nit)
    info.extra = {"optimizer": "SLSQP", "converged": bool(res.success), "message": res.message}
    return build_plan(
        cfg,
        segments,
        info,
        start_xy=start_xy,
        goal_xy=goal_xy,
        vias=[Boundary(v.pos_m, v.vel_mps) for v in vias],
        weights=weights,
    )
