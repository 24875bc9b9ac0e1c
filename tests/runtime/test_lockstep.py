"""The must-show closed-loop runs: controller + simulator in lockstep on a virtual bus.

All with the committed hw_config: Table I Coulomb and viscous friction on, IMU noise on
(``sim.imu_noise_deg``, ``sim.imu_rate_noise_dps``), encoder quantisation. Positions are
checked against the simulator's *truth* (the plant state), not only against what the
controller measured.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.app.session import SessionResult
from ballbot_rt.config import HwConfig
from ballbot_rt.planner.planfile import Plan
from ballbot_rt.runtime.states import State
from ballbot_rt.runtime.telemetry import load_telemetry

from .conftest import session, tweak


def test_the_simulation_has_friction_and_noise_on(hw: HwConfig) -> None:
    assert hw.sim.friction and hw.sim.friction_scale == 1.0
    assert hw.model.d_coulomb_nm == 4.39 and hw.model.d_viscous_nms == 0.1772
    assert hw.sim.imu_noise_deg > 0.0 and hw.sim.imu_rate_noise_dps > 0.0


def truth_xy(res: SessionResult, hw: HwConfig) -> np.ndarray:
    return np.array(res.summary["sim_truth"]["position_m"])


def goal_xy(res: SessionResult) -> np.ndarray:
    """Where the plan ends: its last reference, in the run's frame."""
    a = res.telemetry.arrays()
    hold = np.flatnonzero(a["state"] == State.HOLD)
    return a["pos_ref"][hold[-1]]


def assert_plan_executed(res: SessionResult, plan: Plan, hw: HwConfig) -> None:
    s = res.summary
    assert res.exit_code == 0, s["fault"]
    assert s["end"] == "completed" and s["final_state"] == "STOP"
    assert s["hold_s"] == 5.0  # final error is taken 5 s after t_f
    assert s["final_position_error_m"] <= 0.01
    assert s["max_tracking_error_m"] <= 0.03
    plan_tilt = math.degrees(np.abs(plan.phi).max())
    assert s["plan_max_tilt_deg"] == pytest.approx(plan_tilt)
    assert s["max_tilt_deg"] <= plan_tilt + 1.0
    assert s["max_current_a"] <= s["current_limit_a"] <= hw.limits.max_current_a
    # truth: the ball really is at the goal (the plan is relative to the start, ≈ 0)
    start = np.array([0.0, 0.0])
    assert np.linalg.norm(truth_xy(res, hw) - (start + plan.pos[-1])) <= 0.01
    assert np.linalg.norm(goal_xy(res) - plan.pos[-1]) <= 1e-3  # the reference was the plan
    # nothing lost: one telemetry row per cycle run
    a, _ = load_telemetry(res.run_dir / "telemetry.npz")
    assert len(a["t"]) == s["cycles"] == res.result.cycles
    assert np.allclose(np.diff(a["t"]), hw.control.period_s)


@pytest.fixture(scope="module")
def diag_runs(hw: HwConfig, plan_1m: Plan, tmp_path_factory) -> tuple[SessionResult, SessionResult]:
    """1m_diag twice (same seed): the must-show run and its reproduction."""
    first = session(hw, tmp_path_factory.mktemp("diag1"), plan=plan_1m)
    second = session(hw, tmp_path_factory.mktemp("diag2"), plan=plan_1m)
    return first, second


def test_1m_diag(diag_runs, plan_1m: Plan, hw: HwConfig) -> None:
    assert_plan_executed(diag_runs[0], plan_1m, hw)


def test_two_lockstep_runs_are_bit_identical(diag_runs) -> None:
    (a, meta_a), (b, meta_b) = (load_telemetry(r.run_dir / "telemetry.npz") for r in diag_runs)
    assert meta_a == meta_b
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        assert a[name].tobytes() == b[name].tobytes(), name
    # the wall-clock columns are zero in lockstep (simulated time), not left out
    for name in ("lateness_ns", "collect_ns", "compute_ns", "skipped_periods"):
        assert not a[name].any(), name
    # and the simulator noise is really on: the measured tilt differs from cycle to cycle
    assert np.unique(a["phi"][:, 0]).size > 100


def test_arc(hw: HwConfig, plan_arc: Plan, tmp_path: Path) -> None:
    res = session(hw, tmp_path, plan=plan_arc)
    assert_plan_executed(res, plan_arc, hw)


def test_balance_60_s_drifts_less_than_1_cm(hw: HwConfig, tmp_path: Path) -> None:
    res = session(hw, tmp_path, balance_duration_s=60.0)
    s = res.summary
    assert res.exit_code == 0, s["fault"]
    assert s["state_durations_s"]["BALANCE"] == pytest.approx(60.0, abs=0.01)
    assert np.linalg.norm(truth_xy(res, hw)) <= 0.01
    a = res.telemetry.arrays()
    bal = a["state"] == State.BALANCE
    assert np.abs(a["pos"][bal]).max() <= 0.01


