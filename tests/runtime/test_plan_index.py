"""In lockstep, TRACK cycle k runs plan row k − k₀ — exactly, for every row of the plan.

k₀ is the cycle TRACK begins (it already runs row 0); the plan is relative to where the
robot stands then, so the ball-angle reference is θ(k₀) + θ_plan[k − k₀]. Compared bit for
bit: an index one cycle early or late moves the reference by far less than the tracking
tolerances, which is why the closed-loop tests cannot see it.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ballbot_rt.app.session import SessionResult
from ballbot_rt.config import HwConfig
from ballbot_rt.control.laws import BallbotController, ControlParams
from ballbot_rt.planner.planfile import Plan
from ballbot_rt.runtime.states import State

from .conftest import session, tweak


@pytest.fixture(scope="module")
def diag_run(hw: HwConfig, plan_1m: Plan, tmp_path_factory) -> SessionResult:
    # Start leaning (within the arming window): balancing moves the ball before TRACK, so
    # the plan really is offset from θ = 0.
    cfg = tweak(hw, sim={"initial_tilt_deg": [1.5, -1.0]})
    res = session(
        cfg, tmp_path_factory.mktemp("plan_index"), plan=plan_1m, settle_s=0.5, hold_s=0.5
    )
    assert res.exit_code == 0, res.summary["fault"]
    return res


@pytest.fixture(scope="module")
def plain_run(hw: HwConfig, plan_1m: Plan, tmp_path_factory) -> SessionResult:
    """Upright start: the plan starts where BALANCE held, so TRACK begins without a step in
    the reference and the current is not slew-limited there (every input of row 0 shows)."""
    res = session(
        hw, tmp_path_factory.mktemp("plan_index_plain"), plan=plan_1m, settle_s=0.5, hold_s=0.5
    )
    assert res.exit_code == 0, res.summary["fault"]
    return res


def _track_rows(res: SessionResult, plan: Plan) -> tuple[int, np.ndarray]:
    """k₀ and the cycles k₀ … k₀ + N − 1 that run the plan's N rows."""
    state = res.telemetry.arrays()["state"]
    track = np.flatnonzero(state == State.TRACK)
    k0 = int(track[0])
    n = plan.n_rows
    # TRACK is one block; its last row is run in the cycle that enters HOLD (plan time = t_f)
    assert np.array_equal(track, np.arange(k0, k0 + n - 1))
    assert state[k0 + n - 1] == State.HOLD
    return k0, np.arange(k0, k0 + n)


def test_theta_reference_is_plan_row_k_minus_k0(diag_run, plan_1m: Plan) -> None:
    a = diag_run.telemetry.arrays()
    k0, ks = _track_rows(diag_run, plan_1m)
    th0 = a["theta"][k0]  # where the robot stood when the plan started
    assert np.all(th0 != 0.0)  # a real offset in both planes
    expected = th0 + plan_1m.theta  # row j ↔ cycle k0 + j
    got = a["theta_ref"][ks]
    bad = np.flatnonzero(np.any(got != expected, axis=1))
    assert bad.size == 0, f"cycle k0+{bad[0]} runs another row than {bad[0]}"
    # HOLD keeps the last row
    hold = np.flatnonzero(a["state"] == State.HOLD)
    assert np.all(a["theta_ref"][hold] == expected[-1])


def test_tilt_and_position_references_are_the_same_row(
    diag_run, plan_1m: Plan, hw: HwConfig
) -> None:
    a = diag_run.telemetry.arrays()
    k0, ks = _track_rows(diag_run, plan_1m)
    # φ_d = φ_p + φ_c (the tracking loop's compensation is recorded separately)
    assert np.array_equal(a["phi_ref"][ks], plan_1m.phi + a["phi_c"][ks])
    # floor reference r (θ_p + φ_p) − origin, origin = r (θ + φ) in the first all-fresh cycle
    r = hw.model.r_ball_m
    k1 = int(np.flatnonzero(a["valid_mask"] == 0b1111)[0])
    origin = r * (a["theta"][k1] + a["phi"][k1])
    theta_p = a["theta"][k0] + plan_1m.theta
    # (from k0 + 1: pos_ref and the tracking error are computed before the state machine
    # runs, so in cycle k0 itself they still show the BALANCE reference)
    expected = r * (theta_p + plan_1m.phi) - origin
    assert np.array_equal(a["pos_ref"][ks[1:]], expected[1:])


