"""The per-plane control law: signs, saturation/slew invariants, φ_c limit, feedforward,
friction compensation, reset and invalid input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.control.laws import BallbotController, ControlParams, PlaneController
from ballbot_rt.model import accelerations


@pytest.fixture
def params(hw: HwConfig) -> ControlParams:
    # The continuous law; the quiet-rest law at rest has its own tests (test_quiet.py).
    return dataclasses.replace(ControlParams.from_config(hw), quiet=None)


def no_comp(p: ControlParams) -> ControlParams:
    return dataclasses.replace(p, friction_comp_nm=0.0)


def test_params_from_config(hw: HwConfig) -> None:
    p = ControlParams.from_config(hw)
    assert p.current_limit_a == pytest.approx(hw.control.current_headroom * hw.limits.max_current_a)
    assert p.phi_c_limit_rad == pytest.approx(math.radians(hw.control.phi_c_limit_deg))
    assert p.dt_s == pytest.approx(1.0 / hw.control.rate_hz)
    assert p.feedforward is hw.control.feedforward
    assert ControlParams.from_config(hw, feedforward=True).feedforward is True
    assert ControlParams.from_config(hw, rate_hz=1000.0).dt_s == pytest.approx(1e-3)
    with pytest.raises(ValueError):
        dataclasses.replace(p, current_limit_a=0.0)


@pytest.mark.parametrize("tilt_deg", [0.5, -0.5, 3.0, -3.0])
def test_tilt_produces_the_righting_torque(
    params: ControlParams, hw: HwConfig, tilt_deg: float
) -> None:
    """A body leaning forward gets a torque that accelerates it back (Eq. 1), and vice versa."""
    ctrl = PlaneController(no_comp(params))
    phi = math.radians(tilt_deg)
    for _ in range(20):  # let the slew limit settle the command
        current = ctrl.update(phi, 0.0, 0.0, 0.0)
    tau = current * params.torque_per_amp_nm
    assert math.copysign(1.0, tau) == math.copysign(1.0, tilt_deg)
    # Independent physics: the body's angular acceleration with this torque vs none.
    _, ddphi_free = accelerations(hw.model, phi, 0.0, 0.0, 0.0, 0.0)
    _, ddphi_ctrl = accelerations(hw.model, phi, 0.0, 0.0, tau, 0.0)
    assert ddphi_free * phi > 0.0  # unactuated, it falls further
    assert ddphi_ctrl * phi < 0.0  # controlled, it is pushed back towards upright


def test_tilt_rate_is_damped(params: ControlParams) -> None:
    ctrl = PlaneController(no_comp(params))
    current = ctrl.update(0.0, math.radians(5.0), 0.0, 0.0)
    assert current > 0.0  # falling forward: same sign as a forward lean


def test_ball_behind_plan_leans_forward(params: ControlParams) -> None:
    ctrl = PlaneController(no_comp(params))
    ctrl.update(0.0, 0.0, theta=0.0, dtheta=0.0, theta_p=0.5)
    assert ctrl.phi_c > 0.0 and ctrl.phi_d == pytest.approx(ctrl.phi_c)
    ctrl.reset()
    ctrl.update(0.0, 0.0, theta=0.0, dtheta=0.0, phi_p=0.01, theta_p=-0.5)
    assert ctrl.phi_c < 0.0 and ctrl.phi_d == pytest.approx(0.01 + ctrl.phi_c)  # Eq. 15


def test_phi_c_saturates_and_its_integrator_does_not_wind_up(params: ControlParams) -> None:
    ctrl = PlaneController(no_comp(params))
    lim = params.phi_c_limit_rad
    for _ in range(5000):  # 10 s of a 50 rad ball error
        ctrl.update(0.0, 0.0, theta=0.0, dtheta=0.0, theta_p=50.0)
        assert abs(ctrl.phi_c) <= lim
    assert ctrl.phi_c == pytest.approx(lim) and ctrl.phi_c_saturated
    assert abs(ctrl.outer.i_term) <= lim
    # The error vanishes: φ_c drops out of saturation at once (no stored windup).
    ctrl.update(0.0, 0.0, theta=0.0, dtheta=0.0, theta_p=0.0)
    assert ctrl.phi_c < 0.9 * lim and not ctrl.phi_c_saturated


def test_inner_integrator_stops_while_the_current_saturates(params: ControlParams) -> None:
    gains = dataclasses.replace(params.balance, ki=500.0, integral_limit=1e9)
    p = no_comp(params).with_gains(gains, params.tracking)
    ctrl = PlaneController(p)
    for _ in range(3000):
        ctrl.update(math.radians(10.0), 0.0, 0.0, 0.0)
    assert ctrl.current_a == pytest.approx(p.current_limit_a) and ctrl.saturated
    # Unsaturated, the I-term would integrate ki·ℓ·sin(10°)·6 s ≈ 360 N·m; clamped, it stays
    # no larger than what holds the output at the limit.
    assert abs(ctrl.inner.i_term) <= p.torque_limit_nm + 1e-9


def test_feedforward_toggle(params: ControlParams) -> None:
    base = no_comp(params)
    tau_ff = 7.5
    for ff in (False, True):
        ctrl_a = PlaneController(dataclasses.replace(base, feedforward=ff))
        ctrl_b = PlaneController(dataclasses.replace(base, feedforward=ff))
        for _ in range(10):
            ia = ctrl_a.update(0.001, 0.0, 0.0, 0.0, tau_ff=0.0)
            ib = ctrl_b.update(0.001, 0.0, 0.0, 0.0, tau_ff=tau_ff)
        diff_nm = (ib - ia) * params.torque_per_amp_nm
        assert diff_nm == pytest.approx(tau_ff if ff else 0.0, abs=1e-9)
        assert ctrl_b.tau_ff_nm == (tau_ff if ff else 0.0)


def test_friction_compensation(params: ControlParams) -> None:
    p = dataclasses.replace(
        params, friction_comp_nm=4.0, friction_comp_speed_radps=0.01, friction_comp_filter_hz=0.0
    )
    ctrl = PlaneController(p)
    ctrl.update(0.0, 0.0, 0.0, dtheta=0.5)  # rolling forward: cancel Coulomb friction
    assert ctrl.tau_fc_nm == pytest.approx(4.0)
    ctrl.update(0.0, 0.0, 0.0, dtheta=-0.5)
    assert ctrl.tau_fc_nm == pytest.approx(-4.0)
    # At rest: the sign of the previous feedback torque (here a forward lean → τ_fb > 0).
    ctrl.reset()
    ctrl.update(math.radians(1.0), 0.0, 0.0, 0.0)
    assert ctrl.tau_fb_nm > p.friction_comp_torque_nm
    ctrl.update(math.radians(1.0), 0.0, 0.0, 0.0)
    assert ctrl.tau_fc_nm == pytest.approx(4.0)
    # Feedforward on and the plan moving: Eq. 14's τ_ff already carries the friction.
    ctrl = PlaneController(dataclasses.replace(p, feedforward=True))
    ctrl.update(0.0, 0.0, 0.0, 0.5, dtheta_p=0.5, tau_ff=4.39)
    assert ctrl.tau_fc_nm == 0.0
    ctrl.update(0.0, 0.0, 0.0, 0.5, dtheta_p=0.0)
    assert ctrl.tau_fc_nm == pytest.approx(4.0)


def test_friction_compensation_near_rest_uses_the_filtered_feedback(params: ControlParams) -> None:
    """σ near rest = sat(τ̄_fb/τ_s) with τ̄_fb the feedback torque low-passed at f_c:
    τ̄_k = τ̄_{k−1} + a (τ_fb,k − τ̄_{k−1}), a = 1 − e^{−2π f_c T}, used from the next cycle."""
    f_hz, ts_nm, dc_nm = 2.0, 0.5, 4.0
    p = dataclasses.replace(
        params,
        friction_comp_nm=dc_nm,
        friction_comp_torque_nm=ts_nm,
        friction_comp_filter_hz=f_hz,
    )
    a = 1.0 - math.exp(-2.0 * math.pi * f_hz * p.dt_s)
    ctrl = PlaneController(p)
    rng = np.random.default_rng(5)
    lp = 0.0
    for k in range(400):
        phi = math.radians(0.05 * math.sin(0.03 * k)) + rng.normal(0.0, 1e-4)
        ctrl.update(phi, 0.0, 0.0, 0.0)  # at rest: w = 0, all of σ from τ̄_fb
        assert ctrl.tau_fc_nm == pytest.approx(dc_nm * max(-1.0, min(1.0, lp / ts_nm)), abs=1e-12)
        lp += a * (ctrl.tau_fb_nm - lp)
        assert ctrl.tau_fb_lp_nm == pytest.approx(lp, rel=1e-12, abs=1e-15)
    assert lp != 0.0
    ctrl.reset()
    assert ctrl.tau_fb_lp_nm == 0.0
    ctrl.update(0.0, 0.0, 0.0, 0.0)
    assert ctrl.tau_fc_nm == 0.0


def test_filtered_friction_compensation_is_quiet_at_rest(params: ControlParams) -> None:
    """IMU noise at rest (0.01° rms): raw, τ_fc follows the noise × D̂_c/τ_s; filtered at
    f_c its noise shrinks about as √(f_c / bandwidth)."""
    rng = np.random.default_rng(11)
    noise = rng.normal(0.0, math.radians(0.01), size=(3000, 2)) * np.array([1.0, 5.0])
    spread = {}
    for f_hz in (0.0, 0.5):
        ctrl = PlaneController(dataclasses.replace(params, friction_comp_filter_hz=f_hz))
        fc = []
        for phi, dphi in noise:
            ctrl.update(float(phi), float(dphi), 0.0, 0.0)
            fc.append(ctrl.tau_fc_nm)
        spread[f_hz] = float(np.std(fc[500:]))
    assert spread[0.0] > 0.5  # N·m: the buzz of the raw sign
    assert spread[0.5] < 0.15 * spread[0.0]


def test_reset_sets_slew_start_and_clears_integrators(params: ControlParams) -> None:
    p = no_comp(params)
    ctrl = PlaneController(p)
    for _ in range(100):
        ctrl.update(0.0, 0.0, 0.0, 0.0, theta_p=0.3)
    assert ctrl.outer.i_term != 0.0
    ctrl.reset(current_a=5.0)
    assert ctrl.outer.i_term == 0.0 and ctrl.inner.i_term == 0.0 and ctrl.current_a == 5.0
    step = p.current_slew_a_per_s * p.dt_s
    assert ctrl.update(0.0, 0.0, 0.0, 0.0) == pytest.approx(5.0 - step)
    ctrl.reset(current_a=1e9)  # beyond the limit: clamped
    assert ctrl.current_a == p.current_limit_a


def test_invalid_input_holds_the_current(params: ControlParams) -> None:
    ctrl = PlaneController(params)
    good = ctrl.update(0.01, 0.0, 0.0, 0.0)
    i_outer = ctrl.outer.i_term
    for bad in (math.nan, math.inf, -math.inf):
        assert ctrl.update(bad, 0.0, 0.0, 0.0) == good
        assert not ctrl.valid
        assert ctrl.update(0.0, 0.0, 0.0, 0.0, tau_ff=bad) == good
    assert ctrl.outer.i_term == i_outer
    ctrl.update(0.01, 0.0, 0.0, 0.0)
    assert ctrl.valid


def test_ballbot_controller_planes_are_independent(params: ControlParams) -> None:
    bb = BallbotController(no_comp(params))
    bb.x.update(0.02, 0.0, 0.0, 0.0)
    assert bb.x.current_a > 0.0 and bb.y.current_a == 0.0
    bb.reset()
    assert bb.x.current_a == 0.0 and bb.planes == (bb.x, bb.y)


any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-0.6, 0.6),  # plausible angles/rates, so most cycles are "normal"
)
cycle = st.tuples(*([any_float] * 9))


@settings(max_examples=150, deadline=None)
@given(
    cycles=st.lists(cycle, min_size=1, max_size=60),
    feedforward=st.booleans(),
    comp_nm=st.sampled_from([0.0, 4.0, 50.0]),
    reset_a=st.floats(-100.0, 100.0),
)
def test_current_and_slew_invariants(
    hw: HwConfig, cycles: list, feedforward: bool, comp_nm: float, reset_a: float
) -> None:
    """|i| ≤ limit and |Δi| ≤ slew·dt on every cycle, whatever the sensors say."""
    p = dataclasses.replace(
        ControlParams.from_config(hw, feedforward=feedforward), friction_comp_nm=comp_nm
    )
    ctrl = PlaneController(p)
    ctrl.reset(reset_a)
    prev = ctrl.current_a
    limit = p.current_limit_a
    step = p.current_slew_a_per_s * p.dt_s
    assert abs(prev) <= limit
    for values in cycles:
        current = ctrl.update(*values)
        assert math.isfinite(current)
        assert abs(current) <= limit
        assert abs(current - prev) <= step * (1.0 + 1e-12)
        assert current == ctrl.current_a
        prev = current
