"""The ODrive CANSimple profile end to end (docs/DESIGN.md §9.3): the committed robot
config ``hw_config/odrive.yaml`` against the simulated ODrive boards, in lockstep.

* the 1 m diagonal reaches the goal within today's tolerances, and ``can.log`` holds
  only CANSimple drive frames (decoded with cantools and hw_config/odrive.dbc) plus the
  project's IMU / SYNC / heartbeat / ESTOP frames;
* every injected ODrive fault → FAULT with a named reason, and the detecting cycle puts
  ``Estop`` and ``Set_Axis_State IDLE`` to both boards (and zero torque) on the wire;
* a board whose own watchdog is off is refused before anything is armed.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from ballbot_rt.app.check import check_bus
from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.errors import FaultError
from ballbot_rt.planner.planfile import load_plan
from ballbot_rt.protocol.profiles import odrive as od

from .conftest import PLANS, REPO, session, tweak

ODRIVE_YAML = REPO / "hw_config" / "odrive.yaml"
OD_DB = cantools.database.load_file(str(od.DEFAULT_DBC))


@pytest.fixture(scope="module")
def odcfg() -> HwConfig:
    return load_config(ODRIVE_YAML)


def _frames(run_dir: Path) -> list[can.Message]:
    with can.CanutilsLogReader(run_dir / "can.log") as reader:
        return list(reader)


def _cycles(cfg: HwConfig, run_dir: Path) -> list[list[tuple[str, int, Any]]]:
    """can.log cut at the controller's SYNCs: per cycle (ODrive message, node, signals)."""
    db = cantools.database.load_file(str(cfg.dbc_path))
    sync_id = cfg.can.ids["SYNC"]
    estop_id = cfg.can.ids["ESTOP"]
    cycles: list[list[tuple[str, int, Any]]] = []
    for msg in _frames(run_dir):
        fid = msg.arbitration_id
        if fid == sync_id:
            cycles.append([])
            continue
        if not cycles:
            continue
        if fid == estop_id:
            sig = db.get_message_by_frame_id(fid).decode(bytes(msg.data), decode_choices=False)
            cycles[-1].append(("ESTOP", sig["Sender"], sig))
            continue
        node, cmd = od.split_id(fid)
        if node in (16, 17):
            m = OD_DB.get_message_by_frame_id(cmd)
            sig = None if msg.is_remote_frame else m.decode(bytes(msg.data), decode_choices=False)
            cycles[-1].append((m.name + (" RTR" if msg.is_remote_frame else ""), node, sig))
    return cycles


@pytest.mark.slow
def test_1m_diag_on_odrive_boards(odcfg: HwConfig, tmp_path: Path) -> None:
    plan = load_plan(PLANS / "1m_diag.npz", rate_hz=odcfg.control.rate_hz, limits=odcfg.limits)
    res = session(odcfg, tmp_path, plan=plan, settle_s=1.0, hold_s=5.0)
    s = res.summary
    assert res.exit_code == 0 and s["end"] == "completed", s["fault"]
    assert s["final_position_error_m"] <= 0.01
    assert s["max_tracking_error_m"] <= 0.03

    # can.log: the project's IMU/SYNC/heartbeat/ESTOP ids, everything else CANSimple of
    # the two configured boards, decodable with odrive.dbc.
    ids = odcfg.can.ids
    own = {
        ids[n]
        for n in (
            "SYNC",
            "ESTOP",
            "IMU_ANGLES",
            "IMU_RATES",
            "HEARTBEAT_CONTROLLER",
            "HEARTBEAT_IMU",
        )
    }
    names: dict[str, int] = {}
    for msg in _frames(res.run_dir):
        fid = msg.arbitration_id
        if fid in own:
            assert not msg.is_remote_frame
            continue
        node, cmd = od.split_id(fid)
        assert node in (16, 17), f"frame 0x{fid:03X} is neither ours nor an ODrive board's"
        m = OD_DB.get_message_by_frame_id(cmd)
        if msg.is_remote_frame:
            assert m.name == "Get_Encoder_Estimates"
            key = m.name + " RTR"
        else:
            m.decode(bytes(msg.data))  # raises on a frame the DBC does not describe
            key = m.name
        names[key] = names.get(key, 0) + 1
    cycles = s["cycles"]
    # per cycle and board: one request, one answer, one torque command
    assert names["Get_Encoder_Estimates RTR"] == 2 * cycles
    assert names["Get_Encoder_Estimates"] == 2 * cycles
    assert names["Set_Input_Torque"] == 2 * cycles
    # bring-up, and the mode once more at arming
    assert names["Set_Controller_Mode"] == 4 and names["Clear_Errors"] == 2
    assert names["Heartbeat"] > 0 and "Estop" not in names
    assert set(names) <= {
        "Get_Encoder_Estimates RTR", "Get_Encoder_Estimates", "Set_Input_Torque",
        "Set_Controller_Mode", "Clear_Errors", "Set_Axis_State", "Heartbeat", "RxSdo", "TxSdo",
    }  # fmt: skip
    assert s["bus_load"]["profile"] == "odrive"


