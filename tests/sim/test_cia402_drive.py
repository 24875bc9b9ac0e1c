"""The simulated CiA 402 drive (canopen LocalNode + the EDS): state machine, PDOs, faults.

Configured by real SDO transfers (tests/cia402_support.py), then cycled by the test with
the project's own PDO codec on a hand-moved clock.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol import cia402 as c
from ballbot_rt.sim.backend import make_plant
from ballbot_rt.sim.cia402_drive import PlantPort, SimulatedCia402Drive

from ..cia402_support import SETTINGS, Rig, serving

X, Y = c.DEFAULT_DRIVE_NODE_IDS


@pytest.fixture
def rig(virtual_channel: str) -> Iterator[Rig]:
    r = Rig(virtual_channel)
    yield r
    r.close()


@pytest.fixture
def enabled(rig: Rig) -> Rig:
    rig.configure()
    rig.heartbeat()
    rig.enable()
    return rig


def test_boot_up_then_pre_operational(rig: Rig) -> None:
    rig.collect()
    for node, drive in zip(rig.node_ids, rig.drives, strict=True):
        boot = rig.of(0x700 + node)
        assert [bytes(m.data) for m in boot] == [b"\x00"]
        assert drive.nmt_state == c.NmtState.PRE_OPERATIONAL
        assert drive.state is c.PowerState.SWITCH_ON_DISABLED


def test_no_pdos_before_nmt_start(rig: Rig) -> None:
    rig.configure(start=False)
    assert rig.cycle(c.Command.SHUTDOWN) == {}
    assert all(d.state is c.PowerState.SWITCH_ON_DISABLED for d in rig.drives)


def test_enable_sequence_reaches_operation_enabled(rig: Rig) -> None:
    rig.configure()
    rig.heartbeat()
    assert rig.enable() == 3  # shutdown, switch on, enable operation
    for node in rig.node_ids:
        sw = rig.answers()[node][0]
        assert sw & 0x6F == 0x27
        assert c.check_status(sw) is None


def test_fault_reset_shutdown_switch_on_enable(enabled: Rig) -> None:
    drive = enabled.drives[0]
    drive.inject_fault()
    states = []
    for cw in (
        c.Command.FAULT_RESET,
        c.Command.SHUTDOWN,
        c.Command.SWITCH_ON,
        c.Command.ENABLE_OPERATION,
    ):
        states.append(c.decode_power_state(enabled.cycle(cw)[X][0]))
    assert states == [
        c.PowerState.SWITCH_ON_DISABLED,
        c.PowerState.READY_TO_SWITCH_ON,
        c.PowerState.SWITCHED_ON,
        c.PowerState.OPERATION_ENABLED,
    ]
    assert enabled.answers()[X][0] & 0x6F == 0x27


def test_tpdos_carry_position_velocity_torque_in_drive_units(enabled: Rig) -> None:
    enabled.port.angle_rad, enabled.port.rate_radps = 0.25, -1.5
    _sw, pos, vel, torque = enabled.cycle(c.Command.ENABLE_OPERATION, 400)[X]
    scale = enabled.drives[0].scaling
    assert pos == round(0.25 * 4096 * 4.0 / (2 * 3.141592653589793))
    assert scale.ball_angle_rad(pos) == pytest.approx(0.25, abs=1e-3)
    assert scale.ball_rate_radps(vel) == pytest.approx(-1.5, abs=1e-3)
    assert torque == 400


def test_torque_reaches_the_plant_scaled_and_limited(enabled: Rig) -> None:
    enabled.cycle(c.Command.ENABLE_OPERATION, 500)
    # 500 ‰ of 800 mN·m at the motor, × gear 4 at the ball.
    assert enabled.port.torque_nm[0] == pytest.approx(0.5 * 0.8 * 4.0)
    enabled.cycle(c.Command.ENABLE_OPERATION, 30000)  # beyond 0x6072 = 1500 ‰
    assert enabled.port.torque_nm[0] == pytest.approx(1.5 * 0.8 * 4.0)
    assert enabled.drives[0].torque_permille == 1500


def test_rpdo_type_1_acts_at_the_next_sync(enabled: Rig) -> None:
    enabled.cycle(c.Command.ENABLE_OPERATION, 100)
    enabled.send(c.Cia402Ids.for_node(X).rpdo1, enabled.cmd.encode(0x0F, 700))
    enabled.settle()
    assert enabled.drives[0].torque_permille == 100  # received, not yet actuated
    enabled.send(c.COB_ID_SYNC, enabled.sync.next())
    enabled.settle()
    assert enabled.drives[0].torque_permille == 700


def test_rpdo_type_255_acts_on_reception(rig: Rig) -> None:
    import dataclasses

    rig.configure(dataclasses.replace(SETTINGS, rpdo_transmission_type=255))
    rig.heartbeat()
    rig.enable()
    rig.send(c.Cia402Ids.for_node(X).rpdo1, rig.cmd.encode(0x0F, 321))
    rig.settle()
    assert rig.drives[0].torque_permille == 321


def test_short_rpdo_is_not_processed(enabled: Rig) -> None:
    enabled.send(c.Cia402Ids.for_node(X).rpdo1, b"\x0f\x00")
    enabled.settle()
    emcy = enabled.of(c.Cia402Ids.for_node(X).emcy)
    assert c.decode_emcy(emcy[-1].data)[0] == c.EMCY_PDO_LENGTH


@pytest.mark.parametrize(("qso", "end"), [(2, "SWITCH_ON_DISABLED"), (6, "QUICK_STOP_ACTIVE")])
def test_quick_stop_on_fault(enabled: Rig, qso: int, end: str) -> None:
    """The controller's FAULT command (quick stop) takes the torque off at that SYNC."""
    enabled.drives[0].node.sdo[0x605A].raw = qso  # the drive's own OD (LocalNode)
    enabled.cycle(c.Command.ENABLE_OPERATION, 800)
    assert enabled.port.torque_nm[0] != 0.0
    sw = enabled.cycle(c.Command.QUICK_STOP, 800)[X][0]
    assert enabled.port.torque_nm[0] == 0.0
    assert c.decode_power_state(sw) is c.PowerState[end]
    assert c.check_status(sw) is not None
    if qso == 6:  # transition 16: enable operation leaves quick stop
        assert c.decode_power_state(enabled.cycle(0x0F)[X][0]) is c.PowerState.OPERATION_ENABLED


