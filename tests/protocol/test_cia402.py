"""CiA 402 profile facts against the ``canopen`` library: the EDS, p402, PDO maps, EMCY, NMT.

The references are canopen's own: ``import_od`` of hw_config/cia402_drive.eds, its
``profiles.p402`` tables, its PDO map encoder, ``EmcyError`` and the NMT tables.
"""

from __future__ import annotations

import struct

import canopen
import pytest
from canopen.emcy import EMCY_STRUCT, EmcyError
from canopen.nmt import COMMAND_TO_STATE, NMT_COMMANDS, NMT_STATES
from canopen.profiles.p402 import OperationMode, State402
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import ProtocolError
from ballbot_rt.protocol import cia402 as c
from ballbot_rt.protocol.codec import Codec

NODE = 0x21


@pytest.fixture(scope="module")
def od() -> canopen.ObjectDictionary:
    return canopen.import_od(str(c.EDS_PATH), NODE)


def _var(
    od: canopen.ObjectDictionary, index: int, sub: int = 0
) -> canopen.objectdictionary.ODVariable:
    obj = od[index]
    return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]


def _same_type(fmt: str, var: canopen.objectdictionary.ODVariable) -> bool:
    ref = var.STRUCT_TYPES[var.data_type].format.lstrip("<")
    mine = fmt.lstrip("<")
    return (
        struct.calcsize("<" + mine) == struct.calcsize("<" + ref)
        and mine.islower() == ref.islower()
    )


# --- the EDS as canopen reads it --------------------------------------------------------


def test_eds_has_every_object_with_its_data_type(od: canopen.ObjectDictionary) -> None:
    for index in c.Od:
        assert index in od, f"0x{index:04X} missing from the EDS"
    for index, fmt in c.OBJECT_FORMAT.items():
        sub = 1 if index == c.Od.CONSUMER_HEARTBEAT_TIME else 0
        assert _same_type(fmt, _var(od, index, sub)), f"0x{index:04X}: {fmt}"


def test_eds_mandatory_objects_and_identity(od: canopen.ObjectDictionary) -> None:
    assert od[0x1000].default & 0xFFFF == c.DEVICE_PROFILE_402
    assert od[0x1000].access_type == "ro" and od[0x1001].access_type == "ro"
    identity = od[0x1018]
    assert isinstance(identity, canopen.objectdictionary.ODRecord)
    assert [identity[s].data_type for s in (1, 2, 3, 4)] == [
        canopen.objectdictionary.UNSIGNED32
    ] * 4
    assert od[0x6502].default & c.SUPPORTED_MODE_CST_BIT


@pytest.mark.parametrize(
    ("index", "access", "mappable"),
    [
        (c.Od.CONTROLWORD, "rw", True),
        (c.Od.STATUSWORD, "ro", True),
        (c.Od.TARGET_TORQUE, "rw", True),
        (c.Od.POSITION_ACTUAL, "ro", True),
        (c.Od.VELOCITY_ACTUAL, "ro", True),
        (c.Od.TORQUE_ACTUAL, "ro", True),
        (c.Od.CURRENT_ACTUAL, "ro", True),
        (c.Od.MODES_OF_OPERATION, "rw", True),
        (c.Od.MODES_OF_OPERATION_DISPLAY, "ro", True),
        (c.Od.MAX_TORQUE, "rw", True),
        (c.Od.MOTOR_RATED_TORQUE, "rw", False),
        (c.Od.ABORT_CONNECTION_OPTION, "rw", False),
        (c.Od.QUICK_STOP_OPTION, "rw", False),
        (c.Od.COMMUNICATION_CYCLE_PERIOD, "rw", False),
        (c.Od.SYNC_WINDOW_LENGTH, "rw", False),
        (c.Od.PRODUCER_HEARTBEAT_TIME, "rw", False),
        (c.Od.SYNC_COUNTER_OVERFLOW, "rw", False),
        (c.Od.COB_ID_SYNC, "rw", False),
    ],
)
def test_eds_access_and_mapping(
    od: canopen.ObjectDictionary, index: int, access: str, mappable: bool
) -> None:
    var = _var(od, index)
    assert var.access_type == access
    assert var.pdo_mappable is mappable


