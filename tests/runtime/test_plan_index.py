"""In lockstep, TRACK cycle k runs plan row k − k₀ — exactly, for every row of the plan.

k₀ is the cycle TRACK begins (it already runs row 0); the plan is relative to where the
robot stands then, so the ball-angle reference is θ(k₀) + θ_plan[k − k₀]. Compared bit for
bit: an index one cycle early or late moves the reference by far less than the tracking
tolerances, which is why the closed-loop tests cannot see it.
"""

from __future__ import annotations

import numpy as np
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.planner.planfile import Plan
from ballbot_rt.runtime.session import SessionResult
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
