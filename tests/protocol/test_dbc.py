"""hw_config/ballbot.dbc against the protocol spec (docs/ARCHITECTURE.md), the YAML and constants."""

from __future__ import annotations

import itertools
import math

import cantools
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol import constants
from ballbot_rt.protocol.busload import frame_bits
from ballbot_rt.protocol.codec import Codec

# docs/ARCHITECTURE.md "CAN protocol", transcribed: message → (DLC, {signal: (start, length,
# signed, scale, unit)}) for the payload signals.
SPEC: dict[str, tuple[int, dict[str, tuple[int, int, bool, float, str]]]] = {
    "ESTOP": (3, {"Reason": (16, 8, False, 1, "")}),
    "SYNC": (2, {}),
    "IMU_ANGLES": (
        8,
        {
            "Pitch": (16, 16, True, 0.001, "deg"),
            "Roll": (32, 16, True, 0.001, "deg"),
            "Yaw": (48, 15, True, 180 / 2**14, "deg"),  # a 15-bit binary angle
            "ImuStatus": (63, 1, False, 1, ""),
        },
    ),
    "IMU_RATES": (
        8,
        {
            "PitchRate": (16, 16, True, 0.01, "deg/s"),
            "RollRate": (32, 16, True, 0.01, "deg/s"),
            "YawRate": (48, 16, True, 0.01, "deg/s"),
        },
    ),
}
# The drive frames carry their sender implicitly (in the CRC, docs/DESIGN.md §4.5): no
# Sender nibble, the payload starts at bit 12.
SPEC["DRIVE_CMD"] = (  # the x and y drives' group command
    6,
    {
        "CurrentX": (12, 16, True, 0.001, "A"),
        "CurrentY": (28, 16, True, 0.001, "A"),
        "Enable": (44, 1, False, 1, ""),
    },
)
SPEC["DRIVE_Z_CMD"] = (  # the optional yaw drive (docs/DESIGN.md §8.8)
    4,
    {"Current": (12, 16, True, 0.001, "A"), "Enable": (28, 1, False, 1, "")},
)
for _axis in "XYZ":
    SPEC[f"DRIVE_{_axis}_STATUS"] = (
        6,
        {
            "Position": (12, 12, True, 1, "counts"),  # wraps: the controller unwraps it
            "Velocity": (24, 16, True, 0.001, "rad/s"),
            "DriveState": (40, 2, False, 1, ""),
            "FaultOvercurrent": (42, 1, False, 1, ""),
            "FaultOvertemp": (43, 1, False, 1, ""),
            "FaultEncoder": (44, 1, False, 1, ""),
            "FaultWatchdog": (45, 1, False, 1, ""),
            "FaultEstop": (46, 1, False, 1, ""),
            "FaultUndervoltage": (47, 1, False, 1, ""),
        },
    )
IMPLICIT_SENDER = {"DRIVE_CMD", "DRIVE_Z_CMD", *(f"DRIVE_{a}_STATUS" for a in "XYZ")}
for _node in ("CONTROLLER", "IMU", "DRIVE_X", "DRIVE_Y", "DRIVE_Z"):
    SPEC[f"HEARTBEAT_{_node}"] = (3, {"NodeState": (16, 8, False, 1, "")})

TRANSMITTER = {
    "SYNC": "CONTROLLER",
    "DRIVE_CMD": "CONTROLLER",
    "DRIVE_Z_CMD": "CONTROLLER",
    "IMU_ANGLES": "IMU",
    "IMU_RATES": "IMU",
    "DRIVE_X_STATUS": "DRIVE_X",
    "DRIVE_Y_STATUS": "DRIVE_Y",
    "DRIVE_Z_STATUS": "DRIVE_Z",
}


@pytest.fixture(scope="module")
def db(hw: HwConfig) -> cantools.database.can.Database:
    return cantools.database.load_file(str(hw.dbc_path), strict=True)


def test_loads_in_strict_mode_and_has_the_spec_messages(db) -> None:
    assert {m.name for m in db.messages} == set(SPEC)
    assert {n.name for n in db.nodes} == {"CONTROLLER", "IMU", "DRIVE_X", "DRIVE_Y", "DRIVE_Z"}


