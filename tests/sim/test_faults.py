"""Fault injection: parsing (CLI and YAML) and, per kind, exactly the wire behaviour claimed.

Every wire check is done by the test's own receiver (the harness controller) decoding
with the real codec, cantools or raw bytes. Lockstep: SYNC k is at t = k · period, so a
fault at T starts at cycle T / period.
"""

from __future__ import annotations

import math
import re

import can
import pytest

from ballbot_rt.config import FaultSpec, HwConfig
from ballbot_rt.errors import ConfigError, UsageError
from ballbot_rt.protocol.constants import DriveState, NodeState
from ballbot_rt.protocol.e2e import E2EReceiver, E2EStatus, check_echo
from ballbot_rt.sim.faults import (
    FAULT_KINDS,
    corrupt_crc,
    format_fault,
    parse_fault,
    resolve_faults,
    set_raw_field,
)
from ballbot_rt.sim.nodes import SimulatedRobot

from .harness import Controller, quiet

PERIOD = 0.002  # hw_config: 500 Hz
IMU = ("IMU_ANGLES", "IMU_RATES")


@pytest.fixture
def simulate(hw: HwConfig, virtual_channel: str, codec):
    """Run the robot with faults for some cycles; returns (controller, robot, cfg)."""
    buses = []

    def run(
        faults,
        cycles: int = 500,
        *,
        currents=(0.0, 0.0),
        enable: int = 0,
        seed: int | None = None,
        tilt_deg=(0.0, 0.0),
        **sim_changes,
    ):
        cfg = quiet(hw, initial_tilt_deg=list(tilt_deg), **sim_changes)
        channel = f"{virtual_channel}-{len(buses)}"
        ctl = Controller(cfg, channel, codec)
        rbus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        buses.extend((ctl.bus, rbus))
        robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=codec, faults=faults, seed=seed)
        for _ in range(cycles):
            ctl.cycle(robot, currents_a=currents, enable=enable)
        return ctl, robot, cfg

    yield run
    for b in buses:
        b.shutdown()


def cycles_with(ctl: Controller, name: str) -> set[int]:
    return {f.cycle for f in ctl.named(name)}


# --- parsing -------------------------------------------------------------------------------


def test_parse_cli_syntax(hw: HwConfig):
    f = parse_fault("drop@2:rate=0.01", hw)
    assert (f.kind, f.at_s, f.until_s, f.args["rate"]) == ("drop", 2.0, math.inf, 0.01)
    assert f.nodes == {"imu", "drive_x", "drive_y"}  # default node=all
    f = parse_fault("silent@3:node=imu,duration=0.5", hw)
    assert (f.nodes, f.at_s, f.until_s) == ({"imu"}, 3.0, 3.5)
    f = parse_fault("push@5:torque=30,duration=0.1,axis=x", hw)
    assert f.args == {"torque": 30.0, "axis": "x", "duration": 0.1}
    assert f.until_s == pytest.approx(5.1)
    f = parse_fault("flood@1:id=0x010,count=3", hw)
    assert (f.args["id"], f.args["count"], f.args["dlc"]) == (0x010, 3, 8)
    f = parse_fault("spoof@1", hw)  # defaults from the config
    assert f.args["sender"] not in hw.can.nodes.values()
    assert f.args["current"] == hw.limits.max_current_a
    assert parse_fault("corrupt", hw).at_s == 0.0  # @T optional: from the start
    assert parse_fault("latency@1:ms=5", hw).args == {"ms": 5.0, "node": "all"}
    assert parse_fault("latency@1", hw).args["cycles"] == 1
    assert "drop@2s:rate=0.01" in format_fault(parse_fault("drop@2:rate=0.01", hw))


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("jam@1", "unknown fault kind 'jam'"),
        ("drop@x", "expected a time"),
        ("drop@-1", "expected a time"),
        ("drop@1:rate=2", "drop rate: expected a probability 0..1, got '2'"),
        ("drop@1:rate", "expected ARG=VALUE, got 'rate'"),
        ("drop@1:speed=3", "unknown argument 'speed' for drop"),
        ("drop@1:rate=0.1,rate=0.2", "given twice"),
        ("silent@1:node=gps", "silent node: expected one of all|imu|drive_x|drive_y"),
        ("latency@1:cycles=2,ms=3", "not both"),
        ("push@1:axis=z", "push axis"),
        ("push@1:torque=nan", "push torque: expected a finite number"),
        ("flood@1:id=0x800", "flood id: expected an integer 0..2047"),
        ("drive_fault@1:duration=2", "unknown argument 'duration'"),  # latched
        ("@1", "missing fault kind"),
    ],
)
def test_parse_errors_are_one_line_naming_the_bad_part(hw: HwConfig, text, fragment):
    with pytest.raises(UsageError) as err:
        parse_fault(text, hw)
    msg = str(err.value)
    assert fragment in msg and "\n" not in msg
    assert msg.startswith(f"--fault {text!r}")


