"""Parametric body-angle trajectories (paper §IV–V, docs/DESIGN.md §2.1). Pure, vectorised.

Time is local to a segment: ``t`` runs from 0 to the segment duration ``t_f_s`` (the
paper's t0 = 0). With t_m = t_f / 2 the two sech arguments of Eq. 9 are

    u1 = k (2t − t0 − t_m) / (t_m − t0) = k (4t/t_f − 1)
    u2 = k (2t − t_m − t_f) / (t_f − t_m) = k (4t/t_f − 3)

so the first bump peaks at t_f/4 (lean into the move) and the second at 3t_f/4 (lean
back to stop). Both have du/dt = 4k/t_f.

Eq. 12 adds a cubic that makes φ and φ̇ meet the given start and end values exactly:
sech(±k) and sech(±3k) are small but not zero, so the cubic carries the difference
between the wanted boundary values and those of the sech terms. The cubic is written in
Hermite form on s = t/t_f, which makes φ(0) and φ̇(0) come out as the wanted values by
construction, and keeps the coefficients well conditioned for any t_f.

Everything is linear in the amplitudes (a1, a2) and the boundary values, which the exact
optimiser uses for its analytic Jacobian (:func:`basis`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

K_SECH = 9.0  # the paper's width constant k (Eq. 9)


def _sech_parts(t: np.ndarray, t_f_s: float, k: float) -> tuple[np.ndarray, ...]:
    """The two sech bumps with unit amplitude and their first two time derivatives."""
    du_dt = 4.0 * k / t_f_s
    out: list[np.ndarray] = []
    for offset in (1.0, 3.0):
        u = k * (4.0 * t / t_f_s - offset)
        sech = 1.0 / np.cosh(u)
        tanh = np.tanh(u)
        # d/du sech = −sech tanh;  d²/du² sech = sech (tanh² − sech²)
        out += [sech, -sech * tanh * du_dt, sech * (tanh * tanh - sech * sech) * du_dt * du_dt]
    return tuple(out)


def sech_trajectory(
    t: np.ndarray | float, t_f_s: float, a1_rad: float, a2_rad: float, k: float = K_SECH
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 9, static → static: φ, φ̇, φ̈ of the two-sech body angle trajectory."""
    t = np.asarray(t, dtype=float)
    s1, d1, dd1, s2, d2, dd2 = _sech_parts(t, t_f_s, k)
    return a1_rad * s1 + a2_rad * s2, a1_rad * d1 + a2_rad * d2, a1_rad * dd1 + a2_rad * dd2


