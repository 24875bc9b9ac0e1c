"""Every safety check trips on its injected fault, end to end on the virtual bus.

For each: the simulator (or, for the loop's own timing, the controller) injects the fault
at T; the run must end in FAULT with that check's named reason, not before T, reach the
safe state (zero current, drives commanded off, drives actually disabled) within 2
cycles of the detection, record an ESTOP in can.log, and exit with code 3.
"""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.runtime.clocks import SimulatedClock
from ballbot_rt.runtime.loop import Stall
from ballbot_rt.runtime.states import State

from .conftest import session, tweak

T_FAULT = 1.0  # s; arming takes ≈ 0.2 s, so the robot is balancing by then

CASES = [
    # id, simulator fault, config changes, expected reason prefix
    ("tilt_limit", "push@1:torque=1500,duration=0.4", {"safety": {"tilt_rate_limit_dps": 1000.0}}, "tilt_limit"),
    ("tilt_rate_limit", "push@1:torque=3000,duration=0.05", {}, "tilt_rate_limit"),
    ("sensor_timeout", "silent@1:node=drive_x", {}, "sensor_timeout"),
    ("sensor_timeout_latency", "latency@1:cycles=1", {}, "sensor_timeout"),
    ("stale", "stale@1:node=imu", {}, "stale"),
    ("stale_lag", "stale@1:node=drive_y,lag=3", {}, "stale"),
    ("crc_error_budget", "corrupt@1:rate=0.1", {}, "crc_error_budget"),
    ("drive_fault", "drive_fault@1:node=drive_y,bit=overtemp", {}, "drive_fault"),
    ("heartbeat_timeout", "drop@1:node=imu,msg=HEARTBEAT_IMU", {}, "heartbeat_timeout"),
    ("nan_value", "nan@1:node=imu,signal=Pitch", {}, "sensor_invalid_value"),
    ("nan_rate", "nan@1:node=imu,signal=RollRate,value=min", {}, "sensor_invalid_value"),
    ("out_of_range_ball", "nan@1:node=drive_x,signal=Velocity", {}, "sensor_invalid_value"),
    ("foreign_command", "spoof@1", {}, "foreign_command"),
]  # fmt: skip


def assert_safe_stop(
    res, hw: HwConfig, t_inject: float, reason: str, within_s: float = 1.0
) -> None:
    s = res.summary
    assert res.exit_code == 3
    assert s["final_state"] == "FAULT" and s["end"] == "fault"
    assert s["fault"]["reason"].startswith(reason), s["fault"]["reason"]
    k = s["fault"]["cycle"]
    a = res.telemetry.arrays()
    assert a["t"][k] >= t_inject - 1e-9, "tripped before the fault was injected"
    assert a["t"][k] - t_inject < within_s, "took too long to detect"
    # the cycle that detects it commands zero current with the drives disabled …
    detect = slice(k, k + 3)
    assert np.all(a["state"][detect] == State.FAULT)
    assert np.all(a["current_cmd"][detect] == 0.0) and np.all(a["enable"][detect] == 0)
    assert len(a["t"]) == s["cycles"] >= k + 3
    # … and the simulated drives are off (the ESTOP and Enable=0 were applied)
    assert s["sim_truth"]["drives_enabled"] == [False, False]
    # the drives' own status within 2 cycles, where they still report
    ds = a["drive_state"][k + 1 : k + 3]
    if a["valid_mask"][k + 2] & 0b1100 == 0b1100:
        assert np.all(ds != 1)
    # can.log (written off the loop thread) shows the emergency stop on the wire
    db = cantools.database.load_file(str(hw.dbc_path))
    estop = db.get_message_by_name("ESTOP")
    with can.CanutilsLogReader(res.run_dir / "can.log") as reader:
        reasons = [
            estop.decode(m.data)["Reason"] for m in reader if m.arbitration_id == estop.frame_id
        ]
    assert reasons, "no ESTOP frame in can.log"


