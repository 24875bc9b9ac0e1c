"""Eq. 9 / Eq. 12 trajectories: analytic derivatives and boundary values."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.planner.trajectory import Eq12, basis, sech_trajectory

amp = st.floats(-0.1, 0.1)
dur = st.floats(1.0, 60.0)


def _fd_check(fn, T: float) -> None:
    t = np.linspace(0.02 * T, 0.98 * T, 97)
    h = 1e-5 * T
    _f, df, ddf = fn(t)
    fp, dfp, _ = fn(t + h)
    fm, dfm, _ = fn(t - h)
    # central differences: O(h²) error, compared with the derivative's own scale
    assert np.allclose((fp - fm) / (2 * h), df, rtol=0, atol=1e-5 * (np.abs(df).max() + 1e-12))
    assert np.allclose((dfp - dfm) / (2 * h), ddf, rtol=0, atol=1e-5 * (np.abs(ddf).max() + 1e-12))
    assert np.abs(df).max() > 0.0


@settings(max_examples=30)
@given(T=dur, a1=amp, a2=amp)
def test_eq9_derivatives_match_finite_differences(T: float, a1: float, a2: float) -> None:
    if abs(a1) + abs(a2) < 1e-6:
        a1 = 0.01
    _fd_check(lambda t: sech_trajectory(t, T, a1, a2), T)


@settings(max_examples=30)
@given(T=dur, a1=amp, a2=amp, b=st.lists(st.floats(-0.1, 0.1), min_size=4, max_size=4))
def test_eq12_derivatives_match_finite_differences(T, a1, a2, b) -> None:
    tr = Eq12(T, a1 + 0.01, a2, *b)
    _fd_check(tr.evaluate, T)


@given(T=dur, a1=amp, a2=amp, b=st.lists(st.floats(-0.2, 0.2), min_size=4, max_size=4))
def test_eq12_meets_boundary_values_exactly(T, a1, a2, b) -> None:
    tr = Eq12(T, a1, a2, *b)
    phi, dphi, _ = tr.evaluate(np.array([0.0, T]))
    # "exactly": the wanted value up to the rounding of one addition
    tol = 4 * np.finfo(float).eps * (abs(a1) + abs(a2) + max(map(abs, b)) + 1e-300)
    assert abs(phi[0] - b[0]) <= tol and abs(dphi[0] - b[1]) <= tol * 4 * 9 / T + tol
    assert abs(phi[1] - b[2]) <= tol and abs(dphi[1] - b[3]) <= tol * 4 * 9 / T + tol


def test_eq12_cubic_absorbs_nonzero_sech_ends() -> None:
    """Eq. 9 alone does not start at rest (sech(9) ≠ 0); Eq. 12 with zero ends does."""
    T, a1, a2 = 10.0, 0.05, -0.05
    phi9, dphi9, _ = sech_trajectory(np.array([0.0, T]), T, a1, a2)
    assert abs(phi9[0]) > 1e-6 and abs(dphi9[0]) > 1e-6
    phi12, dphi12, _ = Eq12(T, a1, a2).evaluate(np.array([0.0, T]))
    assert np.all(np.abs(phi12) < 1e-18) and np.all(np.abs(dphi12) < 1e-18)
    # the cubic's coefficients reproduce the same correction in monomial form
    a = Eq12(T, a1, a2).cubic_coefficients()
    t = np.linspace(0, T, 11)
    cubic = a[0] + a[1] * t + a[2] * t**2 + a[3] * t**3
    phi_full, _, _ = Eq12(T, a1, a2).evaluate(t)
    assert np.allclose(phi_full - sech_trajectory(t, T, a1, a2)[0], cubic, atol=1e-16)


@settings(max_examples=25)
@given(T=dur, w=st.lists(st.floats(-0.1, 0.1), min_size=6, max_size=6))
def test_basis_is_eq12_linear_form(T: float, w: list[float]) -> None:
    t = np.linspace(0.0, T, 51)
    B, dB, ddB = basis(t, T)
    phi, dphi, ddphi = Eq12(T, *w).evaluate(t)
    wv = np.array(w)
    assert np.allclose(wv @ B, phi, atol=1e-15)
    assert np.allclose(wv @ dB, dphi, atol=1e-14)
    assert np.allclose(wv @ ddB, ddphi, atol=1e-13)
    assert math.isfinite(float(np.sum(ddB)))
