"""Hardware-in-the-loop over kernel SocketCAN (``pytest -m vcan``; CI runs it in tools/vcan-vm).

The controller (``ballbot-rt run --hw hw_config/vcan.yaml``) and the simulator
(``ballbot-rt sim --interface socketcan --channel vcan0``) run as separate processes on a
vcan interface: kernel sockets and filters, separate schedulers, a real ``can.log``.

* **Plan.** Emulated under tools/vcan-vm, one lockstep cycle of the two processes takes
  ≈ 10 ms of wall time (≈ 0.1 ms in-process on the host), so the HIL run uses a
  shortened 1m_diag: the static (0, 0) → (0.1 m, 0.1 m) diagonal, planned here with the
  planner API by the README's method (exact, t_f 6.07 s; no committed file to keep in
  sync; in-process it costs a few seconds, a ``ballbot-plan`` subprocess ~1 min in the VM).
  The run keeps the full HOLD: the final error is taken 5 s after t_f, with the in-process
  run's tolerances (tests/runtime/test_lockstep.py).
* **Timing.** Both processes are started together (each spends 20–60 s importing in the
  VM; the controller waits in INIT, one SYNC per ``--lockstep-timeout`` second, until the
  simulator answers). Waits have generous timeouts; nothing asserts on wall-clock time.
  Every failure prints the processes' stdout and stderr.
* **Watchdog.** In lockstep the simulator's time — and with it the drive watchdog — only
  advances per SYNC, so a dead controller would freeze the plant, not trip the
  watchdog. The kill-the-controller test therefore runs the simulator in real time (the
  drives' watchdog on their own clock, like real drives, with the robot's 50 ms) and the
  controller in lockstep (it waits for each cycle's frames: a 500 Hz real-time loop cannot
  keep its deadlines under emulation); it is killed while ARMED (drives enabled at 0 A,
  the plant standing still), before any time mismatch matters.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.planner.planfile import Plan, save_plan
from ballbot_rt.protocol.bus import id_filters, open_bus
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.schedule import OPTIONAL_COMMANDS, OPTIONAL_NODE_MESSAGES
from ballbot_rt.runtime.states import State
from ballbot_rt.runtime.telemetry import load_telemetry

from ..vcan_support import REPO, VCAN, VCAN_MARKS, CliProcess, cli_processes

pytestmark = VCAN_MARKS

#: The optional yaw drive's messages (docs/DESIGN.md §8.8): in the DBC, on the bus only
#: with drive.yaw.
_YAW_DRIVE_MESSAGES = {
    *(m for ms in OPTIONAL_NODE_MESSAGES.values() for m in ms),
    *OPTIONAL_COMMANDS.values(),
}

VCAN_YAML = REPO / "hw_config" / "vcan.yaml"
GOAL_XY = (0.1, 0.1)
START_TIMEOUT_S = 300.0  # process start-up (imports) and the first frames, in the VM
RUN_TIMEOUT_S = 900.0  # the whole HIL run (≈ 6300 lockstep cycles)
EXIT_TIMEOUT_S = 120.0
PLAN_TOLERANCE_M = 0.01  # as tests/runtime/test_lockstep.py
TRACKING_TOLERANCE_M = 0.03


@dataclass(frozen=True)
class ShortPlan:
    plan: Plan
    path: Path


@pytest.fixture(scope="module")
def cfg() -> HwConfig:
    return load_config(VCAN_YAML)


@pytest.fixture(scope="module")
def codec(cfg: HwConfig) -> Codec:
    return Codec.from_config(cfg)


@pytest.fixture(scope="module")
def db(cfg: HwConfig) -> cantools.database.can.Database:
    """cantools' reading of hw_config/ballbot.dbc: the independent decoder of can.log."""
    return cantools.database.load_file(str(cfg.dbc_path), strict=True)


@pytest.fixture(scope="module")
def short_plan(cfg: HwConfig, tmp_path_factory: pytest.TempPathFactory) -> ShortPlan:
    """``ballbot-plan static --to 0.1,0.1`` (exact method), made with the planner API."""
    from ballbot_rt.planner.optimize import plan_static

    plan = plan_static(cfg, (0.0, 0.0), GOAL_XY)
    path = tmp_path_factory.mktemp("plan") / "hil_0.1m_diag.npz"
    save_plan(plan, path)
    return ShortPlan(plan, path)


