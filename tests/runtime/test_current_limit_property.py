"""Property: whatever the sensors report, no current command on the wire exceeds the limit.

A scripted node (not the simulator: the inputs are arbitrary, physically meaningless
rows drawn by hypothesis) answers every SYNC with E2E-valid frames carrying the row's
values — anywhere in the wire ranges, jumping from cycle to cycle. The safety monitor's
thresholds are opened up so the control law really acts on those values instead of the
run faulting at once. Every DRIVE_*_CMD frame the controller sends is decoded with
cantools (independent of the codec) and checked against ±current_headroom·max_current_a;
with Enable = 0 the current must be 0.
"""

from __future__ import annotations

import cantools
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.bus import open_bus
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.runtime.link import ControllerLink
from ballbot_rt.runtime.loop import ControlLoop, RunSpec
from ballbot_rt.runtime.telemetry import Telemetry

from .conftest import tweak

row = st.tuples(
    st.floats(-32.767, 32.767),  # pitch [deg]
    st.floats(-32.767, 32.767),  # roll [deg]
    st.floats(-327.67, 327.67),  # pitch rate [deg/s]
    st.floats(-327.67, 327.67),  # roll rate [deg/s]
    st.integers(-(2**23), 2**23 - 1),  # x encoder counts
    st.integers(-(2**23), 2**23 - 1),  # y encoder counts
    st.floats(-32.767, 32.767),  # x ball rate [rad/s]
    st.floats(-32.767, 32.767),  # y ball rate [rad/s]
)


class ScriptedRobot:
    """Answers SYNC with the next row (after a few upright rows so the run arms)."""

    def __init__(self, bus, codec: Codec, cfg: HwConfig, rows, db) -> None:
        self.bus, self.codec, self.cfg, self.db = bus, codec, cfg, db
        self.rows = [(0.0,) * 4 + (0, 0, 0.0, 0.0)] * 8 + list(rows)
        self.i = 0
        self.commands: list[tuple[float, int]] = []
        self.loop: ControlLoop | None = None

    def poll(self) -> None:
        c, n = self.codec, self.cfg.can.nodes
        while (msg := self.bus.recv(0.0)) is not None:
            m = self.db.get_message_by_frame_id(msg.arbitration_id)
            if m.name == "DRIVE_CMD":  # the group command: each drive's field
                d = m.decode(msg.data)
                self.commands.append((d["CurrentX"], d["Enable"]))
                self.commands.append((d["CurrentY"], d["Enable"]))
            elif m.name == "SYNC":
                k = m.decode(msg.data)["Counter"]
                if self.i >= len(self.rows):
                    self.loop.request_stop("end of script")
                p, r, pr, rr, cx, cy, vx, vy = self.rows[min(self.i, len(self.rows) - 1)]
                self.i += 1
                for name, node, vals in (
                    ("IMU_ANGLES", "imu", (p, r, 0.0, 1)),
                    ("IMU_RATES", "imu", (pr, rr, 0.0)),
                    ("DRIVE_X_STATUS", "drive_x", (cx, vx, 1, 0, 0, 0, 0, 0, 0)),
                    ("DRIVE_Y_STATUS", "drive_y", (cy, vy, 1, 0, 0, 0, 0, 0, 0)),
                ):
                    mc = c[name]
                    self.bus.send(mc.message(mc.encode(k, n[node], *vals)))
                for node in ("imu", "drive_x", "drive_y"):
                    mc = c[f"HEARTBEAT_{node.upper()}"]
                    self.bus.send(mc.message(mc.encode(k, n[node], 2)))


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(rows=st.lists(row, min_size=1, max_size=60))
def test_no_current_command_exceeds_the_limit(hw: HwConfig, virtual_channel: str, rows) -> None:
    cfg = tweak(
        hw,
        safety={
            "tilt_limit_deg": 45.0,
            "tilt_rate_limit_dps": 1e6,
            "sensor_max_angle_deg": 1e6,
            "sensor_max_rate_dps": 1e6,
            "sensor_max_ball_speed_radps": 1e6,
            "max_tracking_error_m": 1e6,
            "arm_hold_s": 0.0,
        },
    )
    codec = Codec.from_config(cfg)
    db = cantools.database.load_file(str(cfg.dbc_path))
    channel = f"{virtual_channel}-{id(rows)}"
    bus = open_bus(cfg.can, interface="virtual", channel=channel)
    robot_bus = open_bus(cfg.can, interface="virtual", channel=channel)
    try:
        robot = ScriptedRobot(robot_bus, codec, cfg, rows, db)
        spec = RunSpec(plan=None, balance_duration_s=10.0, lockstep=True)
        loop = ControlLoop(
            cfg, ControllerLink(bus, codec, cfg), spec, Telemetry(spec.capacity(cfg)),
            poll=robot.poll,
        )  # fmt: skip
        robot.loop = loop
        loop.run()
    finally:
        bus.shutdown()
        robot_bus.shutdown()
    limit = cfg.control.current_headroom * cfg.limits.max_current_a
    assert robot.commands, "the controller sent no commands"
    for current, enable in robot.commands:
        assert abs(current) <= limit + 1e-9
        if not enable:
            assert current == 0.0
    cur = loop.telemetry.arrays()["current_cmd"]
    assert abs(cur).max() <= limit
    # the law was really exercised: it balanced (enabled) on the scripted rows
    assert any(e for _, e in robot.commands)
