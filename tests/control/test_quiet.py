"""The quiet-rest law (control/quiet.py, docs/DESIGN.md §3.5): model constants, hand-over,
hold below break-away, the push's direction and size, on a stick–slip model of the joint."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest

from ballbot_rt.app.noise import current_noise_rms_a
from ballbot_rt.config import HwConfig
from ballbot_rt.control.laws import ControlParams, PlaneController
from ballbot_rt.control.quiet import BRAKE, HOLD, OFF, PUSH, QuietParams, QuietRest
from ballbot_rt.model import accelerations


def quiet_cfg(hw: HwConfig) -> HwConfig:
    q = dataclasses.replace(hw.control.quiet, enabled=True)
    return dataclasses.replace(hw, control=dataclasses.replace(hw.control, quiet=q))


def test_model_constants_are_the_stuck_and_sliding_rows_of_eq_1(hw: HwConfig) -> None:
    p = QuietParams.from_config(quiet_cfg(hw))
    m = hw.model
    phi = 1e-5
    # Stuck (θ̈ = 0): the body's row alone, φ̈ = λ_s² φ.
    j_phi = m.alpha + m.gamma + 2.0 * m.beta
    assert p.lambda_sq_per_s2 == pytest.approx(m.m_body_kg * m.g_mps2 * m.l_com_m / j_phi)
    # A joint torque changes θ̈ and φ̈ in the ratio −1/c (momentum about the contact point).
    a0 = accelerations(m, phi, 0.0, 0.0, 0.0, 0.0)
    a1 = accelerations(m, phi, 0.0, 0.0, 1.0, 0.0)
    d_theta, d_phi = a1[0] - a0[0], a1[1] - a0[1]
    assert d_phi / d_theta == pytest.approx(-p.c_ratio, rel=1e-6)
    assert d_theta == pytest.approx(p.accel_radps2_per_nm, rel=1e-6)


class StickSlipPlane:
    """Eq. 1 with exact Coulomb stick (D_c) — the planar plant's joint, noise-free."""

    def __init__(self, hw: HwConfig, phi0: float, substeps: int = 20) -> None:
        self.m = hw.model
        self.dt = 1.0 / hw.control.rate_hz / substeps
        self.n = substeps
        self.theta, self.phi, self.dtheta, self.dphi = 0.0, phi0, 0.0, 0.0

    def step(self, tau: float) -> None:
        m = self.m
        for _ in range(self.n):
            if self.dtheta == 0.0:
                # Stuck: the friction takes whatever keeps θ̈ = 0, up to D_c.
                j = m.alpha + m.gamma + 2.0 * m.beta * math.cos(self.phi)
                ddphi = (m.m_body_kg * m.g_mps2 * m.l_com_m * math.sin(self.phi)) / j
                f = tau - (m.alpha + m.beta * math.cos(self.phi)) * ddphi
                if abs(f) <= m.d_coulomb_nm:
                    self.dphi += ddphi * self.dt
                    self.phi += self.dphi * self.dt
                    continue
                fric = math.copysign(m.d_coulomb_nm, f)
            else:
                fric = math.copysign(m.d_coulomb_nm, self.dtheta) + m.d_viscous_nms * self.dtheta
            ddth, ddphi = accelerations(m, self.phi, self.dtheta, self.dphi, tau, fric)
            v = self.dtheta + ddth * self.dt
            if self.dtheta != 0.0 and v * self.dtheta <= 0.0:
                v = 0.0  # the slide stops: stuck again
            self.dtheta = v
            self.dphi += ddphi * self.dt
            self.theta += self.dtheta * self.dt
            self.phi += self.dphi * self.dt


def run_quiet(hw: HwConfig, phi0: float, seconds: float) -> tuple[QuietRest, list, StickSlipPlane]:
    cfg = quiet_cfg(hw)
    q = QuietRest(QuietParams.from_config(cfg))
    plant = StickSlipPlane(hw, phi0)
    log = []
    for _ in range(round(seconds * hw.control.rate_hz)):
        pl = plant
        tau = q.step(pl.phi, pl.dphi, pl.theta, pl.dtheta, pl.theta + pl.phi, True, 0.0)
        log.append((q.mode, tau, pl.theta + pl.phi, q.u))
        plant.step(tau)
    return q, log, plant


