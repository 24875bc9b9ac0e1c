"""The committed generated codec module (ballbot_rt/protocol/_codec_gen.py, docs/DESIGN.md §4.6).

It must be what ``tools/gen_codec.py`` writes from hw_config/ballbot.dbc today (else CI
fails and says which command to run), the codec must use it for that DBC and only for it,
and its classes — imported, maybe compiled by mypyc — must behave like the same source
``exec``'d at run time, refusals included.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import ProtocolError
from ballbot_rt.protocol import _codec_gen
from ballbot_rt.protocol import codec as codec_mod
from ballbot_rt.protocol.codec import (
    GENERATED_MODULE,
    REGENERATE,
    Codec,
    MessageCodec,
    generated_module_source,
)

from ..conftest import REPO

DBC = REPO / "hw_config" / "ballbot.dbc"
NODES = {"controller": 1, "imu": 2, "drive_x": 3, "drive_y": 4, "drive_z": 5}


def test_committed_module_regenerates() -> None:
    committed = (REPO / GENERATED_MODULE).read_text(encoding="utf-8")
    assert generated_module_source(DBC) == committed, (
        f"{GENERATED_MODULE} is not what {DBC.name} gives: run `{REGENERATE}` and commit it"
    )


def test_module_header_names_the_dbc_and_its_digest() -> None:
    head = (REPO / GENERATED_MODULE).read_text(encoding="utf-8").splitlines()[:30]
    assert any("do not edit" in line for line in head)
    assert DBC.name == _codec_gen.DBC_NAME
    assert codec_mod.dbc_digest(DBC.read_bytes()) == _codec_gen.DIGEST
    assert len(_codec_gen.DIGEST) == 64


def test_the_digest_covers_the_generator_version(monkeypatch: pytest.MonkeyPatch) -> None:
    before = codec_mod.dbc_digest(DBC.read_bytes())
    monkeypatch.setattr(codec_mod, "GENERATOR_VERSION", codec_mod.GENERATOR_VERSION + "+1")
    assert codec_mod.dbc_digest(DBC.read_bytes()) != before


def test_the_codec_of_the_committed_dbc_uses_the_module(hw: HwConfig) -> None:
    for c in (Codec.from_config(hw), Codec.from_dbc(DBC)):
        assert c.generated
        assert all(type(mc._impl) is _codec_gen.MESSAGES[mc.name] for mc in c)
    assert not Codec.from_dbc(DBC, generated=False).generated


def test_another_dbc_is_execd(tmp_path: Path) -> None:
    """One byte more (a comment) in the DBC: another digest, the exec'd codec, same frames."""
    other = tmp_path / "ballbot.dbc"
    other.write_bytes(DBC.read_bytes() + b"\n")
    c, ref = Codec.from_dbc(other), Codec.from_dbc(DBC)
    assert not c.generated and ref.generated
    assert c["DRIVE_CMD"].encode(3, 1, 0.25, -1.5, 1) == ref["DRIVE_CMD"].encode(
        3, 1, 0.25, -1.5, 1
    )


def test_same_dbc_bytes_elsewhere_use_the_module(tmp_path: Path) -> None:
    copy = tmp_path / "robot.dbc"
    shutil.copyfile(DBC, copy)
    assert Codec.from_dbc(copy).generated


def test_a_stale_module_is_not_used(monkeypatch: pytest.MonkeyPatch) -> None:
    """Classes that are not what the generator gives now (edited generator, old module)."""
    monkeypatch.setattr(_codec_gen, "SOURCE_DIGEST", "0" * 64)
    c = Codec.from_dbc(DBC, nodes=NODES)
    assert not c.generated
    assert c["DRIVE_X_STATUS"].decode(
        c["DRIVE_X_STATUS"].encode(1, 3, 5, 0.5, 1, 0, 0, 0, 0, 0, 0)
    )[0]


def test_bound_sender_reaches_the_generated_decode() -> None:
    c = Codec.from_dbc(DBC, nodes=NODES)
    mc = c["DRIVE_Y_STATUS"]
    frame = mc.encode(2, 4, 7, -0.25, 2, 0, 1, 0, 0, 0, 1)
    assert mc.generated and mc.decode(frame)[:4] == (True, 2, 4, 7)
    assert mc.decode(frame, 3)[0] is False


# -- generated (imported) == exec'd ------------------------------------------------------------

GEN = Codec.from_dbc(DBC, nodes=NODES)
EXEC = Codec.from_dbc(DBC, nodes=NODES, generated=False)
NAMES = [mc.name for mc in GEN]


def outcome(f: Any, *args: Any) -> Any:
    """What a call gives: its value, or the type and text of what it raises."""
    try:
        return ("ok", f(*args))
    except (ProtocolError, TypeError) as exc:
        return (type(exc).__name__, str(exc))


def value_of(mc: MessageCodec, i: int) -> st.SearchStrategy[Any]:
    """A physical value for payload signal ``i``: in range, beyond it, at it, or no number."""
    s = mc.signals[i]
    span = s.maximum - s.minimum
    numbers: st.SearchStrategy[Any] = st.floats(s.minimum - span, s.maximum + span)
    edges = st.sampled_from([s.minimum, s.maximum, s.minimum - s.scale / 2, math.inf, -math.inf])
    ints = st.integers(int(s.minimum) - 3, int(s.maximum) + 3)
    bad = st.sampled_from([math.nan, None, "1", [1.0]])
    return st.one_of(numbers, edges, ints, st.booleans(), bad)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_generated_equals_execd(name: str, data: st.DataObject) -> None:
    gen, ref = GEN[name], EXEC[name]
    assert gen.generated and not ref.generated
    header = st.one_of(st.integers(-40, 40), st.sampled_from([None, 1.5]))
    counter, sender = data.draw(header), data.draw(header)
    values = [data.draw(value_of(gen, i)) for i in range(len(gen.signals))]
    got = outcome(gen.encode, counter, sender, *values)
    assert got == outcome(ref.encode, counter, sender, *values)
    frame = data.draw(
        st.one_of(
            st.binary(min_size=gen.dlc, max_size=gen.dlc),
            st.binary(min_size=gen.dlc, max_size=gen.dlc).map(bytearray),
            st.binary(max_size=9),  # mostly the wrong length
            st.sampled_from([None, 5, "abc"]),
        )
    )
    if got[0] == "ok" and data.draw(st.booleans()):
        frame = got[1]  # a valid frame: CRC, counter and sender check out
    assert outcome(gen.decode, frame) == outcome(ref.decode, frame)
    if gen.implicit_sender:
        who = data.draw(st.integers(0, 15))
        assert outcome(gen.decode, frame, who) == outcome(ref.decode, frame, who)


def test_unbound_implicit_decode_refuses_alike() -> None:
    gen, ref = Codec.from_dbc(DBC), Codec.from_dbc(DBC, generated=False)
    frame = ref["DRIVE_X_STATUS"].encode(1, 3, 5, 0.5, 1, 0, 0, 0, 0, 0, 0)
    for c in (gen, ref):
        with pytest.raises(TypeError, match="which node sent it"):
            c["DRIVE_X_STATUS"].decode(frame)
