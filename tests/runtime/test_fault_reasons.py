"""Every :class:`FaultReason`, end to end: its FAULT text and its ESTOP code on the wire.

For each member a lockstep run is made to trip exactly that check (a simulator fault, a
frame injected on the bus, a config, a stalled clock, a bus or code failure); the test
reads ``can.log`` back with cantools and the DBC and checks that the first ESTOP on the
wire carries the member's ``Reason`` code, in the cycle that detected it. A member
without a trigger here fails the test: a new check cannot ship without its wire test.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.constants import EstopReason, NodeState
from ballbot_rt.runtime.clocks import SimulatedClock
from ballbot_rt.runtime.loop import Stall
from ballbot_rt.runtime.reasons import Fault, FaultReason
from ballbot_rt.sim import nodes as sim_nodes

from .conftest import hook_controller_bus, session, tweak

T_INJECT_S = 1.0  # the robot is balancing by then (arming takes ≈ 0.2 s)
ROGUE_SENDER = 9  # a node id no configured node has


def _inject_after(monkeypatch: pytest.MonkeyPatch, action: Callable[[Any], None]) -> None:
    """After every simulator poll from T_INJECT_S on, ``action(robot)`` (frames on its bus)."""
    original = sim_nodes.SimulatedRobot.poll

    def poll(self: Any, timeout_s: float = 0.0) -> int:
        n = original(self, timeout_s)
        if self.t_s >= T_INJECT_S:
            action(self)
        return n

    monkeypatch.setattr(sim_nodes.SimulatedRobot, "poll", poll)


def _send(robot: Any, name: str, counter: int, sender: int, *values: Any) -> None:
    mc = robot.codec[name]
    robot.bus.send(mc.message(mc.encode(counter, sender, *values)))


def _wrong_sender(mp: pytest.MonkeyPatch, hw: HwConfig) -> dict[str, Any]:
    angles = Codec.from_config(hw).schedule.answers[0]
    _inject_after(
        mp, lambda r: _send(r, angles, max(r.sync_counter, 0), ROGUE_SENDER, 0.0, 0.0, 0.0, 1)
    )
    return {}


def _imu_invalid(mp: pytest.MonkeyPatch, hw: HwConfig) -> dict[str, Any]:
    original = sim_nodes.SimulatedRobot.poll

    def poll(self: Any, timeout_s: float = 0.0) -> int:
        if self.t_s >= T_INJECT_S:  # the IMU clears its "valid" bit from now on
            mp.setattr(sim_nodes, "IMU_STATUS_VALID", 0)
        return original(self, timeout_s)

    mp.setattr(sim_nodes.SimulatedRobot, "poll", poll)
    return {}


def _node_fault(mp: pytest.MonkeyPatch, hw: HwConfig) -> dict[str, Any]:
    hb = Codec.from_config(hw).schedule.heartbeats["imu"]
    imu = hw.can.nodes["imu"]
    _inject_after(mp, lambda r: _send(r, hb, 0, imu, int(NodeState.FAULT)))
    return {}


def _estop_received(mp: pytest.MonkeyPatch, hw: HwConfig) -> dict[str, Any]:
    estop = Codec.from_config(hw).schedule.estop
    imu = hw.can.nodes["imu"]
    _inject_after(mp, lambda r: _send(r, estop, 1, imu, int(EstopReason.OPERATOR)))
    return {}


def _bus_error(mp: pytest.MonkeyPatch, hw: HwConfig) -> dict[str, Any]:
    def recv(link: Any) -> None:
        if link._t >= T_INJECT_S:
            raise can.CanError("injected receive failure")

    hook_controller_bus(mp).on_recv = recv
    return {}


def _internal_error(mp: pytest.MonkeyPatch, hw: HwConfig) -> dict[str, Any]:
    def recv(link: Any) -> None:  # a bug on the loop's path (not a CanError)
        if link._t >= T_INJECT_S:
            raise ZeroDivisionError("injected bug on the loop's path")

    hook_controller_bus(mp).on_recv = recv
    return {"expect_raise": ZeroDivisionError}


def _stall(every: int, periods: float) -> Callable[[pytest.MonkeyPatch, HwConfig], dict]:
    def make(mp: pytest.MonkeyPatch, hw: HwConfig) -> dict[str, Any]:
        ms = periods * 1e3 * hw.control.period_s
        return {
            "lockstep": False,
            "clock": SimulatedClock(start_ns=10**9),
            "stalls": (Stall(at_s=T_INJECT_S, ms=ms, every=every),),
        }

    return make


def _sim(fault: str, **changes: Any) -> Callable[[pytest.MonkeyPatch, HwConfig], dict]:
    return lambda mp, hw: {"faults": (fault,), "changes": changes}


TRIGGERS: dict[FaultReason, Callable[[pytest.MonkeyPatch, HwConfig], dict[str, Any]]] = {
    FaultReason.TILT_LIMIT: _sim(
        "push@1:torque=1500,duration=0.4", safety={"tilt_rate_limit_dps": 1000.0}
    ),
    FaultReason.TILT_RATE_LIMIT: _sim("push@1:torque=3000,duration=0.05"),
    FaultReason.SENSOR_TIMEOUT: _sim("silent@1:node=drive_x"),
    FaultReason.STALE: _sim("stale@1:node=imu"),
    FaultReason.CRC_ERROR_BUDGET: _sim("corrupt@1:rate=0.1"),
    FaultReason.WRONG_SENDER: _wrong_sender,
    FaultReason.FOREIGN_COMMAND: _sim("spoof@1"),
    FaultReason.DRIVE_FAULT: _sim("drive_fault@1:node=drive_y,bit=overtemp"),
    FaultReason.IMU_INVALID: _imu_invalid,
    FaultReason.SENSOR_INVALID_VALUE: _sim("nan@1:node=imu,signal=Pitch"),
    FaultReason.HEARTBEAT_TIMEOUT: _sim("drop@1:node=imu,msg=HEARTBEAT_IMU"),
    FaultReason.NODE_FAULT: _node_fault,
    FaultReason.ESTOP_RECEIVED: _estop_received,
    FaultReason.OVERRUN_IN_A_ROW: _stall(1, 2.5),
    FaultReason.OVERRUN_RATE: _stall(3, 1.5),
    FaultReason.TRACKING_ERROR: lambda mp, hw: {
        "changes": {"safety": {"max_tracking_error_m": 1e-4}},
        "plan": True,
    },
    FaultReason.ARM_TIMEOUT: lambda mp, hw: {
        "changes": {"sim": {"initial_tilt_deg": [4.0, 0.0]}, "safety": {"arm_timeout_s": 0.5}}
    },
    FaultReason.BUS_ERROR: _bus_error,
    FaultReason.INTERNAL_ERROR: _internal_error,
}


def test_every_reason_has_a_trigger_and_its_own_estop_code() -> None:
    assert set(TRIGGERS) == set(FaultReason)
    # No check goes out as UNSPECIFIED; the code is a value of the DBC's ESTOP.Reason.
    for reason in FaultReason:
        assert reason.estop is not EstopReason.UNSPECIFIED, reason
        assert reason.description and reason.key == reason.name.lower()


def _estops(run_dir: Path, hw: HwConfig) -> list[tuple[float, int, int]]:
    """(timestamp, Reason, Counter) of every controller ESTOP in can.log (cantools)."""
    db = cantools.database.load_file(str(hw.dbc_path))
    estop = db.get_message_by_name("ESTOP")
    out = []
    with can.CanutilsLogReader(run_dir / "can.log") as reader:
        for m in reader:
            if m.arbitration_id == estop.frame_id:
                d = estop.decode(m.data, decode_choices=False)
                if d["Sender"] != hw.can.nodes["controller"]:
                    continue  # e.g. the injected ESTOP of another node
                out.append((m.timestamp, int(d["Reason"]), int(d["Counter"])))
    return out


@pytest.mark.parametrize("reason", list(FaultReason), ids=lambda r: r.key)
def test_fault_reason_on_the_wire(
    hw: HwConfig,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    plan_1m: Any,
    reason: FaultReason,
) -> None:
    how = TRIGGERS[reason](monkeypatch, hw)
    cfg = tweak(hw, **how.pop("changes", {})) if how.get("changes") else hw
    how.pop("changes", None)
    plan = plan_1m if how.pop("plan", False) else None
    expect_raise = how.pop("expect_raise", None)
    kwargs: dict[str, Any] = {"faults": how.pop("faults", ()), **how}
    if plan is None:
        kwargs["balance_duration_s"] = 2.5
    else:
        kwargs.update(settle_s=0.5, hold_s=0.5)
    if expect_raise is not None:
        with pytest.raises(expect_raise):
            session(cfg, tmp_path, plan=plan, **kwargs)
        (run_dir,) = tmp_path.iterdir()
        import json

        summary = json.loads((run_dir / "summary.json").read_text())
    else:
        res = session(cfg, tmp_path, plan=plan, **kwargs)
        run_dir, summary = res.run_dir, res.summary
        assert res.exit_code == 3
    text = summary["fault"]["reason"]
    assert text.startswith(reason.key + ":"), text
    estops = _estops(run_dir, cfg)
    assert estops, "no ESTOP on the wire"
    assert estops[0][1] == int(reason.estop), (estops[0], reason.estop)
    if reason is FaultReason.INTERNAL_ERROR:
        return  # the loop is gone after the exception: one ESTOP, no next cycle
    # the ESTOP is repeated once in the next cycle, with the same reason
    assert len(estops) >= 2 and estops[1][1] == int(reason.estop)


def test_fault_text_keeps_its_reason() -> None:
    f = Fault(FaultReason.STALE, "IMU_RATES repeated for 5 cycles")
    assert f == "stale: IMU_RATES repeated for 5 cycles" and f.reason is FaultReason.STALE
    import pickle

    g = pickle.loads(pickle.dumps(f))
    assert g == f and g.reason is FaultReason.STALE
