"""``MessageCodec.decode_array`` (the run recorder's decoder) equals ``decode`` frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.errors import ProtocolError
from ballbot_rt.protocol.codec import Codec


@pytest.fixture(scope="module")
def codec(hw: HwConfig) -> Codec:
    return Codec.from_config(hw)


def _frames(codec: Codec, mc: object, rng: np.random.Generator) -> np.ndarray:
    """Random bytes (mostly bad CRCs) plus valid frames of random raw values, limits included."""
    rows = [rng.integers(0, 256, size=(300, mc.dlc), dtype=np.uint8)]
    valid = []
    for k in range(300):
        raw = [
            int(rng.integers(0, 1 << s.length_bits))
            if k % 3
            else (s.raw_max if k % 2 else s.raw_min)
            for s in mc.signals
        ]
        valid.append(np.frombuffer(mc.encode_raw(k, k // 16, *raw), dtype=np.uint8))
    rows.append(np.array(valid, dtype=np.uint8).reshape(-1, mc.dlc))
    return np.concatenate(rows)


def test_decode_array_equals_decode_for_every_message(codec: Codec) -> None:
    rng = np.random.default_rng(12)
    for mc in codec:
        frames = _frames(codec, mc, rng)
        # implicit sender (docs/DESIGN.md §4.5): checked against the bound node, or a given one
        sender = None if not mc.implicit_sender or mc.sender_id is not None else 5
        got = mc.decode_array(frames, sender)
        assert len(got) == 3 + len(mc.signals)
        assert got[0].any() and not got[0].all(), mc.name  # both CRC outcomes seen
        for i, row in enumerate(frames):
            data = row.tobytes()
            expected = mc.decode(data) if sender is None else mc.decode(data, sender)
            actual = tuple(col[i].item() for col in got)
            assert actual == expected, (mc.name, i)
            assert [type(a) for a in actual[1:]] == [type(e) for e in expected[1:]], mc.name


def test_decode_array_refuses_the_wrong_shape(codec: Codec) -> None:
    mc = codec[codec.schedule.sync]
    with pytest.raises(ProtocolError):
        mc.decode_array(np.zeros((3, mc.dlc + 1), dtype=np.uint8))
    assert len(mc.decode_array(np.zeros((0, mc.dlc), dtype=np.uint8))[0]) == 0
