"""Plant physics against independent references (scipy, energy, linearisation, analytics)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.model import ModelParams, accelerations, linearize, unstable_pole
from ballbot_rt.sim.plant import ImuModel, Plant, PlantSpec, encoder_counts

from .reference import (
    closed_loop_reference,
    drive_current_a,
    eq1_accelerations,
    feedback_current_a,
    integrate_period,
    model_accelerations,
)

P = ModelParams()  # Table I
KT = 2.5
IMAX = 20.0


def make_plant(
    *,
    coulomb: bool = True,
    viscous: bool = True,
    lag_s: float = 0.0,
    substep_s: float = 0.0005,
    tilt_rad: tuple[float, float] = (0.0, 0.0),
    fall_rad: float = math.inf,
) -> Plant:
    model = dataclasses.replace(
        P,
        d_coulomb_nm=P.d_coulomb_nm if coulomb else 0.0,
        d_viscous_nms=P.d_viscous_nms if viscous else 0.0,
    )
    spec = PlantSpec(
        model=model,
        substep_s=substep_s,
        torque_per_amp_nm=KT,
        max_current_a=IMAX,
        current_lag_s=lag_s,
        fall_tilt_rad=fall_rad,
    )
    return Plant(spec, tilt_rad)


def state(pl: Plant) -> list[float]:
    return [v for p in pl.planes for v in (p.theta, p.phi, p.dtheta, p.dphi, p.current_a)]


# --- the equations ------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    phi=st.floats(-1.5, 1.5),
    dtheta=st.floats(-50, 50),
    dphi=st.floats(-10, 10),
    tau=st.floats(-100, 100),
    friction=st.floats(-10, 10),
    tau_body=st.floats(-100, 100),
)
def test_reference_equals_model_matrices(phi, dtheta, dphi, tau, friction, tau_body):
    """The test's transcription of Eq. 1 = model.py's M, C, G solved with numpy."""
    a = eq1_accelerations(P, phi, dtheta, dphi, tau, friction, tau_body)
    b = model_accelerations(P, phi, dtheta, dphi, tau, friction, tau_body)
    assert a == pytest.approx(b, rel=1e-9, abs=1e-9)
    if tau_body == 0.0:
        assert a == pytest.approx(accelerations(P, phi, dtheta, dphi, tau, friction), abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    phi=st.floats(-1.5, 1.5),
    dtheta=st.floats(-50, 50),
    dphi=st.floats(-10, 10),
    current=st.floats(-IMAX, IMAX),
    friction=st.floats(-10, 10),
    tau_body=st.floats(-100, 100),
)
def test_plant_equations_match_model(phi, dtheta, dphi, current, friction, tau_body):
    """The plant's inlined 2×2 solve = model.accelerations (+ the body torque on row 2)."""
    pl = make_plant()
    p = pl.planes[0]
    p.phi, p.dtheta, p.dphi, p.current_a, p.friction_nm = phi, dtheta, dphi, current, friction
    pl.set_body_torque(0, tau_body)
    ref = model_accelerations(P, phi, dtheta, dphi, KT * current, friction, tau_body)
    assert pl.accelerations(0) == pytest.approx(ref, rel=1e-9, abs=1e-9)


# --- scipy reference ------------------------------------------------------------------------

RATE_HZ = 100.0  # control (ZOH) rate of the reference comparison; the sub-step is 0.5 ms


def _pushes(rate_hz: float, seed: int = 3):
    """A seeded exogenous input: 0.1 s body torques on both axes once a second."""
    rng = np.random.default_rng(seed)
    table = [
        (round(s * rate_hz), rng.uniform(-150, 150), rng.uniform(-150, 150)) for s in range(1, 10)
    ]
    width = round(0.1 * rate_hz)

    def push(k: int) -> tuple[float, float]:
        for k0, bx, by in table:
            if k0 <= k < k0 + width:
                return (bx, by)
        return (0.0, 0.0)

    return push