def test_disable_voltage_takes_the_torque_off(enabled: Rig) -> None:
    enabled.cycle(c.Command.ENABLE_OPERATION, 800)
    sw = enabled.cycle(c.Command.DISABLE_VOLTAGE, 800)[X][0]
    assert c.decode_power_state(sw) is c.PowerState.SWITCH_ON_DISABLED
    assert enabled.port.torque_nm[0] == 0.0


def test_emcy_fault_is_decoded_with_its_error_code(enabled: Rig) -> None:
    enabled.cycle(c.Command.ENABLE_OPERATION, 800)
    enabled.drives[1].inject_fault(0x4310, 0x08)
    enabled.settle()
    frames = enabled.of(c.Cia402Ids.for_node(Y).emcy)
    code, register, _ = c.decode_emcy(frames[-1].data)
    assert (code, register) == (0x4310, 0x09)  # + generic error bit
    assert "EMCY 0x4310 (drive temperature too high)" in c.emcy_reason(code, register, "y")
    sw = enabled.cycle(c.Command.ENABLE_OPERATION, 800)[Y][0]
    assert c.check_status(sw) is c.StatusFault.DRIVE_FAULT
    assert enabled.port.torque_nm[1] == 0.0
    assert enabled.drives[1].node.sdo[0x603F].raw == 0x4310  # error code object
    enabled.cycle(c.Command.FAULT_RESET)
    reset = c.decode_emcy(enabled.of(c.Cia402Ids.for_node(Y).emcy)[-1].data)
    assert reset[:2] == (0x0000, 0)  # error reset EMCY
    assert enabled.drives[1].node.sdo[0x603F].raw == 0


def test_persistent_fault_survives_reset(enabled: Rig) -> None:
    enabled.drives[0].inject_fault(persistent=True)
    enabled.cycle(c.Command.FAULT_RESET)
    assert enabled.drives[0].state is c.PowerState.FAULT
    enabled.drives[0].clear_fault_cause()
    enabled.cycle(0)
    enabled.cycle(c.Command.FAULT_RESET)
    assert enabled.drives[0].state is c.PowerState.SWITCH_ON_DISABLED


def test_drop_out_of_operation_enabled_is_detected(enabled: Rig) -> None:
    enabled.cycle(c.Command.ENABLE_OPERATION, 300)
    enabled.drives[0].drop_out()
    sw = enabled.cycle(c.Command.ENABLE_OPERATION, 300)[X][0]
    assert c.check_status(sw) is c.StatusFault.DROPPED_OUT
    assert "drive x: drive left OPERATION ENABLED" in c.status_reason(
        c.StatusFault.DROPPED_OUT, sw, "x"
    )
    assert enabled.port.torque_nm[0] == 0.0
    assert enabled.of(c.Cia402Ids.for_node(X).emcy) == []  # no EMCY: only the status says it


