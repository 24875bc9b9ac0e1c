"""The MuJoCo plant (docs/DESIGN.md §8.1–8.3): it reduces to the planar model without yaw,
its frames and signs are those of §8, and its contact/friction settings hold what they
promise (no drive-friction creep, no sinking, energy kept without friction)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.sim.backend import make_plant
from ballbot_rt.sim.mujoco_plant import MujocoPlant, mjcf
from ballbot_rt.sim.plant import ImuSample, Plant, PlantSpec

from .harness import with_sim

mujoco = pytest.importorskip("mujoco")

ENCODER_COUNT_RAD = 2.0 * math.pi / 16384


@pytest.fixture
def hw(hw: HwConfig) -> HwConfig:
    """The committed config at one MuJoCo step per period (2 ms): the step counts below are
    in those steps (the committed 4 steps serve the command delay's grid, §4.7)."""
    return with_sim(hw, mujoco_substeps=1)


def _mj(hw: HwConfig, **sim) -> MujocoPlant:
    plant = make_plant(with_sim(hw, plant="mujoco", **sim))
    assert isinstance(plant, MujocoPlant)
    return plant


def _run_pulses(planar: Plant, mj: MujocoPlant, pulses, cycles: int, period_s: float):
    """Drive both plants with the same per-cycle currents; yield after each cycle."""
    n_pl = round(period_s / planar.substep_s)
    n_mj = round(period_s / mj.substep_s)
    for k in range(cycles):
        t = k * period_s
        cur = pulses(t)
        for axis in (0, 1):
            planar.set_current(axis, cur[axis])
            mj.set_current(axis, cur[axis])
        planar.advance(n_pl)
        mj.advance(n_mj)
        yield k


@pytest.mark.parametrize("friction", [False, True])
@pytest.mark.parametrize("axis", [0, 1])
def test_open_loop_pulses_match_the_planar_plant(hw: HwConfig, axis: int, friction: bool) -> None:
    """Short current pulses on one drive, the body starting tilted in that plane: the 3-D
    plant follows the planar one to µm (its position r(θ + φ) counts from the start)."""
    tilt = [0.5, 0.0] if axis == 0 else [0.0, -0.3]
    cfg = with_sim(hw, friction=friction, initial_tilt_deg=tilt)
    planar = Plant.from_config(cfg)
    mj = _mj(cfg)
    x0 = planar.world_position_m()

    def pulses(t: float) -> tuple[float, float]:
        i = 8.0 if 0.1 <= t < 0.2 else (-6.0 if 0.3 <= t < 0.35 else 0.0)
        return (i, 0.0) if axis == 0 else (0.0, i)

    a, b = ImuSample(), ImuSample()
    worst = dict.fromkeys(("pos", "tilt", "rate", "enc"), 0.0)
    for _ in _run_pulses(planar, mj, pulses, 200, hw.control.period_s):
        planar.imu_truth(a)
        mj.imu_truth(b)
        p, q = planar.world_position_m(), mj.world_position_m()
        worst["pos"] = max(worst["pos"], abs(p[0] - x0[0] - q[0]), abs(p[1] - x0[1] - q[1]))
        worst["tilt"] = max(
            worst["tilt"], abs(a.pitch_rad - b.pitch_rad), abs(a.roll_rad - b.roll_rad)
        )
        worst["rate"] = max(
            worst["rate"],
            abs(a.pitch_rate_radps - b.pitch_rate_radps),
            abs(a.roll_rate_radps - b.roll_rate_radps),
        )
        worst["enc"] = max(
            worst["enc"],
            *(abs(planar.encoder_angle_rad(i) - mj.encoder_angle_rad(i)) for i in (0, 1)),
        )
    # the motion is real: 8 A for 0.1 s moves the ball by centimetres
    assert max(abs(v) for v in mj.world_position_m()) > 0.01
    # Without friction ~1.5 µm, 1e-6 rad; with it the stick–slip instants differ by up to
    # a MuJoCo step (2 ms vs the planar plant's located crossings): ~20 µm, 1.3e-5 rad.
    tol = 4e-5 if friction else 4e-6
    assert worst["pos"] < tol, worst  # m
    assert worst["tilt"] < tol, worst  # rad
    assert worst["rate"] < 1e-3 if friction else 2e-4, worst  # rad/s
    assert worst["enc"] < ENCODER_COUNT_RAD, worst  # rad (< 1 encoder count)
    assert abs(mj.yaw_rad()) < 1e-4


def test_a_body_torque_matches_the_planar_push(hw: HwConfig) -> None:
    cfg = with_sim(hw, friction=True)
    planar, mj = Plant.from_config(cfg), _mj(cfg)
    for axis in (0, 1):
        planar.set_body_torque(axis, 30.0)
        mj.set_body_torque(axis, 30.0)
    planar.advance(200)  # 0.1 s
    mj.advance(50)
    for axis in (0, 1):
        planar.set_body_torque(axis, 0.0)
        mj.set_body_torque(axis, 0.0)
    planar.advance(200)
    mj.advance(50)
    a, b = ImuSample(), ImuSample()
    planar.imu_truth(a)
    mj.imu_truth(b)
    assert a.pitch_rad > 0.004 and a.roll_rad > 0.004  # +τ leans towards +x, +y (§7.3)
    assert b.pitch_rad == pytest.approx(a.pitch_rad, abs=2e-5)
    assert b.roll_rad == pytest.approx(a.roll_rad, abs=2e-5)


def _zero_g(hw: HwConfig) -> PlantSpec:
    spec = dataclasses.replace(PlantSpec.from_config(hw), substep_s=hw.control.period_s)
    return dataclasses.replace(spec, model=dataclasses.replace(spec.model, g_mps2=0.0))


@pytest.mark.parametrize("fraction", [0.5, 0.98, 0.999])
def test_a_torque_below_coulomb_does_not_move_the_joint_in_10_s(hw: HwConfig, fraction: float):
    """MuJoCo's frictionloss is soft and creeps under a torque below D_c (~2.5e-4 rad/s by
    default, ~1e-5 rad/s at the stiffest impedance); the noslip pass (§8.3) makes the stick
    exact, as a real gearbox's: not an encoder count in 10 s, far below it (no gravity: the
    upright robot's own instability would amplify any rounding)."""
    spec = _zero_g(hw)
    plant = MujocoPlant(spec)
    amps = fraction * spec.model.d_coulomb_nm / spec.torque_per_amp_nm
    plant.set_current(0, amps)
    plant.set_current(1, -amps)
    plant.advance(round(10.0 / plant.substep_s))
    for axis in (0, 1):
        assert abs(plant.encoder_angle_rad(axis)) < 1e-9 * ENCODER_COUNT_RAD
    assert max(abs(v) for v in plant.world_position_m()) < 1e-12


@pytest.mark.parametrize("fraction", [1.001, 1.01])
def test_the_joint_breaks_away_at_coulomb_and_slides_without_leak(hw: HwConfig, fraction: float):
    """Above D_c the joint slips at once, and the friction is D_c, not less: 1 s of
    (fraction − 1) D_c net torque turns the joint as far as the frictionless one turned by
    that net torque (a leaking soft friction would turn it farther)."""
    spec = dataclasses.replace(_zero_g(hw), current_lag_s=0.0)  # the torque steps at t = 0
    amps = fraction * spec.model.d_coulomb_nm / spec.torque_per_amp_nm
    slip = MujocoPlant(spec)
    slip.set_current(0, amps)
    slip.advance(round(1.0 / slip.substep_s))
    free_spec = dataclasses.replace(spec, model=dataclasses.replace(spec.model, d_coulomb_nm=0.0))
    free = MujocoPlant(free_spec)
    free.set_current(0, (fraction - 1.0) * spec.model.d_coulomb_nm / spec.torque_per_amp_nm)
    free.advance(round(1.0 / free.substep_s))
    assert slip.encoder_angle_rad(0) > 10.0 * ENCODER_COUNT_RAD
    assert slip.encoder_angle_rad(0) == pytest.approx(free.encoder_angle_rad(0), rel=1e-3)
    assert abs(slip.encoder_angle_rad(1)) < 1e-9


def test_the_model_has_the_noslip_pass(hw: HwConfig) -> None:
    """The exact stick comes from MuJoCo's noslip post-solver on the frictionloss rows."""
    assert _mj(hw).model.opt.noslip_iterations >= 1


def test_the_ball_does_not_sink_into_the_floor(hw: HwConfig) -> None:
    plant = _mj(hw, initial_tilt_deg=[1.0, 0.5])
    worst = 0.0
    for _ in range(250):  # 0.5 s, falling and rolling
        plant.set_current(0, 5.0)
        plant.advance(1)
        worst = max(worst, plant.penetration_m())
    assert max(abs(v) for v in plant.world_position_m()) > 0.02
    assert 0.0 < worst < 1e-4  # in contact, but less than 0.1 mm deep


def test_energy_is_kept_without_friction(hw: HwConfig) -> None:
    plant = _mj(hw, friction=False, initial_tilt_deg=[3.0, -2.0])
    plant.advance(50)  # the contact settles (a few µm) in the first steps
    e0 = plant.energy_j()
    worst = 0.0
    while plant.tilt_rad() < math.radians(25.0):
        plant.advance(10)
        worst = max(worst, abs(plant.energy_j() - e0))
    # tens of joules turned from potential into kinetic, kept to a millijoule
    assert worst < 1e-3


def test_same_inputs_give_bit_identical_states(hw: HwConfig) -> None:
    def run() -> np.ndarray:
        plant = _mj(hw, initial_tilt_deg=[0.7, -0.4])
        for k in range(300):
            plant.set_current(0, 3.0 * math.sin(0.05 * k))
            plant.set_current(1, -2.0 * math.cos(0.03 * k))
            plant.set_body_torque(2, 1.0 if k < 100 else 0.0)
            plant.advance(1)
        return np.concatenate([plant.data.qpos, plant.data.qvel, [plant.encoder_angle_rad(0)]])

    a, b = run(), run()
    assert a.tobytes() == b.tobytes()


def test_attitude_and_gyro_rates_agree_with_mujoco_itself(hw: HwConfig) -> None:
    """The plant's own ZYX attitude and body rates vs MuJoCo's body frame and velocity."""
    plant = _mj(hw, initial_tilt_deg=[2.0, -1.5])
    plant.set_body_torque(2, 5.0)  # and a spin: yaw, gyro z
    plant.set_current(0, -4.0)
    plant.advance(150)
    m, d = plant.model, plant.data
    mujoco.mj_forward(m, d)
    body = m.body("body").id
    res = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, res, 1)
    assert plant.body_rates_radps() == pytest.approx(tuple(res[:3]), abs=1e-12)
    rot = d.xmat[body].reshape(3, 3)
    yaw, pitch, roll = plant.attitude_rad()
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(-roll), math.sin(-roll)  # roll_rh = −φ_y (§7.3)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    assert np.allclose(rz @ ry @ rx, rot, atol=1e-12)
    assert abs(yaw) > 0.01 and abs(pitch) > 0.01 and abs(roll) > 0.01
    s = ImuSample()
    plant.imu_truth(s)
    wx, wy, wz = res[:3]
    assert (s.pitch_rate_radps, s.roll_rate_radps, s.yaw_rate_radps) == pytest.approx((wy, -wx, wz))