CASES = [
    # id, simulator fault, reason, text in the reason
    ("axis_error", "axis_error@1:node=drive_x,error=dc_bus_under_voltage", "drive_fault", "DC_BUS_UNDER_VOLTAGE"),
    ("watchdog_expired", "axis_error@1:node=drive_y,error=watchdog_timer_expired", "drive_fault", "WATCHDOG_TIMER_EXPIRED"),
    ("drive_fault_bit", "drive_fault@1:node=drive_y,bit=overtemp", "drive_fault", "MOTOR_OVER_TEMP"),
    ("disarm", "disarm@1:node=drive_x", "drive_fault", "left CLOSED_LOOP_CONTROL"),
    ("heartbeat_loss", "heartbeat_loss@1:node=drive_y", "heartbeat_timeout", "drive_y"),
    ("deaf", "deaf@1:node=drive_x", "sensor_timeout", "DRIVE_X_STATUS"),
    ("silent", "silent@1:node=drive_y", "sensor_timeout", "DRIVE_Y_STATUS"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("fault", "reason", "text"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_odrive_fault_stops_both_boards_in_the_detecting_cycle(
    odcfg: HwConfig, tmp_path: Path, fault: str, reason: str, text: str
) -> None:
    res = session(odcfg, tmp_path, faults=(fault,), balance_duration_s=2.0)
    s = res.summary
    assert res.exit_code == 3 and s["final_state"] == "FAULT", s["fault"]
    assert s["fault"]["reason"].split(":", 1)[0] == reason, s["fault"]["reason"]
    assert text in s["fault"]["reason"]
    k = s["fault"]["cycle"]
    cycles = _cycles(odcfg, res.run_dir)
    assert len(cycles) == s["cycles"]
    for i in range(k):  # nothing stopped the boards before the detection
        assert not any(n == "Estop" for n, _, _ in cycles[i]), i
    det = cycles[k]
    for node in (16, 17):
        assert ("Estop", node, {}) in det, f"cycle {k}: no Estop to node {node}"
        idle = [sg for n, nd, sg in det if n == "Set_Axis_State" and nd == node]
        assert idle and all(sg["Axis_Requested_State"] == int(od.AxisState.IDLE) for sg in idle)
        torque = [sg for n, nd, sg in det if n == "Set_Input_Torque" and nd == node]
        assert torque == [{"Input_Torque": 0.0}]
    assert any(n == "ESTOP" for n, _, _ in det)  # the project's, for every other node
    for c in cycles[k + 1 :]:  # no torque and no arming afterwards
        for n, _nd, sg in c:
            if n == "Set_Input_Torque":
                assert sg["Input_Torque"] == 0.0
            if n == "Set_Axis_State":
                assert sg["Axis_Requested_State"] != int(od.AxisState.CLOSED_LOOP_CONTROL)


def test_a_board_with_its_watchdog_off_is_refused_before_arming(
    odcfg: HwConfig, tmp_path: Path
) -> None:
    cfg = tweak(odcfg, sim={"faults": [_spec("watchdog_off", node="drive_y")]})
    with pytest.raises(
        FaultError, match=r"refusing to arm: drive_y: the drive's own watchdog is off"
    ):
        session(cfg, tmp_path, balance_duration_s=1.0)
    assert not list(tmp_path.iterdir())  # nothing written, nothing armed
    r = check_bus(cfg, duration_s=0.3, sim=True)
    assert not r["ok"]
    assert r["drives"]["drive_y"]["watchdog_enabled"] == 0
    assert r["drives"]["drive_x"]["watchdog_enabled"] == 1
    assert r["drives"]["drive_x"]["watchdog_timeout_s"] == pytest.approx(0.05)
    assert r["arming_refused"] == ["drive_y: the drive's own watchdog is off (enable_watchdog = 0)"]


def test_check_reports_each_board(odcfg: HwConfig) -> None:
    r = check_bus(odcfg, duration_s=0.3, sim=True)
    assert r["ok"], r
    for name, node in (("drive_x", 16), ("drive_y", 17)):
        d = r["drives"][name]
        assert (d["profile"], d["node_id"], d["state"], d["error"]) == ("odrive", node, "IDLE", 0)
        assert d["heartbeats"] > 0 and d["active_errors"] == 0 and d["disarm_reason"] == 0
        assert d["watchdog_enabled"] == 1 and d["watchdog_timeout_s"] == pytest.approx(0.05)


def test_the_boards_watchdog_expires_when_the_controller_goes_silent(odcfg: HwConfig) -> None:
    """Armed, then only SYNCs (no frame addressed to the board): after watchdog_timeout_s
    the board disarms with WATCHDOG_TIMER_EXPIRED — the safety case's last line."""
    from ballbot_rt.protocol.bus import open_bus
    from ballbot_rt.protocol.codec import Codec
    from ballbot_rt.sim.nodes import SimulatedRobot

    codec = Codec.from_config(odcfg)
    ctl = open_bus(odcfg.can, interface="virtual", channel="od-wd")
    rbus = open_bus(odcfg.can, interface="virtual", channel="od-wd")
    try:
        robot = SimulatedRobot(rbus, odcfg, lockstep=True, codec=codec)
        sync = codec["SYNC"]
        c = od.ODriveCodec()

        def to_x(cmd: od.Cmd, data: bytes) -> None:
            ctl.send(
                can.Message(arbitration_id=od.frame_id(16, cmd), is_extended_id=False, data=data)
            )

        to_x(od.Cmd.SET_CONTROLLER_MODE, c.encode("Set_Controller_Mode", 1, 1))
        to_x(od.Cmd.SET_AXIS_STATE, c.encode("Set_Axis_State", 8))
        robot.poll()
        board = robot.odrive.boards[0]
        assert board.state == 8
        period = odcfg.control.period_s
        for k in range(60):
            ctl.send(sync.message(sync.encode(k, 1)))
            robot.poll()
            if board.state != 8:
                break
        assert board.error == int(od.ODriveError.WATCHDOG_TIMER_EXPIRED)
        assert board.state == int(od.AxisState.IDLE) and board.current_a == 0.0
        assert k * period == pytest.approx(odcfg.drives.odrive.watchdog_timeout_s, abs=period)
    finally:
        ctl.shutdown()
        rbus.shutdown()


def _spec(kind: str, **args: Any) -> Any:
    from ballbot_rt.config import FaultSpec

    return FaultSpec(kind=kind, at_s=0.0, args=args)


def test_torque_and_encoder_scaling_round_trip(odcfg: HwConfig) -> None:
    """1 A of the controller's current is Kt N·m at the motor; one motor turn is 2π/gear rad."""
    a = od.adapter_from_config(odcfg)
    sent: list[can.Message] = []
    a.send_commands(
        lambda m: sent.append(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data))),
        [2.0, -1.0],
        True,
    )
    tq = [
        struct.unpack("<f", bytes(m.data)[:4])[0]
        for m in sent
        if m.arbitration_id & 0x1F == od.Cmd.SET_INPUT_TORQUE
    ]
    assert tq == [pytest.approx(0.25), pytest.approx(-0.125)]
