"""Planar ballbot model (paper §II, docs/DESIGN.md §1). Pure functions, plain floats.

Coordinates per vertical plane: q = [θ, φ], φ the body angle from vertical, θ the ball
angle *relative to the body* (what the drive encoders measure). Ball position on the
floor x = r (θ + φ). The two planes (x–z by pitch, y–z by roll) are decoupled and
identical (paper assumption ii/iii).

Everything here is a function of explicit arguments — no clock, no I/O — so the planner,
the controller's gain design and the plant simulator share one set of equations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class ModelParams:
    """Table I of the paper (SI units)."""

    m_body_kg: float = 51.663
    m_ball_kg: float = 2.437
    r_ball_m: float = 0.1058
    l_com_m: float = 0.69
    i_body_kgm2: float = 37.1873
    i_ball_kgm2: float = 0.0174
    d_coulomb_nm: float = 4.39
    d_viscous_nms: float = 0.1772
    g_mps2: float = 9.81
    # Not in Table I: the body's moment of inertia about its own long (yaw) axis, for the
    # 3-D plant and the heading control (docs/DESIGN.md §8). An estimate: a 51.7 kg body
    # of ~0.4 m diameter with its mass spread out to the shell, ½ m r² ≈ 1 … 2 kg·m².
    i_body_yaw_kgm2: float = 2.0

    # Derived inertia groups (Eq. 2, text below Eq. 5).
    @property
    def alpha(self) -> float:
        """α = I_ball + (m_ball + m_body) r²."""
        return self.i_ball_kgm2 + (self.m_ball_kg + self.m_body_kg) * self.r_ball_m**2

    @property
    def beta(self) -> float:
        """β = m_body r ℓ."""
        return self.m_body_kg * self.r_ball_m * self.l_com_m

    @property
    def gamma(self) -> float:
        """γ = I_body + m_body ℓ²."""
        return self.i_body_kgm2 + self.m_body_kg * self.l_com_m**2

    def scaled(self, mass: float = 1.0, inertia: float = 1.0, friction: float = 1.0) -> ModelParams:
        """A mismatched copy (plant ≠ controller model), for robustness tests."""
        return ModelParams(
            m_body_kg=self.m_body_kg * mass,
            m_ball_kg=self.m_ball_kg * mass,
            r_ball_m=self.r_ball_m,
            l_com_m=self.l_com_m,
            i_body_kgm2=self.i_body_kgm2 * inertia,
            i_ball_kgm2=self.i_ball_kgm2 * inertia,
            d_coulomb_nm=self.d_coulomb_nm * friction,
            d_viscous_nms=self.d_viscous_nms * friction,
            g_mps2=self.g_mps2,
            i_body_yaw_kgm2=self.i_body_yaw_kgm2 * inertia,
        )

    def frictionless(self) -> ModelParams:
        """A copy with both friction terms (D_c, D_v) zero."""
        return self.scaled(friction=0.0)

    def planar_dict(self) -> dict[str, float]:
        """The fields Eq. 1 (the planar model, hence a plan) depends on → value."""
        return {name: getattr(self, name) for name in PLANAR_FIELDS}

    def as_dict(self) -> dict[str, float]:
        """Field name → value (SI units, as the names say)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


#: What the planar model of Eq. 1 (and so a plan, docs/DESIGN.md §6.1) depends on: Table I.
#: The yaw inertia is for the 3-D plant and the heading control only.
PLANAR_FIELDS = (
    "m_body_kg",
    "m_ball_kg",
    "r_ball_m",
    "l_com_m",
    "i_body_kgm2",
    "i_ball_kgm2",
    "d_coulomb_nm",
    "d_viscous_nms",
    "g_mps2",
)


# --- Eq. 2–5: the terms of M q̈ + C + G + D = [τ, 0]ᵀ -------------------------------


def mass_matrix(p: ModelParams, phi: float) -> np.ndarray:
    """M(q), Eq. 2. Symmetric positive definite for every φ."""
    a, b, g = p.alpha, p.beta, p.gamma
    c = math.cos(phi)
    return np.array([[a, a + b * c], [a + b * c, a + g + 2.0 * b * c]])


def coriolis(p: ModelParams, phi: float, dphi: float) -> np.ndarray:
    """C(q, q̇), Eq. 3."""
    v = -p.beta * math.sin(phi) * dphi * dphi
    return np.array([v, v])


def gravity(p: ModelParams, phi: float) -> np.ndarray:
    """G(q), Eq. 4. β g / r = m_body g ℓ."""
    return np.array([0.0, -(p.beta * p.g_mps2 / p.r_ball_m) * math.sin(phi)])


def friction(p: ModelParams, dtheta: float) -> np.ndarray:
    """D(q̇), Eq. 5: Coulomb + viscous friction on the ball–body joint."""
    return np.array([p.d_coulomb_nm * _sgn(dtheta) + p.d_viscous_nms * dtheta, 0.0])


