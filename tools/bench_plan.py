#!/usr/bin/env python3
"""Benchmark: plan the 1 m static move with both methods in one process.

Prints the wall time of each method, their ratio and the terminal residuals (recomputed
from the written plan's arrays). Target: exact ≥ 50× faster than nelder-mead with
residuals ≤ 1e-9 m. Usage: ``.venv/bin/python tools/bench_plan.py [--to X,Y] [--repeat N]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ballbot_rt.config import load_config
from ballbot_rt.planner.optimize import plan_static


def residuals(plan, goal: np.ndarray) -> tuple[float, float]:
    r = plan.meta["model"]["r_ball_m"]
    pos = r * (plan.theta[-1] + plan.phi[-1]) - goal
    vel = r * (plan.dtheta[-1] + plan.dphi[-1])
    return float(np.abs(pos).max()), float(np.abs(vel).max())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--to", default="1,0", help="goal X,Y [m] (default 1,0: the paper's 1 m)")
    ap.add_argument("--repeat", type=int, default=5, help="best of N runs for exact")
    args = ap.parse_args()
    goal = np.array([float(v) for v in args.to.split(",")])
    cfg = load_config()
    plan_static(cfg, (0.0, 0.0), tuple(goal))  # warm-up (imports, caches)
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        exact = plan_static(cfg, (0.0, 0.0), tuple(goal), method="exact")
        times.append(time.perf_counter() - t0)
    t_exact = min(times)
    t0 = time.perf_counter()
    nm = plan_static(cfg, (0.0, 0.0), tuple(goal), method="nelder-mead")
    t_nm = time.perf_counter() - t0
    for name, plan, t in (("exact", exact, t_exact), ("nelder-mead", nm, t_nm)):
        rp, rv = residuals(plan, goal)
        info = plan.meta["planner"]
        print(
            f"{name:12s} {t * 1e3:9.1f} ms  t_f {plan.t_f_s:7.3f} s  residual {rp:.2e} m "
            f"{rv:.2e} m/s  evaluations {info['evaluations']}"
        )
    ratio = t_nm / t_exact
    rp, _ = residuals(exact, goal)
    ok = ratio >= 50.0 and rp <= 1e-9
    print(f"ratio nelder-mead / exact: {ratio:.0f}x  (target >= 50x, residual <= 1e-9 m): "
          f"{'OK' if ok else 'MISSED'}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
