"""The discrete PID: terms, anti-windup, reset, filter, and the output-limit invariant."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.config import PidGains
from ballbot_rt.control.pid import Pid

DT = 0.002


def test_pid_terms_match_hand_computation() -> None:
    pid = Pid(PidGains(kp=2.0, ki=5.0, kd=0.5), DT, derivative_on="measurement")
    errors = [0.3, -0.1, 0.25, 0.0, 1.0]
    rates = [1.0, -2.0, 0.5, 0.0, 3.0]
    integral = 0.0
    for e, r in zip(errors, rates, strict=True):
        integral += 5.0 * DT * e  # backward Euler, current sample included
        out = pid.update(e, 0.0, measurement_rate=r)
        assert out == pytest.approx(2.0 * e + integral - 0.5 * r, abs=1e-15)
        assert pid.i_term == pytest.approx(integral, abs=1e-15)


def test_error_mode_uses_setpoint_rate() -> None:
    on_err = Pid(PidGains(kp=0.0, kd=1.0, derivative_on="error"), DT)
    on_meas = Pid(PidGains(kp=0.0, kd=1.0, derivative_on="measurement"), DT)
    assert on_err.update(0.0, 0.0, setpoint_rate=2.0, measurement_rate=0.5) == pytest.approx(1.5)
    assert on_meas.update(0.0, 0.0, setpoint_rate=2.0, measurement_rate=0.5) == pytest.approx(-0.5)


def test_finite_difference_derivative_without_rates() -> None:
    pid = Pid(PidGains(kp=0.0, kd=1.0), DT, derivative_on="measurement")
    assert pid.update(0.0, 1.0) == 0.0  # primed
    assert pid.update(0.0, 1.01) == pytest.approx(-0.01 / DT)


def test_integral_limit_clamps_the_integrator() -> None:
    pid = Pid(PidGains(kp=0.0, ki=100.0, integral_limit=0.3), DT)
    for _ in range(1000):
        out = pid.update(1.0, 0.0)
    assert pid.i_term == pytest.approx(0.3)
    assert out == pytest.approx(0.3)


def test_anti_windup_integrator_bounded_under_sustained_saturation_and_recovers() -> None:
    gains = PidGains(kp=1.0, ki=50.0)
    pid = Pid(gains, DT, output_limit=1.0)
    naive_integral = 0.0
    for _ in range(5000):  # 10 s pinned at the limit by a large error
        out = pid.update(5.0, 0.0)
        naive_integral += 50.0 * DT * 5.0
        assert out == 1.0 and pid.saturated
    assert abs(pid.i_term) <= 1.0  # bounded by the window, not by the integral of the error
    assert naive_integral > 2000.0  # what a plain integrator would have to unwind
    # The error reverses: the output leaves saturation on the very next cycle.
    out = pid.update(-0.5, 0.0)
    assert out < 1.0 and not pid.saturated
    assert out == pytest.approx(-0.5 + pid.i_term)


def test_conditional_integration_direction() -> None:
    """Saturated high (by a narrowed window): integrate only when it lowers the output."""
    pid = Pid(PidGains(kp=0.0, ki=10.0), DT, output_limit=1.0)
    pid.i_term = 0.99  # the output (= I) sits above the window [-1, -0.5]
    out = pid.update(1.0, 0.0, out_min=-1.0, out_max=-0.5)
    assert out == -0.5 and pid.saturated
    assert pid.i_term == 0.99  # pushing further out: frozen
    pid.update(-1.0, 0.0, out_min=-1.0, out_max=-0.5)
    assert pid.i_term == pytest.approx(0.99 - 10.0 * DT)  # pulling back in: integrates


def test_integrate_false_freezes_integrator() -> None:
    pid = Pid(PidGains(kp=0.0, ki=10.0), DT)
    pid.update(1.0, 0.0)
    frozen = pid.i_term
    for _ in range(10):
        pid.update(1.0, 0.0, integrate=False)
    assert pid.i_term == frozen


def test_no_derivative_kick_after_reset() -> None:
    pid = Pid(PidGains(kp=0.0, kd=10.0), DT, derivative_on="measurement")
    for m in (0.0, 0.001, 0.002):
        pid.update(0.0, m)
    pid.reset()
    assert pid.i_term == 0.0
    # First sample after reset, far from the last one: the derivative is primed, not kicked.
    assert pid.update(0.0, 5.0) == 0.0
    assert pid.d_term == 0.0
    assert pid.update(0.0, 5.0) == 0.0


def test_setpoint_step_kicks_only_in_error_mode() -> None:
    on_meas = Pid(PidGains(kp=0.0, kd=1.0, derivative_on="measurement"), DT)
    on_err = Pid(PidGains(kp=0.0, kd=1.0, derivative_on="error"), DT)
    for pid in (on_meas, on_err):
        pid.update(0.0, 0.0)
    assert on_meas.update(1.0, 0.0) == 0.0  # setpoint not differentiated
    assert on_err.update(1.0, 0.0) == pytest.approx(1.0 / DT)


@pytest.mark.parametrize("f_hz", [5.0, 20.0, 100.0])
def test_derivative_filter_step_response_is_first_order(f_hz: float) -> None:
    """Rate step 0 → 1: the filtered derivative follows 1 − exp(−2π f t) at the samples."""
    pid = Pid(PidGains(kp=0.0, kd=1.0, derivative_filter_hz=f_hz), DT, derivative_on="error")
    pid.update(0.0, 0.0, setpoint_rate=0.0, measurement_rate=0.0)  # primes at 0
    for n in range(1, 200):
        out = pid.update(0.0, 0.0, setpoint_rate=1.0, measurement_rate=0.0)
        assert out == pytest.approx(1.0 - math.exp(-2.0 * math.pi * f_hz * n * DT), abs=1e-12)


def test_filtered_rate_is_primed_by_first_sample() -> None:
    pid = Pid(PidGains(kp=0.0, kd=1.0, derivative_filter_hz=2.0), DT, derivative_on="measurement")
    pid.update(0.0, 0.0, measurement_rate=3.0)
    assert pid.update(0.0, 0.0, measurement_rate=3.0) == pytest.approx(-3.0)


def test_invalid_sample_holds_output_and_keeps_state() -> None:
    pid = Pid(PidGains(kp=1.0, ki=10.0, kd=0.1), DT, output_limit=2.0)
    out = pid.update(0.5, 0.0, measurement_rate=0.0)
    i_before = pid.i_term
    for bad in (math.nan, math.inf, -math.inf):
        assert pid.update(bad, 0.0, measurement_rate=0.0) == out
        assert not pid.valid
        assert pid.i_term == i_before
    assert pid.update(0.0, 0.0, measurement_rate=math.nan) == out
    pid.update(0.5, 0.0, measurement_rate=0.0)
    assert pid.valid and pid.i_term > i_before


@pytest.mark.parametrize(
    ("gains", "kwargs"),
    [
        (PidGains(kp=1.0), {"output_limit": 0.0}),
        (PidGains(kp=1.0), {"derivative_on": "setpoint"}),
        (PidGains(kp=math.nan), {}),
    ],
)
def test_bad_construction_raises(gains: PidGains, kwargs: dict) -> None:
    with pytest.raises(ValueError):
        Pid(gains, DT, **kwargs)
    with pytest.raises(ValueError):
        Pid(PidGains(kp=1.0), 0.0)


any_float = st.floats(allow_nan=True, allow_infinity=True)
sample = st.tuples(any_float, any_float, any_float, st.one_of(st.none(), any_float))


@settings(max_examples=200, deadline=None)
@given(
    kp=st.floats(-1e6, 1e6),
    ki=st.floats(-1e6, 1e6),
    kd=st.floats(-1e6, 1e6),
    limit=st.floats(1e-3, 1e3),
    ilim=st.one_of(st.just(math.inf), st.floats(0.0, 1e3)),
    f_hz=st.sampled_from([0.0, 10.0, 200.0]),
    mode=st.sampled_from(["measurement", "error"]),
    window=st.tuples(any_float, any_float),
    samples=st.lists(sample, min_size=1, max_size=40),
)
def test_output_always_within_limits(
    kp: float,
    ki: float,
    kd: float,
    limit: float,
    ilim: float,
    f_hz: float,
    mode: str,
    window: tuple[float, float],
    samples: list,
) -> None:
    gains = PidGains(kp=kp, ki=ki, kd=kd, integral_limit=ilim, derivative_filter_hz=f_hz)
    pid = Pid(gains, DT, output_limit=limit, derivative_on=mode)
    for sp, m, sp_rate, m_rate in samples:
        out = pid.update(sp, m, sp_rate, m_rate)
        assert math.isfinite(out) and -limit <= out <= limit
        # A narrowed window (NaN bounds ignored, inverted window collapsed) is honoured too.
        lo, hi = window
        out = pid.update(sp, m, sp_rate, m_rate, out_min=lo, out_max=hi)
        assert math.isfinite(out) and -limit <= out <= limit
        lo_eff = max(lo, -limit) if lo == lo else -limit
        hi_eff = min(hi, limit) if hi == hi else limit
        if lo_eff <= hi_eff:
            assert lo_eff <= out <= hi_eff
