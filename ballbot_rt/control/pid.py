"""Discrete PID in plain floats, for the control loop's hot path (docs/DESIGN.md §3.6).

One :class:`Pid` per loop and plane. It is pure: no clock (the period ``dt_s`` is fixed at
construction), no I/O, no allocation beyond the float results of ``update``.

Terms, at cycle k with error e_k = setpoint_k − measurement_k:

* P = kp · e_k
* I_k = clamp(I_{k−1} + ki · dt · e_k, ±integral_limit)  — backward Euler, the I-*term*
  (output units) is what is stored and clamped, so ``integral_limit`` is in output units.
* D = kd · D_k, where D_k is the derivative signal, optionally first-order low-pass
  filtered (``derivative_filter_hz``; 0 = off):
  D_k = D_{k−1} + a (d_k − D_{k−1}),  a = 1 − exp(−2π f dt)  (exact discretisation of
  1/(1 + s/2πf) for a piecewise-constant input).

  ``derivative_on="measurement"``: d_k = −ṁ_k (the setpoint's motion is not
  differentiated: no derivative kick on a setpoint step).
  ``derivative_on="error"``: d_k = ṡ_k − ṁ_k (tracks a moving reference without lag).
  Rates are taken from the caller when given (gyro, encoder velocity — the better
  signal), else by finite difference of the measurement (resp. the error).

Anti-windup: the integrator is clamped to ``±integral_limit`` and, by conditional
integration, is only advanced when the output is not saturated or when advancing it moves
the output back into range (the output window is ``±output_limit`` intersected with the
per-call ``out_min``/``out_max`` — the caller passes its current and slew window so the
integrator also stops when a *downstream* limit saturates). ``integrate=False`` freezes it
from outside (the cascade freezes the outer integrator while the current saturates).

Invalid input: if any term is not finite (NaN, ±inf, or an overflow of a huge input) the
sample is rejected: the state is left untouched, ``valid`` is False and the previous
output clamped into the current window is returned. So the output is always within the
window, whatever the inputs (property-tested in tests/control/test_pid.py). Detecting and
reacting to bad sensors is the safety monitor's job; this only guarantees the limit.

Reset: integrator to zero, derivative filter and finite-difference memory cleared; the
next sample primes them (the first finite-difference derivative after a reset is zero and
a filtered rate starts at the first rate, not at zero): no derivative kick.
"""

from __future__ import annotations

import math

from ..config import PidGains

DERIVATIVE_MODES = ("measurement", "error")


