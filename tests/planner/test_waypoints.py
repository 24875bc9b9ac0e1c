"""Waypoint chains: the paper's arc through a non-static middle configuration."""

from __future__ import annotations

import numpy as np
import pytest

from ballbot_rt.errors import PlanError
from ballbot_rt.planner.planfile import check_limits
from ballbot_rt.planner.waypoints import Via, plan_waypoints, quarter_arc_via

from .helpers import reference_plan_ball, segments_of

ARC_VIA = Via((0.2929, 0.7071), (0.1061, 0.1061))  # the README's arc: midpoint, 0.15 m/s


def test_quarter_arc_midpoint() -> None:
    v = quarter_arc_via((0.0, 0.0), (1.0, 1.0), 0.15)
    assert np.allclose(v.pos_m, (1 - 0.5**0.5, 0.5**0.5))
    assert np.hypot(v.pos_m[0] - 1.0, v.pos_m[1]) == pytest.approx(1.0)  # on the circle
    assert np.allclose(v.vel_mps, (0.15 / 2**0.5, 0.15 / 2**0.5))
    assert np.allclose(ARC_VIA.pos_m, v.pos_m, atol=1e-4)


@pytest.fixture(scope="module")
def arc(hw):
    return plan_waypoints(hw, [ARC_VIA], (1.0, 1.0))


def test_arc_meets_middle_and_goal(arc, hw) -> None:
    r = hw.model.r_ball_m
    pos = r * (arc.theta + arc.phi)
    vel = r * (arc.dtheta + arc.dphi)
    row = round(segments_of(arc)[0][0] * hw.control.rate_hz)
    assert np.abs(pos[row] - ARC_VIA.pos_m).max() <= 1e-9
    assert np.abs(vel[row] - ARC_VIA.vel_mps).max() <= 1e-9
    assert np.abs(pos[-1] - 1.0).max() <= 1e-9 and np.abs(vel[-1]).max() <= 1e-9
    check_limits(arc, hw.limits, "arc")
    # the floor path follows the quarter circle about (1, 0)
    radius = np.hypot(pos[:, 0] - 1.0, pos[:, 1])
    assert np.abs(radius[20:-20] - 1.0).max() < 0.01


def test_arc_junction_is_continuous(arc, hw) -> None:
    (T1, seg1), (_T2, seg2) = segments_of(arc)
    for i in range(2):
        end = [v[0] for v in seg1[i].evaluate(np.array([T1]))]
        start = [v[0] for v in seg2[i].evaluate(np.array([0.0]))]
        assert end[0] == pytest.approx(start[0], abs=1e-15)  # φ
        assert end[1] == pytest.approx(start[1], abs=1e-15)  # φ̇
        assert seg1[i].dphif_radps != 0.0  # the middle configuration is not static
    # θ, θ̇ continuity: an independent integration chained across the junction agrees
    theta_ref = reference_plan_ball(arc, hw.model)
    assert np.abs(arc.theta - theta_ref).max() < 1e-8
    # no jump in the sampled columns at the junction row beyond one step of motion
    row = round(T1 * hw.control.rate_hz)
    dt = 1.0 / hw.control.rate_hz
    for name, rate in (("phi", arc.dphi), ("theta", arc.dtheta)):
        col = getattr(arc, name)
        assert np.all(
            np.abs(col[row + 1] - col[row - 1]) < 2.5 * dt * np.abs(rate[row]).max() + 1e-12
        )


def test_waypoints_need_a_via(hw) -> None:
    with pytest.raises(PlanError, match="via"):
        plan_waypoints(hw, [], (1.0, 1.0))
