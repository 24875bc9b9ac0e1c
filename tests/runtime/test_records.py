"""A full disk while a run is recorded (issue 9, item 3), injected as ENOSPC into the
writers (any user; the real tmpfs version is in tests/cli/test_cli_safety.py).

The loop must not notice (lockstep telemetry identical to an undisturbed run), the run
ends as it would have, the missing records are listed, no temp file is left, and the
exit code is 4 (3 if the run FAULTed: the safety outcome wins).
"""

from __future__ import annotations

import errno
import json
import time
from pathlib import Path

import can
import numpy as np
import pytest

from ballbot_rt.app import session as session_mod
from ballbot_rt.config import HwConfig
from ballbot_rt.errors import EXIT_RECORDS_INCOMPLETE
from ballbot_rt.protocol.bus import open_bus
from ballbot_rt.runtime.telemetry import TAP_RECORD, CandumpWriter, CanLogger, FramePreroll

from .conftest import session


def _enospc(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def _full_after(n_frames: int):
    """CandumpWriter.write_frames failing once more than ``n_frames`` frames came (ENOSPC)."""
    write = CandumpWriter.write_frames
    count = {"n": 0}

    def write_frames(self, msgs):
        count["n"] += len(msgs)
        if count["n"] > n_frames:
            _enospc()
        write(self, msgs)

    return write_frames


def _temp_files(d: Path) -> list[Path]:
    return [p for p in d.rglob("*") if ".tmp-" in p.name]


@pytest.fixture(scope="module")
def undisturbed(hw: HwConfig, tmp_path_factory) -> dict[str, np.ndarray]:
    res = session(hw, tmp_path_factory.mktemp("ok"), balance_duration_s=1.0)
    assert res.exit_code == 0
    return res.telemetry.arrays()


def test_can_log_and_telemetry_lost_exit_4(hw, tmp_path, monkeypatch, undisturbed) -> None:
    monkeypatch.setattr(CandumpWriter, "write_frames", _full_after(200))
    monkeypatch.setattr(session_mod, "write_telemetry", _enospc)
    res = session(hw, tmp_path, balance_duration_s=1.0)
    assert res.exit_code == EXIT_RECORDS_INCOMPLETE == 4
    lost = res.extras["records_incomplete"]
    assert lost[0].startswith("can.log not written (No space left on device, ")
    assert "frames lost" in lost[0]
    assert lost[1] == "telemetry.npz not written (No space left on device)"
    # run.mcap has its own writer, which the disk did not fail here (the next test's does)
    names = sorted(p.name for p in res.run_dir.iterdir())
    assert names == ["config.yaml", "run.mcap", "summary.json"]
    summary = json.loads((res.run_dir / "summary.json").read_text())
    assert summary["records_incomplete"] == lost and summary["end"] == "completed"
    arrays = res.telemetry.arrays()  # the loop ran exactly as without the full disk
    assert arrays.keys() == undisturbed.keys()
    for k, v in undisturbed.items():
        assert np.array_equal(arrays[k], v), k


def test_nothing_fits_not_even_the_summary(hw, tmp_path, monkeypatch) -> None:
    import ballbot_rt.fileio as fileio

    monkeypatch.setattr(CandumpWriter, "write_frames", _full_after(0))
    real = fileio.Path.write_bytes
    monkeypatch.setattr(
        fileio.Path,
        "write_bytes",
        lambda self, data: _enospc() if ".tmp-" in self.name else real(self, data),
    )
    from ballbot_rt.runtime import mcapfile

    monkeypatch.setattr(mcapfile.McapBlockWriter, "_write", lambda self, data: _enospc())
    res = session(hw, tmp_path, balance_duration_s=0.3)
    assert res.exit_code == 4
    assert [s.split(" ")[0] for s in res.extras["records_incomplete"]] == [
        "can.log", "run.mcap", "telemetry.npz", "summary.json", "config.yaml"
    ]  # fmt: skip
    assert list(res.run_dir.iterdir()) == []  # and no temp file


def test_fault_wins_over_incomplete_records(hw, tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(session_mod, "write_telemetry", _enospc)
    res = session(hw, tmp_path, balance_duration_s=2.0, faults=("silent@0.8:node=imu",))
    assert res.exit_code == 3
    assert res.extras["records_incomplete"] == [
        "telemetry.npz not written (No space left on device)"
    ]


def test_can_logger_keeps_draining_after_a_write_error(hw, tmp_path, monkeypatch) -> None:
    channel = "records-logger"
    bus = open_bus(hw.can, interface="virtual", channel=channel)
    tx = open_bus(hw.can, interface="virtual", channel=channel)
    monkeypatch.setattr(CandumpWriter, "write_frames", _full_after(5))
    monkeypatch.setattr(CanLogger, "BATCH_S", 1e6)  # the batches are pumped here, by hand
    logger = CanLogger(bus, tmp_path / "can.log", channel)
    try:
        for i in range(50):
            tx.send(can.Message(arbitration_id=0x100 + i, data=b"\x01", is_extended_id=False))
            if i == 4:
                logger._pump()  # the first batch, 5 frames, is written
            elif i % 10 == 9:
                logger._pump()  # the disk is full from the second batch on
        with pytest.raises(OSError, match="No space"):
            logger.stop()
        assert logger.frames == 5 and logger.frames_lost == 45
        assert bus.recv(0.0) is None  # the handle's queue was drained, not left to grow
        assert list(tmp_path.iterdir()) == []  # the temp file is gone, no can.log
    finally:
        bus.shutdown()
        tx.shutdown()


def test_can_logger_writes_the_frames_read_before_it_existed_first(
    hw, tmp_path, monkeypatch
) -> None:
    """The pre-roll (the bring-up, before the run dir) comes first and complete; beyond
    MAX_FRAMES it counts frames as lost instead of growing."""
    channel = "records-preroll"
    bus = open_bus(hw.can, interface="virtual", channel=channel)
    tx = open_bus(hw.can, interface="virtual", channel=channel)
    monkeypatch.setattr(FramePreroll, "MAX_FRAMES", 30)
    try:
        preroll = FramePreroll(bus)
        for i in range(40):
            tx.send(can.Message(arbitration_id=0x600 + i, data=b"\x40", is_extended_id=False))
        for _ in range(2000):  # the reader thread takes them (bounded wait, no timing assert)
            if len(preroll.frames) + preroll.frames_lost == 40:
                break
            time.sleep(0.005)
        tap = bytearray()
        logger = CanLogger(bus, tmp_path / "can.log", channel, tap=tap, preroll=preroll)
        assert not preroll._thread.is_alive()
        for i in range(5):
            tx.send(can.Message(arbitration_id=0x080, data=bytes((i + 1,)), is_extended_id=False))
        logger.stop()
        ids = [int(line.split()[2].split("#")[0], 16) for line in (tmp_path / "can.log").open()]
        assert ids == [0x600 + i for i in range(30)] + [0x080] * 5
        assert [rec[0] for rec in TAP_RECORD.iter_unpack(tap)] == ids
        assert (logger.frames, logger.frames_lost) == (35, 10)
    finally:
        bus.shutdown()
        tx.shutdown()