def test_off_while_the_plan_moves_and_the_continuous_law_passes_through(hw: HwConfig) -> None:
    q = QuietRest(QuietParams.from_config(quiet_cfg(hw)))
    for _ in range(1000):
        assert q.step(0.0, 0.0, 0.0, 0.0, 0.0, False, 1.234) == 1.234
        assert q.mode == OFF


def test_a_stuck_falling_robot_is_held_below_breakaway_then_pushed_the_way_it_falls(
    hw: HwConfig,
) -> None:
    cfg = quiet_cfg(hw)
    qp = QuietParams.from_config(cfg)
    for sign in (1.0, -1.0):
        _q, log, _ = run_quiet(hw, sign * 2e-5, 6.0)
        modes = [m for m, *_ in log]
        first_push = modes.index(PUSH)
        assert HOLD in modes[:first_push]
        # Holding: never at or above the friction (the joint stays stuck), the way it falls.
        holds = [t for m, t, *_ in log[:first_push] if m == HOLD]
        assert max(abs(t) for t in holds) <= qp.hold_nm < hw.model.d_coulomb_nm
        # A body leaning forward (φ > 0) needs τ > 0 (§3.3): the push is that way.
        assert log[first_push][1] == pytest.approx(sign * (qp.hold_nm + qp.pulse_nm))
        assert BRAKE in modes[first_push:]


def test_pushes_leave_the_stuck_robot_near_balance_and_keep_station_quietly(
    hw: HwConfig,
) -> None:
    """Noise-free stick–slip model: the law alone keeps it up, within the band, quiet."""
    cfg = quiet_cfg(hw)
    qp = QuietParams.from_config(cfg)
    _, log, plant = run_quiet(hw, 5e-5, 30.0)
    modes = [m for m, *_ in log]
    assert OFF not in modes[round(0.5 * hw.control.rate_hz) :], "handed back to the law"
    pushes = sum(1 for a, b in itertools.pairwise(modes) if b == PUSH and a != PUSH)
    assert 10 <= pushes <= 120  # corrections every 0.25–3 s, not a buzz
    pos_m = [abs(x) * hw.model.r_ball_m for _, _, x, _ in log]
    assert max(pos_m) <= qp.exit_band_m
    # The stuck robot's unstable mode stays within a few triggers (late fires: 3×).
    assert abs(plant.phi) < 0.01
    assert max(abs(u) for *_, u in log[500:]) < 4.0 * qp.trigger_radps
    cur = [t / hw.limits.torque_per_amp_nm for _, t, *_ in log[1000:]]
    assert current_noise_rms_a(cur, hw.control.rate_hz) < 0.2


def test_plane_controller_with_quiet_keeps_the_torque_identity_and_moving_plans(
    hw: HwConfig,
) -> None:
    on = PlaneController(ControlParams.from_config(quiet_cfg(hw)))
    off_cfg = dataclasses.replace(
        hw,
        control=dataclasses.replace(
            hw.control, quiet=dataclasses.replace(hw.control.quiet, enabled=False)
        ),
    )
    off = PlaneController(ControlParams.from_config(off_cfg))
    assert off.quiet is None and on.quiet is not None
    # A moving plan: bit-identical to the law without it.
    for k in range(200):
        args = (1e-3 * math.sin(k / 50), 0.01, 0.02 * k, 0.5, 0.001, 0.0, 0.02 * k, 0.5)
        assert on.update(*args) == off.update(*args)
    assert on.quiet.mode == OFF
    # At rest, stuck: the quiet law takes over; τ = τ_ff + τ_fc + τ_fb still holds.
    on.reset()
    for _ in range(400):
        on.update(1e-5, 0.0, 0.0, 0.0)
    assert on.quiet.mode == HOLD
    assert on.tau_nm == pytest.approx(on.tau_ff_nm + on.tau_fc_nm + on.tau_fb_nm, abs=1e-9)