def _closed_loop_errors(substeps: int, lag_s: float, duration_s: float, rate_hz: float = RATE_HZ):
    period = 1.0 / rate_hz
    pl = make_plant(
        coulomb=False, lag_s=lag_s, substep_s=period / substeps, tilt_rad=(0.035, -0.026)
    )
    push = _pushes(rate_hz)
    n = round(duration_s * rate_hz)
    sim = np.empty((n + 1, 10))
    sim[0] = state(pl)
    for k in range(n):
        for axis, p in enumerate(pl.planes):
            pl.set_current(axis, feedback_current_a(p.theta, p.phi, p.dtheta, p.dphi, KT, IMAX))
        bx, by = push(k)
        pl.set_body_torque(0, bx)
        pl.set_body_torque(1, by)
        pl.advance(substeps)
        sim[k + 1] = state(pl)
    model = pl.spec.model
    ref = closed_loop_reference(
        model, sim[0], n, period, push, torque_per_amp_nm=KT, limit_a=IMAX, current_lag_s=lag_s
    )
    err = np.abs(sim - ref).max(axis=0)
    angles = max(err[[0, 1, 5, 6]])
    rates = max(err[[2, 3, 7, 8]])
    current = max(err[[4, 9]])
    return angles, rates, current, ref


def test_matches_scipy_over_10s_with_drive_lag():
    """RK4 (h = 0.5 ms) vs solve_ivp DOP853 rtol 1e-10 on the same sampled-data loop, 10 s.

    Same inputs: the test controller on each integrator's own samples (100 Hz ZOH) plus
    the same seeded body-torque pushes; the plant is open-loop unstable, so replaying one
    run's currents on the other would only measure e^{3 t} error growth. With the
    configured 0.5 ms current lag the difference is the RK4 quadrature of the lag's
    exponential (h/T = 1); stated tolerance: angles 2e-6 rad, rates 1e-4 rad/s.
    """
    angles, rates, current, ref = _closed_loop_errors(20, 0.0005, 10.0)
    assert np.degrees(np.abs(ref[:, [1, 6]]).max()) > 3.0  # the pushes really move it
    assert np.abs(ref[:, [4, 9]]).max() > 0.5 * IMAX  # with large drive currents
    assert angles < 2e-6
    assert rates < 1e-4
    assert current < 1e-3


def test_matches_scipy_over_10s_without_lag():
    """Without the lag the torque is constant per period: RK4 agrees to ~1e-12."""
    angles, rates, current, _ = _closed_loop_errors(20, 0.0, 10.0)
    assert angles < 1e-10
    assert rates < 1e-9
    assert current < 1e-8


def test_fourth_order_convergence():
    """Halving the sub-step divides the error by ~16 (RK4), so it is discretisation error."""
    a1, r1, _, _ = _closed_loop_errors(10, 0.0005, 2.0)
    a2, r2, _, _ = _closed_loop_errors(20, 0.0005, 2.0)
    assert a1 / a2 > 10.0
    assert r1 / r2 > 10.0


# --- energy, falling ------------------------------------------------------------------------


def test_energy_conserved_without_friction_or_torque():
    """10 s of free motion from 1° (it falls through and swings round): energy constant."""
    pl = make_plant(coulomb=False, viscous=False, tilt_rad=(math.radians(1.0), math.radians(-3.0)))
    e0 = [pl.energy_j(0), pl.energy_j(1)]
    swing = 0.0
    worst = 0.0
    for _ in range(20000):  # 10 s at h = 0.5 ms
        pl.step()
        swing = max(swing, abs(pl.planes[0].phi))
        for axis in (0, 1):
            worst = max(worst, abs(pl.energy_j(axis) - e0[axis]))
    assert swing > 3.0  # it fell all the way round: a strongly nonlinear motion
    assert worst / abs(e0[0]) < 1e-8