def test_yaml_faults_resolve_with_config_errors(hw: HwConfig):
    specs = [
        FaultSpec(kind="drop", at_s=1.0, args={"rate": 0.5, "node": "imu"}),
        FaultSpec(kind="push", at_s=2.0, args={"torque": -10}),
    ]
    faults = resolve_faults(specs, hw)
    assert faults[0].nodes == {"imu"} and faults[0].args["rate"] == 0.5
    assert faults[1].args["torque"] == -10.0
    with pytest.raises(ConfigError) as err:
        resolve_faults([specs[0], FaultSpec(kind="drop", args={"rate": "lots"})], hw)
    assert err.value.key == "sim.faults[1].args.rate"
    with pytest.raises(ConfigError) as err:
        resolve_faults([FaultSpec(kind="melt")], hw)
    assert err.value.key == "sim.faults[0].kind"


def test_yaml_faults_are_applied(hw: HwConfig, virtual_channel: str, codec):
    cfg = quiet(hw, faults=[FaultSpec(kind="silent", at_s=0.0, args={"node": "drive_y"})])
    ctl = Controller(cfg, virtual_channel, codec)
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    try:
        robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=codec)
        for _ in range(5):
            ctl.cycle(robot)
    finally:
        ctl.close()
        rbus.shutdown()
    assert not ctl.named("DRIVE_Y_STATUS") and len(ctl.named("DRIVE_X_STATUS")) == 5


def test_targets_checked_against_the_dbc(hw: HwConfig, virtual_channel: str, codec):
    rbus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    try:
        for text, fragment in [
            ("drop@1:node=imu,msg=DRIVE_X_STATUS", "is not sent by node(s) imu"),
            ("nan@1:signal=Velocity", "not a measurement of imu"),
            ("nan@1:signal=Pitch,value=40", "outside Pitch's range"),
        ]:
            with pytest.raises(UsageError, match=re.escape(fragment)):
                SimulatedRobot(rbus, hw, lockstep=True, codec=codec, faults=[text])
    finally:
        rbus.shutdown()


def test_every_kind_is_documented_and_tested():
    tested = {
        "drop",
        "latency",
        "corrupt",
        "stale",
        "freeze",
        "silent",
        "drive_fault",
        "nan",
        "spoof",
        "flood",
        "push",
        # the ODrive boards' kinds: tests/runtime/test_odrive_run.py (end to end)
        "axis_error",
        "disarm",
        "heartbeat_loss",
        "deaf",
        "watchdog_off",
        # the CiA 402 drives' kinds: tests/runtime/test_cia402_run.py (end to end)
        "emcy",
        "drop_out",
        "sdo_abort",
        "consumer_off",
        "spin",
    }
    assert set(FAULT_KINDS) == tested


def test_byte_helpers():
    data = bytes(range(8))
    assert corrupt_crc(data, 0x80)[0] == 0x80 and corrupt_crc(data, 0x80)[1:] == data[1:]
    out = set_raw_field(bytes(8), 16, 16, -1)
    assert out == bytes((0, 0, 0xFF, 0xFF, 0, 0, 0, 0))
    assert set_raw_field(out, 20, 4, 0) == bytes((0, 0, 0x0F, 0xFF, 0, 0, 0, 0))


# --- wire behaviour, kind by kind ----------------------------------------------------------


def test_drop_rate_is_seeded(simulate):
    n = 2000
    ctl, _, _ = simulate(["drop@0:rate=0.2,node=imu"], n, seed=11)
    got = cycles_with(ctl, "IMU_ANGLES")
    lost = 1.0 - len(got) / n
    sigma = math.sqrt(0.2 * 0.8 / n)
    assert abs(lost - 0.2) < 4.0 * sigma
    assert len(ctl.named("DRIVE_X_STATUS")) == n  # other nodes untouched
    again, _, _ = simulate(["drop@0:rate=0.2,node=imu"], n, seed=11)
    assert cycles_with(again, "IMU_ANGLES") == got  # deterministic
    other, _, _ = simulate(["drop@0:rate=0.2,node=imu"], n, seed=12)
    assert cycles_with(other, "IMU_ANGLES") != got


