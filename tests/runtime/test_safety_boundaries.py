"""Safety monitor edges the mutation run (tools/mutate.py) found untested.

Each limit is inclusive (a value exactly at the limit is still fine, the next one up is
not), the sliding windows span exactly one second at any rate, a sentinel-free id or
sender (0 is a valid CAN id and node id) still trips its check, and the monitor's own
counters count every event.
"""

from __future__ import annotations

import math

import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.runtime.safety import SafetyMonitor, _Window
from ballbot_rt.runtime.states import State

from .conftest import CYCLIC_MESSAGES, tweak
from .test_safety import NODES, Feed


@pytest.mark.parametrize("n", [1, 2, 7])
def test_window_sums_exactly_the_last_n_counts(n: int) -> None:
    w = _Window(n)
    pushed: list[int] = []
    for k in range(5 * n + 3):
        count = (k * 7) % 5
        pushed.append(count)
        assert w.push(count) == sum(pushed[-n:]), (n, k)
        assert w.total == sum(pushed[-n:])


def test_crc_window_at_500_hz_is_exactly_one_second(hw: HwConfig) -> None:
    budget = hw.safety.crc_error_budget
    cycles_per_s = round(hw.control.rate_hz)
    # the budget at cycle 0 and one more error in the last cycle of the same second: fault
    feed = Feed(hw)
    feed.f.crc_errors = budget
    assert feed.cycle() is None
    feed.f.crc_errors = 0
    for _ in range(cycles_per_s - 2):
        assert feed.cycle() is None
    feed.f.crc_errors = 1
    r = feed.cycle()
    assert r is not None and r.startswith("crc_error_budget"), r
    # … one cycle later the first errors have left the window: fine
    feed = Feed(hw)
    feed.f.crc_errors = budget
    assert feed.cycle() is None
    feed.f.crc_errors = 0
    for _ in range(cycles_per_s - 1):
        assert feed.cycle() is None
    feed.f.crc_errors = 1
    assert feed.cycle() is None


def test_crc_window_is_one_second_at_a_slow_rate(hw: HwConfig) -> None:
    """At 1 Hz one second is one cycle: the budget applies to each cycle alone."""
    cfg = tweak(hw, control={"rate_hz": 1.0})
    budget = cfg.safety.crc_error_budget
    mon = SafetyMonitor(cfg, CYCLIC_MESSAGES, NODES)
    f = Feed(cfg).f
    for k in range(5):
        f.heartbeat_t = [float(k)] * len(NODES)
        f.crc_errors = budget
        assert mon.check(float(k), State.ARMED, f, overrun=False, tracking_error_m=0.0) is None
    f.crc_errors = budget + 1
    r = mon.check(5.0, State.ARMED, f, overrun=False, tracking_error_m=0.0)
    assert r is not None and r.startswith("crc_error_budget")


def test_the_monitor_counts_every_crc_error_and_overrun(hw: HwConfig) -> None:
    feed = Feed(hw)
    for k in range(20):
        feed.f.crc_errors = k % 3 % 2  # 0, 1, 0, 0, 1, 0 …: below the budget
        assert feed.cycle(overrun=(k % 4 == 0)) is None
    assert feed.mon.crc_errors_total == sum(k % 3 % 2 for k in range(20))
    assert feed.mon.overruns_total == 5


def _at(hw: HwConfig, state: State, **values: float) -> str | None:
    feed = Feed(hw, state)
    for name, v in values.items():
        setattr(feed.f, name, v)
    return feed.cycle()


@pytest.mark.parametrize("attr", ["phi_x", "phi_y"])
def test_tilt_limit_is_inclusive(hw: HwConfig, attr: str) -> None:
    lim = math.radians(hw.safety.tilt_limit_deg)
    for sign in (1.0, -1.0):
        assert _at(hw, State.BALANCE, **{attr: sign * lim}) is None
        r = _at(hw, State.BALANCE, **{attr: sign * math.nextafter(lim, math.inf)})
        assert r is not None and r.startswith("tilt_limit"), r


