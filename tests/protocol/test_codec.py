"""The generated codec equals cantools' encoding/decoding of the same DBC, for every message.

Reference = cantools (``encode_message``/``decode_message``) plus a bitwise CRC over the
data ID read from cantools' attributes (conftest.py); nothing here is computed by the
code under test.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import ConfigError, ProtocolError
from ballbot_rt.protocol.codec import Codec

DBC = Path(__file__).resolve().parents[2] / "hw_config" / "ballbot.dbc"
NAMES = sorted(
    [
        "ESTOP",
        "SYNC",
        "DRIVE_CMD",
        "DRIVE_Z_CMD",
        "IMU_ANGLES",
        "IMU_RATES",
        "DRIVE_X_STATUS",
        "DRIVE_Y_STATUS",
        "DRIVE_Z_STATUS",
        "HEARTBEAT_CONTROLLER",
        "HEARTBEAT_IMU",
        "HEARTBEAT_DRIVE_X",
        "HEARTBEAT_DRIVE_Y",
        "HEARTBEAT_DRIVE_Z",
    ]
)
HEADER = ("CRC", "Counter", "Sender")


def payload_signals(db, name: str) -> list[Any]:
    return [s for s in db.get_message_by_name(name).signals if s.name not in HEADER]


def implicit(db, name: str) -> bool:
    """No Sender signal: the sender is folded into the CRC (docs/DESIGN.md §4.5)."""
    return all(s.name != "Sender" for s in db.get_message_by_name(name).signals)


def header(db, name: str, counter: int, sender: int) -> dict:
    """The header signals cantools packs for ``name`` (no Sender when implicit)."""
    h = {"CRC": 0, "Counter": counter}
    return h if implicit(db, name) else h | {"Sender": sender}


def dec(mc, data, sender: int) -> tuple:
    """``decode`` checked against ``sender`` (passed only where the sender is implicit)."""
    return mc.decode(data, sender) if mc.implicit_sender else mc.decode(data)


def cantools_frame(db, e2e_ref, name: str, counter: int, sender: int, values: dict) -> bytes:
    """The frame as cantools packs it, with the reference E2E CRC in byte 0."""
    sig = header(db, name, counter, sender) | values
    unprotected = db.encode_message(name, sig, strict=True)
    sig["CRC"] = e2e_ref(name, unprotected, sender)
    return bytes(db.encode_message(name, sig, strict=True))


def physical_values(s) -> st.SearchStrategy:
    """In-range physical values: arbitrary floats, exact grid points, limits."""
    if s.scale == 1 and s.offset == 0:
        ints = st.integers(int(s.minimum), int(s.maximum))
        return ints | st.booleans() if s.length == 1 else ints
    grid = st.integers(round(s.minimum / s.scale), round(s.maximum / s.scale)).map(
        lambda r: r * s.scale
    )
    return (
        st.floats(min_value=s.minimum, max_value=s.maximum, allow_nan=False)
        | grid
        | st.sampled_from([s.minimum, s.maximum, 0.0, -0.0])
    )


# -- equality with cantools -----------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None)
@given(draw=st.data())
def test_encode_equals_cantools(codec: Codec, db, e2e_ref, name: str, draw) -> None:
    sigs = payload_signals(db, name)
    values = [draw.draw(physical_values(s), label=s.name) for s in sigs]
    counter = draw.draw(st.integers(0, 15), label="counter")
    sender = draw.draw(st.integers(0, 15), label="sender")
    got = codec[name].encode(counter, sender, *values)
    expected = cantools_frame(
        db, e2e_ref, name, counter, sender, {s.name: v for s, v in zip(sigs, values, strict=True)}
    )
    assert isinstance(got, bytes)
    assert got == expected


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None)
@given(draw=st.data())
def test_decode_equals_cantools(codec: Codec, db, e2e_ref, name: str, draw) -> None:
    m = db.get_message_by_name(name)
    data = bytearray(draw.draw(st.binary(min_size=m.length, max_size=m.length), label="frame"))
    sender = draw.draw(st.integers(0, 15), label="sender")
    if draw.draw(st.booleans(), label="valid crc"):
        data[0] = e2e_ref(name, data, sender)
    ref = db.decode_message(m.frame_id, bytes(data), decode_choices=False)
    expected = (
        data[0] == e2e_ref(name, data, sender),
        ref["Counter"],
        sender if implicit(db, name) else ref["Sender"],
        *(ref[s.name] for s in payload_signals(db, name)),
    )
    got = dec(codec[name], data, sender)  # python-can hands us bytearrays
    assert got == expected
    assert [type(v) for v in got] == [type(v) for v in expected]  # plain bool/int/float
    assert dec(codec[name], bytes(data), sender) == got


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=100, deadline=None)
@given(draw=st.data())
def test_round_trip_within_half_a_step(codec: Codec, db, name: str, draw) -> None:
    sigs = payload_signals(db, name)
    values = [draw.draw(physical_values(s), label=s.name) for s in sigs]
    counter = draw.draw(st.integers(0, 10_000), label="counter")
    crc_ok, c, sender, *decoded = dec(codec[name], codec[name].encode(counter, 9, *values), 9)
    assert crc_ok
    assert (c, sender) == (counter % 16, 9)  # the alive counter wraps mod 16
    for s, v, d in zip(sigs, values, decoded, strict=True):
        assert abs(d - v) <= s.scale / 2 + 1e-9 * max(1.0, abs(v)), s.name


def _all_signals() -> list[tuple[str, str]]:
    import cantools

    db = cantools.database.load_file(str(DBC), strict=True)
    return [(name, s.name) for name in NAMES for s in payload_signals(db, name)]


ALL_SIGNALS = _all_signals()


@pytest.mark.parametrize(("name", "signal"), ALL_SIGNALS)
def test_scaling_limits_and_rounding(codec: Codec, db, e2e_ref, name: str, signal: str) -> None:
    """Raw min/max, sign boundary, half-steps: encode and decode equal cantools."""
    sigs = payload_signals(db, name)
    s = next(x for x in sigs if x.name == signal)
    mid = {x.name: (x.minimum + x.maximum) / 2 if x.scale != 1 else 0 for x in sigs}
    raw_lo, raw_hi = round(s.minimum / s.scale), round(s.maximum / s.scale)
    raws = sorted(
        r for r in {raw_lo, raw_lo + 1, -1, 0, 1, raw_hi - 1, raw_hi} if raw_lo <= r <= raw_hi
    )
    step = s.scale
    physical = [r * step for r in raws] + [s.minimum, s.maximum]
    if step != 1:  # half-way and near-half-way points between grid values
        for r in (raw_lo + 1, -3, -1, 0, 2, raw_hi - 2):
            physical += [(r + f) * step for f in (0.5, 0.4999, 0.5001, -0.5)]
    else:
        physical += [raw_lo + 0.5, raw_hi - 0.5, 0.5, 1.5, 0.49]  # non-integers on int signals
    physical = [v for v in physical if s.minimum <= v <= s.maximum]
    mc = codec[name]
    order = [x.name for x in sigs]
    for v in physical:
        values = dict(mid, **{signal: v})
        frame = mc.encode(5, 3, *(values[n] for n in order))
        assert frame == cantools_frame(db, e2e_ref, name, 5, 3, values), v
    for r in raws:  # decode the raw limits
        raw_values = {x.name: 0 for x in sigs} | {signal: r}
        data = db.encode_message(name, header(db, name, 0, 0) | raw_values, scaling=False)
        ref = db.decode_message(db.get_message_by_name(name).frame_id, data, decode_choices=False)
        assert dec(mc, data, 0)[3 + order.index(signal)] == ref[signal]
    frame = cantools_frame(db, e2e_ref, name, 0, 0, dict(mid, **{signal: s.minimum}))
    assert dec(mc, frame, 0)[3 + order.index(signal)] == pytest.approx(s.minimum)


@pytest.mark.parametrize(("name", "signal"), ALL_SIGNALS)
def test_out_of_range_saturates(codec: Codec, db, e2e_ref, name: str, signal: str) -> None:
    sigs = payload_signals(db, name)
    s = next(x for x in sigs if x.name == signal)
    order = [x.name for x in sigs]
    base = {x.name: 0 for x in sigs}
    mc = codec[name]
    above = [
        s.maximum + s.scale,
        s.maximum + 0.51 * s.scale,
        10 * abs(s.maximum) + 1,
        1e300,
        math.inf,
    ]
    below = [
        s.minimum - s.scale,
        s.minimum - 0.51 * s.scale,
        -10 * abs(s.maximum) - 1,
        -1e300,
        -math.inf,
    ]
    at_max = cantools_frame(db, e2e_ref, name, 1, 2, dict(base, **{signal: s.maximum}))
    at_min = cantools_frame(db, e2e_ref, name, 1, 2, dict(base, **{signal: s.minimum}))
    for v in above:
        assert mc.encode(1, 2, *(dict(base, **{signal: v})[n] for n in order)) == at_max, v
    for v in below:
        assert mc.encode(1, 2, *(dict(base, **{signal: v})[n] for n in order)) == at_min, v


def test_current_command_never_wraps_sign(codec: Codec) -> None:
    mc = codec["DRIVE_CMD"]
    for amps in (32.768, 40.0, 1e6):
        assert mc.decode(mc.encode(0, 1, amps, -amps, 1))[3:5] == pytest.approx((32.767, -32.768))
        assert mc.decode(mc.encode(0, 1, -amps - 0.001, amps, 1))[3:5] == pytest.approx(
            (-32.768, 32.767)
        )
    mc = codec["DRIVE_Z_CMD"]
    assert mc.decode(mc.encode(0, 1, 40.0, 1))[3] == pytest.approx(32.767)


# -- E2E CRC on the wire ----------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=60, deadline=None)
@given(draw=st.data())
def test_any_single_bit_flip_fails_the_crc(codec: Codec, db, name: str, draw) -> None:
    sigs = payload_signals(db, name)
    values = [draw.draw(physical_values(s)) for s in sigs]
    frame = bytearray(codec[name].encode(draw.draw(st.integers(0, 15)), 2, *values))
    assert dec(codec[name], frame, 2)[0] is True
    bit = draw.draw(st.integers(0, 8 * len(frame) - 1))
    frame[bit // 8] ^= 1 << (bit % 8)
    assert dec(codec[name], frame, 2)[0] is False


IMPLICIT = [n for n in NAMES if n.startswith("DRIVE_")]  # the drive commands and statuses


@pytest.mark.parametrize("name", IMPLICIT)
@settings(max_examples=60, deadline=None)
@given(draw=st.data())
def test_implicit_sender_a_frame_of_another_node_fails_the_crc(
    codec: Codec, db, name: str, draw
) -> None:
    """The sender is not on the wire but in the CRC: a frame a node encoded with its own
    id fails the check against any other id, whatever the payload, and sender_of names it
    (docs/DESIGN.md §4.5: this replaces the Sender nibble's check)."""
    mc = codec[name]
    assert mc.implicit_sender and implicit(db, name)
    values = [draw.draw(physical_values(s)) for s in payload_signals(db, name)]
    counter = draw.draw(st.integers(0, 15))
    real = draw.draw(st.integers(0, 15), label="sender")
    frame = mc.encode(counter, real, *values)
    for other in range(16):
        assert mc.decode(frame, other)[0] is (other == real), other
    assert mc.sender_of(frame, [s for s in range(16) if s != real]) is None
    assert mc.sender_of(frame, range(16)) == real


def test_implicit_sender_every_raw_payload_every_pair_of_senders(codec: Codec) -> None:
    """Exhaustively over the payloads of a 12-bit field and all 16 × 15 sender pairs: a
    frame valid for one sender is never valid for another (the CRC start registers of
    distinct senders differ and each later CRC step is a bijection)."""
    mc = codec["DRIVE_X_STATUS"]
    raw = [0] * len(mc.signals)
    for pos in range(-2048, 2048, 7):
        raw[0] = pos
        for real in range(16):
            frame = mc.encode_raw(pos & 15, real, *raw)
            oks = [mc.decode(frame, s)[0] for s in range(16)]
            assert oks == [s == real for s in range(16)], (pos, real)


def test_implicit_sender_unbound_decode_needs_the_sender() -> None:
    codec = Codec.from_dbc(DBC)
    mc = codec["DRIVE_X_STATUS"]
    frame = mc.encode(1, 3, 5, 0.5, 1, 0, 0, 0, 0, 0, 0)
    with pytest.raises(TypeError):
        mc.decode(frame)
    assert mc.decode(frame, 3)[:4] == (True, 1, 3, 5)
    with pytest.raises(ProtocolError, match="which node sent it"):
        mc.crc(frame)
    bound = Codec.from_dbc(DBC, nodes={"drive_x": 3})["DRIVE_X_STATUS"]
    assert bound.decode(frame)[:4] == (True, 1, 3, 5)
    assert bound.crc(frame) == frame[0]
    assert codec["SYNC"].implicit_sender is False


def test_frames_of_one_message_fail_the_crc_of_another(codec: Codec) -> None:
    """Distinct data IDs: a DRIVE_CMD payload under DRIVE_X_STATUS's id is rejected, etc."""
    for a in codec:
        for b in codec:
            if a is b or a.dlc != b.dlc:
                continue
            for counter in range(16):
                raw = [0] * len(a.signals)
                frame = a.encode_raw(counter, 1, *raw)
                assert dec(b, frame, 1)[0] is False, (a.name, b.name)


# -- errors -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_wrong_dlc_raises_protocol_error(codec: Codec, name: str) -> None:
    mc = codec[name]
    for n in {0, 1, mc.dlc - 1, mc.dlc + 1, 8} - {mc.dlc}:
        with pytest.raises(ProtocolError, match=rf"{name}.*expected DLC {mc.dlc}, got {n}"):
            dec(mc, bytes(n), 0)


@pytest.mark.parametrize("bad", [None, 5, 1.0, "abcdefgh"])
def test_non_bytes_frame_raises_protocol_error(codec: Codec, bad: Any) -> None:
    with pytest.raises(ProtocolError):
        codec["DRIVE_X_STATUS"].decode(bad)


@pytest.mark.parametrize(("name", "signal"), ALL_SIGNALS)
def test_nan_raises_protocol_error_naming_the_signal(codec: Codec, name: str, signal: str) -> None:
    mc = codec[name]
    values = [math.nan if n == signal else 0 for n in mc.signal_names]
    with pytest.raises(ProtocolError, match=rf"{name}\.{signal}: cannot encode NaN"):
        mc.encode(0, 1, *values)


@pytest.mark.parametrize("bad", [None, "1.0", [1.0], object()])
def test_non_number_raises_protocol_error(codec: Codec, bad: Any) -> None:
    with pytest.raises(ProtocolError, match=r"IMU_RATES\.RollRate: expected a number"):
        codec["IMU_RATES"].encode(0, 2, 1.0, bad, 0.0)
    with pytest.raises(ProtocolError, match=r"SYNC\.counter: expected a number"):
        codec["SYNC"].encode(bad, 1)


def test_keyword_arguments_and_signal_order(codec: Codec) -> None:
    mc = codec["IMU_ANGLES"]
    assert mc.signal_names == ("Pitch", "Roll", "Yaw", "ImuStatus")
    assert mc.encode(1, 2, Pitch=1.5, Roll=-2.25, Yaw=30.0, ImuStatus=1) == mc.encode(
        1, 2, 1.5, -2.25, 30.0, 1
    )
    assert mc.decode(mc.encode(1, 2, 1.5, -2.25, 45.0, 1)) == (True, 1, 2, 1.5, -2.25, 45.0, 1)


# -- helpers for fault injection and tools ----------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_encode_raw_and_with_crc(codec: Codec, db, e2e_ref, name: str) -> None:
    mc = codec[name]
    sigs = payload_signals(db, name)
    raw = {s.name: (2 ** (s.length - 1) - 1 if s.is_signed else 2**s.length - 1) for s in sigs}
    data = db.encode_message(name, header(db, name, 7, 4) | raw, scaling=False)
    expected = bytes((e2e_ref(name, data, 4),)) + bytes(data[1:])
    assert mc.encode_raw(7, 4, *(raw[s.name] for s in sigs)) == expected
    corrupted = bytes((expected[0] ^ 0x5A,)) + expected[1:]
    assert dec(mc, corrupted, 4)[0] is False
    assert mc.with_crc(corrupted, 4) == expected
    assert mc.crc(corrupted, 4) == expected[0]
    with pytest.raises(ProtocolError):
        mc.encode_raw(7, 4, *([0] * (len(sigs) + 1)))


def test_message_helper(codec: Codec) -> None:
    mc = codec["SYNC"]
    msg = mc.message(mc.encode(3, 1), timestamp=1.5)
    assert isinstance(msg, can.Message)
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc, msg.timestamp) == (
        0x080,
        False,
        2,
        1.5,
    )
    assert codec.by_id[msg.arbitration_id].decode(msg.data) == (True, 3, 1)