def test_open_loop_falls_the_way_it_leans_at_the_unstable_pole():
    """Friction off, no torque: φ(t) = φ0 cosh(λ t), λ = model.unstable_pole; ball goes back."""
    lam = unstable_pole(P)
    assert lam == pytest.approx(3.0, abs=0.05)
    phi0 = 1e-4
    pl = make_plant(coulomb=False, viscous=False, tilt_rad=(phi0, -phi0))
    times, phis = [], []
    for k in range(1, 4001):  # 2 s
        pl.step()
        if k % 200 == 0:
            times.append(pl.t_s)
            phis.append(pl.planes[0].phi)
    phis = np.array(phis)
    times = np.array(times)
    assert np.all(phis > 0.0) and np.all(np.diff(phis) > 0.0)  # falls towards +x
    assert pl.planes[1].phi < -phi0  # and the other plane towards −y
    np.testing.assert_allclose(phis, phi0 * np.cosh(lam * times), rtol=2e-3)
    # growth rate of log|φ| over the last second (cosh → e^{λt})
    rate = np.polyfit(times[times >= 1.0], np.log(phis[times >= 1.0]), 1)[0]
    assert rate == pytest.approx(lam, rel=0.01)
    # momentum: the ball rolls the other way, θ = −(m12/m11)(φ − φ0) in the linear regime
    p = pl.planes[0]
    m11, m12 = P.alpha, P.alpha + P.beta
    assert p.theta == pytest.approx(-(m12 / m11) * (p.phi - phi0), rel=2e-3)
    assert p.position_m(P.r_ball_m) < 0.0


def test_open_loop_with_stiction_falls_as_one_rigid_body():
    """With Coulomb friction and no torque the joint sticks: the robot pivots as one body
    about the floor contact, λ = sqrt(m g ℓ / (I_ball + m_ball r² + I_body + m_body (r+ℓ)²))."""
    pl = make_plant(coulomb=True, tilt_rad=(1e-4, 0.0))
    inertia = (
        P.i_ball_kgm2
        + P.m_ball_kg * P.r_ball_m**2
        + P.i_body_kgm2
        + P.m_body_kg * (P.r_ball_m + P.l_com_m) ** 2
    )
    lam = math.sqrt(P.m_body_kg * P.g_mps2 * P.l_com_m / inertia)
    for _ in range(4000):
        pl.step()
        assert pl.planes[0].theta == 0.0 and pl.planes[0].dtheta == 0.0
        assert pl.planes[0].stuck
    assert pl.planes[0].phi == pytest.approx(1e-4 * math.cosh(lam * 2.0), rel=2e-3)


def test_fall_is_detected_and_frozen():
    pl = make_plant(tilt_rad=(math.radians(1.0), 0.0), fall_rad=math.radians(30.0))
    while not pl.fallen and pl.t_s < 10.0:
        pl.step()
    assert pl.fallen
    assert 1.0 < pl.fall_time_s < 5.0
    assert abs(pl.planes[0].phi) >= math.radians(30.0)
    frozen = state(pl)
    assert frozen[2] == frozen[3] == 0.0  # lies still
    pl.set_current(0, 15.0)
    pl.advance(1000)
    assert state(pl) == frozen
    assert pl.t_s == pytest.approx(pl.fall_time_s + 1000 * pl.substep_s)  # time runs on


# --- Coulomb stick–slip --------------------------------------------------------------------


def test_stiction_holds_a_torque_below_coulomb_without_chatter():
    """Upright at rest, |τ| < D_c for 10 s: nothing moves, friction = τ every sub-step."""
    pl = make_plant(lag_s=0.0005)
    current = 0.9 * P.d_coulomb_nm / KT
    pl.set_current(0, current)
    pl.set_current(1, -current)
    frictions = []
    for _ in range(20000):
        pl.step()
        frictions.append(pl.planes[0].friction_nm)
        assert pl.planes[0].theta == 0.0 and pl.planes[0].phi == 0.0
        assert pl.planes[1].dtheta == 0.0 and pl.planes[1].dphi == 0.0
    f = np.array(frictions)
    assert f[0] == 0.0  # the lagged current starts at 0
    assert np.all(f[1:] > 0.0)  # then one sign throughout: no sign flipping
    assert f[-1] == pytest.approx(KT * current)


