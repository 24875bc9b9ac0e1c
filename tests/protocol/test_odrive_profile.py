"""ODrive CANSimple facts (protocol/profiles/odrive.py, hw_config/odrive.dbc) checked
against the vendor's own ``odrive`` package and against cantools."""

from __future__ import annotations

import math
import struct

import cantools
import odrive.enums as vendor
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.protocol.profiles import odrive as od

DB = cantools.database.load_file(str(od.DEFAULT_DBC))
CODEC = od.ODriveCodec()


@pytest.mark.parametrize(
    ("ours", "theirs"),
    [
        (od.AxisState, vendor.AxisState),
        (od.ControlMode, vendor.ControlMode),
        (od.InputMode, vendor.InputMode),
        (od.ODriveError, vendor.ODriveError),
    ],
    ids=["AxisState", "ControlMode", "InputMode", "ODriveError"],
)
def test_constants_equal_the_vendor_enums(ours: type, theirs: type) -> None:
    """Every member the profile names has the vendor's value (0.6 firmware enums)."""
    for m in ours:
        assert m.name in theirs.__members__, f"{ours.__name__}.{m.name} not in odrive.enums"
        assert int(theirs[m.name]) == int(m), f"{ours.__name__}.{m.name}"


def test_every_vendor_error_bit_is_known() -> None:
    """A heartbeat error bit the vendor defines is named in our reason texts."""
    for e in vendor.ODriveError:
        if int(e):
            assert e.name in od.ODriveError.__members__, e.name


def test_the_dbc_holds_each_command_at_its_id() -> None:
    for cmd, name in od.CMD_MESSAGES.items():
        m = DB.get_message_by_name(name)
        assert m.frame_id == int(cmd)
        assert m.length == (0 if cmd is od.Cmd.ESTOP else 8)  # CANSimple: DLC 8 except Estop
    # The DBC's value tables are the enums
    hb = DB.get_message_by_name("Heartbeat").get_signal_by_name("Axis_State")
    assert {int(k): str(v) for k, v in hb.choices.items()} == {
        int(s): s.name for s in vendor.AxisState if int(s) <= 13 and s.name in hb.choices.values()
    } | {int(s): s.name for s in od.AxisState}


def test_frame_ids_are_node_shifted_by_five() -> None:
    assert od.frame_id(16, od.Cmd.SET_INPUT_TORQUE) == 0x20E
    assert od.split_id(0x229) == (17, od.Cmd.GET_ENCODER_ESTIMATES)


_F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
_U32 = st.integers(0, 2**32 - 1)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pos=_F32, vel=_F32, torque=_F32, err=_U32, state=st.integers(0, 255), flag=st.integers(0, 1))
def test_codec_equals_cantools(
    pos: float, vel: float, torque: float, err: int, state: int, flag: int
) -> None:
    """The precompiled structs encode and decode exactly what cantools does with the DBC."""
    c = CODEC
    cases = {
        "Get_Encoder_Estimates": {"Pos_Estimate": pos, "Vel_Estimate": vel},
        "Set_Input_Torque": {"Input_Torque": torque},
        "Heartbeat": {
            "Axis_Error": err,
            "Axis_State": state,
            "Procedure_Result": 0,
            "Trajectory_Done_Flag": flag,
        },
        "Get_Error": {"Active_Errors": err, "Disarm_Reason": err ^ 0xFFFF},
        "Set_Axis_State": {"Axis_Requested_State": state},
        "TxSdo": {"Reserved0": 0, "Endpoint_ID": state * 7, "Reserved1": 0, "Value": err},
    }
    for name, values in cases.items():
        m = DB.get_message_by_name(name)
        ours = c.encode(name, *(values[s] for s in c[name].signals))
        assert ours == m.encode(values, scaling=False, padding=False), name
        back = dict(zip(c[name].signals, c.decode(name, ours), strict=True))
        ref = m.decode(ours, decode_choices=False, scaling=False)
        for k, v in back.items():
            assert v == ref[k] or (math.isnan(v) and math.isnan(ref[k])), (name, k)


def test_error_names_and_fault_bits() -> None:
    e = od.ODriveError.WATCHDOG_TIMER_EXPIRED | od.ODriveError.DC_BUS_UNDER_VOLTAGE
    assert od.error_names(int(e)) == "DC_BUS_UNDER_VOLTAGE|WATCHDOG_TIMER_EXPIRED"
    assert od.fault_bits(int(e)) == (1 << 3) | (1 << 5)  # DriveFault WATCHDOG | UNDERVOLTAGE
    assert od.error_names(0) == "none"
    assert od.error_names(0x80000000) == "0x80000000"


def test_torque_is_validated_and_clamped_before_the_wire() -> None:
    """NaN → 0; beyond ±max_current_a → clamped; A → N·m at the motor via Kt and direction."""
    axes = (od.AxisSpec("x", 16, 0.125, 20.0, 1), od.AxisSpec("y", 17, 0.125, 20.0, -1))
    a = od.ODriveAdapter(axes, 20.0, codec=CODEC, arm_grace_s=0.1)
    sent: list = []
    a.send_commands(
        lambda m: sent.append((m.arbitration_id, bytes(m.data))), [float("nan"), 1e9], True
    )
    torques = {
        fid: struct.unpack("<f", d[:4])[0]
        for fid, d in sent
        if fid & 0x1F == od.Cmd.SET_INPUT_TORQUE
    }
    assert torques == {0x20E: 0.0, 0x22E: pytest.approx(-20.0 * 0.125)}
    states = [d for fid, d in sent if fid & 0x1F == od.Cmd.SET_AXIS_STATE]
    assert [struct.unpack("<I", d[:4])[0] for d in states] == [8, 8]  # the enable edge arms