def test_metadata(codec: Codec, db) -> None:
    assert len(codec) == len(db.messages)
    for m in db.messages:
        mc = codec[m.name]
        assert m.name in codec
        assert codec.by_id[m.frame_id] is mc
        assert (mc.frame_id, mc.dlc, mc.data_id) == (
            m.frame_id,
            m.length,
            m.dbc.attributes["E2EDataID"].value,
        )
        assert mc.cycle_time_ms == m.cycle_time
        assert mc.senders == tuple(m.senders)
    pitch = codec["IMU_ANGLES"].signals[0]
    assert (pitch.unit, pitch.resolution, pitch.minimum, pitch.maximum) == (
        "deg",
        0.001,
        pytest.approx(-32.768),
        pytest.approx(32.767),
    )
    with pytest.raises(ProtocolError, match="no message named 'NOPE'"):
        codec["NOPE"]


# -- ids from the config ----------------------------------------------------------------------


def test_ids_override(db, e2e_ref) -> None:
    codec = Codec.from_dbc(DBC, ids={"SYNC": 0x090, "IMU_ANGLES": 0x1A1})
    assert codec["SYNC"].frame_id == 0x090
    assert codec.by_id[0x1A1].name == "IMU_ANGLES"
    assert 0x080 not in codec.by_id
    assert codec["DRIVE_CMD"].frame_id == 0x101  # untouched: DBC default
    assert codec.database.get_message_by_frame_id(0x090).name == "SYNC"
    # the wire format does not depend on the id
    frame = codec["IMU_ANGLES"].encode(2, 2, 0.5, 0.25, 0.0, 1)
    assert frame == cantools_frame(
        db, e2e_ref, "IMU_ANGLES", 2, 2, {"Pitch": 0.5, "Roll": 0.25, "Yaw": 0.0, "ImuStatus": 1}
    )