@pytest.mark.parametrize("name", sorted(SPEC))
def test_layout_matches_the_spec(db, name: str) -> None:
    m = db.get_message_by_name(name)
    dlc, payload = SPEC[name]
    assert m.length == dlc
    assert not m.is_extended_frame
    got = {}
    for s in m.signals:
        assert s.byte_order == "little_endian", s.name
        got[s.name] = (s.start, s.length, s.is_signed, s.scale, s.unit or "")
    assert got.pop("CRC") == (0, 8, False, 1, "")
    assert got.pop("Counter") == (8, 4, False, 1, "")
    if name not in IMPLICIT_SENDER:
        assert got.pop("Sender") == (12, 4, False, 1, "")
    assert got == payload
    # payload signals are listed in bit order, which is the order encode() takes them
    starts = [s.start for s in m.signals]
    assert starts == sorted(starts)


@pytest.mark.parametrize("name", sorted(SPEC))
def test_signal_ranges_are_the_full_raw_range(db, name: str) -> None:
    # the codec saturates to [min|max]; they must be what the bits can hold
    for s in db.get_message_by_name(name).signals:
        lo = -(2 ** (s.length - 1)) if s.is_signed else 0
        hi = 2 ** (s.length - 1) - 1 if s.is_signed else 2**s.length - 1
        assert s.minimum == pytest.approx(lo * s.scale), s.name
        assert s.maximum == pytest.approx(hi * s.scale), s.name


def test_transmitters_and_receivers(db, hw: HwConfig) -> None:
    for name, tx in TRANSMITTER.items():
        assert db.get_message_by_name(name).senders == [tx]
    assert set(db.get_message_by_name("ESTOP").senders) == {n.name for n in db.nodes}
    for node in hw.can.nodes:
        hb = db.get_message_by_name(constants.heartbeat_message(node))
        assert hb.senders == [node.upper()]
    assert db.get_message_by_name("IMU_ANGLES").receivers == {"CONTROLLER"}
    cmd = db.get_message_by_name("DRIVE_CMD")
    assert cmd.receivers == {"DRIVE_X", "DRIVE_Y"}
    # each drive's field reaches only that drive; Enable reaches both
    assert cmd.get_signal_by_name("CurrentX").receivers == ["DRIVE_X"]
    assert cmd.get_signal_by_name("CurrentY").receivers == ["DRIVE_Y"]
    assert set(cmd.get_signal_by_name("Enable").receivers) == {"DRIVE_X", "DRIVE_Y"}
    assert db.get_message_by_name("DRIVE_Z_CMD").receivers == {"DRIVE_Z"}
    assert db.get_message_by_name("SYNC").receivers == {"IMU", "DRIVE_X", "DRIVE_Y", "DRIVE_Z"}


def test_dbc_ids_equal_yaml_defaults(db, hw: HwConfig) -> None:
    assert {m.name: m.frame_id for m in db.messages} == hw.can.ids


def test_heartbeat_ids_follow_the_canopen_convention(hw: HwConfig) -> None:
    for node, node_id in hw.can.nodes.items():
        assert hw.can.ids[constants.heartbeat_message(node)] == 0x700 + node_id


def test_priorities(hw: HwConfig) -> None:
    """e-stop < SYNC < commands < sensors < heartbeats (lower id wins arbitration)."""
    ids = hw.can.ids
    groups = [
        ["ESTOP"],
        ["SYNC"],
        ["DRIVE_CMD", "DRIVE_Z_CMD"],
        ["IMU_ANGLES", "IMU_RATES", "DRIVE_X_STATUS", "DRIVE_Y_STATUS", "DRIVE_Z_STATUS"],
        [n for n in ids if n.startswith("HEARTBEAT_")],
    ]
    assert sum(len(g) for g in groups) == len(ids)
    for higher, lower in itertools.pairwise(groups):
        assert max(ids[n] for n in higher) < min(ids[n] for n in lower), (higher, lower)


def test_e2e_data_ids_distinct_16_bit(db) -> None:
    data_ids = [m.dbc.attributes["E2EDataID"].value for m in db.messages]
    assert len(set(data_ids)) == len(data_ids)
    assert all(0 <= d <= 0xFFFF for d in data_ids)
    assert db.dbc.attribute_definitions["E2EDataID"].kind == "BO_"


def test_cycle_times(db, hw: HwConfig) -> None:
    period_ms = 1000.0 / hw.control.rate_hz
    for m in db.messages:
        if m.name == "ESTOP":
            assert m.send_type == "Event"
        elif m.name.startswith("HEARTBEAT_"):
            assert m.cycle_time == pytest.approx(1000.0 * hw.can.heartbeat_period_s)
        else:
            assert m.send_type == "Cyclic"
            assert m.cycle_time == pytest.approx(period_ms), m.name


