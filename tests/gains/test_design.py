"""The discrete closed loop (one-cycle delay), its margins, and the gain design.

The committed YAML gains must give a stable loop at 500 Hz and 1 kHz with gain margins of
at least 6 dB on both sides and a phase margin of at least 30°, and stay stable with
±20 % mass/inertia mismatch. The margin computations are checked against independent
references (eigenvalues of the loop with a real or complex gain inserted, an analytic
scalar example), the discretisation against scipy, the LTI model of the cascade against
the real PlaneController, and the cascade ↔ state-feedback map against the controller's
own linearisation.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from ballbot_rt.config import HwConfig, PidGains
from ballbot_rt.control.laws import ControlParams, PlaneController
from ballbot_rt.gains import design
from ballbot_rt.model import linearize

RATES_HZ = (500.0, 1000.0)
MIN_GAIN_MARGIN_DB = 6.0
MIN_PHASE_MARGIN_DEG = 30.0


def committed(hw: HwConfig, rate_hz: float) -> ControlParams:
    return ControlParams.from_config(hw, rate_hz=rate_hz)


def plant_for(hw: HwConfig, rate_hz: float, delay_cycles: int = 1) -> design.DiscretePlant:
    return design.discrete_plant(
        hw.model, rate_hz, delay_cycles=delay_cycles, current_lag_s=hw.drive.current_lag_s
    )


# --- the model of the loop -------------------------------------------------------------


def test_zoh_discretisation_matches_scipy(hw: HwConfig) -> None:
    A, B = linearize(hw.model)
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(4), np.zeros((4, 1))), 0.002, method="zoh")
    plant = design.discrete_plant(hw.model, 500.0, delay_cycles=0)
    np.testing.assert_allclose(plant.A, Ad, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(plant.B, Bd, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("delay", [1, 2])
def test_delay_line_shifts_the_response(hw: HwConfig, delay: int) -> None:
    def impulse(p: design.DiscretePlant, n: int) -> np.ndarray:
        x = np.zeros(p.n)
        out = []
        for k in range(n):
            out.append(p.C @ x)
            x = p.A @ x + p.B[:, 0] * (1.0 if k == 0 else 0.0)
        return np.array(out)

    ref = impulse(plant_for(hw, 500.0, 0), 40)
    shifted = impulse(plant_for(hw, 500.0, delay), 40 + delay)
    np.testing.assert_allclose(shifted[delay:], ref, rtol=1e-12, atol=1e-18)
    assert np.all(shifted[: delay + 1] == 0.0)  # nothing moves before the command lands


def test_cascade_lti_model_matches_the_plane_controller(hw: HwConfig) -> None:
    """design.cascade_controller is exactly what laws.PlaneController does (small signals)."""
    rng = np.random.default_rng(7)
    base = ControlParams.from_config(hw)
    balance = dataclasses.replace(
        base.balance, kp=900.0, ki=40.0, kd=300.0, derivative_filter_hz=30.0, integral_limit=1e9
    )
    tracking = dataclasses.replace(
        base.tracking, kp=0.02, ki=0.01, kd=0.03, derivative_filter_hz=8.0, integral_limit=1e9
    )
    p = dataclasses.replace(
        base.with_gains(balance, tracking),
        friction_comp_nm=0.0,
        quiet=None,
        current_limit_a=1e12,
        current_slew_a_per_s=1e15,
        phi_c_limit_rad=1e3,
    )
    lti = design.cascade_controller(p)
    assert len(lti.state_names) == 4
    law = PlaneController(p)
    c = np.zeros(lti.A.shape[0])
    scale = 1e-6  # small enough that sin φ = φ to ~1e-13 relative
    for k in range(300):
        # θ, φ, θ̇, φ̇; the first sample is zero: it primes the PID's rate filters, the LTI
        # model starts its filter states at zero (the same thing then).
        y = scale * rng.normal(size=4) if k else np.zeros(4)
        tau_lti = float((lti.C @ c + lti.D @ y)[0])
        c = lti.A @ c + lti.B @ y
        law.update(y[1], y[3], y[0], y[2])
        assert law.tau_nm == pytest.approx(tau_lti, rel=1e-7, abs=1e-12 * scale)


# --- margins: independent references ---------------------------------------------------


def scalar_loop(
    a: float, b: float, k: float
) -> tuple[design.DiscretePlant, design.DiscreteController]:
    """x' = a x + b u, u = −k x (T = 1 s): stable for gains g with |a − b k g| < 1."""
    C = np.zeros((4, 1))
    C[0, 0] = 1.0
    plant = design.DiscretePlant(np.array([[a]]), np.array([[b]]), C, 1.0, 0, 0.0)
    ctrl = design.DiscreteController(
        np.zeros((0, 0)), np.zeros((0, 4)), np.zeros((1, 0)), np.array([[-k, 0.0, 0.0, 0.0]]), ()
    )
    return plant, ctrl