@pytest.mark.parametrize("attr", ["dphi_x", "dphi_y"])
def test_tilt_rate_limit_is_inclusive(hw: HwConfig, attr: str) -> None:
    lim = math.radians(hw.safety.tilt_rate_limit_dps)
    for sign in (1.0, -1.0):
        assert _at(hw, State.TRACK, **{attr: sign * lim}) is None
        r = _at(hw, State.TRACK, **{attr: sign * math.nextafter(lim, math.inf)})
        assert r is not None and r.startswith("tilt_rate_limit"), r


def _plausible_limits(hw: HwConfig) -> dict[str, float]:
    s = hw.safety
    amax = math.radians(s.sensor_max_angle_deg)
    rmax = math.radians(s.sensor_max_rate_dps)
    bmax = s.sensor_max_ball_speed_radps
    return {
        "phi_x": amax, "phi_y": amax, "dphi_x": rmax, "dphi_y": rmax,
        "dtheta_x": bmax, "dtheta_y": bmax,
    }  # fmt: skip


@pytest.mark.parametrize("attr", ["phi_x", "phi_y", "dphi_x", "dphi_y", "dtheta_x", "dtheta_y"])
def test_plausible_value_ranges_are_inclusive(hw: HwConfig, attr: str) -> None:
    limit = _plausible_limits(hw)[attr]
    # ARMED: the tilt limits do not apply yet, only the plausibility ranges
    for sign in (1.0, -1.0):
        assert _at(hw, State.ARMED, **{attr: sign * limit}) is None
        r = _at(hw, State.ARMED, **{attr: sign * math.nextafter(limit, math.inf)})
        assert r is not None and r.startswith("sensor_invalid_value"), r


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"foreign_id": 0, "foreign_sender": 1}, "foreign_command"),
        ({"wrong_sender_id": 0, "wrong_sender": 0}, "wrong_sender"),
        ({"estop_sender": 0}, "estop_received"),
    ],
    ids=["foreign_id_0", "wrong_sender_id_0", "estop_from_node_0"],
)
def test_id_and_node_zero_are_real_ids(hw: HwConfig, fields: dict, reason: str) -> None:
    """-1 means "none": CAN id 0x000 and node id 0 must trip the check like any other."""
    r = _at(hw, State.BALANCE, **fields)
    assert r is not None and r.startswith(reason), r


def test_imu_angles_are_checked_even_when_the_rates_frame_is_missing(hw: HwConfig) -> None:
    amax = math.radians(hw.safety.sensor_max_angle_deg)
    feed = Feed(hw, State.ARMED)
    feed.f.fresh[1] = False  # IMU_RATES lost this cycle; IMU_ANGLES arrived
    feed.f.fresh_mask = 0b1101
    feed.f.phi_y = 1.5 * amax
    r = feed.cycle()
    assert r is not None and r.startswith("sensor_invalid_value") and "IMU_ANGLES" in r, r


def test_a_plan_without_a_model_value_is_refused(hw: HwConfig) -> None:
    from ballbot_rt.errors import PlanError
    from ballbot_rt.runtime.safety import check_plan_matches_model

    model = hw.model.planar_dict()  # what a plan depends on: Table I
    meta = {"model": dict(model), "rate_hz": hw.control.rate_hz}
    check_plan_matches_model(meta, hw, "p.npz")  # the control: complete, it passes
    assert "i_body_yaw_kgm2" not in model  # the yaw inertia is not a plan's concern
    for name in model:
        for bad in (None, "1.0", True):
            broken = {**meta, "model": {k: v for k, v in model.items() if k != name}}
            if bad is not None:
                broken["model"][name] = bad
            with pytest.raises(PlanError, match=rf"meta\.model\.{name}"):
                check_plan_matches_model(broken, hw, "p.npz")
