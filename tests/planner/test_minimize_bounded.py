"""planner.optimize.minimize_bounded is scipy's bounded Brent step for step (bit-equal x)."""

from __future__ import annotations

import math

import pytest
from scipy.optimize import minimize_scalar

from ballbot_rt.planner.optimize import minimize_bounded

FUNCTIONS = [
    (lambda x: (x - 0.3) ** 2, -1.0, 2.0),
    (lambda x: math.cos(x), 0.0, 2 * math.pi),
    (lambda x: abs(x - 1.234567), 0.0, 10.0),  # kink: golden-section steps only
    (lambda x: x**4 - 3 * x**3 + 2, 0.0, 4.0),
    (lambda x: 1.0, -1.0, 1.0),  # flat
    (lambda x: x, 0.0, 1.0),  # minimum on a bound
    (lambda x: 3.0 * math.exp(x) + 0.5 * 40.0 / math.exp(3 * x), 1.0, 3.5),  # J(t_f) shape
]


@pytest.mark.parametrize("xatol", [1e-5, 1e-9, 0.1])
@pytest.mark.parametrize(("f", "lo", "hi"), FUNCTIONS)
def test_equal_to_scipy_bit_for_bit(f, lo: float, hi: float, xatol: float) -> None:
    ref = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": xatol})
    assert minimize_bounded(f, lo, hi, xatol=xatol) == float(ref.x)


def test_maxiter_stops_like_scipy() -> None:
    f, lo, hi = FUNCTIONS[1]
    ref = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"maxiter": 5})
    assert minimize_bounded(f, lo, hi, maxiter=5) == float(ref.x)
