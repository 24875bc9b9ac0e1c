"""The safe stop as the drives see it: on the wire, in the very cycle that detects a fault.

For each fault kind, decoded from ``can.log`` (cantools + the DBC, not the project's codec):
the cycle k that detects the fault (``summary.fault.cycle``) carries, after its SYNC,
``DRIVE_CMD`` (both drives' fields) with k's SYNC counter, currents 0 and Enable = 0, and
an ESTOP from the controller with the reason's code; cycle k + 1 repeats the ESTOP (next
E2E counter) and again commands zero current, disabled. No ESTOP before cycle k: the
detecting cycle is the first to stop the robot, not a later "repeat".
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ballbot_rt.app.session import SessionResult
from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.constants import EstopReason
from ballbot_rt.runtime.clocks import SimulatedClock
from ballbot_rt.runtime.loop import Stall

from .conftest import session, tweak
from .wire import WireCycle, wire_cycles

T_FAULT = 1.0  # s: the robot balances by then (arming ≈ 0.2 s)

CASES = [
    # id, simulator faults, config changes, extra session args, reason prefix, ESTOP code
    # (None: no dedicated code yet — only "the repeat carries the same code" is checked)
    ("tilt_rate_limit", ("push@1:torque=3000,duration=0.05",), {}, {}, "tilt_rate_limit", EstopReason.TILT_RATE_LIMIT),
    ("sensor_timeout", ("silent@1:node=drive_y",), {}, {}, "sensor_timeout", EstopReason.SENSOR_TIMEOUT),
    ("stale", ("stale@1:node=imu",), {}, {}, "stale", EstopReason.STALE_DATA),
    ("crc_error_budget", ("corrupt@1:rate=0.1",), {}, {}, "crc_error_budget", EstopReason.E2E_ERRORS),
    ("drive_fault", ("drive_fault@1:node=drive_x,bit=encoder",), {}, {}, "drive_fault", EstopReason.DRIVE_FAULT),
    ("heartbeat_timeout", ("drop@1:node=drive_y,msg=HEARTBEAT_DRIVE_Y",), {}, {}, "heartbeat_timeout", EstopReason.HEARTBEAT_LOST),
    ("foreign_command", ("spoof@1",), {}, {}, "foreign_command", EstopReason.E2E_ERRORS),
    ("sensor_invalid_value", ("nan@1:node=imu,signal=Roll",), {}, {}, "sensor_invalid_value", None),
    # the loop's own timing (real-time logic on a simulated clock)
    ("overrun_in_a_row", (), {}, {"stall": 2.5}, "overrun_in_a_row", EstopReason.OVERRUN),
    # the state machine's fault (arming window over), not the monitor's
    ("arm_timeout", (), {"sim": {"initial_tilt_deg": [4.0, 0.0]}, "safety": {"arm_timeout_s": 0.5}}, {}, "arm_timeout", None),
]  # fmt: skip


def _run(
    hw: HwConfig, tmp_path: Path, faults: tuple[str, ...], changes: dict, extra: dict
) -> tuple[HwConfig, SessionResult]:
    cfg = tweak(hw, **changes) if changes else hw
    if "stall" in extra:
        period_ms = 1e3 * cfg.control.period_s
        res = session(
            cfg,
            tmp_path,
            lockstep=False,
            clock=SimulatedClock(start_ns=10**9),
            stalls=(Stall(at_s=T_FAULT, ms=extra["stall"] * period_ms),),
            balance_duration_s=2.0,
        )
    else:
        res = session(cfg, tmp_path, faults=faults, balance_duration_s=2.0)
    return cfg, res


def _assert_stopped(cfg: HwConfig, c: WireCycle, what: str) -> None:
    controller = cfg.can.nodes["controller"]
    name = "DRIVE_CMD"
    cmds = c.named(name, sender=controller)
    assert len(cmds) == 1, f"{what}: {len(cmds)} {name} from the controller"
    cmd = cmds[0]
    assert cmd["Counter"] == c.sync_counter, f"{what}: {name} counter ≠ SYNC counter"
    for field in ("CurrentX", "CurrentY"):
        assert cmd[field] == 0.0, f"{what}: {name} {field} = {cmd[field]} A"
    assert cmd["Enable"] == 0, f"{what}: {name} Enable = 1"


@pytest.mark.parametrize(
    ("faults", "changes", "extra", "reason", "code"),
    [c[1:] for c in CASES],
    ids=[c[0] for c in CASES],
)
def test_detecting_cycle_sends_the_safe_stop_on_the_wire(
    hw: HwConfig,
    tmp_path: Path,
    faults: tuple[str, ...],
    changes: dict,
    extra: dict,
    reason: str,
    code: EstopReason | None,
) -> None:
    cfg, res = _run(hw, tmp_path, faults, changes, extra)
    s = res.summary
    assert res.exit_code == 3 and s["final_state"] == "FAULT", s["fault"]
    assert s["fault"]["reason"].split(":", 1)[0] == reason, s["fault"]["reason"]
    k = s["fault"]["cycle"]
    controller = cfg.can.nodes["controller"]
    cycles = wire_cycles(cfg, res.run_dir)
    assert len(cycles) == s["cycles"], "one SYNC per cycle in can.log"
    assert all(c.sync_counter == i & 0xF for i, c in enumerate(cycles))
    assert k + 1 < len(cycles)

    # Before the detection: no ESTOP from us, and the drives were being driven normally.
    for i in range(k):
        assert not cycles[i].named("ESTOP", sender=controller), f"ESTOP in cycle {i} < {k}"

    # The detecting cycle: zero current, Enable = 0, and the ESTOP — all in cycle k.
    det = cycles[k]
    _assert_stopped(cfg, det, f"detecting cycle {k}")
    first = det.named("ESTOP", sender=controller)
    assert len(first) == 1, f"cycle {k}: {len(first)} ESTOPs from the controller"
    if code is not None:
        assert first[0]["Reason"] == int(code)

    # The next cycle repeats it (the next E2E counter of the ESTOP stream).
    nxt = cycles[k + 1]
    _assert_stopped(cfg, nxt, f"cycle {k + 1}")
    again = nxt.named("ESTOP", sender=controller)
    assert len(again) == 1, f"cycle {k + 1}: {len(again)} ESTOPs (the repeat)"
    assert again[0]["Reason"] == first[0]["Reason"]
    assert again[0]["Counter"] == (first[0]["Counter"] + 1) & 0xF

    # … and the drives stay commanded off to the end of the run, which lingers 2 cycles
    # after the repeat (so the telemetry shows the drives' own status, disabled) and ends.
    for i in range(k + 2, len(cycles)):
        _assert_stopped(cfg, cycles[i], f"cycle {i}")
    assert len(cycles) == k + 4


def test_a_bug_inside_the_loop_still_stops_the_drives_on_the_wire(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An exception in the middle of a cycle: that cycle's commands are zero current with
    Enable = 0 and an ESTOP (INTERNAL_ERROR) follows, before the exception propagates."""
    from ballbot_rt.sim.nodes import SimulatedRobot

    real_poll = SimulatedRobot.poll
    calls = {"n": 0}
    bad_cycle = 199  # two polls per cycle: call 2k + 1 is cycle k's first (after SYNC)

    def failing_poll(self, timeout_s: float = 0.0) -> int:
        calls["n"] += 1
        if calls["n"] == 2 * bad_cycle + 1:
            raise RuntimeError("injected bug")
        return real_poll(self, timeout_s)

    monkeypatch.setattr(SimulatedRobot, "poll", failing_poll)
    with pytest.raises(RuntimeError, match="injected bug"):
        session(hw, tmp_path, balance_duration_s=2.0)
    (run_dir,) = tmp_path.iterdir()
    cycles = wire_cycles(hw, run_dir)
    assert len(cycles) == bad_cycle + 1
    controller = hw.can.nodes["controller"]
    for i in range(bad_cycle):
        assert not cycles[i].named("ESTOP", sender=controller)
    assert any(c.named("DRIVE_CMD")[0]["Enable"] == 1 for c in cycles[:bad_cycle])
    last = cycles[bad_cycle]
    _assert_stopped(hw, last, f"cycle {bad_cycle} (the exception)")
    estops = last.named("ESTOP", sender=controller)
    assert [e["Reason"] for e in estops] == [int(EstopReason.INTERNAL_ERROR)]
