"""Control-law contracts found by the mutation run (tools/mutate.py): a reset controller
behaves exactly like a new one, and the friction compensation follows its blend law."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.control.laws import BallbotController, ControlParams, PlaneController


@pytest.fixture
def params(hw: HwConfig) -> ControlParams:
    return ControlParams.from_config(hw)


def _inputs(k: int) -> tuple[float, ...]:
    """A deterministic, varied sequence of (φ, φ̇, θ, θ̇, φ_p, φ̇_p, θ_p, θ̇_p, τ_ff)."""
    s = math.sin(0.1 * k)
    c = math.cos(0.07 * k)
    return (0.01 * s, 0.05 * c, 0.3 * s, 0.2 * c, 0.005 * c, 0.01 * s, 0.3 * c, 0.1 * s, 0.5 * s)


def test_a_reset_controller_is_a_new_controller(params: ControlParams) -> None:
    # integral action and derivative filters on in both loops: every memory matters
    bal = dataclasses.replace(params.balance, ki=20.0, derivative_filter_hz=30.0)
    trk = dataclasses.replace(params.tracking, ki=0.5, derivative_filter_hz=10.0)
    p = params.with_gains(bal, trk)
    used = PlaneController(p)
    for k in range(300):
        used.update(*_inputs(k))
    used.reset(1.5)
    new = PlaneController(p)
    new.reset(1.5)
    readable = (
        "current_a", "phi_c", "phi_d", "tau_nm", "tau_ff_nm", "tau_fc_nm", "tau_fb_nm",
        "saturated", "phi_c_saturated", "valid",
    )  # fmt: skip
    assert {a: getattr(used, a) for a in readable} == {a: getattr(new, a) for a in readable}
    for k in range(300, 400):
        assert used.update(*_inputs(k)) == new.update(*_inputs(k)), k
        assert (used.phi_c, used.phi_d, used.tau_fb_nm) == (new.phi_c, new.phi_d, new.tau_fb_nm)


def test_friction_compensation_blends_speed_sign_and_feedback_sign(params: ControlParams) -> None:
    # τ_s ≠ 1: its scale shows; unfiltered feedback sign (the filter: test_laws.py)
    params = dataclasses.replace(params, friction_comp_torque_nm=0.4, friction_comp_filter_hz=0.0)
    fc = params.friction_comp_nm
    v_s = params.friction_comp_speed_radps
    tau_s = params.friction_comp_torque_nm
    assert fc > 0.0
    # fresh controller: no feedback torque yet, so below v_s it is the speed share alone
    for frac in (0.25, 0.5, -0.75):
        ctrl = PlaneController(params)
        ctrl.update(0.0, 0.0, 0.0, frac * v_s)
        assert ctrl.tau_fc_nm == pytest.approx(fc * frac, rel=1e-12)
    for frac in (1.0, 3.0, -2.0):  # at and above v_s: the full sgn(θ̇)
        ctrl = PlaneController(params)
        ctrl.update(0.0, 0.0, 0.0, frac * v_s)
        assert ctrl.tau_fc_nm == math.copysign(fc, frac)
    # at rest: the sign (saturated ramp) of last cycle's feedback torque
    ctrl = PlaneController(params)
    ctrl.update(1e-4, 0.0, 0.0, 0.0)  # a small lean: a small feedback torque
    tb = ctrl.tau_fb_nm
    assert 0.0 < abs(tb) < tau_s
    ctrl.update(1e-4, 0.0, 0.0, 0.0)
    assert ctrl.tau_fc_nm == pytest.approx(fc * tb / tau_s, rel=1e-12)


def test_a_new_controller_is_valid_unsaturated_and_at_its_reset_current(
    params: ControlParams,
) -> None:
    ctrl = PlaneController(params)
    assert ctrl.valid and not ctrl.saturated and not ctrl.phi_c_saturated
    assert (ctrl.current_a, ctrl.phi_c, ctrl.phi_d, ctrl.tau_nm) == (0.0, 0.0, 0.0, 0.0)
    ctrl.update(float("nan"), 0.0, 0.0, 0.0)
    assert not ctrl.valid
    ctrl.reset(2.0)
    assert ctrl.valid and ctrl.current_a == 2.0
    assert ctrl.tau_nm == pytest.approx(2.0 * params.torque_per_amp_nm)


def test_inner_loop_derivative_term_by_hand(params: ControlParams) -> None:
    """Pure D on the centre-of-mass projection (kp = ki = 0, no outer loop, no friction
    compensation): u = kd (ℓ cos φ_d φ̇_p − ℓ cos φ φ̇), τ = −u, current = τ / k_t."""
    kd = 2.0
    bal = dataclasses.replace(params.balance, kp=0.0, ki=0.0, kd=kd, derivative_on="error")
    trk = dataclasses.replace(params.tracking, kp=0.0, ki=0.0, kd=0.0)
    p = dataclasses.replace(params.with_gains(bal, trk), friction_comp_nm=0.0)
    ell, kt = p.l_com_m, p.torque_per_amp_nm
    for phi, dphi, phi_p, dphi_p in (
        (0.3, 0.0, 0.3, 1.0),
        (0.2, 0.5, -0.1, 0.0),
        (0.0, 0.4, 0.4, 0.3),
    ):
        ctrl = PlaneController(p)
        current = ctrl.update(phi, dphi, 0.0, 0.0, phi_p, dphi_p)
        u = kd * (ell * math.cos(phi_p) * dphi_p - ell * math.cos(phi) * dphi)
        assert current == pytest.approx(-u / kt, rel=1e-12, abs=1e-15)
        assert ctrl.tau_nm == pytest.approx(current * kt, rel=1e-12, abs=1e-15)
        assert ctrl.tau_fb_nm == pytest.approx(-u, rel=1e-12, abs=1e-15)
        assert ctrl.phi_d == phi_p  # no outer-loop compensation


def test_reset_clamps_into_the_limit_and_refuses_non_finite(params: ControlParams) -> None:
    lim = params.current_limit_a
    ctrl = PlaneController(params)
    for asked, expect in ((1e9, lim), (-1e9, -lim), (float("nan"), 0.0), (float("-inf"), 0.0)):
        ctrl.reset(asked)
        assert ctrl.current_a == expect, asked


def test_reset_clears_what_telemetry_reads(params: ControlParams) -> None:
    """After reset the torque parts read as a new controller's: zero (the next cycle's
    compensation starts from no feedback history)."""
    p = dataclasses.replace(params, feedforward=True, friction_comp_filter_hz=5.0)
    ctrl = PlaneController(p)
    for k in range(20):
        ctrl.update(*_inputs(k)[:8], tau_ff=2.0)
    ctrl.update(0.01, 0.0, 0.0, 0.0, tau_ff=2.0)  # the plan at rest: compensation on
    assert ctrl.tau_ff_nm != 0.0 and ctrl.tau_fc_nm != 0.0 and ctrl.tau_fb_nm != 0.0
    assert ctrl.tau_fb_lp_nm != 0.0
    ctrl.reset()
    assert (ctrl.tau_ff_nm, ctrl.tau_fc_nm, ctrl.tau_fb_nm, ctrl.tau_fb_lp_nm) == (0.0,) * 4


def test_no_feedforward_torque_unless_given(params: ControlParams) -> None:
    """``tau_ff`` defaults to none: omitted, the law is the same as with τ_ff = 0."""
    p = dataclasses.replace(params, feedforward=True)
    a, b = PlaneController(p), PlaneController(p)
    for k in range(10):
        assert a.update(*_inputs(k)[:8]) == b.update(*_inputs(k)[:8], tau_ff=0.0)


def test_friction_compensation_of_a_small_estimate(params: ControlParams) -> None:
    """D̂_c below 1 N·m still compensates (the switch is D̂_c > 0)."""
    ctrl = PlaneController(dataclasses.replace(params, friction_comp_nm=0.5))
    ctrl.update(0.0, 0.0, 0.0, 1.0)
    assert ctrl.tau_fc_nm == 0.5


def test_friction_compensation_is_the_speed_sign_from_v_s_on(params: ControlParams) -> None:
    """Between v_s and 2 v_s too: the blend ends at v_s."""
    fc, v_s = params.friction_comp_nm, params.friction_comp_speed_radps
    ctrl = PlaneController(params)
    ctrl.update(1e-3, 0.0, 0.0, 0.0)  # some feedback history: a blend would show it
    for frac in (1.25, -1.5, 1.9):
        ctrl.update(1e-3, 0.0, 0.0, frac * v_s)
        assert ctrl.tau_fc_nm == math.copysign(fc, frac)


def test_torque_limit_is_the_current_limit_in_torque(params: ControlParams) -> None:
    assert params.torque_limit_nm == params.current_limit_a * params.torque_per_amp_nm


@pytest.mark.parametrize("lean", [1e-3, -1e-3])
def test_near_rest_sign_saturates_at_tau_s(params: ControlParams, lean: float) -> None:
    """|τ_fb| = 1.5 τ_s: already the full D̂_c in its direction (sat at ±1, not beyond)."""
    raw = dataclasses.replace(params, friction_comp_filter_hz=0.0)
    probe = PlaneController(raw)
    probe.update(lean, 0.0, 0.0, 0.0)
    tb = probe.tau_fb_nm
    ctrl = PlaneController(dataclasses.replace(raw, friction_comp_torque_nm=abs(tb) / 1.5))
    ctrl.update(lean, 0.0, 0.0, 0.0)
    assert ctrl.tau_fb_nm == tb
    ctrl.update(lean, 0.0, 0.0, 0.0)
    assert ctrl.tau_fc_nm == math.copysign(raw.friction_comp_nm, tb)


def test_blend_of_speed_sign_and_feedback_sign(params: ControlParams) -> None:
    """0 < w < 1 with a feedback history: σ = w sgn(θ̇) + (1 − w) sat(τ̄_fb/τ_s)."""
    raw = dataclasses.replace(params, friction_comp_filter_hz=0.0)
    fc, v_s, tau_s = (
        raw.friction_comp_nm,
        raw.friction_comp_speed_radps,
        raw.friction_comp_torque_nm,
    )
    for lean, frac in ((1e-4, -0.25), (-1e-4, 0.6)):
        ctrl = PlaneController(raw)
        ctrl.update(lean, 0.0, 0.0, 0.0)
        s_tau = max(-1.0, min(1.0, ctrl.tau_fb_nm / tau_s))
        assert 0.0 < abs(s_tau) < 1.0
        ctrl.update(lean, 0.0, 0.0, frac * v_s)
        w = abs(frac)
        want = fc * (w * math.copysign(1.0, frac) + (1.0 - w) * s_tau)
        assert ctrl.tau_fc_nm == pytest.approx(want, rel=1e-12)


def test_current_holds_at_the_negative_limit(params: ControlParams) -> None:
    """Leaning back hard: the current goes to −limit in slew steps and stays there."""
    ctrl = PlaneController(dataclasses.replace(params, friction_comp_nm=0.0))
    step = params.current_slew_a_per_s * params.dt_s
    prev = 0.0
    for _ in range(50):
        i = ctrl.update(math.radians(-10.0), 0.0, 0.0, 0.0)
        assert -params.current_limit_a <= i <= prev and prev - i <= step + 1e-12
        prev = i
    assert i == -params.current_limit_a and ctrl.saturated


def test_ballbot_reset_resets_both_planes_to_their_currents(params: ControlParams) -> None:
    bc = BallbotController(params)
    for k in range(30):
        bc.x.update(*_inputs(k))
        bc.y.update(*_inputs(k + 7))
    assert bc.x.current_a != 0.0 and bc.y.current_a != 0.0
    bc.reset()
    assert (bc.x.current_a, bc.y.current_a) == (0.0, 0.0)
    assert bc.y.outer.i_term == 0.0 and bc.y.tau_fb_nm == 0.0
    bc.reset(1.5, -2.5)
    assert (bc.x.current_a, bc.y.current_a) == (1.5, -2.5)
