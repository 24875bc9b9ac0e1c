#!/usr/bin/env python3
"""Controller CPU time per lockstep cycle, the simulator's share subtracted (and printed). Not a test.

    .venv/bin/python tools/bench_cycle.py [--repeat N] [--repo DIR]

Runs the lockstep 1m_diag in-process (controller + simulator on one thread) and measures
the loop thread's CPU time (``time.thread_time``) minus the time spent inside the
simulator's ``poll``: the controller's own cost per cycle (SYNC, receive and classify,
safety, state machine, control, encode, send, telemetry). CPU time, not wall time, so it
is comparable between runs on a loaded machine; ``--repo`` measures another checkout
(e.g. a ``git worktree`` of the previous commit) for a before/after comparison.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time
from pathlib import Path


def main() -> int:
    """Print min / all per-cycle controller CPU times [µs] over ``--repeat`` runs."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parent.parent)
    args = ap.parse_args()
    sys.path.insert(0, str(args.repo))
    from ballbot_rt.config import load_config
    from ballbot_rt.planner.planfile import load_plan
    from ballbot_rt.protocol.bus import open_bus
    from ballbot_rt.protocol.codec import Codec
    from ballbot_rt.runtime.link import ControllerLink
    from ballbot_rt.runtime.loop import ControlLoop, RunSpec
    from ballbot_rt.runtime.telemetry import Telemetry
    from ballbot_rt.sim.nodes import SimulatedRobot

    cfg = load_config()
    plan = load_plan(
        args.repo / "plans/1m_diag.npz", rate_hz=cfg.control.rate_hz, limits=cfg.limits
    )
    codec = Codec.from_config(cfg)
    per_cycle_us = []
    sim_us = []
    for rep in range(args.repeat):
        channel = f"bench-cycle-{rep}"
        # the lockstep transport of `run --sim --lockstep` (docs/DESIGN.md §5.8), where it exists
        kw = {"lockstep": True} if "lockstep" in inspect.signature(open_bus).parameters else {}
        bus = open_bus(
            cfg.can, interface="virtual", channel=channel, receive_own_messages=False, **kw
        )
        robot_bus = open_bus(cfg.can, interface="virtual", channel=channel, **kw)
        robot = SimulatedRobot(robot_bus, cfg, lockstep=True, codec=codec)
        spec = RunSpec(plan=plan, lockstep=True)
        sim_cpu_s = [0.0]

        def poll(robot: SimulatedRobot = robot, acc: list[float] = sim_cpu_s) -> None:
            t = time.thread_time()
            robot.poll()
            acc[0] += time.thread_time() - t

        link = ControllerLink(bus, codec, cfg, own_messages=False)
        loop = ControlLoop(cfg, link, spec, Telemetry(spec.capacity(cfg)), poll=poll)
        t0 = time.thread_time()
        res = loop.run()
        cpu_s = time.thread_time() - t0 - sim_cpu_s[0]
        per_cycle_us.append(cpu_s / res.cycles * 1e6)
        sim_us.append(sim_cpu_s[0] / res.cycles * 1e6)
        bus.shutdown()
        robot_bus.shutdown()
    print(
        f"{args.repo}: controller CPU per lockstep cycle (simulator excluded): "
        f"min {min(per_cycle_us):.1f} µs; runs {', '.join(f'{v:.1f}' for v in per_cycle_us)}\n"
        f"  the simulator's poll (plant, nodes, their frames): min {min(sim_us):.1f} µs"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