def test_45_degree_yaw_rotates_the_encoders(hw: HwConfig) -> None:
    """§8.2: a pure world-x roll of the ball under a body yawed by ψ = 45° reads
    θ₀ = θ cos ψ, θ₁ = −θ sin ψ on the body-axis encoders (θ = x / r)."""
    psi = math.radians(45.0)
    spec = _zero_g(with_sim(hw, friction=False))
    plant = MujocoPlant(spec, initial_yaw_rad=psi)
    assert plant.yaw_rad() == pytest.approx(psi, abs=1e-12)
    r = spec.model.r_ball_m
    v = 0.2  # m/s along world x, the body translating with the ball
    qv = plant.data.qvel
    qv[0] = v  # ball centre, world frame
    qv[4] = v / r  # ball spin about its y axis = world y (the ball starts unrotated)
    # the body does not rotate in the world: relative to the ball it turns at −ω_ball
    w = plant.body_quat()
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, np.array(w))
    qv[6:9] = -rot.reshape(3, 3).T @ np.array([0.0, v / r, 0.0])
    plant.advance(500)  # 1 s
    x, y = plant.world_position_m()
    assert x == pytest.approx(v * 1.0, rel=1e-3) and abs(y) < 1e-6
    theta = x / r
    assert plant.encoder_angle_rad(0) == pytest.approx(theta * math.cos(psi), rel=1e-6)
    assert plant.encoder_angle_rad(1) == pytest.approx(-theta * math.sin(psi), rel=1e-6)
    assert abs(plant.encoder_angle_rad(2)) < 1e-9  # no relative yaw
    assert plant.yaw_rad() == pytest.approx(psi, abs=1e-9)
    assert plant.tilt_rad() < 1e-9
    # odometry (helper for §8): body-axis displacement rotated by ψ is the world motion
    bx, by = r * plant.encoder_angle_rad(0), r * plant.encoder_angle_rad(1)
    wx_, wy_ = math.cos(psi) * bx - math.sin(psi) * by, math.sin(psi) * bx + math.cos(psi) * by
    assert (wx_, wy_) == pytest.approx((x, y), abs=1e-6)