def test_ids_errors() -> None:
    with pytest.raises(ProtocolError, match="no message named 'BOGUS'"):
        Codec.from_dbc(DBC, ids={"BOGUS": 0x300})
    with pytest.raises(ProtocolError, match="share CAN id 0x080"):
        Codec.from_dbc(DBC, ids={"ESTOP": 0x080})
    with pytest.raises(ProtocolError, match="not an 11-bit id"):
        Codec.from_dbc(DBC, ids={"SYNC": 0x800})


def test_from_config_errors_name_the_key(hw: HwConfig) -> None:
    cfg = dataclasses.replace(hw, can=dataclasses.replace(hw.can, ids={**hw.can.ids, "FOO": 0x300}))
    with pytest.raises(ConfigError, match=r"can\.ids\.FOO: no message 'FOO' in ballbot\.dbc"):
        Codec.from_config(cfg)
    cfg = dataclasses.replace(hw, can=dataclasses.replace(hw.can, dbc="missing.dbc"))
    with pytest.raises(ConfigError, match=r"can\.dbc: DBC file not found"):
        Codec.from_config(cfg)


def test_from_config_applies_yaml_ids(hw: HwConfig) -> None:
    ids = dict(hw.can.ids, DRIVE_CMD=0x111, DRIVE_Z_CMD=0x113)
    cfg = dataclasses.replace(hw, can=dataclasses.replace(hw.can, ids=ids))
    codec = Codec.from_config(cfg)
    assert {mc.name: mc.frame_id for mc in codec} == ids


