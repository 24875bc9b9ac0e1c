"""Real-time mode: the simulator runs on its own thread (its own clock), the controller
keeps absolute deadlines on the monotonic clock — like on the robot, in one process.

No wall-clock assertions (timing is measured by tools/bench_loop.py); this checks that the
run completes without FAULT and that the real-time bookkeeping is consistent.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.app.session import SessionOptions, run_session
from ballbot_rt.config import HwConfig, config_to_dict
from ballbot_rt.planner.planfile import Plan
from ballbot_rt.runtime.loop import RunSpec
from ballbot_rt.runtime.rtsetup import RtOptions
from ballbot_rt.runtime.states import State
from ballbot_rt.runtime.telemetry import load_telemetry

#: A whole-process pause of the host (seen on this 2-vCPU VM every ~10 runs: 50–70 ms in
#: which neither the loop nor the simulator thread runs) trips the simulated drives'
#: 50 ms watchdog — correctly: a real drive would stop too. Such a run may be repeated,
#: but only when its telemetry proves the pause; any other FAULT fails at once.
ATTEMPTS = 3
TIMING_REASONS = ("drive_fault: drive_x reports watchdog", "drive_fault: drive_y reports watchdog",
                  "sensor_timeout", "overrun_in_a_row", "overrun_rate")  # fmt: skip


def _host_pause_ms(res) -> float:
    a = res.telemetry.arrays()
    return float(max(a["lateness_ns"].max(), a["collect_ns"].max())) / 1e6


def _run_real_time(hw: HwConfig, plan_1m: Plan, log_dir: Path):
    return run_session(
        SessionOptions(
            cfg=hw,
            spec=RunSpec(plan=plan_1m, lockstep=False, hold_s=1.0),
            plan_path="plans/1m_diag.npz",
            sim=True,
            log_dir=log_dir,
            install_signal_handlers=False,
            # as `run --sim`: SCHED_FIFO where permitted (warns and goes on if refused), the
            # garbage collector frozen and off for the run (a full collection of this test
            # process's heap pauses for tens of ms: longer than the drive watchdog), no
            # mlockall
            rt=RtOptions(priority=50, lock_memory=False, gc_freeze=True),
        )
    )


def test_real_time_sim_completes_1m_diag(hw: HwConfig, plan_1m: Plan, tmp_path: Path) -> None:
    for attempt in range(ATTEMPTS):
        res = _run_real_time(hw, plan_1m, tmp_path / f"attempt{attempt}")
        if res.exit_code == 0:
            break
        fault = res.summary["fault"]
        pause_ms = _host_pause_ms(res)
        # only a proven host pause longer than the watchdog / stall budget excuses a FAULT
        assert fault["reason"].startswith(TIMING_REASONS), fault
        assert pause_ms > 1e3 * hw.drive.watchdog_s * 0.8 or "overrun" in fault["reason"], (
            f"timing FAULT without a host pause (longest stall {pause_ms:.1f} ms): {fault}"
        )
    else:
        pytest.fail(f"{ATTEMPTS} real-time runs in a row hit host pauses; last: {fault}")
    s = res.summary
    assert res.exit_code == 0, s["fault"]
    assert s["end"] == "completed" and not s["lockstep"]
    a = res.telemetry.arrays()
    assert set(np.unique(a["state"])) >= {State.BALANCE, State.TRACK, State.HOLD, State.STOP}
    # deadlines are absolute: t is a multiple of the period; skipped periods explain the gaps
    period = hw.control.period_s
    steps = np.round(np.diff(a["t"]) / period).astype(int)
    assert np.allclose(np.diff(a["t"]), steps * period, atol=1e-9)
    assert np.array_equal(steps - 1, a["skipped_periods"][:-1])
    assert np.all(a["lateness_ns"] >= 0) and np.all(a["compute_ns"] > 0)
    assert s["timing_us"]["compute"]["p50"] is not None
    assert s["frames"]["logged"] >= 7 * s["cycles"]  # SYNC + 4 answers + 2 commands per cycle
    assert s["max_tracking_error_m"] <= 0.03
    assert {st["name"]: st["ok"] for st in s["rt_setup"]}["gc"]
    assert gc.isenabled()  # restored after the run
    # --sim gives the Python simulator thread 80 % of the period to answer (it is slower
    # than the robot's nodes); everything else is the committed configuration
    assert s["config"]["safety"]["sensor_deadline_fraction"] == 0.8
    assert s["config"]["control"] == config_to_dict(hw.control)


def test_sigint_is_a_controlled_stop(hw: HwConfig, tmp_path: Path) -> None:
    """SIGINT mid-run → STOP (current ramped down, drives disabled), files written, exit 0."""
    timer = threading.Timer(1.0, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        res = run_session(  # 10 simulated minutes: the signal surely arrives mid-run
            SessionOptions(
                cfg=hw,
                spec=RunSpec(plan=None, balance_duration_s=600.0, lockstep=True),
                mode="balance",
                sim=True,
                log_dir=tmp_path,
            )
        )
    finally:
        timer.cancel()
    s = res.summary
    assert res.exit_code == 0 and s["end"] == "SIGINT" and s["final_state"] == "STOP"
    a = res.telemetry.arrays()
    stop = np.flatnonzero(a["state"] == State.STOP)
    assert stop.size and a["t"][-1] < 600.0
    # the STOP ramp: |current| scaled down to 0 over stop_ramp_s, then the drives are off
    ramp = round(hw.safety.stop_ramp_s / hw.control.period_s)
    assert stop.size >= ramp
    assert a["enable"][-1] == 0 and np.all(a["current_cmd"][-2:] == 0.0)
    assert s["sim_truth"]["drives_enabled"] == [False, False]
    assert (res.run_dir / "can.log").is_file() and (res.run_dir / "telemetry.npz").is_file()
    assert len(a["t"]) == s["cycles"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_internal_error_still_writes_the_run_dir(hw: HwConfig, tmp_path: Path, monkeypatch) -> None:
    """A bug inside the loop: the drives are commanded off, the run dir is complete, the
    exception propagates (→ exit 1 from the CLI)."""
    from ballbot_rt.sim.nodes import SimulatedRobot

    real_poll = SimulatedRobot.poll
    calls = {"n": 0}

    def failing_poll(self, timeout_s: float = 0.0) -> int:
        calls["n"] += 1
        if calls["n"] == 400:
            raise RuntimeError("injected bug")
        return real_poll(self, timeout_s)

    monkeypatch.setattr(SimulatedRobot, "poll", failing_poll)
    with pytest.raises(RuntimeError, match="injected bug"):
        run_session(
            SessionOptions(
                cfg=hw,
                spec=RunSpec(plan=None, balance_duration_s=5.0, lockstep=True),
                mode="balance",
                sim=True,
                log_dir=tmp_path,
                install_signal_handlers=False,
            )
        )
    (run_dir,) = tmp_path.iterdir()
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["end"] == "internal_error" and "injected bug" in s["fault"]["reason"]
    a, _ = load_telemetry(run_dir / "telemetry.npz")
    # two polls per cycle: the 400th is cycle 199's second — cycles 0..198 completed
    assert len(a["t"]) == s["cycles"] == 199
    assert (run_dir / "can.log").is_file()
