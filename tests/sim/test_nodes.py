"""The simulated IMU and drive nodes on the virtual bus: the protocol seen from the wire."""

from __future__ import annotations

import math
import threading

import can
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.constants import DriveState, NodeState
from ballbot_rt.protocol.e2e import E2EStatus, check_echo
from ballbot_rt.sim.nodes import SimulatedRobot

from .harness import Controller, quiet, with_sim

CYCLIC = ("IMU_ANGLES", "IMU_RATES", "DRIVE_X_STATUS", "DRIVE_Y_STATUS")


@pytest.fixture
def make_pair(hw: HwConfig, virtual_channel: str, codec):
    """Factory of (controller, robot, cfg) on a fresh virtual channel; noise off.

    No command delay unless asked for: these tests read the plant's setpoint right after a
    command; the delay has its own tests (test_command_delay.py).
    """
    buses = []

    def make(tilt_deg=(2.0, -1.0), **sim_changes):
        sim_changes = {"command_delay_s": 0.0} | sim_changes
        cfg = quiet(hw, initial_tilt_deg=list(tilt_deg), **sim_changes)
        channel = f"{virtual_channel}-{len(buses)}"
        ctl = Controller(cfg, channel, codec)
        rbus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        buses.extend((ctl.bus, rbus))
        return ctl, SimulatedRobot(rbus, cfg, lockstep=True, codec=codec), cfg

    yield make
    for b in buses:
        b.shutdown()


@pytest.fixture
def pair(make_pair):
    """(controller, robot, cfg); 2° / −1° initial tilt."""
    return make_pair()


def test_answers_each_sync_with_its_four_frames(pair, db):
    ctl, robot, cfg = pair
    nodes = cfg.can.nodes
    sender_of = {
        "IMU_ANGLES": nodes["imu"],
        "IMU_RATES": nodes["imu"],
        "DRIVE_X_STATUS": nodes["drive_x"],
        "DRIVE_Y_STATUS": nodes["drive_y"],
    }
    for _ in range(40):
        k = ctl.sync()
        robot.poll()
        frames = [f for f in ctl.collect() if not f.name.startswith("HEARTBEAT")]
        assert [f.name for f in frames] == list(CYCLIC)
        for f in frames:
            crc_ok, counter, sender, *_ = ctl.decode(f)
            assert check_echo(crc_ok, counter, sender, sender_of[f.name], k % 16) == E2EStatus.OK
            ref = db.decode_message(
                f.frame_id, f.data, decode_choices=False
            )  # cantools agrees on the content
            assert ref["Counter"] == k % 16
            if f.name.startswith("DRIVE_"):  # implicit sender: in the CRC (docs/DESIGN.md §4.5)
                assert "Sender" not in ref
                assert ctl.codec[f.name].sender_of(f.data, range(16)) == sender_of[f.name]
            else:
                assert ref["Sender"] == sender_of[f.name]
        ctl.command(k, (0.0, 0.0), enable=0)
        robot.poll()
    assert robot.sync_count == 40
    # lockstep: exactly one control period per SYNC (the first SYNC starts the clock)
    assert robot.t_s == pytest.approx(39 * cfg.control.period_s, abs=1e-12)


def test_values_on_the_wire_are_the_plant_truth(pair, db):
    ctl, robot, cfg = pair
    for _ in range(200):  # open loop, 7.5 N·m > D_c: the ball turns, the body tilts
        frames = ctl.cycle(robot, currents_a=(3.0, -3.0))
    px, py = robot.plant.planes
    got = {
        f.name: db.decode_message(f.frame_id, f.data, decode_choices=False)
        for f in frames
        if f.name in CYCLIC
    }
    # robot.poll() after the commands does not move the plant: these are this cycle's values
    assert got["IMU_ANGLES"]["Pitch"] == pytest.approx(math.degrees(px.phi), abs=0.0006)
    assert got["IMU_ANGLES"]["Roll"] == pytest.approx(math.degrees(py.phi), abs=0.0006)
    assert got["IMU_ANGLES"]["ImuStatus"] & 1
    assert got["IMU_RATES"]["PitchRate"] == pytest.approx(math.degrees(px.dphi), abs=0.006)
    assert got["IMU_RATES"]["RollRate"] == pytest.approx(math.degrees(py.dphi), abs=0.006)
    cpr = cfg.drive.encoder_counts_per_rev
    for name, pl in (("DRIVE_X_STATUS", px), ("DRIVE_Y_STATUS", py)):
        counts = got[name]["Position"]
        # encoder quantisation: whole counts, floor of the true angle
        assert counts * 2 * math.pi / cpr <= pl.theta < (counts + 1) * 2 * math.pi / cpr
        assert got[name]["Velocity"] == pytest.approx(pl.dtheta, abs=0.0006)
        assert got[name]["DriveState"] == DriveState.ENABLED
        assert abs(pl.theta) > 100 * 2 * math.pi / cpr  # the ball really turned (many counts)