# -- DBC layout verification ------------------------------------------------------------------

GOOD = DBC.read_text(encoding="utf-8")


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    assert old in GOOD
    p = tmp_path / "variant.dbc"
    p.write_text(GOOD.replace(old, new, 1), encoding="utf-8")
    return p


@pytest.mark.parametrize(
    ("old", "new", "problem"),
    [
        (
            " SG_ Roll : 32|16@1- (0.001,0)",
            " SG_ Roll : 39|16@0- (0.001,0)",
            r"IMU_ANGLES\.Roll: only little-endian",
        ),
        ('BA_ "E2EDataID" BO_ 128 45058;\n', "", r"SYNC: missing message attribute E2EDataID"),
        (
            'BA_ "E2EDataID" BO_ 128 45058;',
            'BA_ "E2EDataID" BO_ 128 45057;',
            r"share E2EDataID 45057",
        ),
        (
            ' SG_ Counter : 8|4@1+ (1,0) [0|15] "" IMU,DRIVE_X,DRIVE_Y,DRIVE_Z\n SG_ Sender : 12|4',
            ' SG_ Counter : 8|3@1+ (1,0) [0|7] "" IMU,DRIVE_X,DRIVE_Y,DRIVE_Z\n SG_ Sender : 12|4',
            r"SYNC: header signal Counter must be",
        ),
        (
            " SG_ ImuStatus : 63|1@1+",
            " SG_ ImuStatus : 40|1@1+",
            r"cannot load DBC",  # overlaps Roll: cantools' strict mode refuses it
        ),
        (
            " SG_ ImuStatus : 63|1@1+",
            " SG_ ImuStatus : 64|1@1+",
            r"cannot load DBC",  # beyond the 8-byte DLC
        ),
        ("BO_ 128 SYNC: 2 CONTROLLER", "BO_ 2147483776 SYNC: 2 CONTROLLER", r"extended"),
        ("VERSION", "THIS IS NOT A DBC", r"cannot load DBC"),
    ],
)
def test_layout_violations_are_rejected(tmp_path: Path, old: str, new: str, problem: str) -> None:
    with pytest.raises(ProtocolError, match=problem):
        Codec.from_dbc(_variant(tmp_path, old, new))


