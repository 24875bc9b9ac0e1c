"""CandumpWriter writes exactly python-can's CanutilsLogWriter lines, a batch at a time."""

from __future__ import annotations

import random
from pathlib import Path

import can

from ballbot_rt.protocol.inproc import Frame
from ballbot_rt.runtime.telemetry import CandumpWriter


def _frames(seed: int, n: int) -> list[can.Message]:
    """Every kind of frame python-can's writer distinguishes, in random order and times."""
    rng = random.Random(seed)
    out: list[can.Message] = []
    t = 1797363837.381355
    for _ in range(n):
        t += rng.choice((1.7e-5, 0.0, -3e-4, 1e-6))  # sometimes equal or earlier
        kind = rng.randrange(8)
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        channel = rng.choice(("ballbot-sim-1-1", None, 0, "1", "vcan0"))
        if kind == 0:
            out.append(Frame(t, rng.randrange(0x800), data, channel))
        elif kind == 1:
            out.append(can.Message(timestamp=t, arbitration_id=rng.randrange(1 << 29),
                                   is_extended_id=True, data=data, channel=channel))  # fmt: skip
        elif kind == 2:
            out.append(can.Message(timestamp=t, arbitration_id=0x123, is_extended_id=False,
                                   is_remote_frame=True, dlc=len(data), channel=channel))  # fmt: skip
        elif kind == 3:
            out.append(can.Message(timestamp=t, is_error_frame=True, channel=channel))
        elif kind == 4:
            out.append(can.Message(timestamp=t, arbitration_id=0x10, is_extended_id=False,
                                   is_fd=True, bitrate_switch=rng.random() < 0.5,
                                   error_state_indicator=rng.random() < 0.5, data=data,
                                   channel=channel))  # fmt: skip
        else:
            out.append(can.Message(timestamp=t if kind != 5 else 0.0, arbitration_id=rng.randrange(0x800),
                                   is_extended_id=False, data=bytearray(data),
                                   is_rx=rng.random() < 0.5, channel=channel))  # fmt: skip
    return out


def test_lines_equal_python_cans_writer(tmp_path: Path) -> None:
    for seed in range(5):
        msgs = _frames(seed, 400)
        ref = can.CanutilsLogWriter(tmp_path / f"ref{seed}.log", channel="chan_x")
        for m in msgs:
            ref.on_message_received(m)
        ref.stop()
        ours = CandumpWriter(tmp_path / f"ours{seed}.log", channel="chan_x")
        rng = random.Random(seed)
        i = 0
        while i < len(msgs):  # batches of any size, empty ones too
            j = i + rng.randrange(0, 40)
            ours.write_frames(msgs[i:j])
            i = j
        ours.stop()
        expected = (tmp_path / f"ref{seed}.log").read_text()
        assert (tmp_path / f"ours{seed}.log").read_text() == expected
        assert expected.count("\n") == len(msgs)


def test_first_frame_without_time_floors_at_zero(tmp_path: Path) -> None:
    ref = can.CanutilsLogWriter(tmp_path / "ref.log", channel="c")
    ours = CandumpWriter(tmp_path / "ours.log", channel="c")
    msgs = [Frame(0.0, 0x80, b"\x01", None), Frame(5.0, 0x81, b"", "x"), Frame(1.0, 0x82, b"", "x")]
    for m in msgs:
        ref.on_message_received(m)
    ours.write_frames(msgs)
    ref.stop()
    ours.stop()
    assert (tmp_path / "ours.log").read_text() == (tmp_path / "ref.log").read_text()
