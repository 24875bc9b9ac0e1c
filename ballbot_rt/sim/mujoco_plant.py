"""The 3-D plant: one rigid body on a ball, in MuJoCo (docs/DESIGN.md §8.1–8.3).

The MJCF model is generated from the config (:func:`mjcf`): a floor plane, the ball on a
free joint, the body on a ball joint at the ball's centre, the drive torques between them
as generalised forces on that joint's dofs. Frames, joints and signs are those of
docs/DESIGN.md §8.2; the node layer reads it through :class:`~.backend.PlantBackend`
exactly as it reads the planar :class:`~.plant.Plant`, to which it reduces without yaw.

``mujoco`` is imported when a :class:`MujocoPlant` is built, never at module import, so a
planar run does not pay for it (and ``runtime`` never sees it: the import-linter layers).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..config import HwConfig
from ..errors import ConfigError
from .plant import ImuSample, PlantSpec

__all__ = ["ContactSpec", "MujocoPlant", "mjcf"]

# qvel layout of the generated model (the free joint first, then the ball joint):
# 0–2 ball linear velocity (world), 3–5 ball angular velocity (ball frame),
# 6–8 body angular velocity relative to the ball, in body axes (§8.2).
_DOF_JOINT = 6
# Drive-friction constraint (the ball joint's frictionloss, §8.3). The main solver's
# frictionloss row is soft (regulariser R = (1 − d)/d · A): even at d_max = 0.9999, MuJoCo's
# stiffest impedance, and a time constant of two sub-steps (its stability limit) a constant
# torque below D_c creeps at ~1e-5 rad/s. The noslip post-solver (mj_solNoSlip) re-solves the
# dry-friction rows (dof frictionloss, then the contact's friction) without the regulariser,
# clamped to ±D_c: the stick is exact (the joint's velocity → 0 to rounding, no encoder count
# in 10 s at 0.999 D_c) and the joint breaks away at D_c. One pass suffices (1, 2, 5 and 10
# passes hold the same stick, measured); it costs ~30 % of a step.
_FRICTION_SOLIMP = (0.9999, 0.9999, 0.001, 0.5, 2.0)
_NOSLIP_ITERATIONS = 1
# RK4, one step per control period by default (sim.mujoco_substeps): it matches the planar
# RK4 (4 sub-steps of 0.5 ms) to µm at 1/3 of the cost of 4 semi-implicit Euler steps,
# which are first order and drift ~0.1 mm per 0.2 s from it (docs/DESIGN.md §8.3).
_INTEGRATOR = "RK4"


@dataclass(frozen=True, slots=True)
class ContactSpec:
    """Ball–floor contact of the MuJoCo model (``sim.floor_friction``, ``contact_*``)."""

    floor_friction: tuple[float, float, float] = (1.0, 0.01, 0.0)  # sliding, torsion m, roll m
    solref: tuple[float, float] = (0.001, 1.0)  # time constant [s], damping ratio
    solimp: tuple[float, float, float] = (0.99, 0.999, 0.0001)  # d_min, d_max, width [m]

    @classmethod
    def from_config(cls, cfg: HwConfig) -> ContactSpec:
        """From ``sim:`` (the loader checked lengths and ranges)."""
        s = cfg.sim
        ff, sr, si = s.floor_friction, s.contact_solref, s.contact_solimp
        return cls((ff[0], ff[1], ff[2]), (sr[0], sr[1]), (si[0], si[1], si[2]))


def _fmt(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)


def mjcf(spec: PlantSpec, contact: ContactSpec = ContactSpec()) -> str:
    """The MJCF text of the robot (docs/DESIGN.md §8.2: bodies, joints, contact)."""
    p = spec.model
    h = spec.substep_s
    slide, torsion, roll = contact.floor_friction
    condim = 6 if roll > 0.0 else (4 if torsion > 0.0 else 3)
    i_b = p.i_ball_kgm2
    contact_attrs = (
        f'condim="{condim}" friction="{_fmt(slide, torsion, roll)}" '
        f'solref="{_fmt(*contact.solref)}" solimp="{_fmt(*contact.solimp)}"'
    )
    return f"""<mujoco model="ballbot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{h!r}" gravity="0 0 {-p.g_mps2!r}" integrator="{_INTEGRATOR}"
          cone="elliptic" noslip_iterations="{_NOSLIP_ITERATIONS}"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" {contact_attrs}/>
    <body name="ball" pos="0 0 {p.r_ball_m!r}">
      <freejoint name="ball"/>
      <inertial pos="0 0 0" mass="{p.m_ball_kg!r}" diaginertia="{_fmt(i_b, i_b, i_b)}"/>
      <geom name="ball" type="sphere" size="{p.r_ball_m!r}" {contact_attrs}/>
      <body name="body">
        <joint name="drive" type="ball" damping="{p.d_viscous_nms!r}"
               frictionloss="{p.d_coulomb_nm!r}" solreffriction="{_fmt(2.0 * h, 1.0)}"
               solimpfriction="{_fmt(*_FRICTION_SOLIMP)}"/>
        <inertial pos="0 0 {p.l_com_m!r}" mass="{p.m_body_kg!r}"
                  diaginertia="{_fmt(p.i_body_kgm2, p.i_body_kgm2, p.i_body_yaw_kgm2)}"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _quat_zyx(yaw: float, pitch: float, roll_rh: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll_rh) (right-handed angles)."""
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cr, sr = math.cos(0.5 * roll_rh), math.sin(0.5 * roll_rh)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


class MujocoPlant:
    """The 3-D robot (ball on a free joint, body on a ball joint) behind PlantBackend."""

    def __init__(
        self,
        spec: PlantSpec,
        contact: ContactSpec = ContactSpec(),
        initial_tilt_rad: Sequence[float] = (0.0, 0.0),
        initial_yaw_rad: float = 0.0,
    ) -> None:
        if len(initial_tilt_rad) != 2:
            raise ValueError("initial_tilt_rad needs (x, y)")
        try:
            import mujoco
        except ImportError:  # pragma: no cover - mujoco is a main dependency
            raise ConfigError(
                "sim.plant", "", "mujoco is not installed (pip install mujoco)"
            ) from None
        self._mj = mujoco
        self.spec = spec
        self.contact = contact
        self.xml = mjcf(spec, contact)
        self.model: Any = mujoco.MjModel.from_xml_string(self.xml)
        self.data: Any = mujoco.MjData(self.model)
        self._mj_step = mujoco.mj_step
        self.steps = 0
        self.fallen = False
        self.fall_time_s: float | None = None
        self._h = spec.substep_s
        self._kt = spec.torque_per_amp_nm
        self._imax = spec.max_current_a
        lag = spec.current_lag_s
        # Exact first-order lag over a sub-step: end value and the sub-step's mean (the
        # torque is held over the MuJoCo step, so it gets the lagged current's average).
        self._e_full = math.exp(-self._h / lag) if lag > 0.0 else 0.0
        self._avg = (lag / self._h) * (1.0 - self._e_full) if lag > 0.0 else 0.0
        self._cos_fall = math.cos(spec.fall_tilt_rad)
        self._fall = spec.fall_tilt_rad
        self.current_a = [0.0, 0.0, 0.0]  # actual drive currents (after the lag), axes 0–2
        self.current_target_a = [0.0, 0.0, 0.0]  # setpoints, clamped at the drive limit
        self.tau_body_nm = [0.0, 0.0, 0.0]  # external torque on the body, body axes (§8.2)
        self._ball_dofs_loaded = False  # a body torque's share on the ball's dofs is set
        self._enc = [0.0, 0.0, 0.0]  # encoder angles: integrated relative rates [rad]
        self._qpos = self.data.qpos
        self._qvel = self.data.qvel
        self._qfrc = self.data.qfrc_applied
        # Initial attitude: ZYX with the lean signs of §7.3 (roll_rh = −φ_y), ball upright.
        w, x, y, z = _quat_zyx(
            float(initial_yaw_rad), float(initial_tilt_rad[0]), -float(initial_tilt_rad[1])
        )
        self._qpos[7:11] = (w, x, y, z)
        self._jq = (w, x, y, z)  # the joint's quaternion after the last step
        mujoco.mj_forward(self.model, self.data)

    @classmethod
    def from_config(cls, cfg: HwConfig) -> MujocoPlant:
        """A plant per the config: Table I (scaled), contact, ``sim.initial_tilt_deg``."""
        tilt = [math.radians(v) for v in cfg.sim.initial_tilt_deg]
        # sim.initial_yaw_deg is another change's key: read it if this config has it.
        yaw = math.radians(float(getattr(cfg.sim, "initial_yaw_deg", 0.0)))
        spec = dataclasses.replace(
            PlantSpec.from_config(cfg), substep_s=cfg.control.period_s / cfg.sim.mujoco_substeps
        )
        return cls(spec, ContactSpec.from_config(cfg), tilt, yaw)

    # --- inputs ---------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time [s]: sub-steps integrated × h."""
        return self.steps * self._h

    @property
    def substep_s(self) -> float:
        """Integration sub-step h [s] (= MuJoCo's timestep)."""
        return self._h

    def set_current(self, axis: int, current_a: float) -> None:
        """Drive current setpoint [A] of axis 0, 1 (x, y drives) or 2 (yaw drive), clamped."""
        imax = self._imax
        if current_a != current_a:  # NaN: a drive never applies it
            current_a = 0.0
        self.current_target_a[axis] = (
            imax if current_a > imax else (-imax if current_a < -imax else current_a)
        )

    def set_body_torque(self, axis: int, tau_nm: float) -> None:
        """External torque on the body about a body axis [N·m] (push; axis 2: yaw), held."""
        self.tau_body_nm[axis] = tau_nm

    # --- integration ----------------------------------------------------------------

    def advance(self, n_substeps: int) -> None:
        """Integrate ``n_substeps`` sub-steps of h [s] each."""
        step = self.step
        for _ in range(n_substeps):
            step()

    def step(self) -> None:
        """One MuJoCo step of h (a fallen robot lies still; time runs)."""
        self.steps += 1
        if self.fallen:
            return
        cur = self.current_a
        tgt = self.current_target_a
        kt = self._kt
        e, avg = self._e_full, self._avg
        # Mean current over the sub-step (exact for the first-order lag), then its end value.
        i0 = tgt[0] + (cur[0] - tgt[0]) * avg
        i1 = tgt[1] + (cur[1] - tgt[1]) * avg
        i2 = tgt[2] + (cur[2] - tgt[2]) * avg
        cur[0] = tgt[0] + (cur[0] - tgt[0]) * e
        cur[1] = tgt[1] + (cur[1] - tgt[1]) * e
        cur[2] = tgt[2] + (cur[2] - tgt[2]) * e
        qf = self._qfrc
        tb = self.tau_body_nm
        # Joint dofs are the body's rotation relative to the ball in body axes: a force f
        # on them is +f on the body, −f on the ball (§8.2). Drive 0 turns the ball about
        # body +y, drive 1 about body −x (the lean directions of §7.3); drive 2 the body
        # about its +z. Body torques (pushes) in body axes: (−τ1, τ0, τ2) on the body.
        fx = kt * i1 - tb[1]
        fy = -kt * i0 + tb[0]
        fz = kt * i2 + tb[2]
        qf[6] = fx
        qf[7] = fy
        qf[8] = fz
        if tb[0] != 0.0 or tb[1] != 0.0 or tb[2] != 0.0:
            self._body_torque_on_ball_dofs(-tb[1], tb[0], tb[2])
            self._ball_dofs_loaded = True
        elif self._ball_dofs_loaded:
            qf[3] = qf[4] = qf[5] = 0.0
            self._ball_dofs_loaded = False
        self._mj_step(self.model, self.data)
        enc = self._enc
        # Encoders: the ball relative to the body about body +y, −x; body vs ball about z.
        # The joint's rotation over the step, Δq = q_oldᶜ ⊗ q_new, as a rotation vector in
        # body axes: exact for a rotation about a fixed axis (the planar case), second
        # order in the step otherwise.
        # One tolist() instead of numpy scalars: float arithmetic on np.float64 is slow.
        _, _, _, bw, bx, by, bz, jw, jx, jy, jz = self._qpos.tolist()
        ow, ox, oy, oz = self._jq
        dw = ow * jw + ox * jx + oy * jy + oz * jz
        dx = ow * jx - ox * jw - oy * jz + oz * jy
        dy = ow * jy + ox * jz - oy * jw - oz * jx
        dz = ow * jz - ox * jy + oy * jx - oz * jw
        if dw < 0.0:  # the short way round
            dw, dx, dy, dz = -dw, -dx, -dy, -dz
        s = math.sqrt(dx * dx + dy * dy + dz * dz)
        k = 2.0 * math.atan2(s, dw) / s if s > 1e-300 else 2.0
        enc[0] -= k * dy
        enc[1] += k * dx
        enc[2] += k * dz
        self._jq = (jw, jx, jy, jz)
        # The body's world quaternion = ball ⊗ joint; only its x, y parts for R[2][2].
        x = bw * jx + bx * jw + by * jz - bz * jy
        y = bw * jy - bx * jz + by * jw + bz * jx
        if 1.0 - 2.0 * (x * x + y * y) < self._cos_fall and self.tilt_rad() >= self._fall:
            self._fall_over()

    def _body_torque_on_ball_dofs(self, tx: float, ty: float, tz: float) -> None:
        """Generalised force of a body torque (body axes) on the ball's angular dofs.

        ω_body = R_jᵀ ω_ball + ω_joint (body axes), so the torque's generalised force is
        τ on the joint dofs (written by the caller) and R_j τ on the ball's (ball axes).
        """
        w, x, y, z = self._qpos[7:11].tolist()
        qf = self._qfrc
        qf[3] = (1 - 2 * (y * y + z * z)) * tx + 2 * (x * y - w * z) * ty + 2 * (x * z + w * y) * tz
        qf[4] = 2 * (x * y + w * z) * tx + (1 - 2 * (x * x + z * z)) * ty + 2 * (y * z - w * x) * tz
        qf[5] = 2 * (x * z - w * y) * tx + 2 * (y * z + w * x) * ty + (1 - 2 * (x * x + y * y)) * tz

    def _fall_over(self) -> None:
        self.fallen = True
        self.fall_time_s = self.t_s
        self._qvel[:] = 0.0
        self.current_a[:] = [0.0, 0.0, 0.0]

    # --- observation ----------------------------------------------------------------

    def body_quat(self) -> tuple[float, float, float, float]:
        """The body's attitude in the world, quaternion (w, x, y, z) = ball ⊗ joint."""
        _, _, _, bw, bx, by, bz, jw, jx, jy, jz = self._qpos.tolist()
        return (
            bw * jw - bx * jx - by * jy - bz * jz,
            bw * jx + bx * jw + by * jz - bz * jy,
            bw * jy - bx * jz + by * jw + bz * jx,
            bw * jz + bx * jy - by * jx + bz * jw,
        )

    def attitude_rad(self) -> tuple[float, float, float]:
        """(yaw ψ, pitch = φ_x, roll = φ_y) of the body: ZYX, lean signs of §7.3 [rad]."""
        w, x, y, z = self.body_quat()
        r20 = 2.0 * (x * z - w * y)
        r21 = 2.0 * (y * z + w * x)
        r22 = 1.0 - 2.0 * (x * x + y * y)
        r10 = 2.0 * (x * y + w * z)
        r00 = 1.0 - 2.0 * (y * y + z * z)
        pitch = math.asin(-r20 if -1.0 <= -r20 <= 1.0 else math.copysign(1.0, -r20))
        return math.atan2(r10, r00), pitch, -math.atan2(r21, r22)

    def yaw_rad(self) -> float:
        """Body yaw ψ [rad], ZYX (docs/DESIGN.md §8), in (−π, π]."""
        return self.attitude_rad()[0]

    def body_rates_radps(self) -> tuple[float, float, float]:
        """Body angular velocity in body axes (ω_x, ω_y, ω_z) [rad/s] (the gyro's truth)."""
        w, x, y, z = self._qpos[7:11].tolist()
        v = self._qvel.tolist()
        ax, ay, az = v[3], v[4], v[5]  # ball angular velocity, ball axes
        # R_jᵀ ω_ball + ω_joint
        return (
            (1 - 2 * (y * y + z * z)) * ax
            + 2 * (x * y + w * z) * ay
            + 2 * (x * z - w * y) * az
            + v[6],
            2 * (x * y - w * z) * ax
            + (1 - 2 * (x * x + z * z)) * ay
            + 2 * (y * z + w * x) * az
            + v[7],
            2 * (x * z + w * y) * ax
            + 2 * (y * z - w * x) * ay
            + (1 - 2 * (x * x + y * y)) * az
            + v[8],
        )

    def tilt_rad(self) -> float:
        """Largest body lean of the two planes, max(|pitch|, |roll|) [rad]."""
        _, pitch, roll = self.attitude_rad()
        return max(abs(pitch), abs(roll))

    def encoder_angle_rad(self, axis: int) -> float:
        """Axes 0, 1: ball angle relative to the body about body +y, −x; 2: body vs ball yaw."""
        return self._enc[axis]

    def encoder_rate_radps(self, axis: int) -> float:
        """Rate of :meth:`encoder_angle_rad` [rad/s]."""
        v = self._qvel
        if axis == 0:
            return -float(v[7])
        if axis == 1:
            return float(v[6])
        return float(v[8])

    def imu_truth(self, out: ImuSample) -> None:
        """ZYX attitude (pitch = φ_x, roll = φ_y) and body gyro rates about +y, −x, +z."""
        yaw, pitch, roll = self.attitude_rad()
        wx, wy, wz = self.body_rates_radps()
        out.pitch_rad = pitch
        out.roll_rad = roll
        out.yaw_rad = yaw
        out.pitch_rate_radps = wy
        out.roll_rate_radps = -wx
        out.yaw_rate_radps = wz

    def world_position_m(self) -> tuple[float, float]:
        """Ball centre on the floor, world frame [m] (= the planar r (θ + φ) without yaw)."""
        q = self._qpos
        return float(q[0]), float(q[1])

    def penetration_m(self) -> float:
        """How far the ball is below resting on the floor [m] (contact softness)."""
        return self.spec.model.r_ball_m - float(self._qpos[2])

    def energy_j(self) -> float:
        """Kinetic + potential energy of the model [J] (MuJoCo's energy terms)."""
        mj = self._mj
        m, d = self.model, self.data
        saved = m.opt.enableflags
        m.opt.enableflags |= mj.mjtEnableBit.mjENBL_ENERGY
        mj.mj_forward(m, d)
        mj.mj_energyPos(m, d)
        mj.mj_energyVel(m, d)
        m.opt.enableflags = saved
        return float(d.energy[0] + d.energy[1])