@pytest.mark.parametrize("scale", [1.2, 0.8], ids=["plus20%", "minus20%"])
def test_mass_inertia_mismatch_and_frame_loss(
    hw: HwConfig, plan_1m: Plan, tmp_path: Path, scale: float
) -> None:
    """The plant is ±20 % heavier/more inert than the controller believes; 1 % of all
    frames (every node, every message) are lost."""
    cfg = tweak(hw, sim={"mass_scale": scale, "inertia_scale": scale})
    res = session(cfg, tmp_path, plan=plan_1m, faults=("drop@0:rate=0.01",))
    s = res.summary
    assert res.exit_code == 0, s["fault"]
    assert s["frames"]["missing"] > 0  # the loss really happened
    assert np.linalg.norm(truth_xy(res, cfg) - plan_1m.pos[-1]) <= 0.03


def test_lockstep_with_the_simulator_on_another_thread_is_identical(
    hw: HwConfig, tmp_path: Path
) -> None:
    """`run --lockstep` without --sim (the vcan arrangement: `ballbot-rt sim --lockstep` as
    its own process) waits for each cycle's frames instead of polling; the simulator sees the
    same frames in the same order, so the telemetry equals the in-process lockstep run's."""
    import threading

    from ballbot_rt.app.session import SessionOptions, run_session
    from ballbot_rt.protocol.bus import open_bus
    from ballbot_rt.runtime.loop import RunSpec
    from ballbot_rt.sim.nodes import SimulatedRobot

    inproc = session(hw, tmp_path / "a", balance_duration_s=1.0)
    channel = f"ext-lockstep-{id(tmp_path)}"
    robot_bus = open_bus(hw.can, interface="virtual", channel=channel)
    robot = SimulatedRobot(robot_bus, hw, lockstep=True)
    stop = threading.Event()
    thread = threading.Thread(target=robot.run, args=(stop,), daemon=True)
    thread.start()
    try:
        ext = run_session(
            SessionOptions(
                cfg=hw,
                spec=RunSpec(plan=None, balance_duration_s=1.0, lockstep=True),
                mode="balance",
                interface="virtual",
                channel=channel,
                log_dir=tmp_path / "b",
                install_signal_handlers=False,
            )
        )
    finally:
        stop.set()
        thread.join(timeout=5)
        robot_bus.shutdown()
    assert ext.exit_code == 0, ext.summary["fault"]
    a, _ = load_telemetry(inproc.run_dir / "telemetry.npz")
    b, _ = load_telemetry(ext.run_dir / "telemetry.npz")
    for name in a:
        assert a[name].tobytes() == b[name].tobytes(), name


@pytest.mark.parametrize("faults", [(), ("drop@0.5:rate=0.05", "corrupt@0.8:node=imu,rate=0.2")])
def test_lockstep_transport_changes_nothing(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, faults: tuple[str, ...]
) -> None:
    """The in-process lockstep run's transport (shared read-only frames, docs/DESIGN.md §5.8)
    against python-can's virtual bus (our InProcessBus copies): the same telemetry, the
    same can.log frames in the same order, the same simulator statistics."""
    from ballbot_rt.app import session as session_mod
    from ballbot_rt.protocol.inproc import LockstepBus

    fast = session(hw, tmp_path / "fast", balance_duration_s=1.5, faults=faults)
    assert isinstance(fast.robot.bus, LockstepBus)
    real_open_bus = session_mod.open_bus
    monkeypatch.setattr(
        session_mod, "open_bus", lambda *a, lockstep=False, **kw: real_open_bus(*a, **kw)
    )
    slow = session(hw, tmp_path / "slow", balance_duration_s=1.5, faults=faults)
    assert not isinstance(slow.robot.bus, LockstepBus)
    a, _ = load_telemetry(fast.run_dir / "telemetry.npz")
    b, _ = load_telemetry(slow.run_dir / "telemetry.npz")
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].tobytes() == b[name].tobytes(), name

    def frames(res: SessionResult) -> list[str]:  # "ID#DATA R", without time and channel
        return [ln.split(" ", 2)[2] for ln in (res.run_dir / "can.log").read_text().splitlines()]

    assert frames(fast) == frames(slow) and len(frames(fast)) > 1000
    assert fast.summary["sim_truth"]["stats"] == slow.summary["sim_truth"]["stats"]
    assert fast.summary["frames"] == slow.summary["frames"]


def test_lockstep_loop_runs_without_the_cyclic_gc_and_restores_it(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """docs/DESIGN.md §5.8: gc frozen and off for the lockstep loop, as before afterwards."""
    import gc

    from ballbot_rt.runtime.loop import ControlLoop

    seen: list[tuple[bool, int]] = []
    run = ControlLoop.run

    def spy(self: ControlLoop):  # type: ignore[no-untyped-def]
        seen.append((gc.isenabled(), gc.get_freeze_count()))
        return run(self)

    monkeypatch.setattr(ControlLoop, "run", spy)
    assert gc.isenabled()
    res = session(hw, tmp_path, balance_duration_s=0.3)
    assert res.exit_code == 0
    assert seen[0][0] is False and seen[0][1] > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0
