"""``app/replay.py``: recorded runs through the real controller again, open loop.

Every frame the controller sends is compared bit for bit (docs/DESIGN.md §10): a lockstep
run, real-time ``--sim`` runs (with overruns: the replay must rebuild their deadlines and
which frames each cycle saw) and FAULT runs reproduce exactly; another gain diverges at the
cycle where it first acts; a tampered command is found at its cycle and signal.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from ballbot_rt.app.replay import load_recording, replay
from ballbot_rt.app.session import SessionOptions, parse_stall, run_session
from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.planner.planfile import load_plan
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.runtime.loop import RunSpec
from ballbot_rt.runtime.states import State

REPO = Path(__file__).resolve().parents[2]
HW_YAML = REPO / "hw_config" / "ballbot.yaml"
PLAN = REPO / "plans" / "1m_diag.npz"


def _run(tmp: Path, cfg: HwConfig, spec: RunSpec, *, faults=(), name="r", mode="run") -> Path:
    res = run_session(
        SessionOptions(
            cfg=cfg,
            spec=spec,
            mode=mode,
            sim=True,
            sim_faults=list(faults),
            log_dir=tmp,
            run_name=name,
            install_signal_handlers=False,
        )
    )
    return res.run_dir


@pytest.fixture(scope="module")
def cfg() -> HwConfig:
    return load_config(HW_YAML)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory, cfg) -> Path:
    plan = load_plan(PLAN, rate_hz=cfg.control.rate_hz)
    spec = RunSpec(plan=plan, settle_s=0.3, hold_s=0.3, lockstep=True)
    return _run(tmp_path_factory.mktemp("lockstep"), cfg, spec, name="diag")


def test_lockstep_run_reproduces_every_frame(lockstep_run) -> None:
    rec = load_recording(lockstep_run)
    res = replay(rec)
    assert res.difference is None
    n = len(rec.t)
    assert res.cycles_recorded == res.cycles_replayed == n > 6000
    # SYNC and the group command every cycle, plus heartbeats
    assert res.frames_compared == len(rec.tx) >= 2 * n
    assert set(State(s).name for s in rec.state) >= {"BALANCE", "TRACK", "HOLD", "STOP"}
    assert np.array_equal(res.current_recorded, res.current_replayed)
    assert np.abs(res.current_recorded).max() > 0.5  # the plan drove real currents


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["spoof@2", "drive_fault@2", "silent@2:node=imu"])
def test_lockstep_fault_run_reproduces_its_estops(tmp_path, cfg, fault) -> None:
    spec = RunSpec(plan=None, balance_duration_s=3.0, lockstep=True)
    d = _run(tmp_path, cfg, spec, faults=[fault], mode="balance")
    rec = load_recording(d)
    assert rec.summary["final_state"] == "FAULT"
    codec = Codec.from_config(rec.cfg)
    estop = codec[codec.schedule.estop].frame_id
    assert sum(1 for i in range(len(rec.tx)) if rec.tx.get(i)[0] == estop) == 2
    res = replay(rec)
    assert res.difference is None and res.cycles_replayed == len(rec.t)


@pytest.mark.slow
def test_real_time_run_with_overruns_reproduces(tmp_path, cfg) -> None:
    # A few 6 ms stalls: overruns and skipped periods the replay clock must rebuild.
    stall = parse_stall("stall@0.8:ms=6,duration=0.05,every=5")
    spec = RunSpec(plan=None, balance_duration_s=1.5, stalls=(stall,))
    d = _run(tmp_path, cfg, spec, mode="balance")
    rec = load_recording(d)
    assert not rec.spec.lockstep and rec.summary["safety_profile"]["name"] == "sim-inprocess"
    assert rec.skipped.sum() > 0  # the premise: this run skipped periods
    res = replay(rec)
    assert res.difference is None, res.difference
    assert res.cycles_replayed == len(rec.t)


@pytest.mark.slow
def test_real_time_fault_run_reproduces(tmp_path, cfg) -> None:
    # A stall every cycle: overrun_in_a_row → FAULT, ESTOP twice.
    spec = RunSpec(plan=None, balance_duration_s=3.0, stalls=(parse_stall("stall@0.8:ms=5"),))
    d = _run(tmp_path, cfg, spec, mode="balance")
    rec = load_recording(d)
    assert rec.summary["final_state"] == "FAULT"
    res = replay(rec)
    assert res.difference is None, res.difference


def _other_yaml(tmp_path: Path, old: str, new: str) -> Path:
    text = HW_YAML.read_text(encoding="utf-8")
    assert text.count(old) == 1
    path = tmp_path / "other.yaml"
    path.write_text(text.replace(old, new), encoding="utf-8")
    shutil.copy(HW_YAML.parent / "ballbot.dbc", tmp_path / "ballbot.dbc")
    return path


def test_changed_balance_gain_diverges_where_it_first_acts(tmp_path, lockstep_run, cfg) -> None:
    kp, kp_new = cfg.control.balance.kp, 1.3 * cfg.control.balance.kp
    other = _other_yaml(tmp_path, f"kp: {kp}", f"kp: {kp_new!r}")
    rec = load_recording(lockstep_run, other)
    assert rec.cfg.control.balance.kp == kp_new
    res = replay(rec)
    d = res.difference
    assert d is not None
    # Before BALANCE the law does not run (0 A); in the first BALANCE cycle the controller
    # starts from reset, so the commands differ by exactly Δkp·e / torque_per_amp, with
    # e = ℓ (sin φ_d − sin φ) the balance error the run recorded (IMU noise: nonzero).
    k0 = int(np.flatnonzero(rec.state == State.BALANCE)[0])
    with np.load(lockstep_run / "telemetry.npz") as z:
        e = cfg.model.l_com_m * (np.sin(z["phi_ref"][k0]) - np.sin(z["phi"][k0]))
    delta_a = np.abs((kp_new - kp) * e / cfg.limits.torque_per_amp_nm)
    assert delta_a.max() > 0.001  # the premise: more than one step of the wire's current
    assert d.cycle == k0 and d.state == "BALANCE"
    axis = 0 if delta_a[0] > 0.001 else 1
    codec = Codec.from_config(cfg)
    assert d.message == codec.schedule.commands[0]  # the group command: both fields
    assert d.signal == ("CurrentX", "CurrentY")[axis]  # the first current that differs
    assert res.differing_cycles > 100
    assert np.nanmax(np.abs(res.current_replayed - res.current_recorded)) > 0.001


def test_tampered_command_is_found_at_its_cycle(tmp_path, lockstep_run, cfg) -> None:
    d = tmp_path / "run"
    shutil.copytree(lockstep_run, d)
    codec = Codec.from_config(cfg)
    cmd = codec[codec.schedule.commands[0]]  # DRIVE_CMD: CurrentY is bits 28..43
    sync = codec[codec.schedule.sync]
    lines = (d / "can.log").read_text().splitlines(keepends=True)
    cycle, target = -1, 4321
    for i, line in enumerate(lines):
        _, _, frame = line.split(" ", 2)
        fid, data = frame.split()[0].split("#")
        if int(fid, 16) == sync.frame_id:
            cycle += 1
        elif int(fid, 16) == cmd.frame_id and cycle == target:
            raw = bytearray(bytes.fromhex(data))
            before = cmd.decode(bytes(raw))[4]
            raw[4] ^= 0x04  # one bit of the y current (bit 34)
            lines[i] = line.replace(data, raw.hex().upper())
            after = cmd.decode(bytes(raw))[4]
            break
    (d / "can.log").write_text("".join(lines))
    res = replay(load_recording(d))
    diff = res.difference
    assert diff is not None and res.differing_cycles == 1
    assert (diff.cycle, diff.message, diff.signal) == (target, cmd.name, "CurrentY")
    assert diff.recorded.startswith(f"{after:.6g}") and diff.replayed.startswith(f"{before:.6g}")
