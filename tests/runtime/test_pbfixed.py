"""Fixed-layout protobuf (runtime/pbfixed.py) is valid protobuf: the foxglove-sdk's own
encoding of the same FrameTransform reads back to the same fields, and the schemas the
recorder declares describe the bytes it writes."""

from __future__ import annotations

import numpy as np
import pytest

from ballbot_rt.runtime.pbfixed import FieldDef, FixedLayout, file_descriptor_set, varint
from ballbot_rt.runtime.recorder import _frame_transform_layout, state_columns

from .protowire import decode_flat, descriptor, fields, read_varint


def _norm(msg: bytes, depth: int = 0) -> dict:
    """Fields of a message with nested messages expanded (default values dropped)."""
    out = {}
    for k, vals in fields(msg).items():
        v = vals[0]
        if isinstance(v, bytes) and depth == 0 and k in (1, 4, 5):  # nested messages
            v = _norm(v, depth + 1)
        out[k] = v
    return {k: v for k, v in out.items() if v not in (0, b"\0" * 8, {})}


@pytest.mark.parametrize("t", [(0, 0), (1, 5), (12, 999_999_999), (3600, 123_456_789)])
def test_frame_transform_reads_back_like_the_sdks(t: tuple[int, int]) -> None:
    from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

    sec, nsec = t
    vals = {"tx": 1.5, "ty": -0.25, "tz": 0.1, "qx": 0.01, "qy": -0.02, "qz": 0.0, "qw": 0.9997}
    mine = (
        _frame_transform_layout()
        .encode(1, {"sec": [sec], "nsec": [nsec], **{k: [v] for k, v in vals.items()}})[0]
        .tobytes()
    )
    sdk = FrameTransform(
        timestamp=Timestamp(sec=sec, nsec=nsec),
        parent_frame_id="world",
        child_frame_id="base_link",
        translation=Vector3(x=vals["tx"], y=vals["ty"], z=vals["tz"]),
        rotation=Quaternion(x=vals["qx"], y=vals["qy"], z=vals["qz"], w=vals["qw"]),
    ).encode()
    assert _norm(mine) == _norm(sdk)
    assert len(mine) == _frame_transform_layout().size  # the same length for every row


def test_padded_varints_read_as_their_value() -> None:
    layout = FixedLayout().varint_padded(1, "v")
    values = np.array([0, 1, 127, 128, 10**9, (1 << 35) - 1])
    enc = layout.encode(len(values), {"v": values})
    for row, v in zip(enc, values, strict=True):
        got, end = read_varint(row.tobytes(), 1)
        assert (got, end) == (v, 6)
    with pytest.raises(ValueError):
        layout.encode(1, {"v": np.array([-1])})
    assert varint(300) == b"\xac\x02"


def test_the_declared_schema_describes_the_bytes() -> None:
    cols = state_columns()
    fds = file_descriptor_set(
        "ballbot.Test",
        [FieldDef("a", 1, "double"), FieldDef("b", 2, "sfixed32"), FieldDef("c", 20, "double")],
    )
    schema = descriptor(fds)["ballbot.Test"]
    assert schema == {"a": (1, 1, False), "b": (2, 15, False), "c": (20, 1, False)}
    layout = FixedLayout().double(1, "a").sfixed32(2, "b").double(20, "c")
    enc = layout.encode(2, {"a": [0.5, -1e300], "b": [-3, 2**31 - 1], "c": [np.nan, 0.0]})
    row0 = decode_flat(enc[0].tobytes(), schema)
    assert row0["a"] == 0.5 and row0["b"] == -3 and np.isnan(row0["c"])
    assert decode_flat(enc[1].tobytes(), schema) == {"a": -1e300, "b": 2**31 - 1, "c": 0.0}
    assert len(cols) > 20 and cols[0] == ("t", "f8")