def test_resolution_fine_enough_for_control(db) -> None:
    # docs/DESIGN.md §4.1: angle resolution ≤ 0.001°, rate ≤ 0.01°/s; current in mA
    angles = db.get_message_by_name("IMU_ANGLES")
    rates = db.get_message_by_name("IMU_RATES")
    for s in ("Pitch", "Roll"):
        assert angles.get_signal_by_name(s).scale <= 0.001
    for s in ("PitchRate", "RollRate", "YawRate"):
        assert rates.get_signal_by_name(s).scale <= 0.01
    # docs/DESIGN.md §8.6: yaw ≤ 0.011° (0.2 mrad: 0.3 mm of heading error over 1.4 m)
    assert angles.get_signal_by_name("Yaw").scale <= 0.011
    cmd = db.get_message_by_name("DRIVE_CMD")
    for s in ("CurrentX", "CurrentY"):
        assert cmd.get_signal_by_name(s).scale <= 0.001
    assert db.get_message_by_name("DRIVE_Z_CMD").get_signal_by_name("Current").scale <= 0.001


def test_ranges_cover_what_the_robot_can_do(db, hw: HwConfig) -> None:
    def sig(msg: str, name: str):
        return db.get_message_by_name(msg).get_signal_by_name(name)

    # angles beyond the fall detection and the safety limit are still representable
    for s in ("Pitch", "Roll"):
        assert sig("IMU_ANGLES", s).maximum > max(hw.sim.fall_tilt_deg, hw.safety.tilt_limit_deg)
    for s in ("PitchRate", "RollRate"):
        assert sig("IMU_RATES", s).maximum > 3 * hw.safety.tilt_rate_limit_dps
    # yaw covers the whole turn (it wraps at ±180°); the yaw-rate check fits inside the wire
    yaw = sig("IMU_ANGLES", "Yaw")
    assert yaw.minimum == -180.0 and yaw.maximum == pytest.approx(180.0, abs=0.011)
    assert sig("IMU_RATES", "YawRate").maximum > hw.safety.sensor_max_yaw_rate_dps
    for s in ("CurrentX", "CurrentY"):
        assert sig("DRIVE_CMD", s).maximum >= hw.limits.max_current_a
    assert sig("DRIVE_Z_CMD", "Current").maximum >= hw.limits.max_current_a
    ball_rate_radps = hw.limits.max_speed_mps / hw.model.r_ball_m
    assert sig("DRIVE_X_STATUS", "Velocity").maximum > 2 * ball_rate_radps
    assert sig("DRIVE_X_STATUS", "Velocity").maximum > hw.safety.sensor_max_ball_speed_radps
    # The Position wraps (docs/DESIGN.md §4.5): the fastest plausible ball moves less than
    # half the wrap between two fresh samples — sensor_timeout_cycles + 1 periods — at 500 Hz
    # and at 1 kHz, so the controller's shortest-way unwrapping is unambiguous.
    pos = sig("DRIVE_X_STATUS", "Position")
    half_rad = (pos.maximum + 1) / hw.drive.encoder_counts_per_rev * 2 * math.pi
    for rate_hz in (hw.control.rate_hz, 1000.0):
        gap_s = (hw.safety.sensor_timeout_cycles + 1) / rate_hz
        assert hw.safety.sensor_max_ball_speed_radps * gap_s < 0.5 * half_rad


def test_yaw_frames_round_trip_through_cantools(db, codec) -> None:
    """The re-packed IMU frames (docs/DESIGN.md §8.6): the codec and cantools agree on yaw
    and yaw rate, the binary angle wraps at ±180°, and ImuStatus still says valid."""
    angles, rates = codec["IMU_ANGLES"], codec["IMU_RATES"]
    for yaw_deg in (0.0, 45.0, -45.0, 179.98, -180.0, 90.0 + 1e-3):
        data = angles.encode(5, 2, 1.25, -0.5, yaw_deg, 1)
        got = db.decode_message("IMU_ANGLES", data)
        assert got["Yaw"] == pytest.approx(yaw_deg, abs=0.0055)  # half a step of 0.011°
        assert (got["Pitch"], got["Roll"], got["ImuStatus"]) == (1.25, -0.5, 1)
        assert angles.decode(data)[5] == got["Yaw"]
        assert bytes(db.encode_message("IMU_ANGLES", got)) == data
    for rate_dps in (0.0, 57.3, -57.3, 327.67, -327.68):
        data = rates.encode(5, 2, 1.0, -2.0, rate_dps)
        got = db.decode_message("IMU_RATES", data)
        assert got["YawRate"] == pytest.approx(rate_dps, abs=0.005)
        assert rates.decode(data)[5] == got["YawRate"]
    # each rate signal's semantics is stated in the DBC (body gyro rates, §8)
    for name in ("PitchRate", "RollRate", "YawRate"):
        assert "gyro" in db.get_message_by_name("IMU_RATES").get_signal_by_name(name).comment