def test_invalid_sync_is_ignored(pair):
    ctl, robot, cfg = pair
    sync = ctl.codec["SYNC"]
    good = sync.encode(0, cfg.can.nodes["controller"])
    ctl.send_raw(sync.frame_id, bytes((good[0] ^ 0x5A,)) + good[1:])  # bad CRC
    ctl.send("SYNC", 0, sender=cfg.can.nodes["imu"])  # wrong sender
    robot.poll()
    assert ctl.collect() == []
    assert robot.stats["sync_rejected"] == 2 and robot.sync_count == 0


def test_commands_need_crc_sender_and_this_cycles_counter(pair):
    ctl, robot, _ = pair
    k = ctl.sync()
    robot.poll()
    ctl.collect()
    mc = ctl.codec["DRIVE_CMD"]  # the group command: counts are per drive (two here)
    good = mc.encode(k, ctl.node_id, 5.0, -2.0, 1)
    ctl.send_raw(mc.frame_id, bytes((good[0] ^ 1,)) + good[1:])  # CRC
    ctl.send("DRIVE_CMD", k, 5.0, -2.0, 1, sender=9)  # foreign sender (spoof), CRC from 9
    ctl.send("DRIVE_CMD", (k - 1) % 16, 5.0, -2.0, 1)  # stale counter
    robot.poll()
    st = robot.stats
    assert (st["cmd_bad_crc"], st["cmd_bad_sender"], st["cmd_bad_counter"]) == (2, 2, 2)
    assert not robot.drives[0].enabled and robot.plant.planes[0].current_target_a == 0.0
    # a spoofer on a third bus instance is rejected the same way
    spoofer = can.Bus(interface="virtual", channel=ctl.bus.channel_id, ignore_config=True)
    spoofer.send(mc.message(mc.encode(k, 15, 5.0, -2.0, 1)))
    spoofer.shutdown()
    robot.poll()
    assert st["cmd_bad_sender"] == 4 and not robot.drives[0].enabled
    ctl.send("DRIVE_CMD", k, 5.0, -2.0, 1)
    robot.poll()
    # each drive took the current of its own field
    assert robot.drives[0].enabled and robot.plant.planes[0].current_target_a == 5.0
    assert robot.drives[1].enabled and robot.plant.planes[1].current_target_a == -2.0
    assert st["cmd_ok"] == 2


def test_current_limit_and_enable(pair):
    ctl, robot, cfg = pair
    ctl.cycle(robot, currents_a=(30.0, -7.5))
    assert robot.plant.planes[0].current_target_a == cfg.limits.max_current_a
    assert robot.plant.planes[1].current_target_a == -7.5
    frames = ctl.cycle(robot, currents_a=(3.0, 3.0), enable=0)
    status = next(ctl.decode(f) for f in frames if f.name == "DRIVE_Y_STATUS")
    assert status[5] == DriveState.ENABLED  # reported at this SYNC, before the Enable=0
    assert robot.plant.planes[1].current_target_a == 0.0 and not robot.drives[1].enabled


def test_watchdog_disables_the_drive_in_simulated_time(pair):
    ctl, robot, cfg = pair
    for _ in range(10):
        ctl.cycle(robot, currents_a=(0.5, 0.5))
    assert all(d.enabled for d in robot.drives)
    last_cmd_t = robot.t_s
    period = cfg.control.period_s
    tripped_at = None
    for _ in range(100):  # commands stop: SYNCs go on
        frames = ctl.cycle(robot, currents_a=None)
        status = next(ctl.decode(f) for f in frames if f.name == "DRIVE_X_STATUS")
        if status[5] == DriveState.FAULT:
            tripped_at = robot.t_s
            assert status[6 + 3] == 1  # FaultWatchdog
            break
    assert tripped_at is not None
    assert tripped_at - last_cmd_t == pytest.approx(cfg.drive.watchdog_s, abs=period)
    assert not robot.drives[0].enabled and robot.plant.planes[0].current_target_a == 0.0
    # Enable=1 does not re-enable a faulted drive; a valid Enable=0 resets the watchdog fault
    ctl.cycle(robot, currents_a=(1.0, 1.0))
    assert not robot.drives[0].enabled
    ctl.cycle(robot, currents_a=(0.0, 0.0), enable=0)
    ctl.cycle(robot, currents_a=(1.0, 1.0))
    assert robot.drives[0].enabled and robot.drives[0].state == DriveState.ENABLED


