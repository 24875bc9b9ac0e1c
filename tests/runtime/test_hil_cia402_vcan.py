"""Hardware-in-the-loop of the CiA 402 profile over kernel SocketCAN (``pytest -m vcan``;
CI runs it in tools/vcan-vm), as test_hil_odrive_vcan.py does for ODrive: the controller
(``ballbot-rt run --hw hw_config/cia402.yaml``) and the simulated CiA 402 drives
(``canopen.LocalNode`` on hw_config/cia402_drive.eds, hosted by ``ballbot-rt sim``) are
separate processes on vcan — kernel filters, separate schedulers, the SDO configuration
as real transfers through the kernel, and a real ``can.log`` decoded with the PDO layout
``canopen`` reads from the EDS.

Both processes start at once (their imports take a minute each under tools/vcan-vm), the
controller gated: it runs its command only once the simulator says it is running, so its
SDO bring-up finds the drives; both in lockstep, on the short 0.1 m diagonal.
"""

from __future__ import annotations

import json
import signal
import struct
import time
from collections import Counter
from pathlib import Path

import can
import canopen
import pytest

from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.planner.planfile import save_plan
from ballbot_rt.protocol import cia402 as co

from ..vcan_support import REPO, VCAN, VCAN_MARKS, CliProcess, cli_processes

pytestmark = VCAN_MARKS

CIA_YAML = REPO / "hw_config" / "cia402.yaml"
GOAL_XY = (0.1, 0.1)
START_TIMEOUT_S = 300.0
RUN_TIMEOUT_S = 900.0
EXIT_TIMEOUT_S = 120.0
PLAN_TOLERANCE_M = 0.01
TRACKING_TOLERANCE_M = 0.03


@pytest.fixture(scope="module")
def cfg() -> HwConfig:
    return load_config(CIA_YAML)


