#!/usr/bin/env python3
"""Simulator benchmarks (timing lives here, never in tests); sections of tools/bench_can.py.

    .venv/bin/python tools/bench_can.py sim        # simulator µs per control period
    .venv/bin/python tools/bench_can.py bus        # python-can virtual bus µs per frame
    .venv/bin/python tools/bench_can.py lockstep   # lockstep cycles/s, minimal controller
    .venv/bin/python tools/bench_sim.py            # the four alone
    .venv/bin/python tools/bench_sim.py sim run --plant mujoco   # the MuJoCo plant; the
                                                   # lockstep 1m_diag's real-time factor

Every figure is the best of several short runs (other processes on a shared machine only
ever add time).
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can

from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.protocol.codec import Codec
from ballbot_rt.protocol.schedule import COMMAND_ENABLE_SIGNAL, cycle_counter
from ballbot_rt.sim.backend import make_plant
from ballbot_rt.sim.nodes import SimulatedRobot
from ballbot_rt.sim.plant import ImuSample

K_TEST = (21.2, 1316.0, 26.7, 567.0)  # the closed-loop test's state feedback [N·m/rad…]
_channels = iter(range(1_000_000))


def _best_us_per(fn: Callable[[int], None], n: int, repeat: int) -> float:
    """Best µs per iteration of ``fn(n)`` (which does n iterations) over ``repeat`` runs."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def _repeat(args: argparse.Namespace) -> int:
    return max(5, min(30, args.repeat // 10))


def _bus(channel: str, backend: str = "open_bus") -> can.BusABC:
    """A ``virtual`` bus handle: the project's factory (open_bus → protocol.inproc) or
    python-can's own VirtualBus, to compare."""
    if backend == "python-can":
        return can.Bus(interface="virtual", channel=channel, ignore_config=True)
    from ballbot_rt.protocol.bus import open_bus

    return open_bus(_CFG[0].can, interface="virtual", channel=channel)


_CFG: list[HwConfig] = []
BACKENDS = ("python-can", "open_bus")


# --- physics -------------------------------------------------------------------------------


def bench_sim(args: argparse.Namespace) -> None:
    cfg: HwConfig = args.cfg
    kt = cfg.limits.torque_per_amp_nm
    mujoco = cfg.sim.plant == "mujoco"
    n_sub = cfg.sim.mujoco_substeps if mujoco else cfg.sim.substeps
    what = "MuJoCo 3-D plant" if mujoco else "both planes"
    print(f"\n## simulator: µs per control period ({n_sub} RK4 sub-steps, {what})\n")

    def closed_loop_plant(tilt_deg: float, friction: bool) -> Any:
        import dataclasses

        sim = dataclasses.replace(cfg.sim, friction=friction, initial_tilt_deg=[tilt_deg] * 2)
        return make_plant(dataclasses.replace(cfg, sim=sim))

    def physics_backend(pl: Any) -> Callable[[int], None]:
        """State feedback through the node layer's interface (PlantBackend)."""
        imu = ImuSample()

        def run(n: int) -> None:
            for _ in range(n):
                pl.imu_truth(imu)
                for axis, phi, dphi in (
                    (0, imu.pitch_rad, imu.pitch_rate_radps),
                    (1, imu.roll_rad, imu.roll_rate_radps),
                ):
                    tau = K_TEST[0] * pl.encoder_angle_rad(axis) + K_TEST[1] * phi
                    tau += K_TEST[2] * pl.encoder_rate_radps(axis) + K_TEST[3] * dphi
                    pl.set_current(axis, tau / kt)
                pl.advance(n_sub)

        return run

    def physics(pl: Any) -> Callable[[int], None]:
        if mujoco:
            return physics_backend(pl)

        def run(n: int) -> None:
            planes = pl.planes
            for _ in range(n):
                for axis in (0, 1):
                    p = planes[axis]
                    tau = K_TEST[0] * p.theta + K_TEST[1] * p.phi
                    tau += K_TEST[2] * p.dtheta + K_TEST[3] * p.dphi
                    pl.set_current(axis, tau / kt)
                pl.advance(n_sub)

        return run

    rows = []
    for label, friction in (("friction off (slip only)", False), ("stick–slip friction", True)):
        pl = closed_loop_plant(1.0, friction)
        physics(pl)(500)  # settle into the regime being measured
        us = _best_us_per(physics(pl), 500, _repeat(args))
        rows.append((f"physics, closed loop, {label}", us))

    # with the CAN nodes: the robot's share of a lockstep cycle (SYNC in, 4 answers out,
    # the group command in), on a bus whose send/recv cost nothing, then on python-can virtual
    codec = Codec.from_config(cfg)
    nodes = cfg.can.nodes
    sched = codec.schedule
    sync, cmd = codec[sched.sync], tuple(codec[n] for n in sched.commands)

    class NullBus:
        """Hands the robot prepared frames, swallows its answers."""

        def __init__(self) -> None:
            self.queue: list[can.Message] = []

        def recv(self, timeout: float | None = None) -> can.Message | None:
            return self.queue.pop() if self.queue else None

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            pass

    def nodes_cycle(robot: SimulatedRobot, bus: NullBus) -> Callable[[int], None]:
        frames = [
            [sync.message(sync.encode(k, nodes["controller"]))]
            + [
                c.message(
                    c.encode(
                        k,
                        nodes["controller"],
                        *(1 if n == COMMAND_ENABLE_SIGNAL else 0.5 for n in c.signal_names),
                    )
                )
                for c in cmd
            ]
            for k in range(16)
        ]

        def run(n: int) -> None:
            q = bus.queue
            poll = robot.poll
            for i in range(n):
                s, *commands = frames[cycle_counter(robot.sync_count + i)]
                q.append(s)
                poll()
                q.extend(commands)
                poll()

        return run

    bus = NullBus()
    robot = SimulatedRobot(bus, cfg, lockstep=True, codec=codec)  # type: ignore[arg-type]
    nodes_cycle(robot, bus)(200)
    us_nodes = _best_us_per(nodes_cycle(robot, bus), 500, _repeat(args))
    rows.append(("robot: physics + IMU/drive nodes (encode, decode, checks), no bus", us_nodes))
    width = max(len(r[0]) for r in rows)
    for label, us in rows:
        print(f"{label:{width}s} {us:8.1f} µs")
    period_us = 1e6 / cfg.control.rate_hz
    print(
        f"\nperiod {period_us:.0f} µs at {cfg.control.rate_hz:g} Hz: the simulator alone runs"
        f" {period_us / us_nodes:.0f}× real time"
    )


# --- python-can virtual bus ----------------------------------------------------------------


def bench_bus(args: argparse.Namespace) -> None:
    _CFG[:] = [args.cfg]
    print("\n## python-can virtual bus: µs per frame (send + the receiver's recv)\n")
    rows = []
    for backend in BACKENDS:
        for n_rx in (1, 2):
            for kind in ("bytes", "bytearray"):
                ch = f"bench-bus-{next(_channels)}"
                tx = _bus(ch, backend)
                rxs = [_bus(ch, backend) for _ in range(n_rx)]
                msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(8))
                if kind == "bytes":
                    msg.data = bytes(
                        8
                    )  # python-can's deepcopy of bytes is free, of a bytearray not

                def run(n: int, tx=tx, rxs=rxs, msg=msg) -> None:
                    for _ in range(n):
                        tx.send(msg)
                        for r in rxs:
                            r.recv(0.0)

                us = _best_us_per(run, 2000, _repeat(args))
                rows.append((f"{backend:10s} {n_rx} receiver(s), data as {kind}", us))
                for b in (tx, *rxs):
                    b.shutdown()
    ch = f"bench-bus-{next(_channels)}"
    a, b = _bus(ch), _bus(ch)
    us_empty = _best_us_per(lambda n: [b.recv(0.0) for _ in range(n)], 2000, _repeat(args))
    rows.append(("open_bus   recv(0) on an empty queue", us_empty))
    a.shutdown()
    b.shutdown()
    width = max(len(r[0]) for r in rows)
    for label, us in rows:
        print(f"{label:{width}s} {us:8.2f} µs")
    print(
        "\npython-can's VirtualBus.send deep-copies the Message for every other handle on the"
        "\nchannel (a third handle, e.g. a can.log writer, doubles it); open_bus returns"
        "\nprotocol.inproc.InProcessBus (constructor copy, SimpleQueue)."
    )


# --- lockstep over the virtual bus ---------------------------------------------------------


def bench_lockstep(args: argparse.Namespace) -> None:
    cfg: HwConfig = args.cfg
    _CFG[:] = [cfg]
    codec = Codec.from_config(cfg)
    nodes = cfg.can.nodes
    kt = cfg.limits.torque_per_amp_nm
    cpr = cfg.drive.encoder_counts_per_rev
    sched = codec.schedule
    sync, cmd = (codec[n] for n in (sched.sync, *sched.commands))  # cmd: the group command
    angles, rates, status_x, status_y = (codec[n] for n in sched.answers)
    status = {status_x.frame_id: 0, status_y.frame_id: 1}
    status_dec = {status_x.frame_id: status_x.decode, status_y.frame_id: status_y.decode}
    ang_id, rate_id = angles.frame_id, rates.frame_id
    deg = math.pi / 180.0
    ctl_id = nodes["controller"]
    print(
        "\n## lockstep over the virtual bus: minimal controller (SYNC → robot.poll → decode 4"
        "\n   frames → state feedback → the group command → robot.poll), cycles per second\n"
    )
    rows = []
    cases = [
        (f"{backend}: controller + robot" + (" + listener" if extra else ""), backend, extra)
        for backend in BACKENDS
        for extra in (False, True)
    ]
    for label, backend, extra_listener in cases:
        ch = f"bench-lockstep-{next(_channels)}"
        cbus, rbus = _bus(ch, backend), _bus(ch, backend)
        listener = _bus(ch, backend) if extra_listener else None
        robot = SimulatedRobot(rbus, cfg, lockstep=True, codec=codec)
        msgs = {
            "sync": can.Message(arbitration_id=sync.frame_id, is_extended_id=False, data=bytes(2)),
            "cmd": can.Message(
                arbitration_id=cmd.frame_id, is_extended_id=False, data=bytes(cmd.dlc)
            ),
        }
        state = {"k": 0}

        def run(n: int, cbus=cbus, robot=robot, listener=listener, msgs=msgs, state=state) -> None:
            recv, send, poll = cbus.recv, cbus.send, robot.poll
            ms, mc = msgs["sync"], msgs["cmd"]
            for _ in range(n):
                k = state["k"]
                state["k"] = k + 1
                ms.data = sync.encode(k, ctl_id)
                send(ms)
                poll()
                phi = [0.0, 0.0]
                dphi = [0.0, 0.0]
                th = [0.0, 0.0]
                dth = [0.0, 0.0]
                while (m := recv(0.0)) is not None:
                    fid = m.arbitration_id
                    if fid == ang_id:
                        _, _, _, p, r, *_ = angles.decode(m.data)
                        phi[0], phi[1] = p * deg, r * deg
                    elif fid == rate_id:
                        _, _, _, p, r, *_ = rates.decode(m.data)
                        dphi[0], dphi[1] = p * deg, r * deg
                    elif fid in status:
                        v = status_dec[fid](m.data)
                        a = status[fid]
                        th[a] = v[3] * 2.0 * math.pi / cpr
                        dth[a] = v[4]
                amps = [0.0, 0.0]
                for axis in (0, 1):
                    tau = K_TEST[0] * th[axis] + K_TEST[1] * phi[axis]
                    tau += K_TEST[2] * dth[axis] + K_TEST[3] * dphi[axis]
                    amps[axis] = tau / kt
                mc.data = cmd.encode(k, ctl_id, amps[0], amps[1], 1)
                send(mc)
                poll()
                if listener is not None:
                    while listener.recv(0.0) is not None:
                        pass

        run(500)
        us = _best_us_per(run, 500, _repeat(args))
        assert not robot.fallen
        rows.append((label, us))
        for b in (cbus, rbus, *([listener] if listener else [])):
            b.shutdown()
    period_us = 1e6 / cfg.control.rate_hz
    for label, us in rows:
        print(
            f"{label:42s} {us:7.1f} µs/cycle  {1e6 / us:8.0f} cycles/s"
            f"  {period_us / us:5.1f}× real time at {cfg.control.rate_hz:g} Hz"
        )
    print(
        "\n(6 frames per cycle plus 3 heartbeats every 50 cycles; the listener is a third"
        "\nhandle that drains the channel like the runtime's can.log writer;"
        "\ntarget ≥ 20× real time = ≤ 100 µs per cycle)"
    )


# --- the real lockstep run ------------------------------------------------------------------


def bench_run(args: argparse.Namespace) -> None:
    """`ballbot-rt run --plan plans/1m_diag.npz --sim --lockstep` in-process: its
    summary.json real_time_factor (controller + simulator + can.log writer), best of 3."""
    import tempfile

    from ballbot_rt.app.session import SessionOptions, run_session
    from ballbot_rt.planner.planfile import load_plan
    from ballbot_rt.runtime.loop import RunSpec

    cfg: HwConfig = args.cfg
    plan = load_plan(
        Path(__file__).resolve().parent.parent / "plans" / "1m_diag.npz",
        rate_hz=cfg.control.rate_hz,
        limits=cfg.limits,
    )
    print(f"\n## lockstep 1m_diag, plant {cfg.sim.plant}: real-time factor (best of 3)\n")
    best = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(3):
            opts = SessionOptions(
                cfg=cfg,
                spec=RunSpec(plan=plan, lockstep=True),
                mode="run",
                sim=True,
                log_dir=Path(tmp),
                run_name=f"bench{i}",
                install_signal_handlers=False,
            )
            res = run_session(opts)
            rtf = res.summary["real_time_factor"] or 0.0
            print(f"run {i}: {rtf:.1f}× real time ({res.summary['cycles']} cycles)")
            best = max(best, rtf)
    print(f"best {best:.1f}× real time ({1e6 / cfg.control.rate_hz / best:.0f} µs per cycle)")


SIM_SECTIONS: dict[str, Callable[[argparse.Namespace], None]] = {
    "sim": bench_sim,
    "bus": bench_bus,
    "lockstep": bench_lockstep,
    "run": bench_run,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "sections", nargs="*", help=f"any of: {', '.join(SIM_SECTIONS)} (default all)"
    )
    parser.add_argument("--config", default=None, help="hw_config YAML (default: ballbot.yaml)")
    parser.add_argument("--repeat", type=int, default=200, help="timing runs (÷10, 5..30)")
    parser.add_argument(
        "--plant", choices=("planar", "mujoco"), help="simulator plant (default sim.plant)"
    )
    args = parser.parse_args(argv)
    unknown = [s for s in args.sections if s not in SIM_SECTIONS]
    if unknown:
        parser.error(f"unknown section {unknown[0]!r} (choose from {', '.join(SIM_SECTIONS)})")
    args.cfg = load_config(args.config)
    if args.plant is not None:
        import dataclasses

        sim = dataclasses.replace(args.cfg.sim, plant=args.plant)
        args.cfg = dataclasses.replace(args.cfg, sim=sim)
    _CFG[:] = [args.cfg]
    print(f"python {platform.python_version()} on {platform.machine()}, {platform.platform()}")
    for name in args.sections or list(SIM_SECTIONS):
        SIM_SECTIONS[name](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
