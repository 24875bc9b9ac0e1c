"""``ballbot-rt sim``: the plant simulator as its own process, on any configured bus.

    ballbot-rt sim [--hw FILE] [--interface socketcan|virtual] [--channel CH] [--lockstep]
                   [--plant planar|mujoco]
                   [--fault KIND@T[:ARGS]]… [--seed N] [--duration S]

It plays the IMU and both drive nodes (ballbot_rt.sim.nodes) until SIGINT/SIGTERM (or
``--duration`` seconds of wall time), then exits 0. Bad input / a bus that cannot be
opened: one line, exit 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from .common import (
    EXIT_OK,
    add_plant_option,
    bounded_float,
    load_robot_config,
    parse_seed,
    with_plant,
)

if TYPE_CHECKING:  # the command's own imports load when it runs (--help stays light)
    from ..config import HwConfig

SIM_EPILOG = """\
faults (--fault KIND@T[:ARG=VALUE,…], repeatable; T = seconds after the first SYNC,
0 ≤ T ≤ 86400; every kind but drive_fault also takes duration=S, 0 < S ≤ 86400):
  drop         rate=P node=all|imu|drive_x|drive_y msg=NAME   frames not sent (prob. P)
  latency      cycles=N (1..1000) | ms=X (≤ 1000) node=…        cyclic answers sent late
  corrupt      rate=P node=… msg=NAME                           CRC byte flipped
  stale        node=imu lag=N                                   last frame repeated (lag=0)
                                                                or counter N SYNCs old
  freeze       node=imu                                         values held, E2E valid
  silent       node=imu|…|all                                   node sends nothing
  drive_fault  node=drive_x|drive_y bit=overcurrent|overtemp|encoder|undervoltage
  nan          node=imu signal=NAME value=max|min|NUMBER        raw limit / value, CRC valid
  spoof        sender=ID msg=both|drive_cmd current=A (|A| ≤ 1000) enable=0|1
  flood        id=0x000 count=8 (≤ 1000) dlc=8                  high-priority junk per cycle
  push         torque=30 (|τ| ≤ 10000 N·m) axis=x|y duration=0.1 (≤ 10 s)
                                                                torque impulse on the body

examples:
  ballbot-rt sim --interface socketcan --channel vcan0            # HIL peer of `run`
  ballbot-rt sim --channel vcan0 --lockstep --fault drop@2:rate=0.01 --fault push@5:torque=40
