"""Safety monitor: each check fires exactly at its configured threshold, not before.

The monitor is fed a synthetic :class:`CycleFrames` (what the link would have filled in);
the end-to-end tests (test_faults.py) trip the same checks through the simulator.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import PlanError
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.runtime.link import CycleFrames
from ballbot_rt.runtime.safety import SafetyMonitor, check_plan_matches_model
from ballbot_rt.runtime.states import State

NODES = ("imu", "drive_x", "drive_y")


def _answers() -> tuple[str, ...]:
    from ballbot_rt.config import load_config

    return Codec.from_config(load_config()).schedule.answers


CYCLIC_MESSAGES = _answers()


def good_frames() -> CycleFrames:
    f = CycleFrames(len(NODES))
    for i in range(len(CYCLIC_MESSAGES)):
        f.fresh[i] = True
    f.fresh_mask = 0b1111
    f.imu_valid = True
    f.drive_state_x = f.drive_state_y = 1
    return f


class Feed:
    """Drives a monitor cycle by cycle with a frames object the test mutates."""

    def __init__(self, hw: HwConfig, state: State = State.BALANCE) -> None:
        self.hw = hw
        self.mon = SafetyMonitor(hw, CYCLIC_MESSAGES, NODES)
        self.f = good_frames()
        self.state = state
        self.k = 0
        self.period = hw.control.period_s

    def cycle(self, *, overrun: bool = False, track_err: float = 0.0) -> str | None:
        t = self.k * self.period
        for j in range(len(NODES)):  # heartbeats arrive every cycle unless a test says not
            if self.f.node_state[j] != -2:
                self.f.heartbeat_t[j] = t
        self.k += 1
        return self.mon.check(t, self.state, self.f, overrun=overrun, tracking_error_m=track_err)

    def cycles_until_fault(self, n_max: int, **kw: object) -> tuple[int, str]:
        for n in range(1, n_max + 1):
            r = self.cycle(**kw)  # type: ignore[arg-type]
            if r is not None:
                return n, r
        raise AssertionError(f"no fault within {n_max} cycles")


def test_healthy_frames_pass_for_a_long_time(hw: HwConfig) -> None:
    feed = Feed(hw)
    for _ in range(2000):
        assert feed.cycle() is None


def test_tilt_and_tilt_rate_limits(hw: HwConfig) -> None:
    lim = math.radians(hw.safety.tilt_limit_deg)
    feed = Feed(hw)
    feed.f.phi_y = -lim * 0.999
    assert feed.cycle() is None
    feed.f.phi_y = -lim * 1.001
    assert feed.cycle().startswith("tilt_limit")
    feed = Feed(hw)
    rlim = math.radians(hw.safety.tilt_rate_limit_dps)
    feed.f.dphi_x = rlim * 0.999
    assert feed.cycle() is None
    feed.f.dphi_x = rlim * 1.001
    assert feed.cycle().startswith("tilt_rate_limit")
    # not while the robot is not being balanced (it may be leaning on its stand)
    feed = Feed(hw, State.ARMED)
    feed.f.phi_x = lim * 1.5
    assert feed.cycle() is None


def test_sensor_timeout_after_the_configured_cycles(hw: HwConfig) -> None:
    feed = Feed(hw)
    feed.f.fresh[2] = False
    n, reason = feed.cycles_until_fault(100)
    assert n == hw.safety.sensor_timeout_cycles
    assert reason.startswith("sensor_timeout") and "DRIVE_X_STATUS" in reason


def test_stale_frames_after_the_configured_cycles(hw: HwConfig) -> None:
    feed = Feed(hw)
    feed.f.fresh[0] = False
    feed.f.stale[0] = True
    n, reason = feed.cycles_until_fault(100)
    assert n == hw.safety.stale_limit_cycles
    assert reason.startswith("stale") and "IMU_ANGLES" in reason


def test_one_good_frame_resets_the_timeout(hw: HwConfig) -> None:
    feed = Feed(hw)
    limit = hw.safety.sensor_timeout_cycles
    for _ in range(5):
        feed.f.fresh[1] = False
        for _ in range(limit - 1):
            assert feed.cycle() is None
        feed.f.fresh[1] = True
        assert feed.cycle() is None


def test_crc_budget_is_per_sliding_second(hw: HwConfig) -> None:
    budget = hw.safety.crc_error_budget
    cycles_per_s = round(hw.control.rate_hz)
    feed = Feed(hw)
    # exactly the budget within one second: fine, forever
    for k in range(3 * cycles_per_s):
        feed.f.crc_errors = 1 if k % cycles_per_s < budget else 0
        assert feed.cycle() is None
    # one more inside the window: fault
    feed = Feed(hw)
    for _k in range(budget):
        feed.f.crc_errors = 1
        assert feed.cycle() is None
    feed.f.crc_errors = 1
    assert feed.cycle().startswith("crc_error_budget")


@pytest.mark.parametrize(
    ("bits", "dstate", "expect"),
    [(1 << 1, 1, "overtemp"), (1 << 3, 0, "watchdog"), (0, 2, "DriveState=fault")],
)
def test_drive_fault_bits(hw: HwConfig, bits: int, dstate: int, expect: str) -> None:
    feed = Feed(hw, State.INIT)  # even before arming: a faulted drive is never used
    feed.f.fault_bits_y = bits
    feed.f.drive_state_y = dstate
    r = feed.cycle()
    assert r.startswith("drive_fault") and "drive_y" in r and expect in r


def test_heartbeat_timeout_and_node_fault(hw: HwConfig) -> None:
    feed = Feed(hw)
    assert feed.cycle() is None
    feed.f.node_state[1] = -2  # test marker: stop refreshing drive_x's heartbeat time
    t_last = feed.f.heartbeat_t[1]
    while True:
        r = feed.cycle()
        if r is not None:
            break
    t_fault = (feed.k - 1) * feed.period
    assert r.startswith("heartbeat_timeout") and "drive_x" in r
    # the first cycle on which more than heartbeat_timeout_s have passed
    silent_s = t_fault - t_last
    assert (
        hw.safety.heartbeat_timeout_s
        < silent_s
        <= hw.safety.heartbeat_timeout_s + feed.period * 1.01
    )
    feed = Feed(hw)
    feed.f.node_state[0] = 4
    assert feed.cycle().startswith("node_fault: imu")


def test_overrun_budget_in_a_row_and_per_second(hw: HwConfig) -> None:
    feed = Feed(hw)
    n, reason = feed.cycles_until_fault(100, overrun=True)
    assert n == hw.safety.overrun_in_a_row and reason.startswith("overrun_in_a_row")
    # isolated overruns: fault when more than overrun_per_second fall within one second
    feed = Feed(hw)
    per_s = hw.safety.overrun_per_second
    cycles_per_s = round(hw.control.rate_hz)
    every = cycles_per_s // (per_s + 1)
    reason = None
    for k in range(2 * cycles_per_s):
        reason = feed.cycle(overrun=(k % every == 0))
        if reason:
            break
    assert reason is not None and reason.startswith("overrun_rate")
    assert k == per_s * every  # the (per_s + 1)-th overrun


@pytest.mark.parametrize(
    ("attr", "value"),
    [
        ("phi_x", math.nan),
        ("phi_y", math.radians(32.5)),
        ("dphi_y", math.inf),
        ("dphi_x", math.radians(-301.0)),
        ("dtheta_x", 31.0),
        ("theta_y", math.nan),
    ],
)
def test_nan_and_out_of_range_values(hw: HwConfig, attr: str, value: float) -> None:
    feed = Feed(hw, State.ARMED)
    setattr(feed.f, attr, value)
    assert feed.cycle().startswith("sensor_invalid_value")


def test_foreign_sender_wrong_sender_and_estop(hw: HwConfig) -> None:
    feed = Feed(hw, State.INIT)
    feed.f.foreign_id, feed.f.foreign_sender = 0x101, 9
    assert feed.cycle().startswith("foreign_command: frame id 0x101 from sender 9")
    feed = Feed(hw)
    feed.f.wrong_sender_id, feed.f.wrong_sender = 0x181, 7
    assert feed.cycle().startswith("wrong_sender")
    feed = Feed(hw)
    feed.f.estop_sender = 3
    assert feed.cycle().startswith("estop_received: emergency stop from node 3")


def test_tracking_error_only_while_tracking(hw: HwConfig) -> None:
    lim = hw.safety.max_tracking_error_m
    assert Feed(hw, State.BALANCE).cycle(track_err=2 * lim) is None
    assert Feed(hw, State.TRACK).cycle(track_err=0.99 * lim) is None
    assert Feed(hw, State.TRACK).cycle(track_err=1.01 * lim).startswith("tracking_error")
    assert Feed(hw, State.HOLD).cycle(track_err=1.01 * lim).startswith("tracking_error")


@settings(max_examples=200, deadline=None)
@given(
    angles=st.lists(
        st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=4, max_size=4
    )
)
def test_any_non_finite_measurement_is_caught(hw: HwConfig, angles: list[float]) -> None:
    """Property: whatever the values, a NaN/inf among them is reported (never passes)."""
    feed = Feed(hw, State.ARMED)
    feed.f.phi_x, feed.f.phi_y, feed.f.dphi_x, feed.f.dtheta_y = angles
    r = feed.cycle()
    if not all(math.isfinite(v) for v in angles):
        assert r is not None and r.startswith("sensor_invalid_value")


def _meta(hw: HwConfig, **model_changes: float) -> dict:
    model = {**hw.model.as_dict(), **model_changes}
    return {"model": model, "rate_hz": hw.control.rate_hz}


def test_plan_model_mismatch_is_refused(hw: HwConfig) -> None:
    check_plan_matches_model(_meta(hw), hw, "p.npz")  # same model: accepted
    with pytest.raises(PlanError, match="m_body_kg"):
        check_plan_matches_model(_meta(hw, m_body_kg=hw.model.m_body_kg * 1.2), hw, "p.npz")
    bad_rate = {**_meta(hw), "rate_hz": 1000.0}
    with pytest.raises(PlanError, match="rate_hz"):
        check_plan_matches_model(bad_rate, hw, "p.npz")
    with pytest.raises(PlanError, match=r"meta\.model"):
        check_plan_matches_model({"rate_hz": 500.0}, hw, "p.npz")


def test_stop_before_arming_is_not_a_sensor_timeout(hw: HwConfig) -> None:
    # Ctrl-C while still waiting for the nodes: INIT → STOP with sensors missing.
    feed = Feed(hw, State.INIT)
    feed.f.fresh[2] = False
    for _ in range(3 * hw.safety.sensor_timeout_cycles):
        assert feed.cycle() is None
    feed.state = State.STOP
    for _ in range(3 * hw.safety.sensor_timeout_cycles):
        assert feed.cycle() is None
    # … but once the robot was armed, a STOP still watches its sensors.
    feed = Feed(hw, State.BALANCE)
    assert feed.cycle() is None
    feed.state = State.STOP
    feed.f.fresh[2] = False
    n, reason = feed.cycles_until_fault(100)
    assert n == hw.safety.sensor_timeout_cycles and reason.startswith("sensor_timeout")