def test_margins_of_an_analytic_unstable_loop() -> None:
    a, b, k = 1.5, 1.0, 1.2
    plant, ctrl = scalar_loop(a, b, k)
    m = design.loop_margins(plant, ctrl)
    assert m.stable and m.open_loop_unstable_poles == 1
    assert m.gain_margin_low == pytest.approx((a - 1.0) / (b * k), rel=1e-9)
    assert m.gain_margin_high == pytest.approx((a + 1.0) / (b * k), rel=1e-9)
    # |L(e^{jω})| = k b / |e^{jω} − a| = 1 at cos ω = (1 + a² − (kb)²) / (2a).
    w = math.acos((1.0 + a * a - (k * b) ** 2) / (2.0 * a))
    ang_l = -math.atan2(math.sin(w), math.cos(w) - a)  # ∠L = −∠(e^{jω} − a)
    assert m.gain_crossovers_radps[0] == pytest.approx(w, rel=1e-9)
    assert m.phase_margin_deg == pytest.approx(math.degrees(math.pi - abs(ang_l)), rel=1e-9)


@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_gain_margins_agree_with_eigenvalues(hw: HwConfig, rate_hz: float) -> None:
    plant = plant_for(hw, rate_hz)
    ctrl = design.cascade_controller(committed(hw, rate_hz))
    m = design.loop_margins(plant, ctrl)
    lo, hi = design.stable_gain_interval(plant, ctrl)
    assert lo == pytest.approx(m.gain_margin_low, rel=1e-6)
    assert hi == pytest.approx(m.gain_margin_high, rel=1e-6)
    assert design.spectral_radius(plant, ctrl, 0.99 * lo) > 1.0
    assert design.spectral_radius(plant, ctrl, 1.01 * hi) > 1.0


@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_phase_and_disk_margins_agree_with_complex_gain_eigenvalues(
    hw: HwConfig, rate_hz: float
) -> None:
    plant = plant_for(hw, rate_hz)
    ctrl = design.cascade_controller(committed(hw, rate_hz))
    m = design.loop_margins(plant, ctrl)
    pm = math.radians(m.phase_margin_deg)
    for sign in (1.0, -1.0):
        assert (
            design.spectral_radius(
                plant, ctrl, complex(math.cos(0.98 * pm), sign * math.sin(0.98 * pm))
            )
            < 1.0
        )
    beyond = [
        design.spectral_radius(plant, ctrl, complex(math.cos(1.02 * pm), s * math.sin(1.02 * pm)))
        for s in (1.0, -1.0)
    ]
    assert max(beyond) > 1.0
    # Every simultaneous gain/phase perturbation inside the disk keeps the loop stable.
    alpha = 0.98 * m.disk_alpha
    for angle in np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False):
        delta = alpha * complex(math.cos(angle), math.sin(angle))
        f = (1.0 + delta / 2.0) / (1.0 - delta / 2.0)
        assert design.spectral_radius(plant, ctrl, f) < 1.0


# --- the committed gains ---------------------------------------------------------------


@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_committed_gains_stable_with_stated_margins(hw: HwConfig, rate_hz: float) -> None:
    rep = design.evaluate_loop(
        committed(hw, rate_hz), hw.model, delay_cycles=1, current_lag_s=hw.drive.current_lag_s
    )
    m = rep.margins
    assert m.stable and np.all(np.abs(rep.eigenvalues) < 1.0)
    assert m.open_loop_unstable_poles == 1  # the upright robot falls: z = e^{λT}, λ ≈ 2.9/s
    assert m.gain_margin_low_db <= -MIN_GAIN_MARGIN_DB
    assert m.gain_margin_high_db >= MIN_GAIN_MARGIN_DB
    assert m.phase_margin_deg >= MIN_PHASE_MARGIN_DEG
    assert m.disk_phase_margin_deg >= MIN_PHASE_MARGIN_DEG
    assert m.delay_margin_s > 10.0 / rate_hz  # ten more cycles of latency still stable
    assert rep.slowest_decay_per_s > 0.3