@pytest.mark.parametrize(
    ("option", "state"),
    [
        (c.AbortConnection.NO_ACTION, c.PowerState.OPERATION_ENABLED),
        (c.AbortConnection.FAULT, c.PowerState.FAULT),
        (c.AbortConnection.DISABLE_VOLTAGE, c.PowerState.SWITCH_ON_DISABLED),
        (c.AbortConnection.QUICK_STOP, c.PowerState.SWITCH_ON_DISABLED),  # 605A = 2
    ],
)
def test_controller_heartbeat_loss_reaction_per_0x6007(
    rig: Rig, option: c.AbortConnection, state: c.PowerState
) -> None:
    import dataclasses

    rig.configure(dataclasses.replace(SETTINGS, abort_connection=option))
    rig.heartbeat()
    rig.enable()
    rig.cycle(c.Command.ENABLE_OPERATION, 600)
    rig.clock.t += 0.2  # within 250 ms: still fine
    rig.settle()
    assert rig.drives[0].state is c.PowerState.OPERATION_ENABLED
    rig.heartbeat()
    rig.settle()
    rig.clock.t += 0.26  # 260 ms after the last controller heartbeat
    rig.settle()
    for node, drive in zip(rig.node_ids, rig.drives, strict=True):
        assert drive.heartbeat_lost
        assert drive.state is state
        emcy = [c.decode_emcy(m.data)[0] for m in rig.of(c.Cia402Ids.for_node(node).emcy)]
        assert emcy == [c.EMCY_HEARTBEAT_ERROR]
    assert (rig.port.torque_nm[0] == 0.0) is (option != c.AbortConnection.NO_ACTION)
    if option == c.AbortConnection.FAULT:
        assert rig.drives[0].node.sdo[0x603F].raw == c.EMCY_HEARTBEAT_ERROR


def test_no_heartbeat_monitoring_before_the_first_heartbeat(rig: Rig) -> None:
    rig.configure()
    rig.clock.t += 10.0
    rig.settle()
    assert not any(d.heartbeat_lost for d in rig.drives)


def test_drive_produces_its_heartbeat_per_0x1017(rig: Rig) -> None:
    rig.configure()
    hb = c.Cia402Ids.for_node(X).heartbeat
    before = len(rig.of(hb))
    for k in range(1, 6):
        rig.clock.t = k * 0.1 + 1e-9  # just after each 100 ms deadline
        rig.settle()
        rig.clock.t = k * 0.1 + 0.05  # and half-way to the next: nothing due
        rig.settle()
    got = rig.of(hb)[before:]
    assert len(got) == 5  # 0.5 s at 100 ms
    assert {bytes(m.data) for m in got} == {bytes((c.NmtState.OPERATIONAL,))}
    rig.drives[0].heartbeat_silent = True
    n = len(rig.of(hb))
    rig.clock.t += 1.0
    rig.settle()
    assert len(rig.of(hb)) == n


def test_project_sync_with_e2e_header_is_rejected_with_emcy(enabled: Rig) -> None:
    """A 2-byte SYNC (the project's own) is no CiA 301 SYNC with 0x1019 = 16: EMCY 0x8240."""
    n = len(enabled.frames)
    enabled.send(c.COB_ID_SYNC, b"\x00\x00")
    enabled.settle()
    new = enabled.frames[n:]
    assert not [m for m in new if m.arbitration_id == c.Cia402Ids.for_node(X).tpdo1]
    emcy = [
        c.decode_emcy(m.data)[0] for m in new if m.arbitration_id == c.Cia402Ids.for_node(X).emcy
    ]
    assert emcy == [c.EMCY_SYNC_LENGTH]
    assert enabled.drives[0].stats["sync_bad_length"] == 1


def test_nmt_pre_operational_while_enabled_reacts_per_0x6007(enabled: Rig) -> None:
    enabled.send(0x000, bytes((c.NmtCommand.ENTER_PRE_OPERATIONAL, X)))
    enabled.settle()
    assert enabled.drives[0].state is c.PowerState.FAULT  # 0x6007 = 1
    assert enabled.drives[1].state is c.PowerState.OPERATION_ENABLED  # addressed to x only
    assert enabled.cycle(0x0F).keys() == {Y}  # x sends no PDOs in pre-operational


def test_nmt_reset_node_restores_the_eds_defaults(enabled: Rig) -> None:
    enabled.send(0x000, bytes((c.NmtCommand.RESET_NODE, X)))
    enabled.settle()
    d = enabled.drives[0]
    assert d.nmt_state == c.NmtState.PRE_OPERATIONAL
    assert d.state is c.PowerState.SWITCH_ON_DISABLED
    assert d.node.sdo[0x6060].raw == 0 and d.node.sdo[0x1017].raw == 0
    assert [bytes(m.data) for m in enabled.of(0x700 + X)][-1] == b"\x00"  # boot-up again