def test_eds_pdos_match_the_layout(od: canopen.ObjectDictionary) -> None:
    """Default COB-IDs, transmission type 1 and mappings of the EDS are the profile's."""
    for pdo in c.PDOS:
        comm, mapping = od[pdo.communication], od[pdo.mapping]
        assert comm[1].default == pdo.cob_base + NODE
        assert comm[2].default == c.TRANSMISSION_EVERY_SYNC
        n = mapping[0].default
        assert tuple(mapping[k].default for k in range(1, n + 1)) == pdo.mapping_entries()
        for k in range(1, 9):
            assert mapping[k].writable
        for obj in pdo.objects:
            assert od[obj].pdo_mappable
            assert od[obj].writable is pdo.receive or obj == c.Od.CONTROLWORD
        assert pdo.dlc == sum(len(od[obj]) for obj in pdo.objects) // 8
    assert (c.RPDO1.dlc, c.TPDO1.dlc, c.TPDO2.dlc) == (4, 6, 6)


def test_configuration_steps_fit_the_eds(od: canopen.ObjectDictionary) -> None:
    steps = c.configuration_steps(NODE, c.Cia402Settings(500, 1200, 2000, sync_overflow=16))
    for s in steps:
        var = _var(od, s.index, s.subindex)
        assert var.writable, s.label()
        assert _same_type(s.fmt, var), s.label()
        assert var.encode_raw(s.value) == s.data()
    labels = [(s.index, s.subindex, s.value) for s in steps]
    # 0x1019 only while 0x1006 is 0 (CiA 301): cleared first, set after.
    i1019 = next(i for i, (x, _, _) in enumerate(labels) if x == 0x1019)
    assert labels[i1019 - 1] == (0x1006, 0, 0)
    assert labels[i1019 + 1] == (0x1006, 0, 2000)
    assert (0x6060, 0, 10) in labels
    assert (0x1016, 1, (c.CONTROLLER_NODE_ID << 16) | 250) in labels
    for pdo in c.PDOS:  # disabled, mapped, re-enabled on the planned id
        mine = [(x, s, v) for x, s, v in labels if x in (pdo.communication, pdo.mapping)]
        cob = pdo.cob_base + NODE
        assert mine[0] == (pdo.communication, 1, cob | c.PDO_COB_ID_INVALID)
        assert mine[-1] == (pdo.communication, 1, cob)
        assert (pdo.communication, 2, 1) in mine


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rated_torque_mnm", 0),
        ("max_torque_permille", 70000),
        ("cycle_period_us", 0),
        ("sync_overflow", 1),
        ("sync_overflow", 241),
        ("heartbeat_consumer_ms", 0),
        ("heartbeat_producer_ms", 0),
        ("quick_stop_option", 9),
        ("rpdo_transmission_type", 0),
        ("tpdo_transmission_type", 250),
    ],
)
def test_settings_out_of_range_are_refused(field: str, value: int) -> None:
    kwargs = {"rated_torque_mnm": 500, "max_torque_permille": 1000, "cycle_period_us": 2000}
    kwargs[field] = value
    settings_ = c.Cia402Settings(**kwargs)  # type: ignore[arg-type]
    assert settings_.problems()
    with pytest.raises(ProtocolError, match="CiA 402 settings"):
        c.configuration_steps(NODE, settings_)


# --- the power state machine against canopen's p402 tables ------------------------------


def test_states_and_commands_equal_canopen_p402() -> None:
    for state in c.PowerState:
        assert State402.SW_MASK[state.name.replace("_", " ")] == state.value
    assert State402.CW_SHUTDOWN == c.Command.SHUTDOWN
    assert State402.CW_SWITCH_ON == c.Command.SWITCH_ON
    assert State402.CW_OPERATION_ENABLED == c.Command.ENABLE_OPERATION
    assert State402.CW_QUICK_STOP == c.Command.QUICK_STOP
    assert State402.CW_DISABLE_VOLTAGE == c.Command.DISABLE_VOLTAGE
    assert State402.CW_SWITCH_ON_DISABLED == c.Command.FAULT_RESET
    assert OperationMode.CYCLIC_SYNCHRONOUS_TORQUE == c.MODE_CYCLIC_SYNCHRONOUS_TORQUE