def test_data_ids_that_collide_in_the_crc_are_rejected(tmp_path: Path, crc_ref) -> None:
    # data IDs 250 and 0xB001 (ESTOP's) leave the CRC register in the same state, so any
    # payload gets the same CRC under both: SYNC with id 250 could pass for ESTOP.
    for payload in (b"\x00", b"\x12\x34", b"\xff\x00\xaa"):
        assert crc_ref(bytes((250, 0)) + payload) == crc_ref(bytes((0x01, 0xB0)) + payload)
    path = _variant(tmp_path, 'BA_ "E2EDataID" BO_ 128 45058;', 'BA_ "E2EDataID" BO_ 128 250;')
    with pytest.raises(ProtocolError, match="same CRC start value"):
        Codec.from_dbc(path)


def test_variant_helper_itself_accepts_the_unchanged_file(tmp_path: Path) -> None:
    assert len(Codec.from_dbc(_variant(tmp_path, "VERSION", "VERSION"))) == len(NAMES)


def test_missing_dbc(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError, match="DBC file not found"):
        Codec.from_dbc(tmp_path / "nope.dbc")


# -- the generator on layouts the robot's DBC does not exercise -------------------------------

SYNTHETIC_DBC = """VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 16 RUN7: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Sender : 12|4@1+ (1,0) [0|15] "" B
 SG_ X : 16|20@1- (0.5,0) [-262144|262143.5] "" B
 SG_ Y : 36|4@1+ (1,0) [0|15] "" B
 SG_ Z : 40|24@1+ (1,0) [0|16777215] "" B

BO_ 17 DIRECT: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Sender : 12|4@1+ (1,0) [0|15] "" B
 SG_ W : 16|32@1- (0.0001,0) [-214748.3648|214748.3647] "" B
 SG_ V : 48|8@1- (1,0) [-128|127] "" B
 SG_ U : 56|8@1+ (2,-100) [-100|410] "" B

BO_ 18 RUN5: 6 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Sender : 12|4@1+ (1,0) [0|15] "" B
 SG_ P : 16|3@1+ (1,0) [0|7] "" B
 SG_ Q : 19|29@1- (1,0) [-268435456|268435455] "" B

BO_ 19 OFFSET: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Sender : 12|4@1+ (1,0) [0|15] "" B
 SG_ T : 16|16@1+ (0.25,-40) [-40|16343.75] "" B
 SG_ S : 32|12@1- (0.1,5) [-199.8|209.7] "" B
 SG_ R : 44|20@1+ (1,0) [0|1000] "" B

BA_DEF_ BO_  "E2EDataID" INT 0 65535;
BA_DEF_DEF_  "E2EDataID" 0;
BA_ "E2EDataID" BO_ 16 4660;
BA_ "E2EDataID" BO_ 17 9029;
BA_ "E2EDataID" BO_ 18 13398;
BA_ "E2EDataID" BO_ 19 17767;
"""


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Codec, Any]:
    import cantools

    path = tmp_path_factory.mktemp("dbc") / "synthetic.dbc"
    path.write_text(SYNTHETIC_DBC, encoding="utf-8")
    return Codec.from_dbc(path), cantools.database.load_file(str(path), strict=True)