def test_estop_disables_all_drives_until_restart(pair):
    ctl, robot, _ = pair
    ctl.cycle(robot, currents_a=(2.0, -2.0))
    assert all(d.enabled for d in robot.drives)
    ctl.send("ESTOP", 0, 1)
    robot.poll()
    assert robot.estopped and not any(d.enabled for d in robot.drives)
    assert [pl.current_target_a for pl in robot.plant.planes] == [0.0, 0.0]
    for _ in range(3):
        frames = ctl.cycle(robot, currents_a=(2.0, -2.0))
    for f in frames:
        if f.name in ("DRIVE_X_STATUS", "DRIVE_Y_STATUS"):
            v = ctl.decode(f)
            assert v[5] == DriveState.FAULT and v[6 + 4] == 1  # FaultEstop
    assert not any(d.enabled for d in robot.drives)


def test_heartbeats_at_the_configured_rate_in_simulated_time(make_pair):
    ctl, robot, cfg = make_pair(tilt_deg=(0.0, 0.0))  # exactly upright: stays up
    n_cycles = 1000  # 2 s simulated
    for _ in range(n_cycles):
        ctl.cycle(robot, currents_a=(0.0, 0.0), enable=0)
    period_cycles = round(cfg.can.heartbeat_period_s / cfg.control.period_s)  # 50
    for node, name in (("imu", "HEARTBEAT_IMU"), ("drive_x", "HEARTBEAT_DRIVE_X")):
        frames = ctl.named(name)
        assert len(frames) == n_cycles // period_cycles  # 20 in 2 s = 10 Hz
        assert [f.cycle for f in frames] == list(range(0, n_cycles, period_cycles))
        decoded = [ctl.decode(f) for f in frames]
        assert [v[1] for v in decoded] == [i % 16 for i in range(len(frames))]  # own counter
        assert all(v[0] and v[2] == cfg.can.nodes[node] for v in decoded)
        assert all(v[3] == NodeState.OPERATIONAL for v in decoded)
    assert not robot.fallen


def test_fall_is_reported(hw: HwConfig, virtual_channel: str, codec):
    cfg = quiet(hw, initial_tilt_deg=[5.0, 0.0])
    ctl = Controller(cfg, virtual_channel, codec)
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=ctl.codec)
    try:
        ctl.cycle(robot, currents_a=(0.0, 0.0))  # enabled, zero current: nothing holds it
        for _ in range(2000):
            frames = ctl.cycle(robot, currents_a=(0.0, 0.0))
            if robot.fallen:
                break
        assert robot.fallen
        frames = ctl.cycle(robot, currents_a=(5.0, 5.0))
        by = {f.name: ctl.decode(f) for f in frames}
        assert by["IMU_ANGLES"][3] >= cfg.sim.fall_tilt_deg  # the pose where it lies
        assert by["DRIVE_X_STATUS"][5] == DriveState.FAULT
        assert not robot.drives[0].enabled and robot.plant.planes[0].current_target_a == 0.0
        pose = [pl.phi for pl in robot.plant.planes]
        for _ in range(10):
            ctl.cycle(robot)
        assert [pl.phi for pl in robot.plant.planes] == pose  # lies still, no integration
        assert math.degrees(pose[0]) == pytest.approx(by["IMU_ANGLES"][3], abs=0.001)
    finally:
        ctl.close()
        rbus.shutdown()