def test_yaw_drive_and_yaw_torque(hw: HwConfig) -> None:
    """Axis 2: current turns the body about its z against the ball (encoder 2 = body vs
    ball); a yaw body torque spins the body in the world."""
    plant = _mj(hw)
    plant.set_current(2, 2.0)
    plant.advance(250)
    assert plant.encoder_angle_rad(2) > 0.01 and plant.encoder_rate_radps(2) > 0.0
    assert plant.yaw_rad() > 0.0
    spun = _mj(hw)
    spun.set_body_torque(2, 20.0)
    spun.advance(250)
    s = ImuSample()
    spun.imu_truth(s)
    assert spun.yaw_rad() > 0.1 and s.yaw_rate_radps > 0.1
    assert spun.tilt_rad() < 1e-6  # a pure yaw torque does not tip the robot


def test_current_is_clamped_and_nan_is_zero(hw: HwConfig) -> None:
    plant = _mj(hw)
    plant.set_current(0, 1e9)
    plant.set_current(1, -1e9)
    plant.set_current(2, float("nan"))
    assert plant.current_target_a == [hw.limits.max_current_a, -hw.limits.max_current_a, 0.0]


def test_falls_past_the_fall_tilt_and_lies_still(hw: HwConfig) -> None:
    plant = _mj(hw, initial_tilt_deg=[5.0, 0.0], fall_tilt_deg=20.0)
    plant.advance(2000)
    assert plant.fallen and plant.fall_time_s is not None
    assert math.degrees(plant.tilt_rad()) == pytest.approx(20.0, abs=1.0)
    at = plant.data.qpos.copy()
    plant.advance(10)
    assert plant.data.qpos.tobytes() == at.tobytes()
    assert plant.t_s == pytest.approx(2010 * plant.substep_s)


