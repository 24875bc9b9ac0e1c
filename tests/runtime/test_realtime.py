"""Real-time mode: the simulator runs on its own thread, the controller keeps absolute
deadlines — like on the robot, in one process, on simulated time that stops while the host
freezes the process (issue 14).

No wall-clock assertions (timing is measured by tools/bench_loop.py and tools/soak_sim.py);
this checks that the run completes without FAULT, through a whole-process freeze, and that
the real-time bookkeeping is consistent.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import json
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.app.session import SIM_INPROCESS, SessionOptions, host_stall_lines, run_session
from ballbot_rt.config import HwConfig, config_to_dict
from ballbot_rt.planner.planfile import Plan
from ballbot_rt.runtime.loop import RunSpec
from ballbot_rt.runtime.rtsetup import RtOptions
from ballbot_rt.runtime.states import State
from ballbot_rt.runtime.telemetry import load_telemetry

FREEZE_AT_S = 6.0  # wall time after the start: mid-TRACK of 1m_diag
FREEZE_MS = 200

# A libc call through ctypes.PyDLL keeps the GIL: while it sleeps no Python thread of this
# process runs — the loop and the simulator thread are frozen at once, as by the host.
_LIBC = ctypes.PyDLL(ctypes.util.find_library("c"))


def freeze_whole_process(ms: float) -> None:
    """Freeze every Python thread of this process for ``ms`` (holding the GIL)."""
    _LIBC.usleep(int(ms * 1000))


@pytest.mark.slow
def test_real_time_sim_completes_1m_diag_through_a_host_freeze(
    hw: HwConfig, plan_1m: Plan, tmp_path: Path
) -> None:
    """A 200 ms whole-process freeze mid-run (four times the drives' watchdog): simulated
    time stops with it, the run completes within today's tolerances, and the stall is in
    the summary as a host stall — with the warning that a robot would have faulted."""
    freezer = threading.Timer(FREEZE_AT_S, freeze_whole_process, args=(FREEZE_MS,))
    freezer.start()
    try:
        res = run_session(
            SessionOptions(
                cfg=hw,
                spec=RunSpec(plan=plan_1m, lockstep=False, hold_s=1.0),
                plan_path="plans/1m_diag.npz",
                sim=True,
                log_dir=tmp_path,
                install_signal_handlers=False,
                # as `run --sim`: SCHED_FIFO where permitted (warns and goes on if refused),
                # the garbage collector frozen and off for the run, no mlockall
                rt=RtOptions(priority=50, lock_memory=False, gc_freeze=True),
            )
        )
    finally:
        freezer.cancel()
        freezer.join()
    s = res.summary
    assert res.exit_code == 0, s["fault"]
    assert s["end"] == "completed" and not s["lockstep"]
    assert s["final_position_error_m"] <= 0.01
    assert s["max_tracking_error_m"] <= 0.03
    # the freeze: one event in which both threads were frozen, at the time it happened
    hs = s["host_stalls"]
    assert hs["count"] >= 1 and hs["longest_frozen"] == "whole process"
    assert hs["longest_ms"] >= FREEZE_MS
    assert 1.0 < hs["longest_at_s"] < s["duration_s"]
    assert "would have faulted on hardware" in hs["warning"]
    assert any(e["ms"] == hs["longest_ms"] for e in hs["events"])
    lines = "\n".join(host_stall_lines(s))
    assert "host stalled" in lines and "simulated time paused" in lines and "warning" in lines
    # what the loop saw of it: at most the clock's threshold of lateness (plus scheduling)
    a = res.telemetry.arrays()
    assert set(np.unique(a["state"])) >= {State.BALANCE, State.TRACK, State.HOLD, State.STOP}
    # deadlines are absolute: t is a multiple of the period; skipped periods explain the gaps
    period = hw.control.period_s
    steps = np.round(np.diff(a["t"]) / period).astype(int)
    assert np.allclose(np.diff(a["t"]), steps * period, atol=1e-9)
    assert np.array_equal(steps - 1, a["skipped_periods"][:-1])
    # (on simulated time: a cycle whose compute spans a stopped clock measures 0)
    assert np.all(a["lateness_ns"] >= 0) and np.all(a["compute_ns"] >= 0)
    assert np.median(a["compute_ns"]) > 0
    assert s["timing_us"]["compute"]["p50"] is not None
    assert s["frames"]["logged"] >= 6 * s["cycles"]  # SYNC + 4 answers + the group command
    assert {st["name"]: st["ok"] for st in s["rt_setup"]}["gc"]
    assert gc.isenabled()  # restored after the run
    # --sim's widened budgets are the named profile, recorded; config is the YAML's own
    prof = s["safety_profile"]
    assert prof == SIM_INPROCESS.record(hw) and prof["name"] == "sim-inprocess"
    assert prof["effective"]["sensor_deadline_fraction"] == 0.8
    assert prof["yaml"]["sensor_deadline_fraction"] == hw.safety.sensor_deadline_fraction
    assert s["config"]["safety"] == config_to_dict(hw.safety)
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
