"""Frames that cannot be sent: the run FAULTs within a few cycles with the drives off.

The controller's bus handle starts refusing every frame (python-can raises ``CanError``,
as a full TX queue or a bus-off controller does) once the robot is balancing.

Found by tools/mutate.py (issue 15): the loop's ``bus_error`` check runs after SYNC but
before the commands, and ``begin_cycle`` reset the count, so it saw at most one failed
send and a dead bus ended as ``sensor_timeout``. It now counts the previous cycle's
failed sends together with this SYNC's.
"""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.runtime.states import State

from .conftest import hook_controller_bus, session

FAIL_AFTER_SENDS = 2000  # ≈ cycle 400 (≈ 5 frames per cycle): balancing by then


def _failing_bus_run(hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    hook = hook_controller_bus(monkeypatch)
    sent = {"n": 0}

    def send(msg: can.Message) -> None:
        sent["n"] += 1
        if sent["n"] > FAIL_AFTER_SENDS:
            raise can.CanError("transmit buffer full")

    hook.on_send = send
    return session(hw, tmp_path, balance_duration_s=2.0)


def test_frames_that_cannot_be_sent_fault_the_run(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    res = _failing_bus_run(hw, tmp_path, monkeypatch)
    s = res.summary
    assert res.exit_code == 3 and s["final_state"] == "FAULT", s["fault"]
    assert s["frames"]["tx_errors"] >= 2
    a = res.telemetry.arrays()
    k = s["fault"]["cycle"]
    assert np.any(a["state"][:k] == State.BALANCE)  # it was balancing when the bus failed
    assert not a["enable"][k:].any() and not a["current_cmd"][k:].any()


def test_frames_that_cannot_be_sent_are_named_a_bus_error(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    res = _failing_bus_run(hw, tmp_path, monkeypatch)
    assert res.summary["fault"]["reason"].split(":", 1)[0] == "bus_error"
    assert res.summary["frames"]["tx_errors"] >= 2  # the failed sends are counted