def test_breaks_away_above_coulomb():
    pl = make_plant()
    tau = 1.5 * P.d_coulomb_nm
    pl.set_current(0, tau / KT)
    pl.step()
    p = pl.planes[0]
    assert p.dtheta > 0.0 and not p.stuck
    expected, _ = accelerations(P, 0.0, 0.0, 0.0, tau, P.d_coulomb_nm)
    assert p.dtheta / pl.substep_s == pytest.approx(expected, rel=1e-3)


def test_slip_to_stick_and_back_matches_smooth_friction_limit():
    """Stick–slip vs scipy with D_c tanh(θ̇/ε): the smooth model converges to it as ε → 0.

    Open-loop current profile: hold (stick), break away forward, coast to a stop (stick),
    reverse. The smooth solutions (stiff, LSODA) approach the plant's linearly in ε
    (the Filippov limit), to 5e-5 rad at ε = 1e-5 rad/s over a 0.5 rad excursion.
    """
    profile = [(0.1, 0.8), (0.2, 2.0), (0.4, 0.0), (0.3, -1.6)]  # (duration s, τ / D_c)
    period = 0.002
    pl = make_plant(lag_s=0.0005)
    sim = [state(pl)]
    targets = []
    for dur, ratio in profile:
        for _ in range(round(dur / period)):
            target = ratio * P.d_coulomb_nm / KT
            targets.append(target)
            pl.set_current(0, target)
            pl.advance(4)
            sim.append(state(pl))
    sim = np.array(sim)
    assert sim[round(0.1 / period), 0] == 0.0  # held by stiction
    coast = sim[round(0.55 / period) : round(0.7 / period)]
    assert np.all(coast[:, 2] == 0.0) and np.ptp(coast[:, 0]) == 0.0  # stopped and stuck
    assert sim[:, 0].max() > 0.5 and sim[-1, 0] < sim[:, 0].max() - 0.1  # and reversed
    errors = []
    for eps in (1e-3, 1e-4, 1e-5):
        y = sim[0].copy()
        worst = 0.0
        for k, target in enumerate(targets):
            y = integrate_period(
                P,
                y,
                (target, 0.0),
                (0.0, 0.0),
                period,
                torque_per_amp_nm=KT,
                current_lag_s=0.0005,
                coulomb_eps_radps=eps,
                method="LSODA",
                rtol=1e-9,
                atol=1e-11,
            )
            worst = max(worst, abs(y[0] - sim[k + 1, 0]), abs(y[1] - sim[k + 1, 1]))
        errors.append(worst)
    assert errors[0] > 3.0 * errors[1] > 9.0 * errors[2]  # ~linear convergence in ε
    assert errors[2] < 5e-5


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    phi=st.floats(-0.4, 0.4),
    dtheta=st.floats(-2.0, 2.0) | st.floats(-1e-3, 1e-3) | st.just(0.0),
    dphi=st.floats(-1.0, 1.0),
    current=st.floats(-IMAX, IMAX),
    tau_body=st.floats(-30.0, 30.0),
    n=st.integers(1, 20),
)
def test_friction_only_dissipates(phi, dtheta, dphi, current, tau_body, n):
    """Energy balance: E₁ − E₀ ≤ work of the (constant) drive and body torques.

    RK4 does not conserve energy exactly: the same start without friction measures the
    integrator's own energy error over these steps, which the bound allows (twice, plus
    rounding). Friction that added energy would exceed it (see the companion test).
    """

    def balance(pl: Plant) -> tuple[float, float, float]:
        p = pl.planes[0]
        p.phi, p.dtheta, p.dphi = phi, dtheta, dphi
        pl.set_current(0, current)
        pl.set_body_torque(0, tau_body)
        e0, th0, ph0 = pl.energy_j(0), p.theta, p.phi
        pl.advance(n)
        work = KT * current * (p.theta - th0) + tau_body * (p.phi - ph0)
        return pl.energy_j(0) - e0, work, e0

    gained0, work0, _ = balance(make_plant(lag_s=0.0, coulomb=False, viscous=False))
    integrator_err = abs(gained0 - work0)
    gained, work, e0 = balance(make_plant(lag_s=0.0))
    assert gained <= work + 2.0 * integrator_err + 1e-9 * (1.0 + abs(e0))


