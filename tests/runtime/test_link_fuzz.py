"""Fuzzer: random CAN frames arriving at the controller link (issue 9, item 8).

Any id (11- and 29-bit), DLC 0–8, any payload, remote/error flags, and valid-CRC garbage
(built with the codec's ``with_crc`` / ``encode_raw``, with the right or a wrong sender
and counter) go into :meth:`ControllerLink.drain` / :meth:`collect` over an in-process
bus. The cycle then runs what the loop runs on them: the safety monitor, both plane
controllers, the drive commands. Invariant: nothing raises but a one-line
``BallbotError``; the safety verdict is ``None`` or one line; the commands on the wire
(decoded from the bus) never exceed the current limit.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.control.laws import BallbotController, ControlParams
from ballbot_rt.errors import BallbotError
from ballbot_rt.protocol.bus import open_bus
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.runtime.link import ControllerLink
from ballbot_rt.runtime.safety import SafetyMonitor
from ballbot_rt.runtime.states import State

EXAMPLES = 2000
CURRENT_LSB_A = 0.001  # DRIVE_CMD CurrentX/CurrentY resolution (DBC factor)


@pytest.fixture(scope="module")
def rig(hw: HwConfig) -> Iterator[tuple[HwConfig, Codec, can.BusABC, can.BusABC]]:
    codec = Codec.from_config(hw)
    channel = "ballbot-link-fuzz"
    ctrl_bus = open_bus(hw.can, interface="virtual", channel=channel)
    other = open_bus(hw.can, interface="virtual", channel=channel)
    yield hw, codec, ctrl_bus, other
    ctrl_bus.shutdown()
    other.shutdown()


def _flush(bus: can.BusABC) -> None:
    while bus.recv(0.0) is not None:
        pass


# A frame: (id, extended, dlc, payload, remote, error) with random bits, or one of the
# protocol's messages with garbage values under a valid CRC.
def _raw(ext: bool, ident: int, data: bytes, remote: bool, error: bool) -> tuple:
    return ("raw", ident if ext else ident & 0x7FF, ext, data, remote, error)


random_frames = st.builds(
    _raw,
    st.booleans(),
    st.integers(0, 0x1FFFFFFF),
    st.binary(min_size=0, max_size=8),
    st.booleans(),
    st.booleans(),
)
garbage_frames = st.tuples(
    st.just("crc"),
    st.integers(0, 255),  # which message (mod the number of messages)
    st.binary(min_size=8, max_size=8),  # raw bits, cut to the message's DLC
    st.sampled_from(("expected", "echo", "any")),  # sender / counter choice
    st.integers(0, 15),
    st.integers(0, 15),
)
frames = st.lists(st.one_of(random_frames, garbage_frames), min_size=0, max_size=10)


def _message(spec: tuple, codec: Codec, hw: HwConfig, k: int) -> can.Message:
    if spec[0] == "raw":
        _, ident, ext, data, remote, error = spec
        return can.Message(
            arbitration_id=ident,
            is_extended_id=ext,
            data=b"" if remote else data,
            dlc=len(data),
            is_remote_frame=remote,
            is_error_frame=error,
        )
    _, which, bits, mode, counter, sender = spec
    mc = codec.messages[which % len(codec.messages)]
    if mode == "any":
        data = mc.with_crc(bits[: mc.dlc], sender)  # implicit sender: its CRC (§4.5)
    else:
        # The header right: garbage values get past CRC, sender and counter checks.
        own = {"IMU_ANGLES": "imu", "IMU_RATES": "imu", "DRIVE_X_STATUS": "drive_x",
               "DRIVE_Y_STATUS": "drive_y"}  # fmt: skip
        if mode == "expected" and mc.name in own:
            sender = hw.can.nodes[own[mc.name]]
        raw = int.from_bytes(bits, "little")
        values = [(raw >> s.start_bit) & ((1 << s.length_bits) - 1) for s in mc.signals]
        data = mc.encode_raw(k & 0xF if mode == "echo" else counter, sender, *values)
    return mc.message(data)


@settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(cycles=st.lists(frames, min_size=1, max_size=2), use_collect=st.booleans())
def test_random_frames_never_crash_the_link_nor_exceed_the_current_limit(
    rig, cycles, use_collect
) -> None:
    hw, codec, bus, other = rig
    _flush(bus)
    _flush(other)
    link = ControllerLink(bus, codec, hw, own_messages=False)
    safety = SafetyMonitor(hw, link.schedule.answers, link.node_names)
    params = ControlParams.from_config(hw)
    ctrl = BallbotController(params)
    limit_a = params.current_limit_a
    cmd = codec["DRIVE_CMD"]
    for k, specs in enumerate(cycles):
        t = k * hw.control.period_s
        try:
            link.begin_cycle(k, t)
            link.send_sync()
            for spec in specs:
                other.send(_message(spec, codec, hw, k))
            if use_collect:
                link.collect(0, lambda: 1)  # deadline passed: drain what is queued
            else:
                link.drain()
            f = link.frames
            reason = safety.check(t, State.BALANCE, f, overrun=False, tracking_error_m=0.0)
            cx = ctrl.x.update(f.phi_x, f.dphi_x, f.theta_x, f.dtheta_x, 0, 0, 0, 0, 0)
            cy = ctrl.y.update(f.phi_y, f.dphi_y, f.theta_y, f.dtheta_y, 0, 0, 0, 0, 0)
            link.send_commands(cx, cy, reason is None)
        except BallbotError as exc:
            assert "\n" not in str(exc)
            continue
        assert reason is None or (isinstance(reason, str) and "\n" not in reason)
        assert math.isfinite(cx) and math.isfinite(cy)
        assert abs(cx) <= limit_a and abs(cy) <= limit_a
        # What actually went out on the wire (the other handle sees our frames).
        seen = 0
        while (msg := other.recv(0.0)) is not None:
            if msg.arbitration_id == cmd.frame_id:
                crc_ok, _counter, _sender, current_x, current_y, _enable = cmd.decode(msg.data)
                assert crc_ok and abs(current_x) <= limit_a + CURRENT_LSB_A / 2
                assert abs(current_y) <= limit_a + CURRENT_LSB_A / 2
                seen += 1
        assert seen == 1