def test_mass_and_inertia_scales_reach_the_model(hw: HwConfig) -> None:
    plant = _mj(hw, mass_scale=1.2, inertia_scale=0.8)
    m = plant.model
    p = hw.model
    assert m.body_mass[m.body("body").id] == pytest.approx(1.2 * p.m_body_kg)
    assert m.body_mass[m.body("ball").id] == pytest.approx(1.2 * p.m_ball_kg)
    inertia = m.body_inertia[m.body("body").id]
    assert inertia == pytest.approx([0.8 * p.i_body_kgm2] * 2 + [0.8 * p.i_body_yaw_kgm2])
    no_friction = _mj(hw, friction=False)
    assert no_friction.model.dof_frictionloss.max() == 0.0
    assert no_friction.model.dof_damping.max() == 0.0


def test_the_mjcf_has_the_configured_contact(hw: HwConfig) -> None:
    cfg = with_sim(hw, floor_friction=[0.8, 0.02, 0.001])
    plant = _mj(cfg)
    floor = plant.model.geom("floor")
    assert list(floor.friction) == pytest.approx([0.8, 0.02, 0.001])
    assert int(floor.condim[0]) == 6  # rolling friction needs condim 6
    assert 'condim="4"' in mjcf(PlantSpec.from_config(hw))  # default: no rolling resistance


def test_planar_is_the_default_and_mujoco_is_imported_only_when_chosen() -> None:
    code = (
        "import sys\n"
        "from ballbot_rt.config import load_config\n"
        "from ballbot_rt.sim.backend import make_plant\n"
        "import ballbot_rt.cli.rt, ballbot_rt.sim.nodes\n"
        "p = make_plant(load_config())\n"
        "assert type(p).__name__ == 'Plant', p\n"
        "assert 'mujoco' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