def test_lockstep_is_bit_for_bit_reproducible(hw: HwConfig, virtual_channel: str, codec):
    """Same seed, same commands: identical bytes on the wire (noise on)."""

    def run(channel: str, seed: int) -> list[bytes]:
        cfg = with_sim(hw, initial_tilt_deg=[0.5, 0.2])
        ctl = Controller(cfg, channel, codec)
        rbus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=ctl.codec, seed=seed)
        for k in range(300):
            ctl.cycle(robot, currents_a=(0.01 * (k % 7), -0.02 * (k % 5)))
        ctl.close()
        rbus.shutdown()
        return [f.data for f in ctl.frames]

    a = run(virtual_channel + "a", 5)
    assert a == run(virtual_channel + "b", 5)
    assert a != run(virtual_channel + "c", 6)  # the IMU noise depends on the seed


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_real_time_mode_follows_its_clock(hw: HwConfig, virtual_channel: str, codec):
    """Real time: physics follows the (injected) monotonic clock in fixed sub-steps;
    the watchdog and the heartbeats use the same clock."""
    cfg = quiet(hw, initial_tilt_deg=[1.0, 0.0])
    clock = FakeClock()
    ctl = Controller(cfg, virtual_channel, codec)
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    robot = SimulatedRobot(rbus, cfg, lockstep=False, codec=ctl.codec, clock=clock)
    h = cfg.control.period_s / cfg.sim.substeps
    try:
        robot.poll()  # boot: heartbeats before the first SYNC are PRE_OPERATIONAL
        hb = [ctl.decode(f) for f in ctl.collect() if f.name == "HEARTBEAT_IMU"]
        assert hb and hb[0][3] == NodeState.PRE_OPERATIONAL
        clock.t += 5.0  # held on its stand until the first SYNC: time does not run
        ctl.sync()
        robot.poll()
        assert robot.t_s == 0.0
        ctl.command(0, (0.0, 0.0))
        robot.poll()
        clock.t += 0.0123
        ctl.sync()
        robot.poll()
        assert robot.plant.steps == math.floor(0.0123 / h + 1e-9)
        frames = ctl.collect()
        assert {f.name for f in frames} >= set(CYCLIC)
        ctl.command(1, (0.0, 0.0))
        robot.poll()
        clock.t += cfg.drive.watchdog_s * 0.5
        robot.poll()
        assert robot.drives[0].enabled
        clock.t += cfg.drive.watchdog_s * 0.6  # no command for 1.1 watchdog periods
        robot.poll()
        assert not robot.drives[0].enabled and robot.drives[0].state == DriveState.FAULT
        assert robot.t_s == pytest.approx(0.0123 + 1.1 * cfg.drive.watchdog_s, abs=h)
    finally:
        ctl.close()
        rbus.shutdown()


def test_run_thread_serves_and_stops(hw: HwConfig, virtual_channel: str, codec):
    """robot.run() on its own thread answers SYNCs and returns when the event is set."""
    cfg = quiet(hw)
    ctl = Controller(cfg, virtual_channel, codec)
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    robot = SimulatedRobot(rbus, cfg, lockstep=False, codec=ctl.codec)
    stop = threading.Event()
    thread = threading.Thread(target=robot.run, args=(stop,), daemon=True)
    thread.start()
    try:
        got = []
        for _ in range(5):
            ctl.sync()
            msg = ctl.bus.recv(2.0)
            while msg is not None and msg.arbitration_id != ctl.codec["DRIVE_Y_STATUS"].frame_id:
                got.append(msg.arbitration_id)
                msg = ctl.bus.recv(2.0)
            assert msg is not None
        assert ctl.codec["IMU_ANGLES"].frame_id in got
    finally:
        stop.set()
        thread.join(5.0)
        ctl.close()
        rbus.shutdown()
    assert not thread.is_alive()
    assert robot.sync_count == 5


def test_real_time_latency_in_ms(hw: HwConfig, virtual_channel: str, codec):
    """Real time: a latency fault in ms holds the answers until their due time."""
    cfg = quiet(hw)
    clock = FakeClock()
    ctl = Controller(cfg, virtual_channel, codec)
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    robot = SimulatedRobot(
        rbus, cfg, lockstep=False, codec=codec, clock=clock, faults=["latency@0:ms=5,node=imu"]
    )
    try:
        ctl.sync()
        robot.poll()
        first = {f.name for f in ctl.collect()}
        assert "DRIVE_X_STATUS" in first and "IMU_ANGLES" not in first
        clock.t += 0.004
        robot.poll()
        assert not [f for f in ctl.collect() if f.name in ("IMU_ANGLES", "IMU_RATES")]
        clock.t += 0.0011
        robot.poll()
        late = [f for f in ctl.collect() if f.name in ("IMU_ANGLES", "IMU_RATES")]
        assert [f.name for f in late] == ["IMU_ANGLES", "IMU_RATES"]
        assert ctl.decode(late[0])[1] == 0  # the answer to SYNC 0
    finally:
        ctl.close()
        rbus.shutdown()
