"""Hardware-in-the-loop of the ODrive CANSimple profile over kernel SocketCAN
(``pytest -m vcan``; CI runs it in tools/vcan-vm), as tests/runtime/test_hil_vcan.py does
for the native profile: the controller (``ballbot-rt run --hw hw_config/odrive.yaml``)
and the simulated ODrive boards (``ballbot-rt sim --hw hw_config/odrive.yaml``) are
separate processes on vcan — kernel filters (RTR frames included), separate schedulers,
a real ``can.log`` decoded with cantools and hw_config/odrive.dbc.

The simulator is started first and the controller once it runs, so the controller's
bring-up (Clear_Errors, torque + passthrough, the watchdog read back by endpoint access)
finds the boards; both in lockstep, on the short 0.1 m diagonal of test_hil_vcan.py.
"""

from __future__ import annotations

import json
import signal
import time
from collections import Counter
from pathlib import Path

import can
import cantools
import pytest

from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.planner.planfile import save_plan
from ballbot_rt.protocol.profiles import odrive as od

from ..vcan_support import REPO, VCAN, VCAN_MARKS, CliProcess, cli_processes

pytestmark = VCAN_MARKS

ODRIVE_YAML = REPO / "hw_config" / "odrive.yaml"
GOAL_XY = (0.1, 0.1)
START_TIMEOUT_S = 300.0
RUN_TIMEOUT_S = 900.0
EXIT_TIMEOUT_S = 120.0
PLAN_TOLERANCE_M = 0.01
TRACKING_TOLERANCE_M = 0.03


@pytest.fixture(scope="module")
def cfg() -> HwConfig:
    return load_config(ODRIVE_YAML)