def _hermite(
    t: np.ndarray, t_f_s: float
) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Cubic Hermite basis (h00, h10·T, h01, h11·T) and its 1st/2nd time derivatives.

    A cubic c(t) = p0 h00 + v0 T h10 + p1 h01 + v1 T h11 has c(0)=p0, ċ(0)=v0,
    c(T)=p1, ċ(T)=v1.
    """
    T = t_f_s
    s = t / T
    s2, s3 = s * s, s * s * s
    h00 = 2 * s3 - 3 * s2 + 1
    h10 = (s3 - 2 * s2 + s) * T
    h01 = -2 * s3 + 3 * s2
    h11 = (s3 - s2) * T
    dh00 = (6 * s2 - 6 * s) / T
    dh10 = 3 * s2 - 4 * s + 1
    dh01 = (-6 * s2 + 6 * s) / T
    dh11 = 3 * s2 - 2 * s
    ddh00 = (12 * s - 6) / (T * T)
    ddh10 = (6 * s - 4) / T
    ddh01 = (-12 * s + 6) / (T * T)
    ddh11 = (6 * s - 2) / T
    return (h00, h10, h01, h11), (dh00, dh10, dh01, dh11), (ddh00, ddh10, ddh01, ddh11)


@dataclass(frozen=True, slots=True)
class Eq12:
    """One plane's body-angle trajectory of one segment, Eq. 12 (sech + cubic).

    ``phi0_rad``/``dphi0_radps`` at t = 0 and ``phif_rad``/``dphif_radps`` at t = t_f are
    met exactly (up to floating-point rounding of one addition).
    """

    t_f_s: float
    a1_rad: float
    a2_rad: float
    phi0_rad: float = 0.0
    dphi0_radps: float = 0.0
    phif_rad: float = 0.0
    dphif_radps: float = 0.0
    k: float = K_SECH

    def cubic_boundary(self) -> tuple[float, float, float, float]:
        """(p0, v0, p1, v1) the cubic must take: wanted boundary values minus the sech ends."""
        ends = np.array([0.0, self.t_f_s])
        s1, d1, _, s2, d2, _ = _sech_parts(ends, self.t_f_s, self.k)
        sech_phi = self.a1_rad * s1 + self.a2_rad * s2
        sech_dphi = self.a1_rad * d1 + self.a2_rad * d2
        return (
            self.phi0_rad - float(sech_phi[0]),
            self.dphi0_radps - float(sech_dphi[0]),
            self.phif_rad - float(sech_phi[1]),
            self.dphif_radps - float(sech_dphi[1]),
        )

    def evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """φ, φ̇, φ̈ at local times ``t`` (analytic derivatives)."""
        t = np.asarray(t, dtype=float)
        phi, dphi, ddphi = sech_trajectory(t, self.t_f_s, self.a1_rad, self.a2_rad, self.k)
        h, dh, ddh = _hermite(t, self.t_f_s)
        c = self.cubic_boundary()
        phi = phi + (c[0] * h[0] + c[1] * h[1] + c[2] * h[2] + c[3] * h[3])
        dphi = dphi + (c[0] * dh[0] + c[1] * dh[1] + c[2] * dh[2] + c[3] * dh[3])
        ddphi = ddphi + (c[0] * ddh[0] + c[1] * ddh[1] + c[2] * ddh[2] + c[3] * ddh[3])
        return phi, dphi, ddphi

    def cubic_coefficients(self) -> tuple[float, float, float, float]:
        """a0..a3 of Eq. 12's cubic a0 + a1 t + a2 t² + a3 t³ (for reporting)."""
        p0, v0, p1, v1 = self.cubic_boundary()
        T = self.t_f_s
        a2 = (3.0 * (p1 - p0) - (2.0 * v0 + v1) * T) / (T * T)
        a3 = (2.0 * (p0 - p1) + (v0 + v1) * T) / (T * T * T)
        return p0, v0, a2, a3


def basis(
    t: np.ndarray, t_f_s: float, k: float = K_SECH
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 12 is linear in w = (a1, a2, φ0, φ̇0, φ_f, φ̇_f): φ(t) = B(t) · w.

    Returns (B, Ḃ, B̈), each of shape (6, len(t)). The sech columns include the cubic's
    compensation of their end values, so every column meets zero boundary values except
    the one it is the boundary value of.
    """
    t = np.asarray(t, dtype=float)
    ends = np.array([0.0, t_f_s])
    s1, d1, dd1, s2, d2, dd2 = _sech_parts(t, t_f_s, k)
    e1, ed1, _, e2, ed2, _ = _sech_parts(ends, t_f_s, k)
    h, dh, ddh = _hermite(t, t_f_s)

    def comp(
        val: np.ndarray, der: np.ndarray, hh: tuple[np.ndarray, ...]
    ) -> np.ndarray:  # sech end values removed by the cubic
        return -(val[0] * hh[0] + der[0] * hh[1] + val[1] * hh[2] + der[1] * hh[3])

    B = np.stack([s1 + comp(e1, ed1, h), s2 + comp(e2, ed2, h), *h])
    dB = np.stack([d1 + comp(e1, ed1, dh), d2 + comp(e2, ed2, dh), *dh])
    ddB = np.stack([dd1 + comp(e1, ed1, ddh), dd2 + comp(e2, ed2, ddh), *ddh])
    return B, dB, ddB