@pytest.mark.parametrize(
    ("fault", "changes", "reason"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_simulator_fault_trips_its_check(
    hw: HwConfig, tmp_path: Path, fault: str, changes: dict, reason: str
) -> None:
    cfg = tweak(hw, **changes) if changes else hw
    res = session(cfg, tmp_path, faults=(fault,), balance_duration_s=3.0)
    assert_safe_stop(res, cfg, T_FAULT, reason)


def test_tracking_error_beyond_its_limit(hw: HwConfig, tmp_path: Path, plan_1m) -> None:
    """The plan/model mismatch check in flight: tracking error beyond max_tracking_error_m."""
    cfg = tweak(hw, safety={"max_tracking_error_m": 0.004}, sim={"mass_scale": 1.3})
    res = session(cfg, tmp_path, plan=plan_1m, settle_s=0.5, hold_s=0.5)
    t_track = res.telemetry.column("t")[np.argmax(res.telemetry.column("state") == State.TRACK)]
    assert_safe_stop(res, cfg, t_track, "tracking_error", within_s=plan_1m.t_f_s)


def test_arming_timeout_when_the_robot_is_not_upright(hw: HwConfig, tmp_path: Path) -> None:
    cfg = tweak(hw, sim={"initial_tilt_deg": [4.0, 0.0]}, safety={"arm_timeout_s": 0.5})
    res = session(cfg, tmp_path, balance_duration_s=1.0)
    s = res.summary
    assert res.exit_code == 3 and s["fault"]["reason"].startswith("arm_timeout")
    a = res.telemetry.arrays()
    assert not np.any(a["state"] == State.BALANCE)
    assert np.all(a["current_cmd"] == 0.0)  # never drove the motors


def _overrun_run(hw: HwConfig, tmp_path: Path, stall: Stall):
    # Real-time logic on a simulated clock: the loop sleeps to absolute deadlines and the
    # stall advances the clock — deterministic, no wall-clock involved.
    return session(
        hw,
        tmp_path,
        lockstep=False,
        clock=SimulatedClock(start_ns=10**9),
        stalls=(stall,),
        balance_duration_s=3.0,
    )


def test_overruns_in_a_row_skip_whole_periods_then_fault(hw: HwConfig, tmp_path: Path) -> None:
    period_ms = 1e3 * hw.control.period_s
    res = _overrun_run(hw, tmp_path, Stall(at_s=T_FAULT, ms=2.5 * period_ms))
    assert_safe_stop(res, hw, T_FAULT, "overrun_in_a_row")
    a = res.telemetry.arrays()
    k = res.summary["fault"]["cycle"]
    stalled = np.flatnonzero(a["skipped_periods"][:k] > 0)  # the overruns the check saw
    assert len(stalled) == hw.safety.overrun_in_a_row  # fault on the N-th in a row
    # a 2.5-period cycle misses the next 2 deadlines: the loop skips exactly those, no burst
    assert np.all(a["skipped_periods"][stalled] == 2)
    assert np.allclose(np.diff(a["t"][stalled[0] : stalled[-1] + 2]), 3 * hw.control.period_s)
    assert res.summary["overruns"] == np.count_nonzero(a["skipped_periods"])
    before = a["t"][: stalled[0] + 1]
    assert np.allclose(np.diff(before), hw.control.period_s)  # on time before the stall


def test_overrun_rate_budget(hw: HwConfig, tmp_path: Path) -> None:
    period_ms = 1e3 * hw.control.period_s
    # every 3rd cycle overruns: never N in a row, but more than M per second
    res = _overrun_run(hw, tmp_path, Stall(at_s=T_FAULT, ms=1.5 * period_ms, every=3))
    assert_safe_stop(res, hw, T_FAULT, "overrun_rate")
    k = res.summary["fault"]["cycle"]
    skipped = res.telemetry.column("skipped_periods")[:k]
    assert np.count_nonzero(skipped) == hw.safety.overrun_per_second + 1


def test_no_fault_without_injection_in_simulated_real_time(hw: HwConfig, tmp_path: Path) -> None:
    res = session(
        hw, tmp_path, lockstep=False, clock=SimulatedClock(start_ns=0), balance_duration_s=1.5
    )
    assert res.exit_code == 0, res.summary["fault"]
    assert res.summary["overruns"] == 0
    t = res.telemetry.column("t")
    assert np.allclose(np.diff(t), hw.control.period_s)
    assert math.isclose(t[0], 0.0)
