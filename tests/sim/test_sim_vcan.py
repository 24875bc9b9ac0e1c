"""``ballbot-rt sim`` as a separate process over kernel SocketCAN (``pytest -m vcan``).

The test plays the controller over vcan: SYNC, the four answers, the state-feedback
commands, in lockstep, and balances the simulated robot for 2 s. Needs an up vcan
interface (``$BALLBOT_VCAN`` or vcan0; tools/vcan-vm provides one); skipped otherwise.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.bus import id_filters, open_bus
from ballbot_rt.protocol.e2e import E2EStatus, check_echo

from ..vcan_support import VCAN, VCAN_MARKS
from .harness import Controller, Frame, measure, state_feedback_currents

REPO = Path(__file__).resolve().parents[2]
CYCLIC = ("IMU_ANGLES", "IMU_RATES", "DRIVE_X_STATUS", "DRIVE_Y_STATUS")

pytestmark = VCAN_MARKS


class VcanController(Controller):
    """The harness controller on a socketcan bus (answers are awaited, not polled)."""

    def __init__(self, cfg: HwConfig, codec) -> None:
        self.cfg = cfg
        self.codec = codec
        ids = [codec[n].frame_id for n in (*CYCLIC, "HEARTBEAT_IMU")]
        self.bus = open_bus(
            cfg.can, interface="socketcan", channel=VCAN, can_filters=id_filters(ids)
        )
        self.node_id = cfg.can.nodes["controller"]
        self.k = 0
        self.frames = []
        self.cpr = cfg.drive.encoder_counts_per_rev
        self.init_unwrap()

    def wait_answers(self, timeout_s: float = 2.0) -> list[Frame]:
        out: list[Frame] = []
        seen: set[str] = set()
        while seen != set(CYCLIC):
            msg = self.bus.recv(timeout_s)
            assert msg is not None, f"no answer (got {sorted(seen)})"
            mc = self.codec.by_id.get(msg.arbitration_id)
            f = Frame(self.k - 1, msg.arbitration_id, bytes(msg.data), mc.name if mc else None)
            out.append(f)
            if f.name in CYCLIC:
                seen.add(f.name)
        self.frames.extend(out)
        return out


def test_simulator_process_balances_over_vcan_in_lockstep(hw: HwConfig, codec):
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ballbot_rt.cli.rt",
            "sim",
            "--interface",
            "socketcan",
            "--channel",
            VCAN,
            "--lockstep",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ctl = None
    try:
        for line in proc.stdout:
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
    assert f"stopped: {n} SYNCs" in out and f"{2 * n} commands applied" in out
    assert not math.isnan(angles[-1][3])