def test_energy_bound_catches_friction_that_adds_energy():
    """The bound above is not vacuous: Coulomb friction of the wrong sign breaks it."""
    pl = make_plant(lag_s=0.0, coulomb=False, viscous=True)
    pl0 = make_plant(lag_s=0.0, coulomb=False, viscous=False)
    for plant in (pl, pl0):
        plant.planes[0].phi, plant.planes[0].dtheta = 0.1, 1.0
    e_start = pl.energy_j(0)
    pl.advance(10)
    pl0.advance(10)
    # viscous friction removes energy beyond the integrator error …
    assert pl.energy_j(0) - e_start < pl0.energy_j(0) - e_start
    # … so a plant whose friction added the same energy would fail the bound
    added = (pl0.energy_j(0) - e_start) - (pl.energy_j(0) - e_start)
    integrator_err = abs(pl0.energy_j(0) - e_start)  # no work: torques are zero
    assert added > 2.0 * integrator_err + 1e-9 * (1.0 + abs(e_start))


def test_closed_loop_with_stiction_has_no_chatter():
    """The test controller with Coulomb on settles; friction does not flip sign each step."""
    pl = make_plant(lag_s=0.0005, tilt_rad=(math.radians(1.0), math.radians(-0.5)))
    flips = 0
    last = 0.0
    for k in range(5000):  # 10 s at 500 Hz
        for axis, p in enumerate(pl.planes):
            pl.set_current(axis, feedback_current_a(p.theta, p.phi, p.dtheta, p.dphi, KT, IMAX))
        for _ in range(4):
            pl.step()
            f = pl.planes[0].friction_nm
            if k >= 2500 and f * last < 0.0:
                flips += 1
            last = f
    assert flips < 10  # of 10 000 sub-steps in the last 5 s
    assert abs(pl.planes[0].phi) < math.radians(0.3)
    assert abs(pl.planes[0].position_m(P.r_ball_m)) < 0.1


# --- drive ---------------------------------------------------------------------------------


def test_drive_clamps_current_and_ignores_nan():
    pl = make_plant()
    pl.set_current(0, 1e6)
    pl.set_current(1, -1e6)
    assert pl.planes[0].current_target_a == IMAX
    assert pl.planes[1].current_target_a == -IMAX
    pl.set_current(0, math.nan)
    assert pl.planes[0].current_target_a == 0.0


def test_drive_lag_is_first_order():
    """i(t) after a step of the setpoint = the lag ODE's solution (checked via scipy's)."""
    pl = make_plant(lag_s=0.0005)
    pl.set_current(0, 10.0)
    for k in range(1, 9):
        pl.step()
        assert pl.planes[0].current_a == pytest.approx(
            drive_current_a(0.0, 10.0, 0.0005, k * 0.0005), rel=1e-12
        )


# --- sensors -------------------------------------------------------------------------------


def test_encoder_counts_floor_like_an_incremental_encoder():
    cpr = 16384
    step = 2.0 * math.pi / cpr
    assert encoder_counts(0.0, cpr) == 0
    assert encoder_counts(0.999 * step, cpr) == 0
    assert encoder_counts(1.001 * step, cpr) == 1
    assert encoder_counts(-1e-9, cpr) == -1
    assert encoder_counts(2.0 * math.pi + 1e-9, cpr) == cpr
    rng = np.random.default_rng(0)
    for theta in rng.uniform(-100.0, 100.0, 1000):
        c = encoder_counts(theta, cpr)
        assert c * step <= theta < (c + 1) * step + 1e-12