@pytest.mark.parametrize("rate_hz", RATES_HZ)
@pytest.mark.parametrize("delay", [0, 2])
def test_committed_gains_stable_for_other_latencies(
    hw: HwConfig, rate_hz: float, delay: int
) -> None:
    ctrl = design.cascade_controller(committed(hw, rate_hz))
    assert design.spectral_radius(plant_for(hw, rate_hz, delay), ctrl) < 1.0


@pytest.mark.parametrize("rate_hz", RATES_HZ)
@pytest.mark.parametrize("mass", [0.8, 1.0, 1.2])
@pytest.mark.parametrize("inertia", [0.8, 1.0, 1.2])
def test_committed_gains_robust_to_mass_inertia_mismatch(
    hw: HwConfig, rate_hz: float, mass: float, inertia: float
) -> None:
    ctrl = design.cascade_controller(committed(hw, rate_hz))  # nominal gains
    plant = design.discrete_plant(
        hw.model.scaled(mass=mass, inertia=inertia),
        rate_hz,
        delay_cycles=1,
        current_lag_s=hw.drive.current_lag_s,
    )
    assert design.spectral_radius(plant, ctrl) < 1.0


def test_committed_k_phi_takes_a_2deg_tilt_without_saturating(hw: HwConfig) -> None:
    """k_φ·φ₀ is the current the instant the loop takes over (the lead's placeholders: 18.4 A)."""
    sf = design.state_feedback_from_cascade(
        hw.control.balance, hw.control.tracking, hw.model.l_com_m
    )
    p = ControlParams.from_config(hw)
    assert sf.k_phi * math.radians(2.0) / p.torque_per_amp_nm < 0.8 * p.current_limit_a


# --- cascade <-> state feedback -------------------------------------------------------


def test_mapping_round_trip(hw: HwConfig) -> None:
    sf = design.StateFeedback(k_theta=15.0, k_phi=700.0, k_dtheta=14.0, k_dphi=330.0, k_int=6.0)
    bal, trk = design.cascade_from_state_feedback(
        sf, hw.model.l_com_m, hw.control.balance, hw.control.tracking
    )
    assert bal.kp == pytest.approx(700.0 / hw.model.l_com_m)
    assert bal.kd == pytest.approx(330.0 / hw.model.l_com_m)
    assert (trk.kp, trk.ki, trk.kd) == pytest.approx((15.0 / 700.0, 6.0 / 700.0, 14.0 / 700.0))
    assert bal.integral_limit == hw.control.balance.integral_limit  # template fields kept
    back = design.state_feedback_from_cascade(bal, trk, hw.model.l_com_m)
    np.testing.assert_allclose(back.as_array(), sf.as_array(), rtol=1e-12)
    with pytest.raises(ValueError):
        design.state_feedback_from_cascade(dataclasses.replace(bal, ki=1.0), trk, hw.model.l_com_m)


def linear_params(hw: HwConfig, mode: str) -> ControlParams:
    p = ControlParams.from_config(hw)
    bal = dataclasses.replace(p.balance, derivative_on=mode)
    trk = dataclasses.replace(p.tracking, derivative_on=mode)
    return dataclasses.replace(
        p.with_gains(bal, trk), friction_comp_nm=0.0, quiet=None, current_slew_a_per_s=1e12
    )


@pytest.mark.parametrize("mode", ["measurement", "error"])
def test_cascade_linearisation_equals_the_state_feedback(hw: HwConfig, mode: str) -> None:
    """Jacobian of the real law's first-cycle torque = (k_θ + T k_int, k_φ, k_θ̇, k_φ̇)."""
    p = linear_params(hw, mode)
    sf = design.state_feedback_from_cascade(p.balance, p.tracking, p.l_com_m)
    h = 1e-7
    jac = []
    for i in range(4):
        x = [0.0, 0.0, 0.0, 0.0]  # θ, φ, θ̇, φ̇
        x[i] = h
        ctrl = PlaneController(p)
        ctrl.update(x[1], x[3], x[0], x[2])
        jac.append(ctrl.tau_nm / h)
    expected = [sf.k_theta + p.dt_s * sf.k_int, sf.k_phi, sf.k_dtheta, sf.k_dphi]
    np.testing.assert_allclose(jac, expected, rtol=1e-6)
    # The integral gain: a constant θ adds k_int·T·θ per cycle.
    ctrl = PlaneController(p)
    taus = [ctrl.update(0.0, 0.0, h, 0.0) * p.torque_per_amp_nm for _ in range(3)]
    assert (taus[2] - taus[1]) / h == pytest.approx(sf.k_int * p.dt_s, rel=1e-6)


