"""The controller-side CiA 402 link against the simulated drive, cycle by cycle.

The loop's order: SYNC → the drives' TPDOs → decode → command → RPDO1 (actuated by the
drive at the next SYNC, transmission type 1).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.protocol import cia402 as c
from ballbot_rt.protocol.cia402_link import Cia402DriveLink

from ..cia402_support import SETTINGS, Rig

X, Y = c.DEFAULT_DRIVE_NODE_IDS
SCALING = c.DriveScaling(4096, 4.0, SETTINGS.rated_torque_mnm)


class Loop:
    """The controller's cycle over a Rig, with one link per drive."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.links = [
            Cia402DriveLink(n, SCALING, SETTINGS.max_torque_permille, "xy"[k])
            for k, n in enumerate(rig.node_ids)
        ]
        self.t_ns = 0
        self.armed = False  # set once every drive reported Operation enabled

    def cycle(
        self, enable: bool, torque_nm: float = 0.0, *, safe: bool = False
    ) -> list[str | None]:
        """One cycle; returns each drive's fault reason (armed = ``enable``)."""
        rig = self.rig
        for link in self.links:
            link.begin_cycle()
        rig.send(c.COB_ID_SYNC, rig.sync.next())
        for m in rig.settle():
            for link in self.links:
                if link.on_frame(m.arbitration_id, m.data, self.t_ns):
                    break
        reasons = [link.fault_reason(armed=self.armed) for link in self.links]
        self.armed = self.armed or all(link.enabled for link in self.links)
        for link in self.links:
            payload = link.safe_command() if safe else link.command(enable, torque_nm)
            rig.send(link.ids.rpdo1, payload)
        rig.settle()
        self.t_ns += 2_000_000
        return reasons


@pytest.fixture
def loop(virtual_channel: str) -> Iterator[Loop]:
    rig = Rig(virtual_channel)
    rig.configure()
    rig.heartbeat()
    yield Loop(rig)
    rig.close()


def test_enable_then_torque_one_cycle_later(loop: Loop) -> None:
    cycles = 0
    while not all(link.enabled for link in loop.links):
        assert loop.cycle(True, 1.0) == [None, None]  # unarmed: not yet enabled is no fault
        cycles += 1
        assert cycles <= 6
    assert all(link.fresh for link in loop.links)
    # shutdown, switch on, enable operation sent in cycles 1–3, acted on at SYNCs 2–4
    assert cycles == 4
    loop.cycle(True, 1.0)
    assert loop.rig.port.torque_nm[0] == pytest.approx(1.0, abs=SCALING.ball_torque_nm(1))
    assert loop.links[0].torque_actual_permille == round(1.0 / SCALING.ball_torque_nm(1))


def test_angle_and_rate_come_from_the_tpdos(loop: Loop) -> None:
    loop.rig.port.angle_rad, loop.rig.port.rate_radps = -1.25, 3.5
    loop.cycle(False)
    link = loop.links[1]
    assert link.fresh
    assert link.theta_rad == pytest.approx(-1.25, abs=SCALING.ball_angle_rad(1))
    assert link.dtheta_radps == pytest.approx(3.5, abs=SCALING.ball_angle_rad(1))


def _enable(loop: Loop) -> None:
    for _ in range(6):
        loop.cycle(True, 0.5)
    assert all(link.enabled for link in loop.links)


def test_emcy_is_a_named_fault_with_the_code(loop: Loop) -> None:
    _enable(loop)
    loop.rig.drives[1].inject_fault(0x2310, 0x02)
    reasons = loop.cycle(True, 0.5)
    assert reasons[0] is None
    assert reasons[1] == "drive y: EMCY 0x2310 (continuous over-current), error register 0x03"


def test_drop_out_is_a_named_fault_and_safe_command_stops(loop: Loop) -> None:
    _enable(loop)
    loop.rig.drives[0].drop_out()
    reasons = loop.cycle(True, 0.5)
    assert reasons[0] == (
        "drive x: drive left OPERATION ENABLED (statusword 0x0240, SWITCH ON DISABLED)"
    )
    loop.cycle(True, 0.5, safe=True)  # the detecting cycle commands quick stop
    loop.cycle(True, 0.5, safe=True)  # actuated at this SYNC (type 1)
    assert loop.rig.port.torque_nm == {0: 0.0, 1: 0.0}
    assert loop.rig.drives[1].state is c.PowerState.SWITCH_ON_DISABLED  # 605A = 2


def test_heartbeat_loss_seen_by_the_controller_as_emcy(loop: Loop) -> None:
    _enable(loop)
    loop.rig.clock.t += 0.3  # the controller's heartbeat stopped 300 ms ago
    reasons = loop.cycle(True, 0.5)
    assert reasons == [
        "drive x: EMCY 0x8130 (life guard or heartbeat error), error register 0x11",
        "drive y: EMCY 0x8130 (life guard or heartbeat error), error register 0x11",
    ]


def test_disable_commands_zero_torque(loop: Loop) -> None:
    _enable(loop)
    loop.cycle(False, 2.0)
    loop.cycle(False, 2.0)
    assert loop.rig.port.torque_nm == {0: 0.0, 1: 0.0}
    assert not any(link.enabled for link in loop.links)


def test_link_ignores_other_ids_and_counts_bad_lengths() -> None:
    link = Cia402DriveLink(X, SCALING, 1000)
    assert not link.on_frame(0x181, b"\x00" * 7, 0)
    assert link.on_frame(link.ids.tpdo1, b"\x00" * 5, 0)
    assert link.bad_frames == 1 and not link.fresh_status
    assert link.on_frame(link.ids.heartbeat, b"\x05", 7)
    assert (link.nmt_state, link.heartbeat_ns) == (5, 7)
    link.on_frame(link.ids.emcy, struct.pack("<HB5s", 0x8611, 0x20, b""), 0)
    assert "EMCY 0x8611 (following error)" in (link.fault_reason(armed=False) or "")
    link.on_frame(link.ids.emcy, struct.pack("<HB5s", 0, 0, b""), 0)  # error reset
    assert link.emcy_code is None


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(list(c.PowerState)))
def test_command_never_exceeds_the_limit_and_nan_stops(torque: float, state: c.PowerState) -> None:
    link = Cia402DriveLink(X, SCALING, 1200)
    link.statusword = c.statusword(state)
    cw, t = c.PdoCodec(c.RPDO1).decode(link.command(True, torque))
    assert -1200 <= t <= 1200
    if torque != torque:
        assert (cw, t) == (c.Command.QUICK_STOP, 0)
    elif state is not c.PowerState.SWITCHED_ON and state is not c.PowerState.OPERATION_ENABLED:
        assert t == 0  # no torque before enable operation is commanded
    assert c.PdoCodec(c.RPDO1).decode(link.safe_command()) == (c.Command.QUICK_STOP, 0)