def test_transitions_equal_canopen_transition_table() -> None:
    """Every commanded transition of canopen's TRANSITIONTABLE is the pure machine's."""
    by_name = {s.name.replace("_", " "): s for s in c.PowerState}
    checked = 0
    for (src, dst), cw in State402.TRANSITIONTABLE.items():
        if src == "START" or (
            cw == 0 and src in ("NOT READY TO SWITCH ON", "FAULT REACTION ACTIVE")
        ):
            continue  # automatic transitions (0, 1, 14): no command
        qso = 6 if (src, dst) == ("QUICK STOP ACTIVE", "OPERATION ENABLED") else 2
        got = c.next_power_state(by_name[src], cw, previous_cw=0, quick_stop_option=qso)
        assert got is by_name[dst], (src, dst, hex(cw))
        checked += 1
    assert checked == 13  # 16 entries, 3 automatic


def test_fault_reset_needs_a_rising_edge() -> None:
    P = c.PowerState
    assert c.next_power_state(P.FAULT, 0x80, previous_cw=0x80) is P.FAULT
    assert c.next_power_state(P.FAULT, 0x80, previous_cw=0x0F) is P.SWITCH_ON_DISABLED
    assert c.next_power_state(P.FAULT, 0x0F, previous_cw=0x00) is P.FAULT
    assert c.next_power_state(P.OPERATION_ENABLED, 0x8F, previous_cw=0) is P.OPERATION_ENABLED


def test_quick_stop_option_decides_transition_16() -> None:
    P = c.PowerState
    for qso in range(9):
        got = c.next_power_state(P.QUICK_STOP_ACTIVE, 0x0F, 0x02, qso)
        assert got is (P.OPERATION_ENABLED if 5 <= qso <= 8 else P.QUICK_STOP_ACTIVE)


def test_enable_sequence_from_fault_reaches_operation_enabled() -> None:
    """fault reset → shutdown → switch on → enable operation: four words, sw & 0x6F == 0x27."""
    state, cw, words = c.PowerState.FAULT, 0x0F, []
    while state is not c.PowerState.OPERATION_ENABLED:
        nxt = c.enable_controlword(c.statusword(state), cw)
        words.append(nxt)
        state, cw = c.next_power_state(state, nxt, cw), nxt
        assert len(words) <= 4
    assert words == [0x80, 0x06, 0x07, 0x0F]
    assert c.statusword(state) & 0x6F == 0x27


@pytest.mark.parametrize("start", list(c.PowerState))
def test_enable_controlword_reaches_operation_enabled_from_any_state(start: c.PowerState) -> None:
    automatic = {
        c.PowerState.NOT_READY_TO_SWITCH_ON: c.PowerState.SWITCH_ON_DISABLED,
        c.PowerState.FAULT_REACTION_ACTIVE: c.PowerState.FAULT,
    }
    state, cw = start, 0x80  # worst case: the last word already had bit 7
    for _ in range(8):
        if state is c.PowerState.OPERATION_ENABLED:
            break
        cw_new = c.enable_controlword(c.statusword(state), cw)
        state = automatic.get(state) or c.next_power_state(state, cw_new, cw)
        cw = cw_new
    assert state is c.PowerState.OPERATION_ENABLED


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(list(c.PowerState)), st.integers(0, 0xFFFF))
def test_statusword_decodes_to_its_state_whatever_the_other_bits(
    state: c.PowerState, noise: int
) -> None:
    sw = (c.statusword(state) & state.mask) | (noise & ~state.mask & 0xFFFF)
    assert c.decode_power_state(sw) is state
    if state is c.PowerState.OPERATION_ENABLED:
        assert sw & 0x6F == 0x27


def test_undefined_statusword_patterns() -> None:
    # 0x4F-masked patterns none of the states has, e.g. bits 0 and 6 together.
    assert c.decode_power_state(0x0041) is None
    assert c.check_status(0x0041, armed=False) is c.StatusFault.UNDEFINED


