"""Child process of tests/sim/test_cia402_vcan.py: one simulated CiA 402 drive on SocketCAN.

``python tests/sim/cia402_drive_child.py CHANNEL NODE_ID [INDEX:ABORT_CODE …]`` — prints
``ready`` once the drive is on the bus (the test waits for it: the imports alone take
tens of seconds in the emulated VM), serves it until SIGTERM. Kernel filters pass only
what a drive receives (NMT, SYNC, its RPDO1 and SDO requests, the controller's
heartbeat), so a slow drive process never works through — or overflows its socket with —
the other drive's frames. The ball angle is a fixed 0.5 rad, the rate −1 rad/s; the
torque goes nowhere (the test reads torque actual).
"""

from __future__ import annotations

import signal
import sys
import threading

import can

from ballbot_rt.protocol.cia402 import COB_ID_SYNC, CONTROLLER_NODE_ID, Cia402Ids
from ballbot_rt.sim.cia402_drive import SimulatedCia402Drive


class FixedPort:
    """A plant that does not move."""

    def set_ball_torque_nm(self, axis: int, torque_nm: float) -> None:
        self.torque_nm = torque_nm

    def ball_angle_rad(self, axis: int) -> float:
        return 0.5

    def ball_rate_radps(self, axis: int) -> float:
        return -1.0


def main(argv: list[str]) -> int:
    channel, node = argv[0], int(argv[1], 0)
    ids = Cia402Ids.for_node(node)
    rx = (0x000, COB_ID_SYNC, ids.rpdo1, ids.sdo_rx, 0x700 + CONTROLLER_NODE_ID)
    bus = can.Bus(
        interface="socketcan",
        channel=channel,
        ignore_config=True,
        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in rx],
    )
    drive = SimulatedCia402Drive(bus, node, 0, FixedPort(), gear_ratio=4.0)
    for spec in argv[2:]:
        index, code = spec.split(":")
        drive.reject_write(int(index, 0), int(code, 0))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    try:
        drive.run(stop)
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