def test_value_tables_match_constants(db) -> None:
    def table(msg: str, sig: str) -> dict[int, str]:
        choices = db.get_message_by_name(msg).get_signal_by_name(sig).choices
        return {int(k): str(v) for k, v in choices.items()}

    def enum_table(enum_cls) -> dict[int, str]:
        return {int(e): e.name for e in enum_cls}

    assert table("ESTOP", "Reason") == enum_table(constants.EstopReason)
    for axis in "XY":
        assert table(f"DRIVE_{axis}_STATUS", "DriveState") == enum_table(constants.DriveState)
    for m in db.messages:
        if m.name.startswith("HEARTBEAT_"):
            assert table(m.name, "NodeState") == enum_table(constants.NodeState)


def test_fault_bits_match_constants(db) -> None:
    for axis in "XY":
        m = db.get_message_by_name(f"DRIVE_{axis}_STATUS")
        faults = [s for s in m.signals if s.name.startswith("Fault")]
        assert tuple(s.name for s in faults) == constants.FAULT_SIGNALS
        assert [s.start for s in faults] == list(range(42, 48))
        assert all(s.length == 1 for s in faults)
    flags = list(constants.DriveFault)
    assert len(flags) == len(constants.FAULT_SIGNALS)
    for i, (flag, sig) in enumerate(zip(flags, constants.FAULT_SIGNALS, strict=True)):
        assert flag.value == 1 << i
        assert sig.lower() == "fault" + flag.name.lower()


def test_fault_flag_helpers_round_trip() -> None:
    for value in range(64):
        bits = constants.fault_bits(value)
        assert len(bits) == 6
        assert constants.fault_flags(*bits) == value
    assert constants.fault_bits(constants.DriveFault.WATCHDOG) == (0, 0, 0, 1, 0, 0)


def test_header_constant(db) -> None:
    for m in db.messages:
        n = 2 if m.name in IMPLICIT_SENDER else 3  # no Sender: it is folded into the CRC
        assert tuple(s.name for s in m.signals[:n]) == constants.HEADER_SIGNALS[:n]


def test_frame_bits_match_design_budget() -> None:
    # docs/DESIGN.md §4.5: an 8-byte standard frame is 111 bits, 135 worst-case stuffed
    assert frame_bits(8, stuffed=False) == 111
    assert frame_bits(8) == 135
    assert frame_bits(0, stuffed=False) == 47


def test_bus_load_under_budget(hw: HwConfig) -> None:
    codec = Codec.from_config(hw)
    bl = codec.schedule.bus_load(
        codec, hw.control.rate_hz, hw.can.bitrate, len(hw.can.nodes), hw.can.heartbeat_period_s
    )
    load = bl["load_percent_worst"] / 100
    # per cycle: SYNC 2, IMU 8+8, status 6+6, group command 6 bytes; heartbeats 4×3 bytes
    # at 10 Hz (docs/DESIGN.md §4.5)
    per_cycle = sum(frame_bits(n) for n in (2, 8, 8, 6, 6, 6))
    assert per_cycle == 690
    per_hb = 4 * frame_bits(3)
    expected = (
        per_cycle * hw.control.rate_hz + per_hb / hw.can.heartbeat_period_s
    ) / hw.can.bitrate
    assert load == pytest.approx(expected)
    assert load < 0.7
    # … and at 1 kHz (issue 13: ≤ 70 % worst case, heartbeats included)
    at_1k = codec.schedule.bus_load(
        codec, 1000.0, hw.can.bitrate, len(hw.can.nodes), hw.can.heartbeat_period_s
    )
    assert at_1k["load_percent_worst"] == pytest.approx(69.34)
    assert at_1k["load_percent_worst"] <= 70.0