def test_drop_one_message_from_t(simulate):
    ctl, _, _ = simulate(["drop@0.5:node=imu,msg=IMU_RATES"], 400)
    assert cycles_with(ctl, "IMU_RATES") == set(range(250))
    assert cycles_with(ctl, "IMU_ANGLES") == set(range(400))


def test_latency_in_cycles(simulate):
    ctl, _, _ = simulate(["latency@0.5:cycles=2,node=imu"], 300)
    angles = ctl.named("IMU_ANGLES")
    assert {f.cycle for f in angles} == set(range(250)) | set(range(252, 300))
    for f in angles:
        counter = ctl.decode(f)[1]
        late = 2 if f.cycle >= 252 else 0
        assert counter == (f.cycle - late) % 16  # the answer of 2 SYNCs ago
    assert len(ctl.named("DRIVE_X_STATUS")) == 300  # on time


def test_latency_in_ms_rounds_up_to_cycles_in_lockstep(simulate):
    ctl, _, _ = simulate(["latency@0:ms=5,node=drive_x"], 50)  # 5 ms → 3 cycles of 2 ms
    frames = ctl.named("DRIVE_X_STATUS")
    assert frames[0].cycle == 3
    assert all(ctl.decode(f)[1] == (f.cycle - 3) % 16 for f in frames)


def test_corrupt_crc(simulate):
    ctl, _, _ = simulate(["corrupt@0.2:node=drive_y"], 200)
    for f in ctl.named("DRIVE_Y_STATUS") + ctl.named("HEARTBEAT_DRIVE_Y"):
        assert ctl.decode(f)[0] == (f.cycle < 100)
    assert all(ctl.decode(f)[0] for f in ctl.named("DRIVE_X_STATUS"))
    ctl, _, _ = simulate(["corrupt@0:rate=0.3,node=imu,msg=IMU_ANGLES"], 2000, seed=3)
    bad = sum(not ctl.decode(f)[0] for f in ctl.named("IMU_ANGLES")) / 2000
    assert abs(bad - 0.3) < 4.0 * math.sqrt(0.3 * 0.7 / 2000)


def test_stale_repeats_the_last_frame(simulate, hw: HwConfig):
    ctl, _, _ = simulate(["stale@0.1:node=imu"], 120, tilt_deg=(1.0, 0.0))
    frames = ctl.named("IMU_ANGLES")
    before = frames[49]
    assert before.cycle == 49
    assert all(f.data == before.data for f in frames[50:])  # byte for byte
    rx = E2EReceiver(hw.can.nodes["imu"], hw.can.max_delta_counter)
    statuses = [rx.check(*ctl.decode(f)[:3]) for f in frames]
    assert set(statuses[:50]) == {E2EStatus.OK}
    assert set(statuses[50:]) == {E2EStatus.REPEATED}


def test_stale_counter_lag(simulate, hw: HwConfig):
    ctl, _, _ = simulate(["stale@0.1:node=drive_x,lag=3"], 100)
    for f in ctl.named("DRIVE_X_STATUS"):
        crc_ok, counter, sender, *_ = ctl.decode(f)
        status = check_echo(crc_ok, counter, sender, hw.can.nodes["drive_x"], f.cycle % 16)
        assert status == (E2EStatus.OK if f.cycle < 50 else E2EStatus.WRONG_SEQUENCE)
        assert counter == (f.cycle - (3 if f.cycle >= 50 else 0)) % 16


def test_freeze_holds_values_with_fresh_e2e(simulate, hw: HwConfig):
    ctl, robot, _ = simulate(["freeze@0.2:node=imu"], 300, tilt_deg=(1.0, -1.0))
    angles = ctl.named("IMU_ANGLES")
    pitches = [ctl.decode(f)[3] for f in angles]
    assert pitches[100:] == [pitches[100]] * 200  # held …
    assert math.degrees(robot.plant.planes[0].phi) > pitches[100] + 0.1  # … while it falls
    assert len(set(pitches[:101])) > 50
    for f in angles:
        crc_ok, counter, sender, *_ = ctl.decode(f)
        assert (
            check_echo(crc_ok, counter, sender, hw.can.nodes["imu"], f.cycle % 16) == E2EStatus.OK
        )