# --- the status decoder (controller side) -----------------------------------------------


@pytest.mark.parametrize(
    ("state", "armed", "fault"),
    [
        (c.PowerState.OPERATION_ENABLED, True, None),
        (c.PowerState.SWITCH_ON_DISABLED, True, c.StatusFault.DROPPED_OUT),
        (c.PowerState.READY_TO_SWITCH_ON, True, c.StatusFault.DROPPED_OUT),
        (c.PowerState.SWITCHED_ON, True, c.StatusFault.DROPPED_OUT),
        (c.PowerState.NOT_READY_TO_SWITCH_ON, True, c.StatusFault.DROPPED_OUT),
        (c.PowerState.QUICK_STOP_ACTIVE, True, c.StatusFault.QUICK_STOP),
        (c.PowerState.FAULT, True, c.StatusFault.DRIVE_FAULT),
        (c.PowerState.FAULT_REACTION_ACTIVE, True, c.StatusFault.FAULT_REACTION),
        (c.PowerState.SWITCH_ON_DISABLED, False, None),
        (c.PowerState.FAULT, False, c.StatusFault.DRIVE_FAULT),
    ],
)
def test_check_status(state: c.PowerState, armed: bool, fault: c.StatusFault | None) -> None:
    assert c.check_status(c.statusword(state), armed=armed) is fault


def test_status_reason_names_the_drive_and_word() -> None:
    sw = c.statusword(c.PowerState.SWITCH_ON_DISABLED)
    text = c.status_reason(c.StatusFault.DROPPED_OUT, sw, "x")
    assert text == "drive x: drive left OPERATION ENABLED (statusword 0x0240, SWITCH ON DISABLED)"


# --- cyclic PDO codec -------------------------------------------------------------------

_RANGES = {"H": (0, 0xFFFF), "h": (-0x8000, 0x7FFF), "i": (-(2**31), 2**31 - 1)}


def _values(layout: c.PdoLayout) -> st.SearchStrategy[tuple[int, ...]]:
    return st.tuples(
        *(st.integers(*_RANGES[c.OBJECT_FORMAT[o].lstrip("<")]) for o in layout.objects)
    )


_OD_CACHE: list[canopen.ObjectDictionary] = []


def _canopen_map(layout: c.PdoLayout) -> canopen.pdo.PdoMap:
    """canopen's own PDO map of ``layout`` read from the EDS (a LocalNode, no bus)."""
    if not _OD_CACHE:
        _OD_CACHE.append(canopen.import_od(str(c.EDS_PATH), NODE))
    node = canopen.LocalNode(NODE, _OD_CACHE[0])
    canopen.Network().add_node(node)  # no bus: read() only registers its subscription
    pdos = node.rpdo if layout.receive else node.tpdo
    n = 1 + (layout.communication & 0xFF)
    pdos.map[n].read(from_od=True)
    return pdos.map[n]


@pytest.mark.parametrize("layout", c.PDOS, ids=lambda p: p.name)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_pdo_codec_round_trips_and_equals_canopen(layout: c.PdoLayout, data: st.DataObject) -> None:
    values = data.draw(_values(layout))
    codec = c.PdoCodec(layout)
    frame = codec.encode(*values)
    assert len(frame) == layout.dlc == codec.dlc
    assert codec.decode(frame) == values
    ref = _canopen_map(layout)
    assert [(v.index, v.length) for v in ref.map] == [
        (o, struct.calcsize(c.OBJECT_FORMAT[o]) * 8) for o in layout.objects
    ]
    for var, value in zip(ref.map, values, strict=True):
        var.raw = value
    assert bytes(ref.data) == frame
    ref.data = bytearray(frame)
    assert tuple(var.raw for var in ref.map) == values


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0xFFFF), st.floats(allow_nan=False, width=32))
def test_command_codec_saturates_like_pdo_codec(cw: int, torque: float) -> None:
    fast = c.CommandCodec(1500)
    frame = fast.encode(cw, torque)
    ref_cw, ref_t = c.PdoCodec(c.RPDO1).decode(frame)
    assert ref_cw == cw
    assert -1500 <= ref_t <= 1500
    if abs(torque) < 1499:
        assert ref_t == round(torque)
    else:
        assert ref_t == (1500 if torque > 0 else -1500)


