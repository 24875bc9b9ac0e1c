"""State machine edges found by the mutation run (tools/mutate.py): pure, time is an argument."""

from __future__ import annotations

import pytest

from ballbot_rt.runtime.states import State

from .test_states import DT, make, run_until, step


def test_a_fault_during_the_stop_ramp_ends_the_run_as_a_fault() -> None:
    sm = make(plan_s=None)
    k = run_until(sm, State.STOP)  # balance_duration over: a completed run starts stopping
    assert sm.end_reason == "completed" and not sm.done
    sm.fault(k + 1, "tilt_limit: test")
    assert sm.state is State.FAULT and sm.done
    assert sm.end_reason == "fault" and sm.fault_cycle == k + 1
    assert sm.current_scale((k + 1) * DT) == 0.0 and sm.drives_enabled is False


def test_the_stop_ramp_goes_linearly_to_zero_and_stays_there() -> None:
    sm = make(plan_s=None, stop_ramp_s=0.2)
    k = run_until(sm, State.STOP)
    t0 = sm.t_entered
    assert sm.current_scale(t0) == pytest.approx(1.0)
    assert sm.current_scale(t0 + 0.05) == pytest.approx(0.75)
    assert sm.current_scale(t0 + 0.1) == pytest.approx(0.5)
    # asked past the ramp's end (before update() marks it done): zero, never negative
    for late_s in (0.25, 1.0, 10.0):
        assert sm.current_scale(t0 + late_s) == 0.0
    while not sm.done:
        k += 1
        step(sm, k)
    assert sm.current_scale(k * DT) == 0.0


def test_the_arming_window_counts_from_the_first_update_not_from_zero() -> None:
    t0 = 100.0
    sm = make(arm_timeout_s=1.0)
    for k in range(int(0.9 / DT)):  # never ready, but within the window
        assert (
            sm.update(t0 + k * DT, k, nodes_ready=False, tilt_abs_max_rad=0.0, plan_time_s=0.0)
            is State.INIT
        )
    k = int(1.1 / DT)
    assert (
        sm.update(t0 + k * DT, k, nodes_ready=False, tilt_abs_max_rad=0.0, plan_time_s=0.0)
        is State.FAULT
    )
    assert sm.fault_reason.startswith("arm_timeout")


def test_upright_exactly_at_the_limit_arms() -> None:
    import math

    lim = math.radians(2.0)
    sm = make(arm_upright_rad=lim)
    k = run_until(sm, State.ARMED)
    k = run_until(sm, State.BALANCE, start=k + 1, tilt=lim)
    assert sm.state is State.BALANCE
    sm = make(arm_upright_rad=lim)
    k = run_until(sm, State.ARMED)
    for j in range(k + 1, k + 200):
        assert step(sm, j, tilt=math.nextafter(lim, 1.0)) is State.ARMED