def _plant_friction(hw: HwConfig, scale: float) -> HwConfig:
    """The plant's joint ``scale`` × D_c; the law's settings (``breakaway_nm``) unchanged."""
    return dataclasses.replace(
        hw, model=dataclasses.replace(hw.model, d_coulomb_nm=scale * hw.model.d_coulomb_nm)
    )


def _hand_backs(log: list) -> int:
    return sum(1 for (a, *_), (b, *_) in itertools.pairwise(log) if b == OFF and a != OFF)


@pytest.mark.parametrize("scale", [0.9, 1.1])
def test_a_joint_weaker_or_stronger_than_breakaway_nm_is_learned_not_chattered(
    hw: HwConfig, scale: float
) -> None:
    """±10 % friction: the brakes measure D_c, a slipping hold is lowered for good, no chatter."""
    q, log, plant = run_quiet(_plant_friction(hw, scale), 5e-5, 30.0)
    d_c = scale * hw.model.d_coulomb_nm
    # D̂ has moved most of the way from breakaway_nm to D_c (the brake's measure ignores the
    # viscous term and the body's pull: within a few %).
    d0 = hw.control.quiet.breakaway_nm
    assert abs(q.breakaway_nm - d_c) < 0.5 * abs(d0 - d_c)
    # The hold the law uses from now on is below the real break-away.
    assert min(hw.control.quiet.hold_nm, q.hold_cap_nm) < d_c
    assert _hand_backs(log) <= 2, "chatters between take-over and hand-back"
    if q.mode == OFF:
        # Handed back once after the slip; the continuous law (here: none, τ = 0) has it.
        assert _hand_backs(log) == 1 and scale < 1.0
        return
    assert abs(plant.phi) < 0.01
    pos_m = [abs(x) * hw.model.r_ball_m for _, _, x, _ in log]
    assert max(pos_m) <= 0.01


def test_a_push_that_does_not_break_away_is_raised(hw: HwConfig) -> None:
    """A pulse too weak for the joint: handed back once, then the next push breaks away."""
    cfg = quiet_cfg(hw)
    q_cfg = dataclasses.replace(cfg.control.quiet, pulse_nm=0.3)
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, quiet=q_cfg))
    q = QuietRest(QuietParams.from_config(cfg))
    plant = StickSlipPlane(_plant_friction(hw, 1.1), 5e-5)
    modes = []
    for _ in range(round(20.0 * hw.control.rate_hz)):
        p = plant
        tau = q.step(p.phi, p.dphi, p.theta, p.dtheta, p.theta + p.phi, True, 0.0)
        modes.append(q.mode)
        plant.step(tau)
    assert q.pulse_nm > 0.3
    assert BRAKE in modes, "no push ever broke away"
    assert q.breakaway_nm >= hw.control.quiet.hold_nm + 0.3


def test_release_hands_back_for_good_until_reset(hw: HwConfig) -> None:
    """The STOP ramp's release (runtime/loop.py): the continuous law alone until the next
    reset brings the quiet law back from its start."""
    on = PlaneController(ControlParams.from_config(quiet_cfg(hw)))
    law = on.quiet
    for _ in range(400):
        on.update(1e-5, 0.0, 0.0, 0.0)
    assert law is not None and law.mode == HOLD
    on.release_quiet()
    assert on.quiet is None and law.mode == OFF
    # It never takes over again, however long the robot stays stuck at rest.
    for _ in range(1000):
        on.update(1e-5, 0.0, 0.0, 0.0)
    assert on.quiet is None and law.mode == OFF
    on.reset()
    assert on.quiet is law and law.mode == OFF
    for _ in range(400):
        on.update(1e-5, 0.0, 0.0, 0.0)
    assert law.mode == HOLD
