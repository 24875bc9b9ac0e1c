"""State machine transitions (pure: time is an argument)."""

from __future__ import annotations

import math

import pytest

from ballbot_rt.runtime.reasons import Fault, FaultReason
from ballbot_rt.runtime.states import State, StateMachine

DT = 0.002


def make(plan_s: float | None = 1.0, **kw: float) -> StateMachine:
    args = {
        "arm_upright_rad": math.radians(2.0),
        "arm_hold_s": 0.1,
        "arm_timeout_s": 1.0,
        "stop_ramp_s": 0.2,
        "settle_s": 0.5,
        "hold_s": 0.3,
        "plan_duration_s": plan_s,
        "balance_duration_s": 0.4,
    }
    args.update(kw)
    return StateMachine(**args)


def step(sm: StateMachine, k: int, *, ready: bool = True, tilt: float = 0.0, plan_t: float = 0.0):
    return sm.update(k * DT, k, nodes_ready=ready, tilt_abs_max_rad=tilt, plan_time_s=plan_t)


def run_until(sm: StateMachine, state: State, start: int = 0, limit: int = 10_000, **kw) -> int:
    for k in range(start, start + limit):
        if step(sm, k, **kw) is state:
            return k
    raise AssertionError(f"never reached {state.name}; in {sm.state.name}")


def test_full_sequence_with_the_documented_timings() -> None:
    sm = make()
    assert step(sm, 0, ready=False) is State.INIT
    assert not sm.drives_enabled and sm.current_scale(0.0) == 0.0
    k_armed = run_until(sm, State.ARMED, 1)
    assert k_armed == 1
    assert sm.drives_enabled and sm.current_scale(k_armed * DT) == 0.0  # enabled, zero current
    k_bal = run_until(sm, State.BALANCE, k_armed + 1)
    # the upright timer starts on the first cycle spent in ARMED; arm_hold_s = 0.1 s
    assert (k_bal - k_armed) * DT == pytest.approx(0.1, abs=2 * DT)
    assert sm.current_scale(k_bal * DT) == 1.0
    k_track = run_until(sm, State.TRACK, k_bal + 1)
    assert sm.tracking_started
    assert (k_track - k_bal) * DT == pytest.approx(0.5, abs=2 * DT)
    # plan time runs from TRACK start: HOLD when it reaches the plan's duration (1 s)
    k = k_track + 1
    while step(sm, k, plan_t=(k - k_track) * DT) is State.TRACK:
        assert not sm.tracking_started
        k += 1
    assert sm.state is State.HOLD and (k - k_track) * DT == pytest.approx(1.0, abs=2 * DT)
    k_stop = run_until(sm, State.STOP, k + 1)
    assert (k_stop - k) * DT == pytest.approx(0.3, abs=2 * DT)
    assert sm.end_reason == "completed"
    # STOP ramps the current scale linearly from 1 to 0 over stop_ramp_s, then disables
    t_stop = k_stop * DT
    assert sm.current_scale(t_stop + 0.05) == pytest.approx(0.75)
    assert sm.current_scale(t_stop + 0.15) == pytest.approx(0.25)
    assert sm.drives_enabled
    k = k_stop + 1
    while not sm.done:
        step(sm, k)
        k += 1
    assert (k - 1 - k_stop) * DT == pytest.approx(0.2, abs=2 * DT)
    assert sm.current_scale((k - 1) * DT) == 0.0 and not sm.drives_enabled


def test_arming_needs_the_robot_upright_for_the_whole_hold_time() -> None:
    sm = make()
    step(sm, 0)
    assert sm.state is State.ARMED
    # upright for 40 cycles, then tilted: the hold timer restarts
    for k in range(1, 41):
        step(sm, k, tilt=math.radians(1.0))
    step(sm, 41, tilt=math.radians(2.5))
    assert sm.state is State.ARMED
    k_bal = run_until(sm, State.BALANCE, 42, tilt=math.radians(1.0))
    assert (k_bal - 42) * DT == pytest.approx(0.1, abs=2 * DT)


@pytest.mark.parametrize(
    ("ready", "tilt", "why"),
    [(False, 0.0, "not all nodes heard"), (True, math.radians(5.0), "not upright")],
)
def test_arming_times_out_into_fault(ready: bool, tilt: float, why: str) -> None:
    sm = make()
    k = run_until(sm, State.FAULT, 0, ready=ready, tilt=tilt)
    assert k * DT == pytest.approx(1.0, abs=2 * DT)
    assert sm.fault_reason.startswith("arm_timeout") and why in sm.fault_reason
    assert sm.fault_cycle == k and sm.done
    assert not sm.drives_enabled and sm.current_scale(k * DT) == 0.0


def test_balance_only_run_stops_after_its_duration() -> None:
    sm = make(plan_s=None)
    k_bal = run_until(sm, State.BALANCE)
    k_stop = run_until(sm, State.STOP, k_bal + 1)
    assert (k_stop - k_bal) * DT == pytest.approx(0.4, abs=2 * DT)


def test_stop_request_before_balancing_ends_at_once_and_from_track_ramps() -> None:
    sm = make()
    step(sm, 0, ready=False)
    sm.request_stop(0.0, "SIGINT")
    assert sm.state is State.STOP and sm.done and sm.end_reason == "SIGINT"
    assert sm.current_scale(0.0) == 0.0 and not sm.drives_enabled

    sm = make()
    k = run_until(sm, State.TRACK)
    sm.request_stop(k * DT, "SIGTERM")
    assert sm.state is State.STOP and not sm.done
    assert sm.current_scale(k * DT + 0.1) == pytest.approx(0.5)


def test_fault_is_terminal_and_first_reason_wins() -> None:
    sm = make()
    k = run_until(sm, State.BALANCE)
    sm.fault(k, Fault(FaultReason.TILT_LIMIT, "first"))
    sm.fault(k + 1, Fault(FaultReason.SENSOR_TIMEOUT, "second"))
    sm.request_stop(k * DT, "SIGINT")
    for j in range(k + 1, k + 100):
        assert step(sm, j) is State.FAULT
    assert sm.fault_reason == "tilt_limit: first" and sm.fault_cycle == k
    assert not sm.drives_enabled and sm.current_scale(k * DT) == 0.0