# --- the drive's own SDO checks (canopen's SDO server answers with the abort) ------------


def _client(rig: Rig, node: int) -> canopen.RemoteNode:
    net = canopen.Network(rig.ctrl)
    net.NOTIFIER_CYCLE = 0.02
    net.connect()
    remote = net.add_node(node, str(c.EDS_PATH))
    remote.sdo.RESPONSE_TIMEOUT = 0.5
    return remote


@pytest.mark.parametrize(
    ("index", "sub", "value", "code"),
    [
        (0x6060, 0, 9, 0x06090030),  # only CST (and "no mode")
        (0x6007, 0, 4, 0x06090030),
        (0x1019, 0, 16, 0x08000022),  # 0x1006 is not 0
        (0x1A00, 1, 0x60400010, 0x08000022),  # mapping a PDO that is valid
        (0x1005, 0, 0x81, 0x06090030),
        (0x6041, 0, 1, 0x06010002),  # read-only (canopen's own check)
    ],
)
def test_drive_aborts_bad_writes(rig: Rig, index: int, sub: int, value: int, code: int) -> None:
    rig.configure(start=False)
    remote = _client(rig, X)
    try:
        with serving(rig.drives), pytest.raises(SdoAbortedError) as exc:
            var = remote.sdo[index] if sub == 0 else remote.sdo[index][sub]
            var.raw = value
        assert exc.value.code == code
    finally:
        remote.network.notifier.stop()


def test_mapping_rejects_an_object_that_cannot_be_mapped(rig: Rig) -> None:
    rig.configure(start=False)
    remote = _client(rig, X)
    try:
        with serving(rig.drives):
            remote.sdo[0x1800][1].raw = c.PDO_COB_ID_INVALID | 0x1A1
            with pytest.raises(SdoAbortedError) as exc:
                remote.sdo[0x1A00][1].raw = (0x6076 << 16) | 32  # rated torque: not mappable
            assert exc.value.code == 0x06040041
            with pytest.raises(SdoAbortedError) as exc:
                remote.sdo[0x1A00][1].raw = (0x6041 << 16) | 32  # statusword is 16 bits
            assert exc.value.code == 0x06040041
    finally:
        remote.network.notifier.stop()


def test_tpdo_values_agree_with_canopens_own_decoding(enabled: Rig) -> None:
    """canopen's PDO map (read back over SDO from the drive) decodes the TPDO like the codec."""
    remote_net = canopen.Network(enabled.ctrl)
    remote = remote_net.add_node(X, str(c.EDS_PATH))
    remote_net.NOTIFIER_CYCLE = 0.02
    remote_net.connect()
    try:
        with serving(enabled.drives):
            remote.tpdo.read()  # the mapping as configured, over SDO
            remote.rpdo.read()
        enabled.port.angle_rad = -0.75
        frame = enabled.cmd.encode(0x0F, -250)
        rpdo = remote.rpdo[1]
        rpdo["Controlword"].raw = 0x0F
        rpdo["Target torque"].raw = -250
        assert bytes(rpdo.data) == frame
        enabled.drives[0].poll(0.0)
        enabled.send(c.Cia402Ids.for_node(X).rpdo1, frame)
        enabled.send(c.COB_ID_SYNC, enabled.sync.next())
        enabled.drives[0].poll(0.0)
        assert remote.tpdo[1].wait_for_reception(2.0) is not None
        tp1 = remote.tpdo[1]
        sw, pos = enabled.tpdo1.decode(bytes(tp1.data))
        assert (tp1["Statusword"].raw, tp1["Position actual value"].raw) == (sw, pos)
        assert pos == enabled.drives[0].scaling.position_inc(-0.75)
    finally:
        remote_net.notifier.stop()


# --- the plant interface ------------------------------------------------------------------


def test_plant_port_drives_the_plant(hw: HwConfig, virtual_channel: str) -> None:
    import can

    plant = make_plant(hw)
    plant.planes[1].theta, plant.planes[1].dtheta = 0.3, 2.0
    port = PlantPort(plant)
    kt = hw.limits.torque_per_amp_nm
    port.set_ball_torque_nm(1, 0.5 * kt)
    assert plant.planes[1].current_target_a == pytest.approx(0.5)
    assert (port.ball_angle_rad(1), port.ball_rate_radps(1)) == (0.3, 2.0)
    bus = can.Bus(interface="virtual", channel=virtual_channel, ignore_config=True)
    try:
        drive = SimulatedCia402Drive(bus, 0x22, 1, port, counts_per_motor_rev=2048, gear_ratio=2.0)
        raw = drive.node.get_data(0x6064, 0)
        assert struct.unpack("<i", raw)[0] == drive.scaling.position_inc(0.3)
    finally:
        bus.shutdown()
