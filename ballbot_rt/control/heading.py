"""Heading control for a yaw drive (docs/DESIGN.md §8.8): a PID on the wrapped yaw error.

Pure like the rest of ``control``: plain floats, no clock (dt = 1/rate_hz), no I/O. The
body is a free rigid body in yaw (I_yaw ψ̈ = τ_drive + τ_disturbance, §8.4), so the PID
(``control.heading``: torque per rad of heading error, its derivative on the error rate
ψ̇_ref − ψ̇ from the yaw gyro) acts on ``wrap(ψ_ref − ψ)`` — the short way round — and its
torque becomes the yaw drive's current, limited to ``current_headroom · max_current_a``
and the loop's slew rate like the ball drives (§3.6). Committed gains: ω ≈ 30 rad/s,
ζ ≈ 0.8 on I_yaw = 2 kg·m² (kp = I ω², kd = 2 ζ ω I), a 20 N·m disturbance leaves ≈ 0.6°.
"""

from __future__ import annotations

import math

from ..config import HwConfig
from .pid import Pid

__all__ = ["HeadingController", "wrap_rad"]

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def wrap_rad(a: float) -> float:
    """``a`` [rad] wrapped into [−π, π)."""
    return (a + _PI) % _TWO_PI - _PI


class HeadingController:
    """Yaw drive current from the heading error (one instance per run)."""

    __slots__ = ("_di_max_a", "_inv_kt", "_limit_a", "current_a", "pid", "tau_nm")

    def __init__(self, cfg: HwConfig) -> None:
        c = cfg.control
        self.pid = Pid(c.heading, c.period_s, derivative_on="error")
        self._inv_kt = 1.0 / cfg.limits.torque_per_amp_nm
        self._limit_a = c.current_headroom * cfg.limits.max_current_a
        self._di_max_a = c.current_slew_a_per_s * c.period_s
        self.current_a = 0.0
        self.tau_nm = 0.0

    def reset(self, current_a: float = 0.0) -> None:
        """Integrator and derivative memory cleared; the slew limit starts at ``current_a``."""
        self.pid.reset()
        self.current_a = current_a

    def update(
        self, yaw_ref_rad: float, yaw_rad: float, yaw_rate_ref_radps: float, yaw_rate_radps: float
    ) -> float:
        """One cycle: the yaw drive current [A] (within the limit and the slew window)."""
        prev = self.current_a
        lim = self._limit_a
        lo = prev - self._di_max_a
        hi = prev + self._di_max_a
        if lo < -lim:
            lo = -lim
        if hi > lim:
            hi = lim
        kt = 1.0 / self._inv_kt
        e = wrap_rad(yaw_ref_rad - yaw_rad)
        tau = self.pid.update(
            e, 0.0, yaw_rate_ref_radps, yaw_rate_radps, out_min=lo * kt, out_max=hi * kt
        )
        if not self.pid.valid:  # NaN in: hold the last command (still within the window)
            return prev if lo <= prev <= hi else (lo if prev < lo else hi)
        current = tau * self._inv_kt
        current = hi if current > hi else (lo if current < lo else current)
        self.tau_nm = tau
        self.current_a = current
        return current