def test_error_mode_is_state_feedback_on_the_plan_deviation(hw: HwConfig) -> None:
    p = linear_params(hw, "error")
    sf = design.state_feedback_from_cascade(p.balance, p.tracking, p.l_com_m)
    plan = (0.004, 0.01, 2.0, 0.3)  # φ_p, φ̇_p, θ_p, θ̇_p on the robot's own plan
    dev = np.array([2e-6, -1e-6, 3e-6, -2e-6])  # Δθ, Δφ, Δθ̇, Δφ̇

    def tau(d: np.ndarray) -> float:
        ctrl = PlaneController(p)
        ctrl.update(plan[0] + d[1], plan[1] + d[3], plan[2] + d[0], plan[3] + d[2], *plan)
        return ctrl.tau_nm

    assert tau(np.zeros(4)) == pytest.approx(0.0, abs=1e-9)  # on the plan: no feedback torque
    k = np.array([sf.k_theta + p.dt_s * sf.k_int, sf.k_phi, sf.k_dtheta, sf.k_dphi])
    assert tau(dev) == pytest.approx(float(k @ dev), rel=1e-4)


# --- the design routine ----------------------------------------------------------------


def test_full_lqr_gain_matches_riccati_value_iteration(hw: HwConfig) -> None:
    """design_lqr's DARE gain (in scaled coordinates) vs plain value iteration, unscaled."""
    w = dataclasses.replace(design.COMMITTED_WEIGHTS, int_ms=None)
    des = design.design_lqr(hw.model, 100.0, w, delay_cycles=0)
    plant = design.discrete_plant(hw.model, 100.0, delay_cycles=0)
    r = hw.model.r_ball_m
    rows = [
        (np.array([r, r, 0, 0]), w.pos_m),
        (np.array([0, 1.0, 0, 0]), w.tilt_rad),
        (np.array([0, 0, r, r]), w.vel_mps),
        (np.array([0, 0, 0, 1.0]), w.tilt_rate_radps),
    ]
    Q = sum(np.outer(c, c) / s**2 for c, s in rows)
    R = np.array([[1.0 / w.torque_nm**2]])
    A, B = plant.A, plant.B
    P = Q.copy()
    for _ in range(200000):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P_new = Q + A.T @ P @ (A - B @ K)
        if np.max(np.abs(P_new - P)) <= 1e-12 * np.max(np.abs(P)):
            break
        P = P_new
    np.testing.assert_allclose(des.full_gain, -K.ravel(), rtol=1e-5)
    # No delay, no lag, no integrator: the cascade realises the full LQR, nothing lost.
    np.testing.assert_allclose(des.state_feedback.as_array()[:4], -K.ravel(), rtol=1e-4)


def test_design_reproduces_the_committed_gains_and_is_robust(hw: HwConfig) -> None:
    des = design.design_lqr(
        hw.model,
        hw.control.rate_hz,
        design.COMMITTED_WEIGHTS,
        delay_cycles=1,
        current_lag_s=hw.drive.current_lag_s,
        robust_models=design.mismatch_corners(hw.model),
    )
    assert des.cost_structured >= des.cost_full  # the structure can only cost
    bal, trk = design.cascade_from_state_feedback(des.state_feedback, hw.model.l_com_m)
    c = hw.control
    for got, want in ((bal, c.balance), (trk, c.tracking)):
        for key in ("kp", "ki", "kd"):
            assert getattr(got, key) == pytest.approx(getattr(want, key), rel=1e-4, abs=1e-12), (
                "hw_config gains differ from the design: run tools/design_gains.py --write"
            )
    params = ControlParams.from_config(hw).with_gains(
        dataclasses.replace(c.balance, kp=bal.kp, kd=bal.kd),
        dataclasses.replace(c.tracking, kp=trk.kp, ki=trk.ki, kd=trk.kd),
    )
    ctrl = design.cascade_controller(params)
    for model in design.mismatch_corners(hw.model):
        assert design.spectral_radius(plant_for_model(model, hw), ctrl) < 1.0


def plant_for_model(model, hw: HwConfig) -> design.DiscretePlant:
    return design.discrete_plant(
        model, hw.control.rate_hz, delay_cycles=1, current_lag_s=hw.drive.current_lag_s
    )


def test_pid_gains_template_defaults() -> None:
    sf = design.StateFeedback(1.0, 100.0, 2.0, 30.0)
    bal, trk = design.cascade_from_state_feedback(sf, 0.5)
    assert isinstance(bal, PidGains) and bal.ki == 0.0 and trk.ki == 0.0
    with pytest.raises(ValueError):
        design.cascade_from_state_feedback(dataclasses.replace(sf, k_phi=-1.0), 0.5)