@pytest.fixture(scope="module")
def plan_path(cfg: HwConfig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from ballbot_rt.planner.optimize import plan_static

    path = tmp_path_factory.mktemp("plan") / "hil_odrive_0.1m.npz"
    save_plan(plan_static(cfg, (0.0, 0.0), GOAL_XY), path)
    return path


def _bus_args(yaml: Path = ODRIVE_YAML) -> list[str]:
    return ["--hw", str(yaml), "--interface", "socketcan", "--channel", VCAN]


def _slow_grace_yaml(tmp_path: Path) -> Path:
    """odrive.yaml with arm_grace_s 1 s: a lockstep controller against real-time boards
    may run faster than their 20 ms heartbeat (arming is judged in controller time)."""
    text = ODRIVE_YAML.read_text().replace("arm_grace_s: 0.1 ", "arm_grace_s: 1.0 ")
    assert "arm_grace_s: 1.0" in text
    p = tmp_path / "odrive_slow_grace.yaml"
    p.write_text(text)
    (tmp_path / "ballbot.dbc").write_bytes((REPO / "hw_config" / "ballbot.dbc").read_bytes())
    return p


def _start(procs: list[CliProcess], log_dir: Path, name: str, args: list[str]) -> CliProcess:
    p = CliProcess(name, args, log_dir)
    procs.append(p)
    return p


def _run_dir(log_dir: Path) -> Path:
    dirs = [d for d in (log_dir / "runs").iterdir() if d.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


def _can_log(run_dir: Path, cfg: HwConfig) -> Counter[str]:
    """Frame names in can.log: ours by ballbot.dbc, the boards' by odrive.dbc (cantools)."""
    ours = cantools.database.load_file(str(cfg.dbc_path), strict=True)
    boards = cantools.database.load_file(str(od.DEFAULT_DBC), strict=True)
    nodes = {a.node_id for a in cfg.drives.axes.values()}
    own = {cfg.can.ids[n] for n in ("SYNC", "ESTOP", "IMU_ANGLES", "IMU_RATES",
                                    "HEARTBEAT_CONTROLLER", "HEARTBEAT_IMU")}  # fmt: skip
    names: Counter[str] = Counter()
    with can.CanutilsLogReader(run_dir / "can.log") as reader:
        for msg in reader:
            fid = msg.arbitration_id
            if fid in own:
                names[ours.get_message_by_frame_id(fid).name] += 1
                continue
            node, cmd = od.split_id(fid)
            assert node in nodes, f"0x{fid:03X} is neither ours nor a board's"
            m = boards.get_message_by_frame_id(cmd)
            if msg.is_remote_frame:
                names[m.name + " RTR"] += 1
            else:
                m.decode(bytes(msg.data))
                names[m.name] += 1
    return names


def test_controller_and_odrive_boards_reach_the_goal(
    cfg: HwConfig, plan_path: Path, tmp_path: Path
) -> None:
    with cli_processes(tmp_path) as procs:
        sim = _start(procs, tmp_path, "sim", ["sim", *_bus_args(), "--lockstep"])
        sim.wait_for_output("running", START_TIMEOUT_S)
        assert "drive profile odrive" in sim.stdout()
        ctl = _start(
            procs,
            tmp_path,
            "controller",
            ["run", *_bus_args(), "--lockstep", "--plan", str(plan_path),
             "--log-dir", str(tmp_path / "runs")],
        )  # fmt: skip
        rc = ctl.wait(RUN_TIMEOUT_S)
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(EXIT_TIMEOUT_S) == 0
        assert rc == 0, "the controller did not complete the plan"
        assert "not read back" not in ctl.stderr()  # the bring-up read both watchdogs

        run_dir = _run_dir(tmp_path)
        s = json.loads((run_dir / "summary.json").read_text())
        assert (s["interface"], s["channel"], s["lockstep"]) == ("socketcan", VCAN, True)
        assert s["end"] == "completed" and s["fault"] is None
        assert s["final_position_error_m"] <= PLAN_TOLERANCE_M
        assert s["max_tracking_error_m"] <= TRACKING_TOLERANCE_M
        assert s["bus_load"]["profile"] == "odrive"

        names = _can_log(run_dir, cfg)
        assert "ESTOP" not in names and "Estop" not in names
        cycles = s["cycles"]
        assert names["SYNC"] == cycles
        assert names["Get_Encoder_Estimates RTR"] == names["Set_Input_Torque"] == 2 * cycles
        # every request answered once the boards were up (they were, before the controller)
        assert names["Get_Encoder_Estimates"] == 2 * cycles
        assert names["TxSdo"] == names["RxSdo"] == 4  # two settings × two boards
        assert names["Heartbeat"] > 0 and "HEARTBEAT_DRIVE_X" not in names


def test_killing_the_controller_trips_the_boards_watchdog(cfg: HwConfig, tmp_path: Path) -> None:
    """The boards in real time (their watchdog on their own clock), the controller in
    lockstep killed while ARMED: each board reports WATCHDOG_TIMER_EXPIRED in its heartbeat."""
    hb_ids = {od.frame_id(a.node_id, od.Cmd.HEARTBEAT) for a in cfg.drives.axes.values()}
    bus = can.Bus(
        interface="socketcan",
        channel=VCAN,
        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in hb_ids],
    )
    codec = od.ODriveCodec()
    try:
        with cli_processes(tmp_path) as procs:
            sim = _start(procs, tmp_path, "sim", ["sim", *_bus_args()])
            sim.wait_for_output("running", START_TIMEOUT_S)
            ctl = _start(
                procs,
                tmp_path,
                "controller",
                ["balance", *_bus_args(_slow_grace_yaml(tmp_path)), "--lockstep", "--duration", "600",
                 "--log-dir", str(tmp_path / "runs")],
            )  # fmt: skip
            armed: set[int] = set()
            expired: set[int] = set()
            killed = False
            end = time.monotonic() + START_TIMEOUT_S
            while len(expired) < len(hb_ids):
                assert time.monotonic() < end, f"armed {armed}, expired {expired}"
                msg = bus.recv(1.0)
                if msg is None or len(msg.data) != 8:
                    continue
                err, state, _p, _d = codec.decode("Heartbeat", msg.data)
                if state == od.AxisState.CLOSED_LOOP_CONTROL:
                    armed.add(msg.arbitration_id)
                if not killed and armed == hb_ids:
                    ctl.proc.kill()
                    killed = True
                if killed and err & od.ODriveError.WATCHDOG_TIMER_EXPIRED:
                    assert state == od.AxisState.IDLE
                    expired.add(msg.arbitration_id)
            assert ctl.wait(EXIT_TIMEOUT_S) == -signal.SIGKILL
            sim.send_signal(signal.SIGTERM)
            assert sim.wait(EXIT_TIMEOUT_S) == 0
    finally:
        bus.shutdown()
