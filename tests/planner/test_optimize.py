"""Optimisers: exact terminal equalities, limits, determinism, and the paper's Nelder–Mead."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.errors import PlanError
from ballbot_rt.planner.optimize import Weights, plan_static
from ballbot_rt.planner.planfile import check_limits, load_plan, save_plan

from .helpers import reference_plan_ball

POS_TOL_M = 1e-9
VEL_TOL_MPS = 1e-9


def _terminal_errors(plan, goal_rel) -> tuple[float, float]:
    """Recomputed from the plan's arrays (not the residuals the planner reports)."""
    r = plan.meta["model"]["r_ball_m"]
    pos = r * (plan.theta[-1] + plan.phi[-1])
    vel = r * (plan.dtheta[-1] + plan.dphi[-1])
    return float(np.abs(pos - goal_rel).max()), float(np.abs(vel).max())


@pytest.mark.parametrize("goal", [(1.0, 0.0), (0.0, -1.0), (1.0, 1.0)])
def test_exact_meets_terminal_conditions(hw, goal) -> None:
    plan = plan_static(hw, (0.0, 0.0), goal)
    e_pos, e_vel = _terminal_errors(plan, np.array(goal))
    assert e_pos <= POS_TOL_M and e_vel <= VEL_TOL_MPS
    # at rest at both ends, within limits, one row per control period
    assert np.all(plan.phi[[0, -1]] == 0.0) and np.all(np.abs(plan.dphi[[0, -1]]) < 1e-15)
    check_limits(plan, hw.limits, "plan")
    assert np.allclose(np.diff(plan.t), 1.0 / hw.control.rate_hz)
    assert plan.meta["planner"]["residuals"]["max_pos_m"] <= POS_TOL_M


def test_exact_ball_matches_independent_integration(hw) -> None:
    plan = plan_static(hw, (0.0, 0.0), (1.0, 1.0))
    theta_ref = reference_plan_ball(plan, hw.model)
    assert np.abs(plan.theta - theta_ref).max() < 1e-8  # rad → < 1 nm of floor
    # and the goal is met in the reference too
    r = hw.model.r_ball_m
    assert np.abs(r * (theta_ref[-1] + plan.phi[-1]) - 1.0).max() < 1e-8


@settings(
    max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    start=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
    delta=st.tuples(st.floats(-3, 3), st.floats(-3, 3)).filter(lambda d: math.hypot(*d) > 0.05),
)
def test_exact_random_goals(hw, start, delta) -> None:
    goal = (start[0] + delta[0], start[1] + delta[1])
    plan = plan_static(hw, start, goal)
    e_pos, e_vel = _terminal_errors(plan, np.array(goal) - np.array(start))
    assert e_pos <= POS_TOL_M and e_vel <= VEL_TOL_MPS
    check_limits(plan, hw.limits, "plan")


def test_exact_is_deterministic(hw) -> None:
    a = plan_static(hw, (0.0, 0.0), (0.7, -0.4))
    b = plan_static(hw, (0.0, 0.0), (0.7, -0.4))
    for name, arr in a.arrays().items():
        assert np.array_equal(arr, getattr(b, name)), name
    assert a.meta == b.meta


def test_fixed_tf(hw) -> None:
    plan = plan_static(hw, (0.0, 0.0), (1.0, 0.0), t_f_s=19.54)
    assert plan.t_f_s == pytest.approx(19.54, abs=1e-12)
    e_pos, e_vel = _terminal_errors(plan, np.array([1.0, 0.0]))
    assert e_pos <= POS_TOL_M and e_vel <= VEL_TOL_MPS
    # the paper's t_f gives the paper's amplitudes to within its own 0.6 %
    seg = plan.meta["planner"]["parameters"]["segments"][0]["planes"][0]
    assert math.degrees(seg["a1_rad"]) == pytest.approx(0.4062, rel=0.02)
    assert math.degrees(seg["a2_rad"]) == pytest.approx(-0.4087, rel=0.02)


def test_fixed_tf_too_short_is_refused(hw) -> None:
    with pytest.raises(PlanError, match="limits"):
        plan_static(hw, (0.0, 0.0), (1.0, 1.0), t_f_s=2.0)


def test_limits_lengthen_the_move(hw) -> None:
    tight = dataclasses.replace(hw, limits=dataclasses.replace(hw.limits, max_tilt_deg=0.5))
    free = plan_static(hw, (0.0, 0.0), (1.0, 1.0))
    limited = plan_static(tight, (0.0, 0.0), (1.0, 1.0))
    assert limited.t_f_s > free.t_f_s
    tilt = np.degrees(np.hypot(limited.phi[:, 0], limited.phi[:, 1])).max()
    assert 0.45 < tilt <= 0.5


def test_goal_equals_start_is_an_error(hw) -> None:
    with pytest.raises(PlanError, match="nothing to plan"):
        plan_static(hw, (1.0, 1.0), (1.0, 1.0))


def test_nelder_mead_from_the_paper_start(hw, tmp_path) -> None:
    """§VII-A: 1 m from (0.35°, −0.35°, 15 s). The penalty (w1 = w2 = 1e3 on rad², and
    ode45's 1e-3 relative tolerance inside the objective) leaves millimetres, not 1e-9."""
    plan = plan_static(hw, (0.0, 0.0), (1.0, 0.0), method="nelder-mead")
    info = plan.meta["planner"]
    assert info["parameters"]["x0_deg_s"][:2] == [0.35, -0.35]
    assert info["parameters"]["x0_deg_s"][4] == 15.0
    e_pos, e_vel = _terminal_errors(plan, np.array([1.0, 0.0]))
    assert e_pos < 0.01 and e_vel < 0.01
    assert 10.0 < plan.t_f_s < 30.0
    assert np.all(plan.phi[:, 1] == 0.0)  # the other plane does not move
    # ends at ~mm/s, not 1e-9: still static and derivative-consistent for the loader
    out = tmp_path / "nm.npz"
    save_plan(plan, out)
    again = load_plan(out, rate_hz=hw.control.rate_hz, limits=hw.limits)
    assert np.array_equal(again.phi, plan.phi)


def test_weights_trade_time_for_effort(hw) -> None:
    slow = plan_static(hw, (0.0, 0.0), (1.0, 0.0), weights=Weights(w3=1.0, w4=2.0))
    fast = plan_static(hw, (0.0, 0.0), (1.0, 0.0), weights=Weights(w3=1.0, w4=0.1))
    assert fast.t_f_s < slow.t_f_s