def test_pdo_codec_refuses_nan_wrong_count_wrong_length() -> None:
    codec = c.PdoCodec(c.RPDO1)
    with pytest.raises(ProtocolError, match="not a number"):
        codec.encode(0x0F, float("nan"))
    with pytest.raises(ProtocolError, match="expected 2"):
        codec.encode(0x0F)
    with pytest.raises(ProtocolError, match="5 bytes"):
        codec.decode(b"\x00" * 5)
    with pytest.raises(ProtocolError, match="NaN"):
        c.CommandCodec().encode(0x0F, float("nan"))
    assert codec.encode(0x0F, 1e9) == struct.pack("<Hh", 0x0F, 0x7FFF)
    assert codec.encode(0x0F, -1e12) == struct.pack("<Hh", 0x0F, -0x8000)


# --- SYNC, EMCY, NMT --------------------------------------------------------------------


def test_sync_without_counter_is_dlc_0() -> None:
    enc = c.SyncEncoder(0)
    assert [enc.next() for _ in range(3)] == [b"", b"", b""]


def test_sync_counter_runs_1_to_overflow() -> None:
    enc = c.SyncEncoder(16)
    got = [enc.next() for _ in range(34)]
    assert all(len(p) == 1 for p in got)
    assert [p[0] for p in got] == [*range(1, 17), *range(1, 17), 1, 2]
    enc.reset()
    assert enc.next() == b"\x01"


@pytest.mark.parametrize("bad", [1, 241, -1])
def test_sync_overflow_out_of_range(bad: int) -> None:
    with pytest.raises(ProtocolError, match="0x1019"):
        c.SyncEncoder(bad)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.binary(min_size=5, max_size=5))
def test_emcy_decodes_canopen_producer_frames(code: int, register: int, vendor: bytes) -> None:
    frame = EMCY_STRUCT.pack(code, register, vendor)  # what canopen's EmcyProducer sends
    assert c.decode_emcy(frame) == (code, register, vendor)
    ref = EmcyError(code, register, vendor, 0.0).get_desc().lower()
    mine = c.emcy_description(code)
    if code not in c.EMCY_CODES:
        assert mine == (ref or "unknown")
    reason = c.emcy_reason(code, register, "y")
    assert reason.startswith(f"drive y: EMCY 0x{code:04X} (")


def test_emcy_classes_equal_canopen() -> None:
    assert [(v, m, t) for v, m, t in c.EMCY_CLASSES] == [
        (v, m, t.lower()) for v, m, t in EmcyError.DESCRIPTIONS
    ]


def test_emcy_reason_text() -> None:
    assert c.emcy_reason(0x2310, 0x03, "x") == (
        "drive x: EMCY 0x2310 (continuous over-current), error register 0x03"
    )
    with pytest.raises(ProtocolError, match="8"):
        c.decode_emcy(b"\x10\x23\x03")


def test_nmt_codes_equal_canopen() -> None:
    assert NMT_COMMANDS["OPERATIONAL"] == c.NmtCommand.START
    assert NMT_COMMANDS["STOPPED"] == c.NmtCommand.STOP
    assert NMT_COMMANDS["PRE-OPERATIONAL"] == c.NmtCommand.ENTER_PRE_OPERATIONAL
    assert NMT_COMMANDS["RESET"] == c.NmtCommand.RESET_NODE
    assert NMT_COMMANDS["RESET COMMUNICATION"] == c.NmtCommand.RESET_COMMUNICATION
    assert COMMAND_TO_STATE[c.NmtCommand.START] == c.NmtState.OPERATIONAL
    assert NMT_STATES[c.NmtState.PRE_OPERATIONAL] == "PRE-OPERATIONAL"
    assert NMT_STATES[c.NmtState.STOPPED] == "STOPPED"
    assert NMT_STATES[c.NmtState.BOOT_UP] == "INITIALISING"


