"""The command delay as a fraction of a period (docs/DESIGN.md §3.8, §4.7).

``discrete_plant(delay_s=d)`` is the ZOH with input delay; checked against an independent
construction — the same plant discretised on a grid ``N`` times finer, where d is a whole
number of fine steps (the plain delay line) and the input is held for N fine steps — and
against the whole-cycle model it must reproduce bit for bit at d = T.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ballbot_rt.app.robot import check_closed_loop
from ballbot_rt.config import HwConfig
from ballbot_rt.control.laws import ControlParams
from ballbot_rt.errors import ConfigError
from ballbot_rt.gains import design

RATE_HZ = 500.0
FINE = 8  # fine steps per period in the reference


def _plant(hw: HwConfig, rate_hz: float = RATE_HZ, **kw: float) -> design.DiscretePlant:
    return design.discrete_plant(hw.model, rate_hz, current_lag_s=hw.drive.current_lag_s, **kw)


def test_one_period_is_the_one_cycle_model_exactly(hw: HwConfig) -> None:
    one = _plant(hw, delay_cycles=1)
    frac = _plant(hw, delay_s=1.0 / RATE_HZ)
    assert np.array_equal(one.A, frac.A) and np.array_equal(one.B, frac.B)
    assert frac.delay_cycles == 1 and frac.delay_s == 1.0 / RATE_HZ
    two = _plant(hw, delay_cycles=2)
    assert np.array_equal(two.A, _plant(hw, delay_s=2.0 / RATE_HZ).A)
    zero = _plant(hw, delay_cycles=0)
    z = _plant(hw, delay_s=0.0)
    assert np.array_equal(zero.A, z.A) and np.array_equal(zero.B, z.B)


def _response(p: design.DiscretePlant, u: np.ndarray, hold: int = 1) -> np.ndarray:
    """Physical states at every ``hold``-th step for the input u[k] held ``hold`` steps."""
    x = np.zeros(p.n)
    out = []
    for k in range(u.size * hold):
        if k % hold == 0:
            out.append(x[:4].copy())
        x = p.A @ x + p.B[:, 0] * u[k // hold]
    return np.array(out)


@pytest.mark.parametrize("fine_steps", [1, 3, 4, 7, 12, 19])
def test_fractional_delay_matches_a_finer_grid(hw: HwConfig, fine_steps: int) -> None:
    """d = fine_steps · T/FINE (0 < d < 2.5 T, whole and fractional): the coarse model and a
    fine model with a whole-step delay agree at every coarse sample."""
    rng = np.random.default_rng(fine_steps)
    u = rng.normal(size=60)  # an arbitrary command sequence [N·m]
    d = fine_steps / (RATE_HZ * FINE)
    coarse = _response(_plant(hw, delay_s=d), u)
    fine = _response(_plant(hw, RATE_HZ * FINE, delay_cycles=fine_steps), u, hold=FINE)
    np.testing.assert_allclose(coarse, fine, rtol=1e-9, atol=1e-12 * np.abs(fine).max())


def test_delay_shifts_the_response_by_exactly_d(hw: HwConfig) -> None:
    """A step applied later by Δ: nothing moves before the command acts."""
    d = 0.75 / RATE_HZ
    x = _response(_plant(hw, delay_s=d), np.ones(4))
    assert np.all(x[0] == 0.0) and np.any(x[1] != 0.0)  # acts within the first period
    x = _response(_plant(hw, delay_s=1.0 / RATE_HZ + d), np.ones(4))
    assert np.all(x[:2] == 0.0) and np.any(x[2] != 0.0)  # … and one period later at T + d


def test_margins_follow_the_delay(hw: HwConfig) -> None:
    """The delay margin is what is left of the same budget: margin(d) + d is constant."""
    params = ControlParams.from_config(hw)
    lag = hw.drive.current_lag_s
    reps = {
        d: design.evaluate_loop(params, hw.model, delay_s=d, current_lag_s=lag)
        for d in (0.0, 0.5e-3, 1.0 / RATE_HZ)
    }
    budget = [r.margins.delay_margin_s + d for d, r in reps.items()]
    np.testing.assert_allclose(budget, budget[0], rtol=2e-3)
    highs = [r.margins.gain_margin_high_db for r in reps.values()]
    assert highs[0] > highs[1] > highs[2]  # less delay, more upper gain margin
    assert reps[1.0 / RATE_HZ].delay_s == 1.0 / RATE_HZ and reps[0.5e-3].delay_cycles == 1
    one = design.evaluate_loop(params, hw.model, delay_cycles=1, current_lag_s=lag)
    assert one.margins == reps[1.0 / RATE_HZ].margins  # d = T: today's numbers exactly


def test_bad_delay_refused(hw: HwConfig) -> None:
    for bad in (-1e-6, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="delay_s"):
            _plant(hw, delay_s=bad)
    with pytest.raises(ValueError, match="delay_cycles"):
        _plant(hw, delay_cycles=-1)


def _scaled_balance(hw: HwConfig, factor: float, delay: object) -> HwConfig:
    b = hw.control.balance
    bal = dataclasses.replace(b, kp=b.kp * factor, kd=b.kd * factor)
    return dataclasses.replace(
        hw,
        control=dataclasses.replace(hw.control, balance=bal),
        sim=dataclasses.replace(hw.sim, command_delay_s=delay),
    )


def test_load_check_uses_the_configured_delay(hw: HwConfig) -> None:
    """Loop gain ×30 (29.5 dB): inside the upper gain margin at 0.5 ms (+33.7 dB), beyond it
    with a full cycle (+26.8 dB) — the check accepts the one and refuses the other."""
    check_closed_loop(_scaled_balance(hw, 30.0, 0.0005))
    with pytest.raises(ConfigError, match="2 ms command delay"):
        check_closed_loop(_scaled_balance(hw, 30.0, "cycle"))