"""


MAX_SIM_DURATION_S = 7 * 24 * 3600.0  # a week of wall time (threading.Timer's range)
_duration_s = bounded_float(0.0, MAX_SIM_DURATION_S, lo_open=True)


def add_parser(sub: Any) -> None:
    """Add the ``sim`` subcommand to ``sub``."""
    p = sub.add_parser(
        "sim",
        help="CAN plant simulator: the IMU and drive nodes of the ballbot",
        description="Simulate the ballbot's IMU and both drive nodes on a CAN bus: answer "
        "each SYNC with the sensor frames, take the drive commands (CRC, sender and counter "
        "checked), heartbeats, drive watchdog, e-stop, fault injection. Real time by "
        "default; --lockstep advances one control period per SYNC.",
        epilog=SIM_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--hw", metavar="FILE", help="hardware YAML (default hw_config/ballbot.yaml)")
    p.add_argument(
        "--interface",
        choices=("socketcan", "virtual"),
        help="override can.interface (virtual only reaches buses in this process)",
    )
    p.add_argument("--channel", metavar="CH", help="override can.channel (e.g. vcan0)")
    add_plant_option(p)
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="advance exactly one control period per SYNC (deterministic)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@T[:ARGS]",
        help="inject a fault (repeatable), in addition to sim.faults of the YAML",
    )
    p.add_argument(
        "--seed", type=parse_seed, metavar="N", help="random seed, 0 ≤ N < 2**32 (default sim.seed)"
    )
    p.add_argument(
        "--duration",
        type=_duration_s,
        metavar="S",
        help=f"exit after S seconds of wall time, 0 < S ≤ {MAX_SIM_DURATION_S:g} "
        "(default: until SIGINT/SIGTERM)",
    )
    p.set_defaults(func=cmd_sim)


@contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` (clean exit 0) instead of raising in the middle of I/O."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda _signum, _frame: stop.set())
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _plant_text(cfg: HwConfig, robot: Any) -> str:
    """Which plant backend (sim.plant) and how it integrates."""
    sim = cfg.sim
    if sim.plant == "mujoco":
        ff = sim.floor_friction
        return (
            f"mujoco 3-D (ball on a free joint, body on a ball joint; RK4 "
            f"{robot.plant.substep_s * 1e3:g} ms; floor friction {ff[0]:g}/{ff[1]:g} m/{ff[2]:g} m)"
        )
    return f"planar, both planes of Eq. 1 (RK4 {robot.plant.substep_s * 1e3:g} ms)"


def describe(robot: Any, cfg: HwConfig, bus_text: str) -> str:
    """The banner: what is simulated, on which bus, in which mode, with which faults."""
    from ..sim.faults import format_fault

    sim, m = cfg.sim, robot.plant.spec.model
    nodes = cfg.can.nodes
    h_ms = robot.plant.substep_s * 1e3
    mode = "lockstep (one control period per SYNC)" if robot.lockstep else "real time"
    friction = (
        f"{'stick–slip' if sim.plant == 'planar' else 'constraint (MuJoCo frictionloss)'} "
        f"Coulomb D_c {m.d_coulomb_nm:g} N·m + viscous D_v {m.d_viscous_nms:g} N·m·s"
        if sim.friction
        else "off"
    )
    scales = f"mass ×{sim.mass_scale:g}, inertia ×{sim.inertia_scale:g}"
    scales += f", friction ×{sim.friction_scale:g}"
    lines = [
        f"ballbot-rt sim: IMU (node {nodes['imu']}), drive_x (node {nodes['drive_x']}), "
        f"drive_y (node {nodes['drive_y']}) on {bus_text}",
        f"  mode {mode}; control {cfg.control.rate_hz:g} Hz, sub-step {h_ms:g} ms; "
        "time starts with the first SYNC",
        f"  plant: {_plant_text(cfg, robot)} ({scales}); friction {friction}; "
        f"falls past {sim.fall_tilt_deg:g}°; initial tilt "
        f"({sim.initial_tilt_deg[0]:g}°, {sim.initial_tilt_deg[1]:g}°)",
        f"  drives: {cfg.limits.torque_per_amp_nm:g} N·m/A, ±{cfg.limits.max_current_a:g} A, "
        f"lag {cfg.drive.current_lag_s * 1e3:g} ms, {cfg.drive.encoder_counts_per_rev} counts/rev, "
        f"watchdog {cfg.drive.watchdog_s * 1e3:g} ms",
        f"  IMU: noise {sim.imu_noise_deg:g}° / {sim.imu_rate_noise_dps:g}°/s, bias "
        f"{sim.imu_bias_deg:g}°, latency {sim.imu_latency_cycles} cycles; seed {robot.seed}; "
        f"heartbeats every {cfg.can.heartbeat_period_s:g} s",
        "  faults: " + ("; ".join(format_fault(f) for f in robot.faults) or "none"),
    ]
    if robot.odrive is not None:
        o = cfg.drives.odrive
        boards = ", ".join(f"{b.name} = ODrive node {b.node_id}" for b in robot.odrive.boards)
        lines.insert(
            4,
            f"  drive profile odrive (CANSimple {o.firmware}): {boards}; heartbeat "
            f"{o.heartbeat_period_s * 1e3:g} ms, watchdog {o.watchdog_timeout_s * 1e3:g} ms",
        )
    if robot.cia402 is not None:
        c = cfg.drives.cia402
        drives = ", ".join(
            f"{n} = CiA 402 node 0x{d.node_id:02X}"
            for n, d in zip(robot.cia402.names, robot.cia402.drives, strict=True)
        )
        lines.insert(
            4,
            f"  drive profile cia402 (CANopen, cyclic synchronous torque): {drives}; "
            f"configured by the controller over SDO (heartbeat {c.heartbeat_producer_ms} ms, "
            f"consumer {c.heartbeat_consumer_ms} ms)",
        )
    return "\n".join(lines)


def cmd_sim(args: argparse.Namespace) -> int:
    """``ballbot-rt sim``: simulate the nodes until a signal or ``--duration``; exit code."""
    stop = threading.Event()
    # Handlers first: a signal at any point from here on is a clean stop (exit 0).
    with _stop_on_signals(stop):
        return _simulate(args, stop)


def _simulate(args: argparse.Namespace, stop: threading.Event) -> int:
    from ..protocol.bus import id_filters, open_bus
    from ..protocol.codec import Codec
    from ..sim.faults import check_fault_targets, faults_from_config, parse_fault
    from ..sim.nodes import SimulatedRobot

    cfg = with_plant(load_robot_config(args.hw), args.plant)
    faults = [parse_fault(text, cfg) for text in args.fault]
    codec = Codec.from_config(cfg)
    check_fault_targets((*faults_from_config(cfg), *faults), codec)  # all before the bus
    wanted = codec.schedule.simulator_rx_ids(codec)
    if cfg.drives.profile == "odrive":  # the boards hear every frame addressed to them
        from ..protocol.profiles import odrive

        wanted = sorted(set(wanted) | set(odrive.board_rx_ids(cfg)))
    elif cfg.drives.profile == "cia402":  # NMT, SYNC, RPDOs, SDO requests, our heartbeat
        from ..protocol.profiles import cia402

        wanted = sorted(set(wanted) | set(cia402.board_rx_ids(cfg)))
    bus = open_bus(
        cfg.can, interface=args.interface, channel=args.channel, can_filters=id_filters(wanted)
    )
    try:
        robot = SimulatedRobot(
            bus, cfg, lockstep=args.lockstep, faults=faults, seed=args.seed, codec=codec
        )
        iface = args.interface or cfg.can.interface
        chan = args.channel or cfg.can.channel
        print(describe(robot, cfg, f"{iface} {chan}"), flush=True)
        print("  running — Ctrl-C (SIGINT) or SIGTERM stops it", flush=True)
        timer = None
        if args.duration is not None:
            timer = threading.Timer(args.duration, stop.set)
            timer.daemon = True
            timer.start()
        robot.run(stop)
        if timer is not None:
            timer.cancel()
    finally:
        bus.shutdown()
    st = robot.stats
    rejected = st["cmd_bad_crc"] + st["cmd_bad_sender"] + st["cmd_bad_counter"]
    if robot.odrive is not None:  # ODrive boards: Set_Input_Torque frames taken
        st = {**st, "cmd_ok": robot.odrive.stats["torque"]}
    if robot.cia402 is not None:  # CiA 402 drives: RPDOs taken
        st = {**st, "cmd_ok": sum(d.stats["rpdo"] for d in robot.cia402.drives)}
    print(
        f"stopped: {robot.sync_count} SYNCs, simulated {robot.t_s:.3f} s, {st['sent']} frames "
        f"sent, {st['cmd_ok']} commands applied, {rejected} rejected"
        + (", the robot fell" if robot.fallen else "")
        + (", e-stopped" if robot.estopped else ""),
        flush=True,
    )
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover - use `ballbot-rt sim`
    from .rt import main

    sys.exit(main(["sim", *sys.argv[1:]]))