def test_imu_noise_statistics_are_seeded():
    pl = make_plant(tilt_rad=(0.01, -0.02))
    sigma, sigma_rate, bias = 1e-3, 5e-3, 2e-3
    n = 20000

    def samples(seed: int) -> np.ndarray:
        imu = ImuModel(
            np.random.default_rng(seed), noise_rad=sigma, rate_noise_radps=sigma_rate, bias_rad=bias
        )
        out = np.empty((n, 4))
        for k in range(n):
            s = imu.sample(pl)
            out[k] = (s.pitch_rad, s.roll_rad, s.pitch_rate_radps, s.roll_rate_radps)
        return out

    a = samples(7)
    np.testing.assert_array_equal(a, samples(7))  # same seed, same noise
    assert not np.array_equal(a, samples(8))
    err = a - np.array([0.01 + bias, -0.02 + bias, 0.0, 0.0])
    se = 4.0 / math.sqrt(n)  # 4 standard errors
    assert abs(err[:, 0].mean()) < se * sigma and abs(err[:, 1].mean()) < se * sigma
    assert abs(err[:, 2].mean()) < se * sigma_rate
    assert err[:, 0].std() == pytest.approx(sigma, rel=0.03)
    assert err[:, 3].std() == pytest.approx(sigma_rate, rel=0.03)
    assert abs(np.corrcoef(err[:, 0], err[:, 1])[0, 1]) < 0.05  # independent axes
    assert abs(np.corrcoef(err[:-1, 0], err[1:, 0])[0, 1]) < 0.05  # white


def test_imu_latency_reports_old_samples():
    pl = make_plant()
    imu = ImuModel(np.random.default_rng(0), latency_cycles=3)
    reported = []
    for k in range(10):
        pl.planes[0].phi = 0.001 * k
        reported.append(imu.sample(pl).pitch_rad)
    assert reported[:4] == [0.0, 0.0, 0.0, 0.0]
    assert reported[4:] == pytest.approx([0.001 * (k - 3) for k in range(4, 10)])


def test_spec_from_config_applies_mismatch_and_friction_switch(hw: HwConfig):
    sim = dataclasses.replace(hw.sim, mass_scale=1.2, inertia_scale=0.9, friction_scale=2.0)
    spec = PlantSpec.from_config(dataclasses.replace(hw, sim=sim))
    assert spec.model.m_body_kg == pytest.approx(1.2 * hw.model.m_body_kg)
    assert spec.model.i_body_kgm2 == pytest.approx(0.9 * hw.model.i_body_kgm2)
    assert spec.model.d_coulomb_nm == pytest.approx(2.0 * hw.model.d_coulomb_nm)
    assert spec.substep_s == pytest.approx(hw.control.period_s / hw.sim.substeps)
    off = PlantSpec.from_config(
        dataclasses.replace(hw, sim=dataclasses.replace(hw.sim, friction=False))
    )
    assert off.model.d_coulomb_nm == 0.0 and off.model.d_viscous_nms == 0.0
    pl = Plant.from_config(
        dataclasses.replace(hw, sim=dataclasses.replace(hw.sim, initial_tilt_deg=[1.0, -2.0]))
    )
    assert pl.planes[0].phi == pytest.approx(math.radians(1.0))
    assert pl.planes[1].phi == pytest.approx(math.radians(-2.0))


def test_linearisation_sign_convention():
    """Positive τ accelerates θ positively and pitches the body back (model.linearize)."""
    _, B = linearize(P)
    pl = make_plant(coulomb=False)
    pl.set_current(0, 4.0)
    pl.step()
    assert pl.planes[0].dtheta > 0.0 and pl.planes[0].dphi < 0.0
    assert np.sign(B[2, 0]) == 1 and np.sign(B[3, 0]) == -1
