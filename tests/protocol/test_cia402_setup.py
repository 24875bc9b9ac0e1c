"""The start-up configuration as real SDO transfers against the LocalNode drive.

The values are verified in the drive's own object dictionary (canopen's LocalNode data
store, read through its SDO server), not in what the configurator believes it wrote.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Iterator

import can
import pytest

from ballbot_rt.errors import DriveSetupError
from ballbot_rt.protocol import cia402 as c
from ballbot_rt.protocol.cia402_setup import (
    Supervision,
    configure_drive,
    read_supervision,
    sdo_network,
)

from ..cia402_support import SETTINGS, Rig, serving

X, Y = c.DEFAULT_DRIVE_NODE_IDS


@pytest.fixture
def rig(virtual_channel: str) -> Iterator[Rig]:
    r = Rig(virtual_channel)
    yield r
    r.close()


def _od(rig: Rig, k: int, index: int, sub: int = 0) -> int:
    """A value of drive k's object dictionary as its SDO server would upload it."""
    fmt = c.OBJECT_FORMAT.get(index, "<I")
    if (index in (0x1400, 0x1800, 0x1801) and sub == 2) or (
        index in (0x1600, 0x1A00, 0x1A01) and sub == 0
    ):
        fmt = "<B"
    return struct.unpack(fmt, rig.drives[k].node.get_data(index, sub, check_readable=True))[0]


def test_configuration_lands_in_the_drives_object_dictionary(rig: Rig) -> None:
    rig.configure(start=False)
    for k, node in enumerate(rig.node_ids):
        assert _od(rig, k, 0x6060) == 10
        assert _od(rig, k, 0x6061) == 10  # mode display follows
        assert _od(rig, k, 0x6076) == SETTINGS.rated_torque_mnm
        assert _od(rig, k, 0x6072) == SETTINGS.max_torque_permille
        assert _od(rig, k, 0x1006) == SETTINGS.cycle_period_us
        assert _od(rig, k, 0x1019) == SETTINGS.sync_overflow
        assert _od(rig, k, 0x1017) == SETTINGS.heartbeat_producer_ms
        assert _od(rig, k, 0x1016, 1) == (c.CONTROLLER_NODE_ID << 16) | 250
        assert _od(rig, k, 0x6007) == c.AbortConnection.FAULT
        assert _od(rig, k, 0x605A) == SETTINGS.quick_stop_option
        ids = c.Cia402Ids.for_node(node)
        for pdo, cob in ((c.RPDO1, ids.rpdo1), (c.TPDO1, ids.tpdo1), (c.TPDO2, ids.tpdo2)):
            assert _od(rig, k, pdo.communication, 1) == cob  # valid (bit 31 clear)
            assert _od(rig, k, pdo.communication, 2) == 1  # every SYNC
            n = _od(rig, k, pdo.mapping, 0)
            got = tuple(_od(rig, k, pdo.mapping, s) for s in range(1, n + 1))
            assert got == pdo.mapping_entries()
        assert rig.drives[k].nmt_state == c.NmtState.PRE_OPERATIONAL  # not started


def test_configuration_is_the_step_list_and_each_is_read_back(rig: Rig) -> None:
    tap = can.Bus(interface="virtual", channel=rig.channel, ignore_config=True)
    try:
        with serving(rig.drives), sdo_network(rig.ctrl) as net:
            writes = configure_drive(net, X, SETTINGS, axis_name="x")
        frames = []
        while (m := tap.recv(0.0)) is not None:
            frames.append(m)
    finally:
        tap.shutdown()
    assert writes == len(c.configuration_steps(X, SETTINGS))
    requests = [bytes(m.data) for m in frames if m.arbitration_id == 0x600 + X]
    answers = [bytes(m.data) for m in frames if m.arbitration_id == 0x580 + X]
    # the two identity reads, then per step a download and an upload — all expedited
    assert len(requests) == len(answers) == 2 + 2 * writes
    downloads = [r for r in requests if r[0] & 0xE0 == 0x20]
    assert len(downloads) == writes
    steps = c.configuration_steps(X, SETTINGS)
    for req, step in zip(downloads, steps, strict=True):
        assert struct.unpack_from("<HB", req, 1) == (step.index, step.subindex)
        size = 4 - ((req[0] >> 2) & 3)
        assert req[4 : 4 + size] == step.data()
    assert not [a for a in answers if a[0] == 0x80]  # no abort


def test_rejected_write_is_a_start_up_error_naming_object_and_abort_code(rig: Rig) -> None:
    rig.drives[0].reject_write(0x6060, 0x06090030)
    with pytest.raises(DriveSetupError) as exc:
        rig.configure()
    msg = str(exc.value)
    assert msg == (
        "drive x (CiA 402 node 0x21): SDO write 0x6060:00 (modes of operation: CST) = 10 "
        "rejected: abort code 0x06090030 (Value range of parameter exceeded) — nothing armed"
    )
    assert "\n" not in msg
    assert exc.value.exit_code == 3 and exc.value.abort_code == 0x06090030
    # Nothing armed, nothing started: both drives still pre-operational, x unconfigured.
    assert [d.nmt_state for d in rig.drives] == [c.NmtState.PRE_OPERATIONAL] * 2
    assert all(d.state is c.PowerState.SWITCH_ON_DISABLED for d in rig.drives)


@pytest.mark.parametrize(("index", "sub"), [(0x1016, 1), (0x1A01, 2), (0x6072, 0)])
def test_any_rejected_step_names_its_object(rig: Rig, index: int, sub: int) -> None:
    rig.drives[1].reject_write(index, 0x08000020, subindex=sub)
    with pytest.raises(DriveSetupError, match=rf"drive y .*0x{index:04X}:{sub:02X} .*0x08000020"):
        rig.configure()


def test_drive_that_does_not_answer(rig: Rig) -> None:
    with sdo_network(rig.ctrl) as net, pytest.raises(DriveSetupError, match="no SDO answer"):
        configure_drive(net, 0x30, SETTINGS, axis_name="x", sdo_timeout_s=0.02)


def test_device_that_is_not_cia402(rig: Rig) -> None:
    rig.drives[0].node.data_store[0x1000] = {0: struct.pack("<I", 0x00000191)}
    with pytest.raises(DriveSetupError, match="not a CiA 402 device"):
        rig.configure()


def test_drive_without_cyclic_synchronous_torque(rig: Rig) -> None:
    rig.drives[0].node.data_store[0x6502] = {0: struct.pack("<I", 0x00000180)}  # csp, csv
    with pytest.raises(DriveSetupError, match="lack cyclic synchronous torque"):
        rig.configure()


def test_supervision_read_back_and_problems(rig: Rig) -> None:
    rig.configure(start=False)
    with serving(rig.drives), sdo_network(rig.ctrl) as net:
        sup = read_supervision(net, X, axis_name="x")
    assert sup == Supervision(c.CONTROLLER_NODE_ID, 250, 100, 1, 0x0240, 0)
    assert sup.problems() == []
    off = dataclasses.replace(sup, consumer_ms=0, abort_connection=0, producer_ms=0)
    assert off.problems() == [
        "heartbeat consumer 0x1016:01 is off",
        "abort connection option 0x6007 is 0 (no reaction)",
        "producer heartbeat 0x1017 is off",
    ]
    wrong = dataclasses.replace(sup, consumer_node_id=0x01)
    assert wrong.problems() == ["heartbeat consumer watches node 0x01, the controller is 0x20"]