def test_silent_node_from_t_for_a_while(simulate):
    ctl, _, _ = simulate(["silent@0.5:node=drive_x,duration=0.3"], 1000)
    expect = set(range(250)) | set(range(400, 1000))
    assert cycles_with(ctl, "DRIVE_X_STATUS") == expect
    assert {f.cycle for f in ctl.named("HEARTBEAT_DRIVE_X")} <= expect
    assert len(ctl.named("HEARTBEAT_DRIVE_X")) == 20 - 3  # 0.5, 0.6, 0.7 s missing
    assert len(ctl.named("DRIVE_Y_STATUS")) == 1000 and len(ctl.named("HEARTBEAT_IMU")) == 20


def test_drive_fault_bit_at_t(simulate):
    ctl, robot, _ = simulate(
        ["drive_fault@0.1:node=drive_y,bit=overtemp"], 100, enable=1, currents=(0.0, 1.0)
    )
    for f in ctl.named("DRIVE_Y_STATUS"):
        v = ctl.decode(f)
        state, bits = v[5], v[6:]
        if 0 < f.cycle < 50:  # (enabled by the first command, after the first status)
            assert state == DriveState.ENABLED and not any(bits)
        elif f.cycle >= 50:
            assert state == DriveState.FAULT and list(bits) == [0, 1, 0, 0, 0, 0]  # Overtemp
    hb = [ctl.decode(f)[3] for f in ctl.named("HEARTBEAT_DRIVE_Y")]
    assert hb[-1] == NodeState.FAULT
    assert not robot.drives[1].enabled and robot.plant.planes[1].current_target_a == 0.0
    assert robot.drives[0].enabled  # the other drive carries on


@pytest.mark.parametrize(("value", "expected"), [("max", 32.767), ("min", -32.768), ("25", 25.0)])
def test_nan_payload_at_byte_level(simulate, db, value, expected):
    ctl, _, _ = simulate([f"nan@0.1:signal=Pitch,value={value}"], 60)
    for f in ctl.named("IMU_ANGLES"):
        ref = db.decode_message(f.frame_id, f.data, decode_choices=False)
        crc_ok = ctl.decode(f)[0]
        assert crc_ok  # E2E-valid: only a plausibility check can reject it
        if f.cycle >= 50:
            assert ref["Pitch"] == pytest.approx(expected)
            assert ref["Roll"] == pytest.approx(0.0)  # only the named signal
        else:
            assert ref["Pitch"] == pytest.approx(0.0)
    raw = ctl.named("IMU_ANGLES")[-1].data
    if value == "max":
        assert raw[2:4] == b"\xff\x7f"  # int16 0x7FFF
    if value == "min":
        assert raw[2:4] == b"\x00\x80"  # int16 0x8000: the "not a number" pattern


def test_nan_defaults_to_all_measurements_of_a_drive(simulate, db):
    ctl, _, _ = simulate(["nan@0:node=drive_x,value=min"], 3)
    ref = db.decode_message(0x191, ctl.named("DRIVE_X_STATUS")[0].data, decode_choices=False)
    assert ref["Position"] == -(1 << 11) and ref["Velocity"] == pytest.approx(-32.768)


def test_spoofed_commands_from_a_foreign_sender(simulate, hw: HwConfig):
    ctl, robot, _ = simulate(["spoof@0.1:current=7.5"], 100)
    frames = ctl.named("DRIVE_CMD")
    assert {f.cycle for f in frames} == set(range(50, 100))
    for f in frames:
        mc = ctl.codec["DRIVE_CMD"]
        assert not ctl.decode(f)[0]  # fails the CRC over the controller's id …
        crc_ok, counter, _sender, current_x, current_y, enable = mc.decode(f.data, 15)
        assert crc_ok and counter == f.cycle % 16  # … looks like this cycle's command …
        assert mc.sender_of(f.data, range(16)) == 15  # … from a stranger
        assert 15 not in hw.can.nodes.values()
        assert (current_x, current_y, enable) == (7.5, 7.5, 1)
    assert not any(d.enabled for d in robot.drives)  # the robot's drives never took them


