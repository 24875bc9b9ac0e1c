"""CiA 402 over kernel SocketCAN: simulated drives as separate processes (``pytest -m vcan``).

The test is the controller: it configures both drives over SDO with the canopen library,
NMT-starts them, enables them with the cyclic PDOs of protocol/cia402_link.py, then
stops its heartbeat and sees each drive's EMCY 0x8130 and FAULT. A second test shows a
rejected SDO write as the start-up error. Needs an up vcan interface; skipped otherwise.
Bounded waits on conditions (readiness line, this cycle's TPDOs), generous bounds, no
wall-clock asserts (tools/vcan-vm is slow).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from ballbot_rt.errors import DriveSetupError
from ballbot_rt.protocol import cia402 as c
from ballbot_rt.protocol.cia402_link import Cia402DriveLink
from ballbot_rt.protocol.cia402_setup import configure_drive, sdo_network, start_drives

from ..vcan_support import VCAN, VCAN_MARKS

pytestmark = VCAN_MARKS
REPO = Path(__file__).resolve().parents[2]
CHILD = Path(__file__).with_name("cia402_drive_child.py")
# The test is the controller, in Python, and under tools/vcan-vm one of its cycles (SYNC
# out, both drive processes' TPDOs in) takes tens to hundreds of ms: a 2 s consumer time
# keeps the drives from losing its heartbeat by accident (hw_config/cia402.yaml: 250 ms).
SETTINGS = c.Cia402Settings(
    rated_torque_mnm=800,
    max_torque_permille=1500,
    cycle_period_us=10_000,
    sync_overflow=16,
    heartbeat_consumer_ms=2000,
)
SCALING = c.DriveScaling(4096, 4.0, SETTINGS.rated_torque_mnm)
NODES = c.DEFAULT_DRIVE_NODE_IDS
#: Bounds of the waits below (each ends as soon as its condition holds; tools/vcan-vm is
#: 50–100x slower than the host, more under load). No wall-clock asserts.
READY_TIMEOUT_S = 300.0  # a drive process's imports and bus set-up
CYCLE_TIMEOUT_S = 5.0  # one cycle: this SYNC's TPDO1 and TPDO2 from both drives
PHASE_TIMEOUT_S = 120.0  # enabling; the EMCY after the heartbeat stops; FAULT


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

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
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


def _children(tmp_path: Path, *reject: str, nodes: tuple[int, ...] = NODES) -> list[Child]:
    kids = [Child(n, tmp_path, *reject) for n in nodes]  # all start (import) at once
    for k in kids:
        k.wait_ready()
    return kids


class _Controller:
    """The test's cyclic controller: SYNC, wait for this SYNC's TPDOs, RPDOs, heartbeat.

    Each cycle waits (bounded) for both drives' fresh TPDOs instead of a fixed period, so
    it runs at the speed the drive processes answer: no backlog builds up on a slow host
    and every statusword is seen. Like the real controller, it stops enabling once a
    drive has sent an EMCY and sends quick stop (docs/DESIGN.md §9.2) — enabling would
    fault-reset the drive out of FAULT.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.links = [
            Cia402DriveLink(n, SCALING, SETTINGS.max_torque_permille, "xy"[k])
            for k, n in enumerate(NODES)
        ]
        self.sync = c.SyncEncoder(SETTINGS.sync_overflow)
        self.heartbeat = True
        self.torque_nm = 1.0
        self.cycles = 0

    def _send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _take(self, m: can.Message | None) -> None:
        if m is not None:
            for link in self.links:
                if link.on_frame(m.arbitration_id, m.data, time.monotonic_ns()):
                    break

    def cycle(self) -> None:
        links = self.links
        for link in links:
            link.begin_cycle()
        self._send(c.COB_ID_SYNC, self.sync.next())
        end = time.monotonic() + CYCLE_TIMEOUT_S
        while not all(link.fresh for link in links) and (left := end - time.monotonic()) > 0:
            self._take(self.bus.recv(left))
        while (m := self.bus.recv(0.0)) is not None:  # EMCY, heartbeats already queued
            self._take(m)
        faulted = any(link.emcy_code is not None for link in links)
        for link in links:
            data = link.safe_command() if faulted else link.command(True, self.torque_nm)
            self._send(link.ids.rpdo1, data)
        if self.heartbeat:
            self._send(0x700 + c.CONTROLLER_NODE_ID, c.HEARTBEAT_OPERATIONAL)
        self.cycles += 1

    def until(self, what: str, condition: Callable[[], bool]) -> None:
        """Cycle until ``condition()`` holds (AssertionError after PHASE_TIMEOUT_S)."""
        end = time.monotonic() + PHASE_TIMEOUT_S
        while not condition():
            statuswords = [hex(link.statusword) for link in self.links]
            assert time.monotonic() < end, (
                f"{what}: not within {PHASE_TIMEOUT_S:g} s ({self.cycles} cycles, "
                f"statuswords {statuswords})"
            )
            self.cycle()


def test_drive_processes_configure_enable_and_react_to_heartbeat_loss(
    bus: can.BusABC, tmp_path: Path
) -> None:
    kids = _children(tmp_path)
    try:
        with sdo_network(bus) as net:
            for k, node in enumerate(NODES):
                configure_drive(net, node, SETTINGS, axis_name="xy"[k], sdo_timeout_s=2.0)
            start_drives(net, NODES)
        ctl = _Controller(bus)
        links = ctl.links
        ctl.until(
            "Operation enabled with torque",
            lambda: all(lk.enabled and lk.torque_actual_permille for lk in links),
        )
        assert all(link.fault_reason(armed=True) is None for link in links)
        assert links[0].torque_actual_permille == round(1.0 / SCALING.ball_torque_nm(1))
        assert links[0].theta_rad == pytest.approx(0.5, abs=1e-3)
        ctl.heartbeat = False  # the controller's heartbeat stops; SYNC and PDOs go on
        ctl.until("EMCY from both drives", lambda: all(lk.emcy_code is not None for lk in links))
        for link in links:
            assert link.emcy_code == c.EMCY_HEARTBEAT_ERROR
            assert "EMCY 0x8130" in (link.fault_reason(armed=True) or "")
        ctl.until(
            "FAULT in both statuswords",
            lambda: all(
                lk.fresh and c.check_status(lk.statusword) is c.StatusFault.DRIVE_FAULT
                for lk in links
            ),
        )
    finally:
        for k in kids:
            k.stop()


def test_rejected_sdo_write_from_a_drive_process(bus: can.BusABC, tmp_path: Path) -> None:
    kids = _children(tmp_path, "0x6060:0x06090030", nodes=NODES[:1])  # the one configured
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
