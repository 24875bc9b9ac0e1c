"""CiA 402 over kernel SocketCAN: simulated drives as separate processes (``pytest -m vcan``).

The test is the controller: it configures both drives over SDO with the canopen library,
NMT-starts them, enables them with the cyclic PDOs of protocol/cia402_link.py, then
stops its heartbeat and sees each drive's EMCY 0x8130 and FAULT. A second test shows a
rejected SDO write as the start-up error. Needs an up vcan interface; skipped otherwise.
Generous timeouts, no wall-clock asserts (tools/vcan-vm is slow).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from ballbot_rt.errors import DriveSetupError
from ballbot_rt.protocol import cia402 as c
from ballbot_rt.protocol.cia402_link import Cia402DriveLink
from ballbot_rt.protocol.cia402_setup import configure_drive, sdo_network, start_drives

from ..vcan_support import VCAN

# Not yet in CI's VM stage: under the emulated VM (tools/vcan-vm, TCG) the simulated
# CiA 402 drive processes answer too slowly for these timings and the tests fail there
# (2026-12-15); they pass with the simulator on a thread over a virtual bus. Issue 11 open.
pytestmark = [pytest.mark.skip(reason="CiA 402 vcan: fails under the emulated VM (issue 11 open)")]
REPO = Path(__file__).resolve().parents[2]
CHILD = Path(__file__).with_name("cia402_drive_child.py")
# A slow VM must not lose the controller's heartbeat by accident: 1 s consumer time.
SETTINGS = c.Cia402Settings(
    rated_torque_mnm=800,
    max_torque_permille=1500,
    cycle_period_us=10_000,
    sync_overflow=16,
    heartbeat_consumer_ms=1000,
)
SCALING = c.DriveScaling(4096, 4.0, SETTINGS.rated_torque_mnm)
NODES = c.DEFAULT_DRIVE_NODE_IDS


class Child:
    """One drive process, stdout/stderr in files."""

    def __init__(self, node: int, log_dir: Path, *reject: str) -> None:
        self.out = log_dir / f"drive-{node:02x}.stdout"
        self.err = log_dir / f"drive-{node:02x}.stderr"
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        with open(self.out, "wb") as out, open(self.err, "wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, str(CHILD), VCAN, hex(node), *reject],
                cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
            )  # fmt: skip

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        end = time.monotonic() + timeout_s
        while "ready" not in self.out.read_text():
            assert self.proc.poll() is None, self.err.read_text()
            assert time.monotonic() < end, f"drive not ready: {self.err.read_text()}"
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


@pytest.fixture
def bus() -> Iterator[can.BusABC]:
    b = can.Bus(interface="socketcan", channel=VCAN, ignore_config=True)
    yield b
    b.shutdown()


def _children(tmp_path: Path, *reject: str) -> list[Child]:
    kids = [Child(n, tmp_path, *reject) for n in NODES]
    for k in kids:
        k.wait_ready()
    return kids


def test_drive_processes_configure_enable_and_react_to_heartbeat_loss(
    bus: can.BusABC, tmp_path: Path
) -> None:
    kids = _children(tmp_path)
    try:
        with sdo_network(bus) as net:
            for k, node in enumerate(NODES):
                configure_drive(net, node, SETTINGS, axis_name="xy"[k], sdo_timeout_s=2.0)
            start_drives(net, NODES)
        links = [
            Cia402DriveLink(n, SCALING, SETTINGS.max_torque_permille, "xy"[k])
            for k, n in enumerate(NODES)
        ]
        sync = c.SyncEncoder(SETTINGS.sync_overflow)
        hb_id = 0x700 + c.CONTROLLER_NODE_ID

        def cycle(heartbeat: bool, torque_nm: float) -> None:
            for link in links:
                link.begin_cycle()
            bus.send(
                can.Message(arbitration_id=c.COB_ID_SYNC, data=sync.next(), is_extended_id=False)
            )
            end = time.monotonic() + 0.01
            while (left := end - time.monotonic()) > 0:
                m = bus.recv(left)
                if m is not None:
                    for link in links:
                        if link.on_frame(m.arbitration_id, m.data, time.monotonic_ns()):
                            break
            for link in links:
                bus.send(
                    can.Message(
                        arbitration_id=link.ids.rpdo1,
                        data=link.command(True, torque_nm),
                        is_extended_id=False,
                    )
                )
            if heartbeat:
                bus.send(
                    can.Message(
                        arbitration_id=hb_id, data=c.HEARTBEAT_OPERATIONAL, is_extended_id=False
                    )
                )

        for _ in range(300):  # enable: a few cycles; generous for a slow VM
            cycle(True, 1.0)
            if all(link.enabled for link in links) and all(
                link.torque_actual_permille for link in links
            ):
                break
        assert all(link.enabled for link in links), [hex(link.statusword) for link in links]
        assert all(link.fault_reason(armed=True) is None for link in links)
        assert links[0].torque_actual_permille == round(1.0 / SCALING.ball_torque_nm(1))
        assert links[0].theta_rad == pytest.approx(0.5, abs=1e-3)
        for _ in range(3000):  # the controller's heartbeat stops; SYNC and PDOs go on
            # (bounds generous for the emulated VM: each loop ends as soon as it holds)
            cycle(False, 1.0)
            if all(link.emcy_code is not None for link in links):
                break
        for link in links:
            assert link.emcy_code == c.EMCY_HEARTBEAT_ERROR
            assert "EMCY 0x8130" in (link.fault_reason(armed=True) or "")
        for _ in range(1000):
            cycle(False, 1.0)
            if all(c.check_status(link.statusword) is c.StatusFault.DRIVE_FAULT for link in links):
                break
        assert [c.check_status(link.statusword) for link in links] == [
            c.StatusFault.DRIVE_FAULT
        ] * 2
    finally:
        for k in kids:
            k.stop()


def test_rejected_sdo_write_from_a_drive_process(bus: can.BusABC, tmp_path: Path) -> None:
    kids = _children(tmp_path, "0x6060:0x06090030")
    try:
        with sdo_network(bus) as net, pytest.raises(DriveSetupError) as exc:
            configure_drive(
                net, NODES[0], dataclasses.replace(SETTINGS), axis_name="x", sdo_timeout_s=2.0
            )
        assert "0x6060:00" in str(exc.value) and "0x06090030" in str(exc.value)
        assert exc.value.exit_code == 3
    finally:
        for k in kids:
            k.stop()