def _sgn(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def accelerations(
    p: ModelParams, phi: float, dtheta: float, dphi: float, tau: float, friction_nm: float
) -> tuple[float, float]:
    """Solve Eq. 1 for (θ̈, φ̈) given the ball–body torque τ and the friction torque.

    ``friction_nm`` is the first row of D (Eq. 5) as the caller models it (the simulator
    smooths/sticks the Coulomb part, the energy tests pass 0). Plain floats, closed-form
    2×2 solve: this is the simulator's inner loop.
    """
    a, b, g = p.alpha, p.beta, p.gamma
    s, c = math.sin(phi), math.cos(phi)
    m11, m12, m22 = a, a + b * c, a + g + 2.0 * b * c
    cor = -b * s * dphi * dphi
    # Right-hand sides: [τ, 0] − C − G − D
    r1 = tau - cor - friction_nm
    r2 = -cor + (b * p.g_mps2 / p.r_ball_m) * s
    det = m11 * m22 - m12 * m12
    ddtheta = (m22 * r1 - m12 * r2) / det
    ddphi = (m11 * r2 - m12 * r1) / det
    return ddtheta, ddphi


def ball_acceleration(p: ModelParams, phi: float, dphi: float, ddphi: float) -> float:
    """θ̈ from the dynamic constraint, Eq. 8/11 (second row of Eq. 1 solved for θ̈)."""
    a, b, g = p.alpha, p.beta, p.gamma
    s, c = math.sin(phi), math.cos(phi)
    num = b * (p.g_mps2 / p.r_ball_m) * s + b * s * dphi * dphi - (a + g + 2.0 * b * c) * ddphi
    return num / (a + b * c)


def ball_acceleration_array(
    p: ModelParams, phi: np.ndarray, dphi: np.ndarray, ddphi: np.ndarray
) -> np.ndarray:
    """Vectorised Eq. 8 for the planner's fixed-grid quadrature."""
    a, b, g = p.alpha, p.beta, p.gamma
    s, c = np.sin(phi), np.cos(phi)
    num = b * (p.g_mps2 / p.r_ball_m) * s + b * s * dphi * dphi - (a + g + 2.0 * b * c) * ddphi
    return num / (a + b * c)


def feedforward_torque(
    p: ModelParams,
    phi: np.ndarray | float,
    dphi: np.ndarray | float,
    ddphi: np.ndarray | float,
    ddtheta: np.ndarray | float,
    dtheta: np.ndarray | float,
    *,
    with_friction: bool = True,
) -> np.ndarray | float:
    """τ along a plan, first row of Eq. 1 (Eq. 14):

    τ = α θ̈ + (α + β cos φ) φ̈ − β sin φ φ̇² + D_c sgn(θ̇) + D_v θ̇
    """
    a, b = p.alpha, p.beta
    tau = a * ddtheta + (a + b * np.cos(phi)) * ddphi - b * np.sin(phi) * dphi * dphi
    if with_friction:
        tau = tau + p.d_coulomb_nm * np.sign(dtheta) + p.d_viscous_nms * dtheta
    return tau


def energy(p: ModelParams, phi: float, dtheta: float, dphi: float) -> float:
    """Total mechanical energy ½ q̇ᵀ M q̇ + m_body g ℓ cos φ (conserved when τ = D = 0)."""
    a, b, g = p.alpha, p.beta, p.gamma
    c = math.cos(phi)
    kinetic = 0.5 * (
        a * dtheta * dtheta
        + 2.0 * (a + b * c) * dtheta * dphi
        + (a + g + 2.0 * b * c) * dphi * dphi
    )
    return kinetic + (b * p.g_mps2 / p.r_ball_m) * c


def linearize(p: ModelParams, *, with_viscous: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time linearisation about upright rest, for gain design.

    State x = [θ, φ, θ̇, φ̇], input u = τ. ẋ = A x + B u. Coulomb friction is left out
    (it is not differentiable at rest); viscous friction is kept unless told otherwise.
    """
    a, b, g = p.alpha, p.beta, p.gamma
    m = np.array([[a, a + b], [a + b, a + g + 2.0 * b]])
    minv = np.linalg.inv(m)
    k_grav = b * p.g_mps2 / p.r_ball_m  # ∂(−G₂)/∂φ at φ = 0
    dv = p.d_viscous_nms if with_viscous else 0.0
    # M q̈ = [τ − D_v θ̇, k_grav φ]
    stiffness = np.array([[0.0, 0.0], [0.0, k_grav]])  # acts on [θ, φ]
    damping = np.array([[-dv, 0.0], [0.0, 0.0]])  # acts on [θ̇, φ̇]
    A = np.zeros((4, 4))
    A[0:2, 2:4] = np.eye(2)
    A[2:4, 0:2] = minv @ stiffness
    A[2:4, 2:4] = minv @ damping
    B = np.zeros((4, 1))
    B[2:4, 0] = minv @ np.array([1.0, 0.0])
    return A, B


def unstable_pole(p: ModelParams) -> float:
    """The positive real eigenvalue of the unactuated upright robot [1/s] (falls as e^{λt})."""
    A, _ = linearize(p, with_viscous=False)
    return float(max(np.linalg.eigvals(A).real))


def ball_position(p: ModelParams, theta: float, phi: float) -> float:
    """Floor position of the ball centre, x = r (θ + φ) [m]."""
    return p.r_ball_m * (theta + phi)
