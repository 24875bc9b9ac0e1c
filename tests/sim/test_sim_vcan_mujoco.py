"""``ballbot-rt sim --plant mujoco`` as a separate process over kernel SocketCAN
(``pytest -m vcan``): the 3-D plant behind the same nodes, balanced for 2 s in lockstep by
the harness controller over vcan (as tests/sim/test_sim_vcan.py does for the planar plant).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.e2e import E2EStatus, check_echo

from ..vcan_support import VCAN, VCAN_MARKS
from .harness import measure, state_feedback_currents
from .test_sim_vcan import CYCLIC, VcanController

REPO = Path(__file__).resolve().parents[2]

pytestmark = [*VCAN_MARKS, pytest.mark.slow]


def test_mujoco_simulator_process_balances_over_vcan_in_lockstep(hw: HwConfig, codec):
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    # In a child first: the mujoco wheels need AVX, and an emulated CPU without it would
    # kill the process (SIGILL) — say so instead of "no answer" from a dead simulator.
    probe = subprocess.run(
        [sys.executable, "-c", "import mujoco; mujoco.MjModel.from_xml_string('<mujoco/>')"],
        capture_output=True,
        text=True,
    )
    assert probe.returncode == 0, f"mujoco does not run here (exit {probe.returncode}; the "
    f"x86-64 wheels need AVX): {probe.stderr.strip()[-300:]}"
    argv = [sys.executable, "-m", "ballbot_rt.cli.rt", "sim", "--interface", "socketcan"]
    argv += ["--channel", VCAN, "--lockstep", "--plant", "mujoco"]
    proc = subprocess.Popen(
        argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    ctl = None
    banner = []
    try:
        for line in proc.stdout:
            banner.append(line)
            if "running" in line:
                break
        ctl = VcanController(hw, codec)
        kt = hw.limits.torque_per_amp_nm
        nodes = hw.can.nodes
        senders = dict(
            zip(
                CYCLIC,
                (nodes["imu"], nodes["imu"], nodes["drive_x"], nodes["drive_y"]),
                strict=True,
            )
        )
        n = round(2.0 * hw.control.rate_hz)
        for _ in range(n):
            k = ctl.sync()
            frames = ctl.wait_answers()
            for f in frames:
                if f.name in CYCLIC:
                    crc_ok, counter, sender, *_ = ctl.decode(f)
                    expected = senders[f.name]
                    assert check_echo(crc_ok, counter, sender, expected, k % 16) == E2EStatus.OK
            ctl.command(k, state_feedback_currents(measure(ctl, frames), kt))
        angles = [ctl.decode(f) for f in ctl.named("IMU_ANGLES")]
        assert len(angles) == n
        assert max(abs(v[3]) for v in angles) < 1.5 and max(abs(v[4]) for v in angles) < 1.5
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if ctl is not None:
            ctl.bus.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert any("plant: mujoco 3-D" in line for line in banner), banner
    assert f"stopped: {n} SYNCs" in out and f"{2 * n} commands applied" in out
    assert "the robot fell" not in out
    assert not math.isnan(angles[-1][3])
