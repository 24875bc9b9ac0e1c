"""Pid constructor and reset contracts (mutation-run findings, tools/mutate.py)."""

from __future__ import annotations

import math

import pytest

from ballbot_rt.config import PidGains
from ballbot_rt.control.pid import Pid

DT = 0.002


@pytest.mark.parametrize("dt_s", [0.0, -DT, math.nan, math.inf])
def test_the_period_must_be_positive_and_finite(dt_s: float) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        Pid(PidGains(kp=1.0), dt_s)


@pytest.mark.parametrize("limit", [0.0, -1.0, math.nan])
def test_the_output_limit_must_be_positive(limit: float) -> None:
    with pytest.raises(ValueError, match="output_limit"):
        Pid(PidGains(kp=1.0), DT, output_limit=limit)


def test_unknown_derivative_mode_and_non_finite_gains_are_refused() -> None:
    with pytest.raises(ValueError, match="derivative_on"):
        Pid(PidGains(kp=1.0), DT, derivative_on="rate")
    for name in ("kp", "ki", "kd"):
        gains = {"kp": 1.0, name: math.inf}
        with pytest.raises(ValueError, match=name):
            Pid(PidGains(**gains), DT)


def test_no_filter_means_alpha_one_and_a_filter_is_first_order() -> None:
    assert Pid(PidGains(kp=1.0, derivative_filter_hz=0.0), DT).filter_alpha == 1.0
    f_hz = 20.0
    a = Pid(PidGains(kp=1.0, derivative_filter_hz=f_hz), DT).filter_alpha
    assert a == pytest.approx(1.0 - math.exp(-2.0 * math.pi * f_hz * DT))


def test_reset_forgets_everything() -> None:
    pid = Pid(PidGains(kp=2.0, ki=50.0, kd=0.3, integral_limit=10.0), DT, derivative_on="error")
    fresh = Pid(PidGains(kp=2.0, ki=50.0, kd=0.3, integral_limit=10.0), DT, derivative_on="error")
    for k in range(50):
        pid.update(1.0, 0.01 * k)
    pid.reset()
    assert (pid.i_term, pid.d_filtered, pid.p_term, pid.d_term, pid.output) == (0.0,) * 5
    assert not pid.saturated and pid.valid
    # the same answers as a new controller from here on (no derivative kick either)
    for k in range(5):
        assert pid.update(0.5, 0.1 * k) == fresh.update(0.5, 0.1 * k)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_integrator_is_clamped_at_both_limits(sign: float) -> None:
    pid = Pid(PidGains(kp=0.0, ki=100.0, integral_limit=0.3), DT)
    for _ in range(200):
        pid.update(sign * 1.0, 0.0)
    assert pid.i_term == sign * 0.3
    assert pid.output == sign * 0.3


def test_a_non_finite_sample_holds_the_last_output_inside_the_window() -> None:
    pid = Pid(PidGains(kp=1.0), DT, output_limit=10.0)
    assert pid.update(3.0, 0.0) == 3.0 and pid.valid and not pid.saturated
    out = pid.update(math.nan, 0.0, out_min=-1.0, out_max=1.0)  # held 3.0, window ±1
    assert out == 1.0 and pid.output == 1.0
    assert not pid.valid and pid.saturated
    assert pid.update(0.5, 0.0) == 0.5 and pid.valid and not pid.saturated


def test_reset_clears_saturation() -> None:
    pid = Pid(PidGains(kp=100.0), DT, output_limit=0.5)
    assert pid.update(1.0, 0.0) == 0.5 and pid.saturated
    pid.reset()
    assert not pid.saturated and pid.valid and pid.output == 0.0
