"""The run's three files come through one atomic writer: same permissions, no temp left."""

from __future__ import annotations

import stat
from pathlib import Path

from ballbot_rt.config import HwConfig
from ballbot_rt.fileio import RUN_FILE_MODE

from .conftest import session


def test_run_files_share_one_writer(hw: HwConfig, tmp_path: Path) -> None:
    res = session(hw, tmp_path, balance_duration_s=0.3)
    files = sorted(p.name for p in res.run_dir.iterdir())
    assert files == ["can.log", "run.mcap", "summary.json", "telemetry.npz"]  # no temp file left
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in res.run_dir.iterdir()}
    assert set(modes.values()) == {RUN_FILE_MODE}, modes
