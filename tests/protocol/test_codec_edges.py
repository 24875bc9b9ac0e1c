"""Codec edges the robot's DBC does not exercise (mutation-run findings, tools/mutate.py):
an offset of exactly 1, physical bounds off the raw grid, a signal without a range, and
the classic-CAN DLC bound of the bus-load arithmetic."""

from __future__ import annotations

from typing import Any

import pytest

from ballbot_rt.protocol.busload import frame_bits
from ballbot_rt.protocol.codec import MAX_DLC, Codec

EDGES_DBC = """VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 20 EDGES: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Sender : 12|4@1+ (1,0) [0|15] "" B
 SG_ K : 16|8@1+ (0.5,1) [1|128.5] "" B
 SG_ G : 24|8@1+ (0.3,0) [0.1|10] "" B
 SG_ N : 32|4@1+ (1,0) [0|0] "" B
 SG_ M : 36|12@1+ (1,0) [0|4095] "" B
 SG_ H : 48|8@1+ (1,0) [0|255] "" B
 SG_ J : 56|8@1- (1,0) [-128|127] "" B

BA_DEF_ BO_  "E2EDataID" INT 0 65535;
BA_DEF_DEF_  "E2EDataID" 0;
BA_ "E2EDataID" BO_ 20 4242;
"""


@pytest.fixture(scope="module")
def edges(tmp_path_factory) -> tuple[Any, Any]:
    import cantools

    path = tmp_path_factory.mktemp("dbc") / "edges.dbc"
    path.write_text(EDGES_DBC, encoding="utf-8")
    return Codec.from_dbc(path)["EDGES"], cantools.database.load_file(str(path), strict=True)


def _both(edges, *values: float) -> tuple[tuple[Any, ...], dict[str, Any]]:
    mc, db = edges
    frame = mc.encode(5, 3, *values)
    ref = db.decode_message("EDGES", frame, decode_choices=False)
    return mc.decode(frame), ref


@pytest.mark.parametrize("k", [1.0, 1.5, 2.0, 64.5, 128.5])
def test_offset_of_one_round_trips_like_cantools(edges, k: float) -> None:
    ours, ref = _both(edges, k, 1.2, 3, 4, 513, -2)
    assert ours[3] == k and ref["K"] == k


def test_saturation_stays_inside_bounds_off_the_raw_grid(edges) -> None:
    # G: scale 0.3 within [0.1, 10] → raw 1..33, i.e. 0.3 … 9.9 (never 0.0 or 10.2)
    for g, expect in ((-5.0, 0.3), (0.0, 0.3), (0.1, 0.3), (10.0, 9.9), (100.0, 9.9)):
        ours, ref = _both(edges, 2.0, g, 3, 4, 513, -2)
        assert ours[4] == pytest.approx(expect) and ref["G"] == pytest.approx(expect), g
    mc, _ = edges
    g_spec = next(s for s in mc.signals if s.name == "G")
    assert (g_spec.raw_min, g_spec.raw_max) == (1, 33)


def test_a_signal_without_a_range_saturates_at_its_field_width(edges) -> None:
    mc, _ = edges
    n_spec = next(s for s in mc.signals if s.name == "N")
    assert (n_spec.raw_min, n_spec.raw_max) == (0, 15)
    for n, expect in ((100, 15), (15, 15), (-3, 0), (7, 7)):
        ours, ref = _both(edges, 2.0, 1.2, n, 9, 513, -2)
        assert ours[5] == expect and ref["N"] == expect, n
        assert ours[6] == 9 and ref["M"] == 9, "the neighbour field is untouched"


@pytest.mark.parametrize("m", [0, 1, 15, 16, 0x123, 4095])
def test_a_two_byte_packed_field_and_its_crc_match_cantools(edges, crc_ref, m: int) -> None:
    """N (4 bits) and M (12 bits) share bytes 4–5: one two-byte field."""
    mc, db = edges
    frame = mc.encode(7, 3, 2.0, 1.2, 9, m, 200, -2)
    ref = db.decode_message("EDGES", frame, decode_choices=False)
    assert (ref["N"], ref["M"], ref["H"], ref["J"], ref["Counter"]) == (9, m, 200, -2, 7)
    assert frame[0] == crc_ref(bytes((4242 & 0xFF, 4242 >> 8)) + bytes(frame[1:]))
    assert mc.decode(frame) == (True, 7, 3, 2.0, pytest.approx(1.2), 9, m, 200, -2)


def test_frame_bits_classic_can_only() -> None:
    assert MAX_DLC == 8
    assert frame_bits(0, stuffed=False) == 47 and frame_bits(8, stuffed=False) == 111
    assert frame_bits(8) == 135 and frame_bits(0) == 47 + 33 // 4
    for bad in (-1, 9, 64):
        with pytest.raises(ValueError, match="DLC"):
            frame_bits(bad)


@pytest.mark.parametrize(
    ("signal_line", "extra", "problem"),
    [
        (' SG_ F : 16|32@1- (1,0) [0|0] "" B', "SIG_VALTYPE_ 20 F : 1;\n", "IEEE float"),
        (' SG_ _F : 16|8@1+ (1,0) [0|255] "" B', "", "Python identifiers"),
        (' SG_ lambda : 16|8@1+ (1,0) [0|255] "" B', "", "Python identifiers"),
    ],
)
def test_codec_refuses_signals_it_cannot_generate(
    tmp_path, signal_line: str, extra: str, problem: str
) -> None:
    """Float signals and names that are not plain identifiers are refused at load."""
    from ballbot_rt.errors import BallbotError

    text = (
        EDGES_DBC.split(" SG_ K :", 1)[0]
        + signal_line
        + "\n\n"
        + extra
        + (
            'BA_DEF_ BO_  "E2EDataID" INT 0 65535;\nBA_DEF_DEF_  "E2EDataID" 0;\n'
            'BA_ "E2EDataID" BO_ 20 4242;\n'
        )
    )
    path = tmp_path / "bad.dbc"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(BallbotError, match=problem):
        Codec.from_dbc(path)