@pytest.fixture(scope="module")
def plan_path(cfg: HwConfig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from ballbot_rt.planner.optimize import plan_static

    path = tmp_path_factory.mktemp("plan") / "hil_cia402_0.1m.npz"
    save_plan(plan_static(cfg, (0.0, 0.0), GOAL_XY), path)
    return path


def _bus_args(yaml: Path = CIA_YAML) -> list[str]:
    return ["--hw", str(yaml), "--interface", "socketcan", "--channel", VCAN]


#: hw_config/cia402.yaml's values → the real-time-drives test's (see _slow_host_yaml)
SLOW_HOST = {
    "heartbeat_period_s: 0.1\n": "heartbeat_period_s: 0.01\n",
    "heartbeat_consumer_ms: 250 ": "heartbeat_consumer_ms: 10000 ",
}


def _slow_host_yaml(tmp_path: Path) -> Path:
    """cia402.yaml for a lockstep controller against real-time drives on a slow host.

    The controller's heartbeat goes out every ``can.heartbeat_period_s`` of *controller*
    time (every 50 cycles at 0.1 s), the drives' heartbeat consumers count *wall* time:
    under tools/vcan-vm a lockstep cycle takes 10–800 ms of wall time, so 50 cycles are
    seconds and the drives' 250 ms consumer would fault them before the controller arms.
    Here the heartbeat goes every 5 cycles and the consumer waits 10 s; the robot's
    values stay in hw_config/cia402.yaml (docs/DESIGN.md §9.2).
    """
    text = CIA_YAML.read_text()
    for old, new in SLOW_HOST.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    p = tmp_path / "cia402_slow_host.yaml"
    p.write_text(text)
    (tmp_path / "ballbot.dbc").write_bytes((REPO / "hw_config" / "ballbot.dbc").read_bytes())
    return p


#: What the controller imports (ballbot-rt run/balance on socketcan, cia402 profile): its
#: gated start (CliProcess ``preload``) imports them while the simulator starts.
CONTROLLER_PRELOAD = (
    "numpy",
    "cantools",
    "canopen",
    "can.interfaces.socketcan",
    "ballbot_rt.app.session",
    "ballbot_rt.app.robot",
    "ballbot_rt.protocol.profiles.cia402",
    "ballbot_rt.protocol.cia402_setup",
    "ballbot_rt.runtime.recorder",
)


def _start(
    procs: list[CliProcess],
    log_dir: Path,
    name: str,
    args: list[str],
    preload: tuple[str, ...] | None = None,
) -> CliProcess:
    p = CliProcess(name, args, log_dir, preload=preload)
    procs.append(p)
    return p


def _run_dir(log_dir: Path) -> Path:
    dirs = [d for d in (log_dir / "runs").iterdir() if d.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


def _pdo_formats() -> dict[str, str]:
    """PDO name → struct format of its mapped objects, read from the EDS by canopen."""
    od = canopen.import_od(str(co.EDS_PATH))
    fmt = {8: "B", 16: "H", 32: "I"}
    out = {}
    for pdo in co.PDOS:
        f = "<"
        for obj in pdo.objects:
            var = od[obj]
            c = fmt[len(var)]
            f += c.lower() if var.data_type in canopen.objectdictionary.SIGNED_TYPES else c
        out[pdo.name] = f
    return out


def _can_log(run_dir: Path, cfg: HwConfig) -> Counter[str]:
    """Frame kinds in can.log: the project's by can.ids, the rest by the CiA 402 id plan."""
    own = {cfg.can.ids[n]: n for n in ("ESTOP", "IMU_ANGLES", "IMU_RATES",
                                       "HEARTBEAT_CONTROLLER", "HEARTBEAT_IMU")}  # fmt: skip
    nodes = tuple(a.node_id for a in cfg.drives.axes.values())
    plan = co.cia402_can_ids(nodes, cfg.drives.cia402.controller_node_id)
    fmts = _pdo_formats()
    pdo_of = {}
    for n in nodes:
        d = co.Cia402Ids.for_node(n)
        pdo_of.update({d.rpdo1: "RPDO1", d.tpdo1: "TPDO1", d.tpdo2: "TPDO2"})
    names: Counter[str] = Counter()
    with can.CanutilsLogReader(run_dir / "can.log") as reader:
        for msg in reader:
            fid = msg.arbitration_id
            assert not msg.is_remote_frame
            if fid in own:
                names[own[fid]] += 1
                continue
            assert fid in plan, f"0x{fid:03X} is neither ours nor CiA 402's"
            if fid == co.COB_ID_SYNC:
                assert len(msg.data) == 1
                names["SYNC"] += 1
            elif fid in pdo_of:
                struct.unpack(fmts[pdo_of[fid]], bytes(msg.data))
                names[pdo_of[fid]] += 1
            else:
                names[plan[fid].split(" (")[0].split()[-1]] += 1
    return names


def test_controller_and_cia402_drives_reach_the_goal(
    cfg: HwConfig, plan_path: Path, tmp_path: Path
) -> None:
    with cli_processes(tmp_path) as procs:
        sim = _start(procs, tmp_path, "sim", ["sim", *_bus_args(), "--lockstep"])
        ctl = _start(
            procs,
            tmp_path,
            "controller",
            ["run", *_bus_args(), "--lockstep", "--plan", str(plan_path),
             "--log-dir", str(tmp_path / "runs")],
            CONTROLLER_PRELOAD,
        )  # fmt: skip
        sim.wait_for_output("running", START_TIMEOUT_S)
        assert "drive profile cia402" in sim.stdout()
        ctl.open_gate()  # its SDO bring-up needs the drives on the bus
        rc = ctl.wait(RUN_TIMEOUT_S)
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(EXIT_TIMEOUT_S) == 0
        assert rc == 0, "the controller did not complete the plan"

        run_dir = _run_dir(tmp_path)
        s = json.loads((run_dir / "summary.json").read_text())
        assert (s["interface"], s["channel"], s["lockstep"]) == ("socketcan", VCAN, True)
        assert s["end"] == "completed" and s["fault"] is None
        assert s["final_position_error_m"] <= PLAN_TOLERANCE_M
        assert s["max_tracking_error_m"] <= TRACKING_TOLERANCE_M
        assert s["bus_load"]["profile"] == "cia402"

        names = _can_log(run_dir, cfg)
        cycles = s["cycles"]
        assert names["SYNC"] == cycles and "ESTOP" not in names and "EMCY" not in names
        assert names["RPDO1"] == names["TPDO1"] == names["TPDO2"] == 2 * cycles
        assert names["request"] > 0 and names["request"] == names["response"]  # SDO
        assert names["heartbeat"] > 0 and names["NMT"] >= 1


def test_killing_the_controller_faults_the_drives_by_their_heartbeat_consumer(
    tmp_path: Path,
) -> None:
    """The drives in real time (their heartbeat consumer on their own clock), the
    controller killed while ARMED: each drive sends EMCY 0x8130 (heartbeat error).

    With the slow-host heartbeat settings (:func:`_slow_host_yaml`): the EMCY comes 10 s
    after the kill."""
    cfg = load_config(CIA_YAML)
    nodes = [a.node_id for a in cfg.drives.axes.values()]
    tpdo1 = {co.Cia402Ids.for_node(n).tpdo1: n for n in nodes}
    emcy = {co.Cia402Ids.for_node(n).emcy: n for n in nodes}
    bus = can.Bus(
        interface="socketcan",
        channel=VCAN,
        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (*tpdo1, *emcy)],
    )
    try:
        with cli_processes(tmp_path) as procs:
            yaml = _slow_host_yaml(tmp_path)
            sim = _start(procs, tmp_path, "sim", ["sim", *_bus_args(yaml)])
            ctl = _start(
                procs,
                tmp_path,
                "controller",
                ["balance", *_bus_args(yaml), "--lockstep", "--duration", "600",
                 "--log-dir", str(tmp_path / "runs")],
                CONTROLLER_PRELOAD,
            )  # fmt: skip
            sim.wait_for_output("running", START_TIMEOUT_S)
            ctl.open_gate()
            armed: set[int] = set()
            lost: set[int] = set()
            killed = False
            end = time.monotonic() + START_TIMEOUT_S
            while len(lost) < len(nodes):
                assert time.monotonic() < end, f"armed {armed}, lost {lost}"
                msg = bus.recv(1.0)
                if msg is None:
                    continue
                if msg.arbitration_id in tpdo1 and len(msg.data) == 6:
                    sw, _pos = struct.unpack("<Hi", bytes(msg.data))
                    if co.decode_power_state(sw) is co.PowerState.OPERATION_ENABLED:
                        armed.add(tpdo1[msg.arbitration_id])
                if not killed and armed == set(nodes):
                    ctl.proc.kill()
                    killed = True
                if killed and msg.arbitration_id in emcy and len(msg.data) == 8:
                    code, _reg, _ = co.decode_emcy(bytes(msg.data))
                    if code == co.EMCY_HEARTBEAT_ERROR:
                        lost.add(emcy[msg.arbitration_id])
            assert ctl.wait(EXIT_TIMEOUT_S) == -signal.SIGKILL
            sim.send_signal(signal.SIGTERM)
            assert sim.wait(EXIT_TIMEOUT_S) == 0
    finally:
        bus.shutdown()