class Pid:
    """A discrete PID controller (see the module docstring for the exact law)."""

    __slots__ = (
        "_alpha",
        "_has_prev",
        "_inv_dt",
        "_on_error",
        "_prev_signal",
        "d_filtered",
        "d_term",
        "dt_s",
        "gains",
        "i_term",
        "integral_limit",
        "kd",
        "ki",
        "kp",
        "output",
        "output_limit",
        "p_term",
        "saturated",
        "valid",
    )

    def __init__(
        self,
        gains: PidGains,
        dt_s: float,
        *,
        output_limit: float = math.inf,
        derivative_on: str | None = None,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a positive finite period, got {dt_s!r}")
        if not output_limit > 0.0:
            raise ValueError(f"output_limit must be > 0, got {output_limit!r}")
        mode = gains.derivative_on if derivative_on is None else derivative_on
        if mode not in DERIVATIVE_MODES:
            raise ValueError(f"derivative_on must be one of {DERIVATIVE_MODES}, got {mode!r}")
        for name in ("kp", "ki", "kd"):
            if not math.isfinite(getattr(gains, name)):
                raise ValueError(f"gain {name} must be finite, got {getattr(gains, name)!r}")
        self.gains = gains  # mutate: equivalent — kept for callers; nothing in the package reads it
        self.kp = float(gains.kp)
        self.ki = float(gains.ki)
        self.kd = float(gains.kd)
        self.integral_limit = float(gains.integral_limit)
        self.output_limit = float(output_limit)
        self.dt_s = float(dt_s)
        self._inv_dt = 1.0 / self.dt_s
        self._on_error = mode == "error"
        f_hz = gains.derivative_filter_hz
        # a = 1 means no filtering (D_k = d_k).
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * f_hz * self.dt_s) if f_hz > 0.0 else 1.0
        self.reset()

    @property
    def derivative_on(self) -> str:
        """What the D-term differentiates: ``"error"`` or ``"measurement"``."""
        return "error" if self._on_error else "measurement"

    @property
    def filter_alpha(self) -> float:
        """The derivative filter's coefficient a (1.0 = unfiltered)."""
        return self._alpha

    def reset(self) -> None:
        """Integrator to zero; derivative memory primed by the next sample."""
        self.i_term = 0.0
        self.d_filtered = 0.0
        # mutate: equivalent — never read while _has_prev is False
        self._prev_signal = 0.0
        self._has_prev = False
        self.p_term = 0.0
        self.d_term = 0.0
        self.output = 0.0
        self.saturated = False
        self.valid = True

    def update(
        self,
        setpoint: float,
        measurement: float,
        setpoint_rate: float = 0.0,
        measurement_rate: float | None = None,
        *,
        out_min: float = -math.inf,
        out_max: float = math.inf,
        integrate: bool = True,
    ) -> float:
        """One cycle. Returns the output, always within the (clamped) output window.

        ``setpoint_rate`` is used only with ``derivative_on="error"`` and a measured rate.
        ``out_min``/``out_max`` narrow the window ``±output_limit`` for this cycle.
        """
        lim_out = self.output_limit
        # Window [lo, hi] ⊆ [−limit, +limit]; a NaN bound counts as no narrowing.
        # mutate: equivalent[> → >=] — clamping at equality gives the same value (NaN fails both)
        lo = out_min if out_min > -lim_out else -lim_out
        # mutate: equivalent[> → >=] — clamping at equality gives the same value
        if lo > lim_out:
            lo = lim_out
        # mutate: equivalent[< → <=] — clamping at equality gives the same value (NaN fails both)
        hi = out_max if out_max < lim_out else lim_out
        # mutate: equivalent[< → <=] — clamping at equality gives the same value
        if hi < -lim_out:
            hi = -lim_out
        # mutate: equivalent[> → >=] — lo = hi: the midpoint is that same value
        if lo > hi:  # an inverted window: collapse it onto its midpoint (inside ±limit)
            lo = hi = 0.5 * (lo + hi)
        error = setpoint - measurement

        # Derivative signal d_k. The differenced signal is kept either way, so a caller that
        # stops passing rates does not get a kick from stale memory.
        signal = error if self._on_error else -measurement
        if measurement_rate is not None:
            d_raw = (setpoint_rate - measurement_rate) if self._on_error else -measurement_rate
            d_filt = (
                d_raw
                if not self._has_prev
                else self.d_filtered + self._alpha * (d_raw - self.d_filtered)
            )
        elif self._has_prev:
            d_raw = (signal - self._prev_signal) * self._inv_dt
            d_filt = self.d_filtered + self._alpha * (d_raw - self.d_filtered)
        else:
            d_filt = 0.0  # primed: no kick on the first sample after reset
        p = self.kp * error
        d = self.kd * d_filt
        i_old = self.i_term
        i_new = i_old + self.ki * self.dt_s * error
        lim = self.integral_limit
        # mutate: equivalent[> → >=] — clamping at equality gives the same value
        if i_new > lim:
            i_new = lim
        # mutate: equivalent[< → <=] — clamping at equality gives the same value
        elif i_new < -lim:
            i_new = -lim
        u = p + i_new + d
        if not math.isfinite(u):
            # Rejected sample: keep the state, hold the last output inside the window.
            self.valid = False
            out = self.output
            # mutate: equivalent[< → <=; > → >=] — clamping at equality gives the same value
            out = lo if out < lo else (hi if out > hi else out)
            self.output = out
            self.saturated = True
            return out
        # Conditional integration: advance only if unsaturated or moving back into range.
        if integrate and (
            # mutate: equivalent[< → <=; > → >=] — at equality the first clause (or i_new = i_old) decides
            (lo <= u <= hi) or (u > hi and i_new < i_old) or (u < lo and i_new > i_old)
        ):
            self.i_term = i_new
        else:
            u = p + i_old + d
        if u > hi:
            out = hi
            self.saturated = True
        elif u < lo:
            out = lo
            self.saturated = True
        else:
            out = u
            self.saturated = False
        self.p_term = p  # mutate: equivalent — diagnostic term; nothing in the package reads it
        self.d_term = d  # mutate: equivalent — diagnostic term; nothing in the package reads it
        self.d_filtered = d_filt
        self._prev_signal = signal
        self._has_prev = True
        self.valid = True
        self.output = out
        return out
