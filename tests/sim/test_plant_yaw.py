"""The planar plant with yaw (docs/DESIGN.md §8.4): body yaw, rotating body-frame planes,
the world position, the yaw drive."""

from __future__ import annotations

import math

import pytest

from ballbot_rt.sim.plant import ImuSample, Plant, wrap_angle

from .test_plant import make_plant


def _roll(pl: Plant, dtheta_x: float) -> None:
    """The ball rolling along body x at ``dtheta_x`` (body upright and still)."""
    pl.planes[0].dtheta = dtheta_x


def test_a_constant_yaw_torque_spins_the_body_like_a_free_rigid_body() -> None:
    pl = make_plant(coulomb=False, viscous=False)
    pl.set_body_torque(2, 4.0)  # I_yaw = 2 kg·m²: ψ̈ = 2 rad/s²
    pl.advance(1000)  # 0.5 s
    t = pl.t_s
    assert pl.dyaw == pytest.approx(2.0 * t, rel=1e-12)
    assert pl.yaw == pytest.approx(t * t, rel=1e-12)  # ½ ψ̈ t²
    for p in pl.planes:  # nothing else moves: the spin alone does not tilt or roll
        assert (p.phi, p.dphi, p.theta, p.dtheta) == (0.0, 0.0, 0.0, 0.0)


def test_the_yaw_drive_turns_the_body_through_its_current_lag() -> None:
    pl = make_plant(coulomb=False, viscous=False, lag_s=0.0005)
    pl.set_current(2, 2.0)  # 5 N·m at 2.5 N·m/A
    pl.advance(2000)  # 1 s ≫ the lag
    assert pl.yaw_current_a == pytest.approx(2.0, rel=1e-9)
    assert pl.dyaw == pytest.approx(2.5 * (pl.t_s - 0.0005), rel=1e-3)
    pl.set_current(2, 1e9)  # the drive clamps it like the ball drives
    assert pl.yaw_current_target_a == 20.0


def test_a_spinning_body_does_not_drag_the_rolling_ball_around() -> None:
    """The rolling rate is a world-fixed vector: spinning the body over it changes its body
    components (rotated by −Δψ), not the ball's world path, which stays a straight line."""
    calm = make_plant(coulomb=False, viscous=False)
    spun = make_plant(coulomb=False, viscous=False)
    for pl in (calm, spun):
        _roll(pl, 2.0)
    spun.dyaw = 3.0  # rad/s, free spin
    calm.advance(600)
    spun.advance(600)  # 0.3 s: 0.9 rad of turn
    (xc, yc), (xs, ys) = calm.world_position_m(), spun.world_position_m()
    assert xc == pytest.approx(2.0 * 0.1058 * 0.3, rel=0.02)  # ≈ r θ̇ t
    assert math.hypot(xs - xc, ys - yc) < 2e-4  # vs 3 cm if the ball turned with the body
    # …and in body axes the ball now rolls along −0.9 rad: θ̇ rotated, its norm kept
    px, py = spun.planes
    assert math.atan2(py.dtheta, px.dtheta) == pytest.approx(-0.9, abs=1e-3)
    assert math.hypot(px.dtheta, py.dtheta) == pytest.approx(
        math.hypot(*(p.dtheta for p in calm.planes)), rel=1e-9
    )


def test_world_position_turns_body_motion_by_the_yaw() -> None:
    """At ψ = 90° a roll along body x is a move along world +y (encoders still say x)."""
    pl = make_plant(coulomb=False, viscous=False)
    pl.yaw = math.pi / 2
    _roll(pl, 1.0)
    pl.advance(200)
    x, y = pl.world_position_m()
    assert pl.encoder_angle_rad(0) > 0.0 and pl.encoder_angle_rad(1) == 0.0
    assert abs(x) < 1e-6 and y == pytest.approx(0.1058 * pl.encoder_angle_rad(0), rel=1e-3)


def test_imu_truth_reports_the_wrapped_yaw_and_its_rate() -> None:
    pl = make_plant()
    pl.yaw, pl.dyaw = 3.5, -0.25
    s = ImuSample()
    pl.imu_truth(s)
    assert s.yaw_rad == pytest.approx(3.5 - 2 * math.pi) and s.yaw_rate_radps == -0.25
    assert pl.yaw_rad() == 3.5  # unwrapped: it counts turns
    assert wrap_angle(math.pi) == -math.pi and wrap_angle(-math.pi) == -math.pi


def test_without_yaw_the_world_position_is_r_theta_plus_phi_exactly() -> None:
    """ψ ≡ 0: every number is the planar model's (no rotation, no correction term)."""
    pl = make_plant(tilt_rad=(0.01, -0.02))
    pl.set_current(0, 3.0)
    pl.set_current(1, -2.0)
    pl.advance(500)
    r = pl.spec.model.r_ball_m
    px, py = pl.planes
    assert pl.world_position_m() == (r * (px.theta + px.phi), r * (py.theta + py.phi))
    assert pl.yaw == 0.0 and pl.dyaw == 0.0