# --- processes and the bus ------------------------------------------------------------------


def start_sim(procs: list[CliProcess], log_dir: Path, *, lockstep: bool) -> CliProcess:
    args = ["sim", "--interface", "socketcan", "--channel", VCAN]
    p = CliProcess("sim", [*args, "--lockstep"] if lockstep else args, log_dir)
    procs.append(p)
    return p


def start_controller(procs: list[CliProcess], log_dir: Path, *args: str) -> CliProcess:
    """``ballbot-rt CMD --hw hw_config/vcan.yaml --lockstep --log-dir DIR ARGS…``."""
    cmd, *rest = args
    bus = ["--hw", str(VCAN_YAML)] + (["--channel", VCAN] if VCAN != "vcan0" else [])
    p = CliProcess(
        "controller", [cmd, *bus, "--lockstep", "--log-dir", str(log_dir / "runs"), *rest], log_dir
    )
    procs.append(p)
    return p


def the_run_dir(log_dir: Path) -> Path:
    dirs = [d for d in (log_dir / "runs").iterdir() if d.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


@pytest.fixture
def listener(cfg: HwConfig) -> Iterator[Callable[..., can.BusABC]]:
    """``listener(*message names)``: a socketcan handle whose kernel filter passes those."""
    buses: list[can.BusABC] = []

    def make(codec: Codec, *names: str) -> can.BusABC:
        ids = [codec[n].frame_id for n in names]
        bus = open_bus(cfg.can, interface="socketcan", channel=VCAN, can_filters=id_filters(ids))
        buses.append(bus)
        return bus

    yield make
    for b in buses:
        b.shutdown()


def receive_until(
    bus: can.BusABC,
    db: cantools.database.can.Database,
    done: Callable[[str, dict[str, Any]], bool],
    *,
    timeout_s: float,
    alive: tuple[CliProcess, ...] = (),
    what: str,
) -> None:
    """Decode frames (cantools) until ``done(name, signals)``; fail on timeout or if a
    process in ``alive`` exits first."""
    end = time.monotonic() + timeout_s
    while True:
        for p in alive:
            if p.returncode is not None:
                raise AssertionError(f"{p.name} exited ({p.returncode}) while waiting for {what}")
        left = end - time.monotonic()
        if left <= 0:
            raise AssertionError(f"no {what} within {timeout_s:g} s")
        msg = bus.recv(min(left, 1.0))
        if msg is None:
            continue
        m = db.get_message_by_frame_id(msg.arbitration_id)
        if done(m.name, m.decode(msg.data, decode_choices=True)):
            return


@dataclass(frozen=True)
class LoggedFrame:
    t: float
    name: str
    signals: dict[str, Any]
    crc_ok: bool


def read_can_log(path: Path, db: cantools.database.can.Database, codec: Codec) -> list[LoggedFrame]:
    """Every frame of a run's can.log (candump format, python-can's reader), decoded by
    cantools; identical frames are decoded once (≈ 30 % of a lockstep log)."""
    cache: dict[tuple[int, bytes], tuple[str, dict[str, Any], bool]] = {}
    out = []
    for i, msg in enumerate(can.LogReader(str(path))):
        key = (msg.arbitration_id, bytes(msg.data))
        hit = cache.get(key)
        if hit is None:
            try:
                m = db.get_message_by_frame_id(msg.arbitration_id)
                signals = m.decode(key[1], decode_choices=True)
                if "Sender" not in signals:  # implicit sender: in the CRC (docs/DESIGN.md §4.5)
                    who = codec.by_id[msg.arbitration_id].sender_of(key[1], range(16))
                    signals["Sender"] = who
            except Exception as exc:
                raise AssertionError(
                    f"{path} frame {i + 1}: {msg} does not decode: {exc}"
                ) from None
            hit = cache[key] = (m.name, signals, codec.by_id[msg.arbitration_id].decode(key[1])[0])
        out.append(LoggedFrame(msg.timestamp, *hit))
    return out


def stopped_line(sim: CliProcess) -> str:
    lines = [ln for ln in sim.stdout().splitlines() if ln.startswith("stopped:")]
    assert len(lines) == 1, "the simulator printed no 'stopped:' line"
    return lines[0]


# --- the HIL run ----------------------------------------------------------------------------


def test_controller_and_simulator_processes_reach_the_goal(
    cfg: HwConfig, codec: Codec, db, short_plan: ShortPlan, tmp_path: Path
) -> None:
    with cli_processes(tmp_path) as procs:
        sim = start_sim(procs, tmp_path, lockstep=True)
        ctl = start_controller(procs, tmp_path, "run", "--plan", str(short_plan.path))
        sim.wait_for_output("running", START_TIMEOUT_S)
        rc = ctl.wait(RUN_TIMEOUT_S)
        sim.send_signal(signal.SIGTERM)
        sim_rc = sim.wait(EXIT_TIMEOUT_S)
        assert rc == 0, "the controller did not complete the plan"
        assert sim_rc == 0

        run_dir = the_run_dir(tmp_path)
        s = json.loads((run_dir / "summary.json").read_text())
        assert (s["interface"], s["channel"], s["sim"], s["lockstep"]) == (
            "socketcan",
            VCAN,
            False,
            True,
        )
        assert s["end"] == "completed" and s["final_state"] == "STOP" and s["fault"] is None
        assert s["hold_s"] == 5.0  # the final error is taken 5 s after t_f
        assert s["final_position_error_m"] <= PLAN_TOLERANCE_M
        assert s["max_tracking_error_m"] <= TRACKING_TOLERANCE_M
        plan = short_plan.plan
        assert s["max_tilt_deg"] <= math.degrees(np.abs(plan.phi).max()) + 1.0
        assert s["max_current_a"] <= s["current_limit_a"]
        a, _ = load_telemetry(run_dir / "telemetry.npz")
        hold = np.flatnonzero(a["state"] == State.HOLD)
        assert np.linalg.norm(a["pos_ref"][hold[-1]] - plan.pos[-1]) <= 1e-3  # tracked the plan
        assert np.linalg.norm(a["pos"][-1] - np.array(GOAL_XY)) <= PLAN_TOLERANCE_M

        # Nothing lost between the processes: from the simulator's first answer on, every
        # cycle had all four answers fresh (SYNCs sent before its socket existed are lost).
        stopped = stopped_line(sim)
        n_sync = int(stopped.split()[1])
        assert f"{2 * n_sync} commands applied, 0 rejected" in stopped
        fresh = a["valid_mask"] == 0b1111
        first = int(np.argmax(fresh))
        assert fresh[first:].all() and np.count_nonzero(fresh) == n_sync

        # can.log: every frame decodes with cantools and carries a valid E2E CRC; every
        # message of the DBC but ESTOP is there (no fault: ESTOP appears in the fault test).
        frames = read_can_log(run_dir / "can.log", db, codec)
        assert all(f.crc_ok for f in frames)
        kinds = Counter(f.name for f in frames)
        assert set(kinds) == {m.name for m in db.messages} - {"ESTOP"} - _YAW_DRIVE_MESSAGES
        cycles = s["cycles"]
        assert kinds["SYNC"] == kinds["DRIVE_CMD"] == cycles  # the group command
        for name in ("IMU_ANGLES", "IMU_RATES", "DRIVE_X_STATUS", "DRIVE_Y_STATUS"):
            assert kinds[name] == n_sync, name


# --- faults over real sockets ------------------------------------------------------------------


def test_killing_the_simulator_faults_the_controller(
    cfg: HwConfig, codec: Codec, db, short_plan: ShortPlan, tmp_path: Path, listener
) -> None:
    """SIGKILL the simulator mid-TRACK: sensor_timeout → FAULT, safe state, exit 3."""
    rate = cfg.control.rate_hz
    bus = listener(codec, "DRIVE_CMD")
    with cli_processes(tmp_path) as procs:
        sim = start_sim(procs, tmp_path, lockstep=True)
        ctl = start_controller(procs, tmp_path, "run", "--plan", str(short_plan.path))
        sim.wait_for_output("running", START_TIMEOUT_S)
        # BALANCE starts with the first non-zero current; TRACK 1 s (--settle) later
        receive_until(
            bus,
            db,
            lambda _n, sig: sig["Enable"] == 1 and sig["CurrentX"] != 0.0,
            timeout_s=START_TIMEOUT_S,
            alive=(sim, ctl),
            what="balancing currents",
        )
        commands = [0]

        def half_a_second_of_track(_name: str, _sig: dict[str, Any]) -> bool:
            commands[0] += 1
            return commands[0] >= round(1.5 * rate)

        receive_until(
            bus, db, half_a_second_of_track, timeout_s=RUN_TIMEOUT_S, alive=(sim, ctl), what="TRACK"
        )
        sim.proc.kill()
        assert sim.wait(EXIT_TIMEOUT_S) == -signal.SIGKILL
        rc = ctl.wait(EXIT_TIMEOUT_S)
        assert rc == 3, "the controller must end in FAULT (exit 3)"
        err = ctl.stderr()
        assert "FAULT at cycle" in err and "sensor_timeout" in err

        run_dir = the_run_dir(tmp_path)
        s = json.loads((run_dir / "summary.json").read_text())
        assert s["end"] == "fault" and s["final_state"] == "FAULT"
        reason = s["fault"]["reason"]
        limit = cfg.safety.sensor_timeout_cycles
        assert reason.startswith("sensor_timeout: no valid ") and f"(limit {limit})" in reason
        a, _ = load_telemetry(run_dir / "telemetry.npz")
        fc = s["fault"]["cycle"]
        state = a["state"]
        assert state[fc - 1] == State.TRACK and (state[fc:] == State.FAULT).all()
        assert not (a["valid_mask"][fc - limit + 1 : fc + 1] == 0b1111).any()
        # safe state from the detecting cycle on: zero current, drives disabled
        assert (a["current_cmd"][fc:] == 0.0).all() and (a["enable"][fc:] == 0).all()

        frames = read_can_log(run_dir / "can.log", db, codec)
        assert all(f.crc_ok for f in frames)
        # ESTOP too; the yaw drive's frames only with drive.yaw (not configured here)
        assert {f.name for f in frames} == {m.name for m in db.messages} - _YAW_DRIVE_MESSAGES
        me = cfg.can.nodes["controller"]
        estops = [i for i, f in enumerate(frames) if f.name == "ESTOP"]
        assert estops and all(frames[i].signals["Sender"] == me for i in estops)
        assert all(str(frames[i].signals["Reason"]) == "SENSOR_TIMEOUT" for i in estops)
        last_sensor = max(i for i, f in enumerate(frames) if f.name == "IMU_ANGLES")
        assert estops[0] > last_sensor
        after = [f for f in frames[estops[0] :] if f.name == "DRIVE_CMD"]
        assert after and all(
            f.signals["Enable"] == 0 and f.signals["CurrentX"] == f.signals["CurrentY"] == 0
            for f in after
        )


def test_killing_the_controller_trips_the_drive_watchdog(
    cfg: HwConfig, codec: Codec, db, tmp_path: Path, listener
) -> None:
    """SIGKILL the controller while the drives are enabled: no ESTOP is ever sent, the
    simulated drives disable themselves by watchdog (real-time simulator, see above)."""
    drives = ("DRIVE_X", "DRIVE_Y")
    bus = listener(codec, *(f"{d}_STATUS" for d in drives), *(f"HEARTBEAT_{d}" for d in drives))
    with cli_processes(tmp_path) as procs:
        sim = start_sim(procs, tmp_path, lockstep=False)
        ctl = start_controller(procs, tmp_path, "balance", "--duration", "60")
        sim.wait_for_output("running", START_TIMEOUT_S)
        enabled: dict[str, bool] = {}

        def both_enabled(name: str, sig: dict[str, Any]) -> bool:
            if name.endswith("_STATUS"):
                faults = [v for k, v in sig.items() if k.startswith("Fault") and v]
                assert not faults, f"{name} reports a fault before the kill: {sig}"
                enabled[name] = str(sig["DriveState"]) == "ENABLED"
            return len(enabled) == 2 and all(enabled.values())

        receive_until(
            bus,
            db,
            both_enabled,
            timeout_s=START_TIMEOUT_S,
            alive=(sim, ctl),
            what="drives enabled",
        )
        ctl.proc.kill()  # no chance to send anything: no Enable = 0, no ESTOP
        assert ctl.wait(EXIT_TIMEOUT_S) == -signal.SIGKILL
        faulted: set[str] = set()

        def heartbeats_fault(name: str, sig: dict[str, Any]) -> bool:
            if name.startswith("HEARTBEAT_") and str(sig["NodeState"]) == "FAULT":
                faulted.add(name)
            return len(faulted) == 2

        receive_until(
            bus, db, heartbeats_fault, timeout_s=60.0, alive=(sim,), what="drive heartbeats FAULT"
        )
        # Which fault: ask the drives with a SYNC of our own (the controller is gone).
        sync = codec["SYNC"]
        bus.send(sync.message(sync.encode(9, cfg.can.nodes["controller"])))
        status: dict[str, dict[str, Any]] = {}

        def answers(name: str, sig: dict[str, Any]) -> bool:
            if name.endswith("_STATUS") and sig["Counter"] == 9:
                status[name] = sig
            return len(status) == 2

        receive_until(bus, db, answers, timeout_s=60.0, alive=(sim,), what="answers to our SYNC")
        for name, sig in status.items():
            assert str(sig["DriveState"]) == "FAULT", (name, sig)
            assert sig["FaultWatchdog"] == 1 and sig["FaultEstop"] == 0, (name, sig)
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(EXIT_TIMEOUT_S) == 0
        stopped = stopped_line(sim)
        assert "e-stopped" not in stopped and "fell" not in stopped


def test_foreign_command_sender_is_detected_over_vcan(
    cfg: HwConfig, codec: Codec, db, tmp_path: Path
) -> None:
    """The controller's session (its kernel filters, link, safety) on vcan0 against a
    simulator on its own socket that also puts drive commands from node 9 on the bus."""
    from ballbot_rt.app.session import SessionOptions, run_session
    from ballbot_rt.runtime.loop import RunSpec
    from ballbot_rt.sim.nodes import SimulatedRobot

    spoof_at_s = 0.2
    ids = [codec[n].frame_id for n in ("ESTOP", "SYNC", "DRIVE_CMD")]
    robot_bus = open_bus(cfg.can, interface="socketcan", channel=VCAN, can_filters=id_filters(ids))
    robot = SimulatedRobot(
        robot_bus, cfg, lockstep=True, faults=[f"spoof@{spoof_at_s}:sender=9"], codec=codec
    )
    stop = threading.Event()
    sim_thread = threading.Thread(target=robot.run, args=(stop,), daemon=True)
    sim_thread.start()
    try:
        res = run_session(
            SessionOptions(
                cfg=cfg,
                spec=RunSpec(plan=None, lockstep=True, balance_duration_s=5.0),
                mode="balance",
                interface="socketcan",
                channel=VCAN,
                log_dir=tmp_path,
                install_signal_handlers=False,
            )
        )
    finally:
        stop.set()
        sim_thread.join(30)
        robot_bus.shutdown()
    s = res.summary
    assert res.exit_code == 3 and s["end"] == "fault"
    reason = s["fault"]["reason"]
    assert reason.startswith("foreign_command: frame id 0x10") and "from sender 9 " in reason
    # our own SYNC/commands/heartbeats (same ids, never looped back) were not taken for it
    assert s["fault"]["t_s"] >= spoof_at_s - 1e-9
    assert robot.estopped  # the controller's ESTOP reached the drives
    frames = read_can_log(res.run_dir / "can.log", db, codec)
    spoofed = [
        i
        for i, f in enumerate(frames)
        if f.name == "DRIVE_CMD" and f.signals["Sender"] == 9  # its CRC fits node 9
    ]
    estops = [i for i, f in enumerate(frames) if f.name == "ESTOP"]
    assert spoofed and estops and spoofed[0] < estops[0]
    assert all(str(frames[i].signals["Reason"]) == "E2E_ERRORS" for i in estops)
