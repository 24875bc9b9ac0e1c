"""The CiA 402 profile end to end (docs/DESIGN.md §9.2): the committed robot config
``hw_config/cia402.yaml`` against the simulated CiA 402 drives (``canopen.LocalNode``
on hw_config/cia402_drive.eds) hosted by the simulator, in lockstep.

* the 1 m diagonal reaches the goal within today's tolerances, and ``can.log`` holds only
  CANopen frames of the two configured drives and the controller (each PDO decoded with
  the mapping the ``canopen`` library reads from the EDS) plus the project's IMU /
  heartbeat / ESTOP frames; the SYNC on 0x080 is the CiA 301 one (DLC 1, counter);
* every injected drive fault → FAULT with a named reason, and the detecting cycle puts
  quick stop (zero torque) to both drives;
* a rejected SDO write at configuration → DriveSetupError (exit 3), nothing armed or
  written; a drive whose heartbeat consumer stays off is refused by run and ``check``.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import can
import canopen
import pytest

from ballbot_rt.app.check import check_bus
from ballbot_rt.config import FaultSpec, HwConfig, load_config
from ballbot_rt.errors import DriveSetupError
from ballbot_rt.planner.planfile import load_plan
from ballbot_rt.protocol import cia402 as co
from ballbot_rt.protocol.profiles import cia402 as prof

from .conftest import PLANS, REPO, session, tweak

CIA_YAML = REPO / "hw_config" / "cia402.yaml"
NODES = (0x21, 0x22)


@pytest.fixture(scope="module")
def cocfg() -> HwConfig:
    return load_config(CIA_YAML)


def _frames(run_dir: Path) -> list[can.Message]:
    with can.CanutilsLogReader(run_dir / "can.log") as reader:
        return list(reader)


def _eds_pdo_formats() -> dict[str, str]:
    """PDO name → struct format of its mapped objects, as canopen reads them from the EDS."""
    od = canopen.import_od(str(co.EDS_PATH))
    fmt = {1: "b", 8: "B", 16: "H", 32: "I"}
    out = {}
    for pdo in co.PDOS:
        f = "<"
        for obj in pdo.objects:
            var = od[obj]
            code = fmt[len(var)]
            f += code.lower() if var.data_type in canopen.objectdictionary.SIGNED_TYPES else code
        out[pdo.name] = f
    return out


def _cycles(cfg: HwConfig, run_dir: Path) -> list[list[tuple[str, int, Any]]]:
    """can.log cut at the SYNCs: per cycle (kind, node, decoded values)."""
    fmts = _eds_pdo_formats()
    by_id: dict[int, tuple[str, int]] = {}
    for n in NODES:
        ids = co.Cia402Ids.for_node(n)
        by_id.update({ids.rpdo1: ("RPDO1", n), ids.tpdo1: ("TPDO1", n), ids.tpdo2: ("TPDO2", n)})
    cycles: list[list[tuple[str, int, Any]]] = []
    for msg in _frames(run_dir):
        fid = msg.arbitration_id
        if fid == co.COB_ID_SYNC:
            cycles.append([])
        elif cycles and fid in by_id:
            name, n = by_id[fid]
            cycles[-1].append((name, n, struct.unpack(fmts[name], bytes(msg.data))))
        elif cycles and fid == cfg.can.ids["ESTOP"]:
            cycles[-1].append(("ESTOP", 0, None))
    return cycles


@pytest.mark.slow
def test_1m_diag_on_cia402_drives(cocfg: HwConfig, tmp_path: Path) -> None:
    plan = load_plan(PLANS / "1m_diag.npz", rate_hz=cocfg.control.rate_hz, limits=cocfg.limits)
    res = session(cocfg, tmp_path, plan=plan, settle_s=1.0, hold_s=5.0)
    s = res.summary
    assert res.exit_code == 0 and s["end"] == "completed", s["fault"]
    assert s["final_position_error_m"] <= 0.01
    assert s["max_tracking_error_m"] <= 0.03
    assert s["bus_load"]["profile"] == "cia402"

    ids = cocfg.can.ids
    project = {
        ids[n]
        for n in ("ESTOP", "IMU_ANGLES", "IMU_RATES", "HEARTBEAT_CONTROLLER", "HEARTBEAT_IMU")
    }
    plan_ids = co.cia402_can_ids(NODES, cocfg.drives.cia402.controller_node_id)
    fmts = _eds_pdo_formats()
    pdo_of = {}
    for n in NODES:
        d = co.Cia402Ids.for_node(n)
        pdo_of.update({d.rpdo1: "RPDO1", d.tpdo1: "TPDO1", d.tpdo2: "TPDO2"})
    counts: dict[str, int] = {}
    sync_counters = []
    for msg in _frames(res.run_dir):
        fid = msg.arbitration_id
        assert not msg.is_remote_frame and not msg.is_extended_id
        if fid in project:
            continue
        assert fid in plan_ids, f"frame 0x{fid:03X} is neither the project's nor CiA 402's"
        role = plan_ids[fid]
        if fid == co.COB_ID_SYNC:
            assert len(msg.data) == 1  # CiA 301 SYNC with counter, never the 2-byte project one
            sync_counters.append(msg.data[0])
        elif fid in pdo_of:
            assert len(msg.data) == struct.calcsize(fmts[pdo_of[fid]])
            struct.unpack(fmts[pdo_of[fid]], bytes(msg.data))
            role = pdo_of[fid]
        elif "EMCY" in role:
            pytest.fail(f"EMCY in a fault-free run: {bytes(msg.data).hex()}")
        counts[role.split(" (")[0].split()[-1]] = counts.get(role.split(" (")[0].split()[-1], 0) + 1
    cycles = s["cycles"]
    assert counts["RPDO1"] == counts["TPDO1"] == counts["TPDO2"] == 2 * cycles
    assert len(sync_counters) == cycles
    assert sync_counters[:17] == [*range(1, 17), 1]
    assert counts["request"] > 0 and counts["response"] > 0  # the SDO configuration
    assert counts["heartbeat"] > 0 and counts["NMT"] >= 1


def _spec(kind: str, **args: Any) -> FaultSpec:
    return FaultSpec(kind=kind, at_s=0.0, args=args)


CASES = [
    ("emcy", "emcy@1:node=drive_x,code=0x2310", "drive_fault", "EMCY 0x2310 (continuous over-current)"),
    ("emcy_y", "emcy@1:node=drive_y,code=0x4310", "drive_fault", "EMCY 0x4310"),
    ("drop_out", "drop_out@1:node=drive_y", "drive_fault", "left OPERATION ENABLED"),
    ("heartbeat_loss", "heartbeat_loss@1:node=drive_x", "heartbeat_timeout", "drive_x"),
    ("silent", "silent@1:node=drive_y", "sensor_timeout", ""),
]  # fmt: skip


@pytest.mark.parametrize(
    ("fault", "reason", "text"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_cia402_fault_quick_stops_both_drives_in_the_detecting_cycle(
    cocfg: HwConfig, tmp_path: Path, fault: str, reason: str, text: str
) -> None:
    res = session(cocfg, tmp_path, faults=(fault,), balance_duration_s=2.0)
    s = res.summary
    assert res.exit_code == 3 and s["final_state"] == "FAULT", s["fault"]
    assert s["fault"]["reason"].split(":", 1)[0] == reason, s["fault"]["reason"]
    assert text in s["fault"]["reason"]
    k = s["fault"]["cycle"]
    cycles = _cycles(cocfg, res.run_dir)
    assert len(cycles) == s["cycles"]
    for i in range(k):  # nothing stopped the drives before the detection
        assert not any(n == "RPDO1" and v[0] == co.Command.QUICK_STOP for n, _, v in cycles[i]), i
    det = cycles[k]
    for node in NODES:
        rpdo = [v for n, nd, v in det if n == "RPDO1" and nd == node]
        assert (int(co.Command.QUICK_STOP), 0) in rpdo, f"cycle {k}: no quick stop to {node:#x}"
        assert all(t == 0 for _cw, t in rpdo)
    assert any(n == "ESTOP" for n, _, _ in det)  # the project's, for the other nodes
    for c in cycles[k + 1 :]:  # no torque and no enable afterwards
        for n, _nd, v in c:
            if n == "RPDO1":
                assert v[1] == 0 and v[0] != co.Command.ENABLE_OPERATION


def test_a_rejected_sdo_write_is_exit_3_before_anything_is_armed(
    cocfg: HwConfig, tmp_path: Path
) -> None:
    cfg = tweak(cocfg, sim={"faults": [_spec("sdo_abort", node="drive_y", index=0x6072)]})
    with pytest.raises(DriveSetupError, match=r"drive y .*0x6072:00.*abort code 0x06090030") as e:
        session(cfg, tmp_path, balance_duration_s=1.0)
    assert e.value.exit_code == 3
    assert not list(tmp_path.iterdir())  # nothing written, nothing armed


def test_a_drive_whose_heartbeat_consumer_stays_off_is_refused(
    cocfg: HwConfig, tmp_path: Path
) -> None:
    cfg = tweak(cocfg, sim={"faults": [_spec("consumer_off", node="drive_x")]})
    with pytest.raises(DriveSetupError, match=r"drive x .*0x1016:01.*reads back 0"):
        session(cfg, tmp_path, balance_duration_s=1.0)
    assert not list(tmp_path.iterdir())
    r = check_bus(cfg, duration_s=0.3, sim=True)
    assert not r["ok"]
    assert r["drives"]["drive_x"]["consumer_ms"] == 0
    assert "heartbeat consumer 0x1016:01 is off" in r["drives"]["drive_x"]["problems"]
    assert r["drives"]["drive_y"]["consumer_ms"] == 250 and not r["drives"]["drive_y"]["problems"]
    assert any(p.startswith("drive_x: heartbeat consumer") for p in r["arming_refused"])


def test_check_reports_each_drive(cocfg: HwConfig) -> None:
    r = check_bus(cocfg, duration_s=0.3, sim=True)
    assert r["ok"], r
    for name, node in (("drive_x", 0x21), ("drive_y", 0x22)):
        d = r["drives"][name]
        assert (d["profile"], d["node_id"], d["state"], d["error"]) == (
            "cia402", node, "SWITCH_ON_DISABLED", 0,
        )  # fmt: skip
        assert d["heartbeats"] > 0 and d["nmt_state"] == co.NmtState.PRE_OPERATIONAL
        assert (d["consumer_node_id"], d["consumer_ms"], d["producer_ms"]) == (0x20, 250, 100)
        assert d["abort_connection"] == co.AbortConnection.FAULT


def test_bus_load_at_500_hz_and_1_khz(cocfg: HwConfig) -> None:
    from ballbot_rt.protocol.codec import Codec

    codec = Codec.from_config(cocfg)
    lo = prof.bus_load(codec, cocfg, 500.0)
    hi = prof.bus_load(codec, cocfg, 1000.0)
    # SYNC + 2 IMU answers + 3 PDOs per drive
    assert lo["frames_per_cycle"] == hi["frames_per_cycle"] == 1 + 2 + 3 * 2
    assert 0 < lo["load_percent"] < hi["load_percent"] < lo["load_percent_worst"] * 2 + 1
    assert hi["load_percent_worst"] < 100.0


def test_the_id_plan_collision_is_refused_naming_both(cocfg: HwConfig) -> None:
    from ballbot_rt.app.robot import check_drive_ids
    from ballbot_rt.errors import ConfigError

    ids = dict(cocfg.can.ids)
    ids["IMU_RATES"] = co.Cia402Ids.for_node(0x21).tpdo1
    cfg = tweak(cocfg, can={"ids": ids})
    with pytest.raises(ConfigError, match=r"drive x TPDO1.*0x1A1.*can.ids.IMU_RATES"):
        check_drive_ids(cfg)


def test_replay_refuses_a_cia402_run_in_one_line(cocfg: HwConfig, tmp_path: Path) -> None:
    from ballbot_rt.app.replay import load_recording
    from ballbot_rt.errors import UsageError

    res = session(cocfg, tmp_path, balance_duration_s=0.2)
    assert res.exit_code == 0, res.summary["fault"]
    with pytest.raises(UsageError, match=r"recorded with drives.profile: cia402"):
        load_recording(res.run_dir)