@pytest.mark.parametrize("name", ["RUN7", "DIRECT", "RUN5", "OFFSET"])
@settings(max_examples=150, deadline=None)
@given(draw=st.data())
def test_generator_equals_cantools_on_other_layouts(synthetic, crc_ref, name: str, draw) -> None:
    codec, db = synthetic
    m = db.get_message_by_name(name)
    data_id = m.dbc.attributes["E2EDataID"].value

    def ref_crc(data: bytes) -> int:
        return crc_ref(bytes((data_id & 0xFF, data_id >> 8)) + bytes(data[1:]))

    sigs = payload_signals(db, name)
    values = {s.name: draw.draw(physical_values(s), label=s.name) for s in sigs}
    header = {"CRC": 0, "Counter": draw.draw(st.integers(0, 15)), "Sender": 3}
    unprotected = db.encode_message(name, header | values)
    expected = db.encode_message(name, header | values | {"CRC": ref_crc(unprotected)})
    frame = codec[name].encode(header["Counter"], 3, *values.values())
    assert frame == expected
    raw = bytearray(draw.draw(st.binary(min_size=m.length, max_size=m.length)))
    ref = db.decode_message(m.frame_id, bytes(raw), decode_choices=False)
    assert codec[name].decode(raw) == (
        raw[0] == ref_crc(raw),
        ref["Counter"],
        ref["Sender"],
        *(ref[s.name] for s in sigs),
    )


def test_generator_struct_layouts(synthetic) -> None:
    codec, _ = synthetic
    first_lines = {mc.name: mc.source.splitlines()[0] for mc in codec}
    assert first_lines == {
        "RUN7": "# struct '<BIHB'",  # bytes 1..7: one 7-byte run in 4 + 2 + 1 pieces
        "DIRECT": "# struct '<BBibB'",  # 32-bit and 8-bit signals are struct fields
        "RUN5": "# struct '<BIB'",
        "OFFSET": "# struct '<BBHI'",  # T is direct; S and R share the 4-byte run 4..7
    }