def test_flood_of_high_priority_junk(simulate):
    ctl, _, _ = simulate(["flood@0.1:count=5"], 60)
    junk = [f for f in ctl.frames if f.frame_id == 0x000]
    assert len(junk) == 5 * 10 and {f.cycle for f in junk} == set(range(50, 60))
    assert all(len(f.data) == 8 for f in junk)
    assert len({f.data for f in junk}) == len(junk)  # random, not a constant pattern
    again, _, _ = simulate(["flood@0.1:count=5"], 60)
    assert [f.data for f in again.frames if f.frame_id == 0] == [f.data for f in junk]
    assert len(ctl.named("IMU_ANGLES")) == 60  # the robot still answers


def test_push_tilts_the_body(simulate):
    """A body torque on x for 0.1 s: x tilts the way it is pushed, y does not move."""
    n = 101  # the last SYNC at t = 0.2 s: right after the push
    ctl, pushed, _ = simulate(["push@0.1:torque=40,duration=0.1,axis=x"], n)
    _, calm, _ = simulate([], n)
    px, cx = pushed.plant.planes[0], calm.plant.planes[0]
    assert cx.phi == 0.0 and cx.dphi == 0.0  # upright and still without the push
    assert px.phi > 0.0 and px.dphi > 0.0
    assert pushed.plant.planes[1].phi == 0.0
    pitches = [ctl.decode(f)[3] for f in ctl.named("IMU_ANGLES")]
    assert set(pitches[:51]) == {0.0} and pitches[56] > 0.0  # starts at T = 0.1 s (cycle 50)
    # The body's generalised momentum p_φ = m12 θ̇ + m22 φ̇ gains the impulse ∫τ dt =
    # 4 N·m·s (friction acts on θ only; gravity adds a little as it tilts).
    p = pushed.plant.spec.model
    c = math.cos(px.phi)
    p_phi = (p.alpha + p.beta * c) * px.dtheta + (p.alpha + p.gamma + 2 * p.beta * c) * px.dphi
    assert p_phi == pytest.approx(4.0, rel=0.05)


def test_spin_turns_the_body_at_the_rate(simulate):
    """spin@0.1:rate=1,duration=0.5: the yaw rate reaches ≈ 1 rad/s, the wire's YawRate says
    so, and after the window the torque is released (the frictionless joint coasts)."""
    n = 301  # up to t = 0.6 s
    ctl, spun, _ = simulate(["spin@0.1:rate=1,duration=0.5"], n)
    _, calm, _ = simulate([], n)
    assert calm.plant.yaw == 0.0 and calm.plant.dyaw == 0.0
    assert spun.plant.dyaw == pytest.approx(1.0, abs=0.01)  # 5 servo time constants in
    assert spun.plant.tau_yaw_nm != 0.0 or spun.plant.t_s >= 0.6
    rates = [ctl.decode(f)[5] for f in ctl.named("IMU_RATES")]
    assert set(rates[:51]) == {0.0}  # starts at T = 0.1 s
    assert rates[-1] == pytest.approx(57.3, abs=0.7)  # °/s
    yaws = [ctl.decode(f)[5] for f in ctl.named("IMU_ANGLES")]
    assert 0.0 < yaws[-1] < 30.0  # ≈ 0.45 rad turned, degrees on the wire


def test_spin_is_bounded(hw: HwConfig):
    with pytest.raises(UsageError, match="spin rate"):
        parse_fault("spin@1:rate=11", hw)
    f = parse_fault("spin@2:rate=-1,duration=8", hw)
    assert (f.at_s, f.until_s, f.args["rate"], f.nodes) == (2.0, 10.0, -1.0, frozenset())


def test_faults_do_not_change_the_noise_stream(simulate, hw: HwConfig):
    """Each fault draws from its own stream: the IMU noise is the same with or without."""
    a, _, _ = simulate([], 100, seed=4, imu_noise_deg=0.01)
    b, _, _ = simulate(["drop@0:rate=0.5,node=drive_x"], 100, seed=4, imu_noise_deg=0.01)
    assert [f.data for f in a.named("IMU_ANGLES")] == [f.data for f in b.named("IMU_ANGLES")]


def test_faults_combine_in_a_fixed_order(simulate, db):
    """nan then corrupt on the same frame: the CRC stays broken whatever the list order."""
    for faults in (["corrupt@0", "nan@0:signal=Roll"], ["nan@0:signal=Roll", "corrupt@0"]):
        ctl, _, _ = simulate(faults, 3)
        for f in ctl.named("IMU_ANGLES"):
            assert not ctl.decode(f)[0]
            assert db.decode_message(f.frame_id, f.data)["Roll"] == pytest.approx(32.767)