@pytest.mark.parametrize("run", ["diag_run", "plain_run"])
def test_the_commanded_currents_are_the_law_on_plan_row_k_minus_k0(
    run: str, request: pytest.FixtureRequest, plan_1m: Plan, hw: HwConfig
) -> None:
    """Replay: a fresh controller fed the recorded measurements and, per state, the
    reference the loop must use (BALANCE: hold θ where it was; TRACK cycle k: every column
    of plan row k − k₀; HOLD: the last row at rest) reproduces every commanded current
    bit for bit."""
    res = request.getfixturevalue(run)
    a = res.telemetry.arrays()
    state = a["state"]
    k0, _ = _track_rows(res, plan_1m)
    if run == "plain_run":  # the entry cycle's current is the law's, not the slew limit's
        assert abs(a["current_cmd"][k0] - a["current_cmd"][k0 - 1]).max() < 0.5
    kb = int(np.flatnonzero(state == State.BALANCE)[0])
    stop = np.flatnonzero(state == State.STOP)
    k_end = int(stop[0]) if stop.size else len(state)
    ctrl = BallbotController(ControlParams.from_config(hw))
    ctrl.reset(0.0, 0.0)
    n = plan_1m.n_rows
    zero = (0.0, 0.0)
    for k in range(kb, k_end):
        if k < k0:  # BALANCE: station keeping where it stood at BALANCE entry
            th_p, phi_p, dphi_p, dth_p, tau = a["theta"][kb], zero, zero, zero, zero
        elif k < k0 + n:  # TRACK (and the cycle entering HOLD): row k − k0
            j = k - k0
            th_p = a["theta"][k0] + plan_1m.theta[j]
            phi_p, dphi_p = plan_1m.phi[j], plan_1m.dphi[j]
            dth_p, tau = plan_1m.dtheta[j], plan_1m.tau_ff[j]
            if j == n - 1:  # entering HOLD: the last row, at rest
                dphi_p = dth_p = zero
        else:  # HOLD: the last row, at rest
            th_p = a["theta"][k0] + plan_1m.theta[-1]
            phi_p, dphi_p, dth_p, tau = plan_1m.phi[-1], zero, zero, plan_1m.tau_ff[-1]
        for axis, plane in enumerate(ctrl.planes):
            current = plane.update(
                float(a["phi"][k, axis]), float(a["dphi"][k, axis]),
                float(a["theta"][k, axis]), float(a["dtheta"][k, axis]),
                float(phi_p[axis]), float(dphi_p[axis]), float(th_p[axis]),
                float(dth_p[axis]), float(tau[axis]),
            )  # fmt: skip
            assert current == a["current_cmd"][k, axis], (k, k - k0, axis)


def test_no_frame_is_counted_missing_in_a_clean_lockstep_run(diag_run) -> None:
    """Lockstep without injected faults: every cyclic frame answers its SYNC."""
    a = diag_run.telemetry.arrays()
    assert np.all(a["valid_mask"] == 0b1111)
    assert not a["frames_missing"].any() and not a["frames_late"].any()
    assert diag_run.summary["frames"]["missing"] == 0


def test_position_is_relative_to_where_the_robot_first_stood(diag_run, hw: HwConfig) -> None:
    """pos = r (θ + φ) − origin, origin taken in the first cycle with every frame fresh."""
    a = diag_run.telemetry.arrays()
    r = hw.model.r_ball_m
    k1 = int(np.flatnonzero(a["valid_mask"] == 0b1111)[0])
    origin = r * (a["theta"][k1] + a["phi"][k1])
    assert np.all(origin != 0.0)  # the tilted start: a real offset
    assert np.all(a["pos"][k1] == 0.0)
    assert np.array_equal(a["pos"][k1:], r * (a["theta"][k1:] + a["phi"][k1:]) - origin)


def test_final_position_error_is_taken_when_hold_ends(plain_run) -> None:
    """summary.final_position_error_m: |pos − pos_ref| in the cycle HOLD hands over to STOP."""
    a = plain_run.telemetry.arrays()
    k_stop = int(np.flatnonzero(a["state"] == State.STOP)[0])
    assert a["state"][k_stop - 1] == State.HOLD
    err = np.hypot(*(a["pos"][k_stop] - a["pos_ref"][k_stop]))
    assert plain_run.summary["final_position_error_m"] == err


def test_drive_states_are_recorded_every_cycle(plain_run) -> None:
    """The drives report DriveState = enabled (1) through BALANCE, TRACK and HOLD."""
    a = plain_run.telemetry.arrays()
    busy = (a["state"] >= State.BALANCE) & (a["state"] <= State.HOLD)
    assert busy.sum() > 1000
    assert np.all(a["drive_state"][busy] == 1)


def test_a_clean_run_counts_no_frame_errors_and_its_heartbeat_counts_up(
    plain_run, hw: HwConfig
) -> None:
    from .wire import wire_cycles

    f = plain_run.summary["frames"]
    assert (f["crc_errors"], f["tx_errors"], f["unknown"], f["missing"]) == (0, 0, 0, 0)
    controller = hw.can.nodes["controller"]
    counters = [
        hb["Counter"]
        for c in wire_cycles(hw, plain_run.run_dir)
        for hb in c.named("HEARTBEAT_CONTROLLER", sender=controller)
    ]
    assert len(counters) > 20
    assert all((b - a) & 0xF == 1 for a, b in itertools.pairwise(counters))