# --- the id plan ------------------------------------------------------------------------


def test_default_id_plan(hw: HwConfig) -> None:
    ids = c.cia402_can_ids()
    assert ids[0x000] == "NMT" and ids[0x080] == "SYNC"
    assert ids[0x720] == "controller heartbeat (CiA 301)"
    assert ids[0x1A1] == "drive x TPDO1 (statusword, position)"
    assert ids[0x222] == "drive y RPDO1 (controlword, target torque)"
    assert len(ids) == 3 + 2 * 7
    # No id of the project's own protocol (§4.1) is taken, except the SYNC the profile's
    # CiA 301 SYNC replaces.
    codec = Codec.from_config(hw)
    native = {m.frame_id: m.name for m in codec}
    clash = {i: (ids[i], native[i]) for i in ids.keys() & native.keys()}
    assert set(clash) == {c.COB_ID_SYNC}, clash
    hb_native = {0x700 + n for n in range(1, 16)}  # the 4-bit E2E sender range
    assert not ids.keys() & hb_native


def test_default_cob_ids_of_nodes_1_to_4_would_collide(hw: HwConfig) -> None:
    """Why the plan moves the drives to 0x21/0x22: node 1 puts TPDO1 on IMU_ANGLES."""
    native = {m.frame_id for m in Codec.from_config(hw)}
    for node in (1, 2):
        assert c.Cia402Ids.for_node(node).tpdo1 in native


def test_id_plan_refuses_a_collision() -> None:
    with pytest.raises(ProtocolError, match="0x0A1 is both drive x EMCY and drive y EMCY"):
        c.cia402_can_ids((0x21, 0x21))
    with pytest.raises(ProtocolError, match="both"):
        c.cia402_can_ids((0x21,), controller_node_id=0x21)
    with pytest.raises(ProtocolError, match=r"1\.\.127"):
        c.cia402_can_ids((0x80,))


# --- units ------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(st.floats(-50.0, 50.0), st.floats(-100.0, 100.0), st.floats(-40.0, 40.0))
def test_scaling_round_trips(angle: float, rate: float, torque: float) -> None:
    s = c.DriveScaling(counts_per_motor_rev=4096, gear_ratio=4.0, rated_torque_mnm=800)
    step = 2 * 3.141592653589793 / (4096 * 4.0)
    assert abs(s.ball_angle_rad(s.position_inc(angle)) - angle) <= step
    assert abs(s.ball_rate_radps(s.velocity_incps(rate)) - rate) <= step
    assert s.ball_torque_nm(s.torque_permille(torque)) == pytest.approx(torque, abs=1e-9)
    assert s.ball_torque_nm(1000) == pytest.approx(0.8 * 4.0)  # rated torque × gear


def test_bus_load_numbers_of_design_9_2() -> None:
    """docs/DESIGN.md §9.2's bus-load figures, from the one formula (protocol/busload.py)."""
    from ballbot_rt.protocol.busload import bus_load_fraction, frame_bits

    dlcs = c.cycle_frame_dlcs()
    assert dlcs == (1, 6, 6, 4, 6, 6, 4)
    assert sum(frame_bits(n, stuffed=False) for n in dlcs) == 593
    assert sum(frame_bits(n) for n in dlcs) == 715

    def load(rate_hz: float, extra: tuple[int, ...] = (), stuffed: bool = False) -> float:
        return bus_load_fraction(dlcs + extra, rate_hz, 1_000_000, 3, 0.1, 1, stuffed=stuffed)

    assert (round(100 * load(500), 1), round(100 * load(500, stuffed=True), 1)) == (29.8, 35.9)
    assert (round(100 * load(1000), 1), round(100 * load(1000, stuffed=True), 1)) == (59.5, 71.7)
    imu = (7, 6)  # IMU_ANGLES, IMU_RATES (hw_config/ballbot.dbc)
    assert round(100 * load(500, imu), 1) == 39.7
    assert round(100 * load(500, imu, stuffed=True), 1) == 47.9
    assert round(100 * load(1000, imu, stuffed=True)) == 96
    assert c.cycle_frame_dlcs(sync_overflow=0)[0] == 0
