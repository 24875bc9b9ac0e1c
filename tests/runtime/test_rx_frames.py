"""Telemetry ``rx_frames``: the frames the controller handled in each cycle (what replay
needs to know which can.log frames each cycle saw, docs/DESIGN.md §10.1)."""

from __future__ import annotations

import numpy as np

from ballbot_rt.config import HwConfig

from .conftest import session


def test_rx_frames_count_every_frame_the_controller_handled(hw: HwConfig, tmp_path) -> None:
    res = session(hw, tmp_path, balance_duration_s=0.5)
    a = res.telemetry.arrays()
    rx = a["rx_frames"]
    assert int(rx.sum()) == res.summary["frames"]["received"]
    # lockstep: every cycle the four answers, plus the three nodes' heartbeats now and then
    hb_every = round(hw.can.heartbeat_period_s * hw.control.rate_hz)
    k = np.arange(len(rx))
    assert set(np.unique(rx).tolist()) <= {4, 7}
    assert (rx == 7).sum() >= len(rx) // hb_every - 1
    assert np.all(rx[(k % hb_every) != 0] == 4)


def test_rx_frames_follow_a_silent_node(hw: HwConfig, tmp_path) -> None:
    res = session(hw, tmp_path, balance_duration_s=2.0, faults=("silent@0.5:node=imu",))
    a = res.telemetry.arrays()
    rx, t = a["rx_frames"], a["t"]
    after = rx[t >= 0.5 + 0.01]
    assert after.size and after.max() <= 3  # the IMU's two answers and heartbeat are gone
    assert int(rx.sum()) == res.summary["frames"]["received"]
