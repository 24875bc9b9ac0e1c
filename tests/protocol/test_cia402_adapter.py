"""The CiA 402 profile adapter on its own (docs/DESIGN.md §9.2): commands validated and
clamped before encoding, freshness by reception after the SYNC, EMCY / statusword faults
named, quick stop in safe_stop, the CiA 301 SYNC and heartbeat frames."""

from __future__ import annotations

import math
import struct

import can
import pytest

from ballbot_rt.config import load_config
from ballbot_rt.protocol import cia402 as co
from ballbot_rt.protocol.profiles import adapter_for
from ballbot_rt.protocol.profiles import cia402 as prof
from ballbot_rt.runtime.link import CycleFrames

from ..conftest import REPO

CFG = load_config(REPO / "hw_config" / "cia402.yaml")


def _adapter() -> tuple[prof.Cia402Adapter, CycleFrames, list[can.Message]]:
    a = adapter_for(CFG)
    assert isinstance(a, prof.Cia402Adapter)
    f = CycleFrames(4)
    a.bind(f, [2, 3], [1, 2])
    return a, f, []


def _tpdo(node: int, sw: int, pos: int = 0, vel: int = 0, tq: int = 0) -> list[can.Message]:
    d = co.Cia402Ids.for_node(node)
    return [
        can.Message(arbitration_id=d.tpdo1, data=struct.pack("<Hi", sw, pos), is_extended_id=False),
        can.Message(arbitration_id=d.tpdo2, data=struct.pack("<ih", vel, tq), is_extended_id=False),
    ]


def _feed(a: prof.Cia402Adapter, msgs: list[can.Message]) -> None:
    for m in msgs:
        kind, axis = a.rx_ids[m.arbitration_id]
        a.handle(kind, axis, m)


def test_sync_and_heartbeat_frames_are_cia301() -> None:
    a, _f, _ = _adapter()
    assert [bytes(a.sync_frame(c).data) for c in (0, 1, 15)] == [b"\x01", b"\x02", b"\x10"]
    assert a.sync_frame(0).arbitration_id == co.COB_ID_SYNC
    hb = a.heartbeat_frame()
    assert (hb.arbitration_id, bytes(hb.data)) == (0x720, bytes((co.NmtState.OPERATIONAL,)))


@pytest.mark.parametrize("current_a", [math.nan, 1e9, -1e9, 3.0])
def test_commands_are_validated_and_clamped(current_a: float) -> None:
    a, _f, sent = _adapter()
    a.begin(0.0)
    a.on_sync(sent.append, 0.0)
    sw_on = co.statusword(co.PowerState.OPERATION_ENABLED)
    _feed(a, _tpdo(0x21, sw_on) + _tpdo(0x22, sw_on))
    a.send_commands(sent.append, [current_a, 0.0], True)
    cw, t = struct.unpack("<Hh", bytes(sent[0].data))
    assert cw == co.Command.ENABLE_OPERATION
    lim_permille = CFG.limits.max_current_a * 2.5 / (500e-6 * 20.0)
    if current_a != current_a:
        assert t == 0
    elif abs(current_a) > 1e6:
        assert abs(t) == round(lim_permille) and math.copysign(1, t) == math.copysign(1, current_a)
    else:
        assert t == round(current_a * 2.5 / (500e-6 * 20.0))


def test_freshness_late_tpdos_are_stale() -> None:
    a, f, sent = _adapter()
    a.begin(0.0)
    _feed(a, _tpdo(0x21, 0x0040))  # before this cycle's SYNC: late
    assert f.stale[2] and f.frames_late == 2 and not f.fresh[2]
    a.on_sync(sent.append, 0.0)
    _feed(a, _tpdo(0x21, 0x0040, pos=4096 * 20))
    assert f.fresh[2] and f.theta_x == pytest.approx(2 * math.pi)
    _feed(a, _tpdo(0x21, 0x0040)[:1])  # a second copy in one cycle
    assert f.stale[2]


def test_emcy_and_dropping_out_are_faults_with_named_reasons() -> None:
    a, f, sent = _adapter()
    a.begin(0.0)
    a.on_sync(sent.append, 0.0)
    sw_on = co.statusword(co.PowerState.OPERATION_ENABLED)
    a.send_commands(sent.append, [0.0, 0.0], True)
    _feed(a, _tpdo(0x21, sw_on) + _tpdo(0x22, sw_on))
    assert (f.drive_state_x, f.drive_state_y) == (1, 1)
    emcy = can.Message(
        arbitration_id=0x0A1,
        data=struct.pack("<HB5s", 0x2310, 0x03, bytes(5)),
        is_extended_id=False,
    )
    _feed(a, [emcy])
    assert f.drive_state_x == 2
    assert a.describe_error(0) == (
        "drive_x (CiA 402 node 0x21): EMCY 0x2310 (continuous over-current), error register 0x03"
    )
    a.begin(0.002)
    a.on_sync(sent.append, 0.002)  # the next cycle
    _feed(a, _tpdo(0x22, co.statusword(co.PowerState.SWITCH_ON_DISABLED)))
    assert f.drive_state_y == 2
    assert "drive left OPERATION ENABLED" in a.describe_error(1)
    sent.clear()
    a.safe_stop(sent.append)
    assert [struct.unpack("<Hh", bytes(m.data)) for m in sent] == [(co.Command.QUICK_STOP, 0)] * 2
    assert [m.arbitration_id for m in sent] == [0x221, 0x222]


def test_not_reaching_operation_enabled_within_the_grace_is_a_fault() -> None:
    a, f, sent = _adapter()
    a.begin(0.0)
    a.on_sync(sent.append, 0.0)
    a.send_commands(sent.append, [0.0, 0.0], True)
    t = CFG.drives.cia402.arm_grace_s + 0.01
    a.begin(t)
    a.on_sync(sent.append, t)
    _feed(a, _tpdo(0x21, co.statusword(co.PowerState.SWITCH_ON_DISABLED)))
    assert f.drive_state_x == 2
    assert "did not reach OPERATION ENABLED" in a.describe_error(0)


def test_a_received_rpdo_is_a_foreign_command() -> None:
    a, f, _ = _adapter()
    m = can.Message(arbitration_id=0x222, data=bytes(4), is_extended_id=False)
    _feed(a, [m])
    assert f.foreign_id == 0x222


def test_drive_heartbeats_fill_the_heartbeat_slots() -> None:
    a, f, _sent = _adapter()
    a.begin(1.5)
    _feed(a, [can.Message(arbitration_id=0x722, data=b"\x05", is_extended_id=False)])
    assert f.heard[2] and f.heartbeat_t[2] == 1.5 and f.node_state[2] == 2
