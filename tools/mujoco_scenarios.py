#!/usr/bin/env python3
"""The issue-10 scenarios on the MuJoCo plant (lockstep, in-process). Not a test: a table.

    .venv/bin/python tools/mujoco_scenarios.py [--only NAME …] [--log-dir DIR]

Committed hw_config (friction, IMU noise on), ``sim.plant: mujoco`` unless the row says
planar. Columns: end, final position error and max tracking error (the controller's
``summary.json``), the plant's final position (``sim_truth``) against the goal, max tilt,
lockstep real-time factor, and a per-row note (planar vs MuJoCo per-cycle difference,
arc path error, push, …). Exit 1 if a row misses its target.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import ballbot_rt.sim.nodes as nodes_module  # noqa: E402
from ballbot_rt.app.robot import load_robot_config  # noqa: E402
from ballbot_rt.app.session import SessionOptions, SessionResult, run_session  # noqa: E402
from ballbot_rt.config import HwConfig  # noqa: E402
from ballbot_rt.planner.planfile import load_plan  # noqa: E402
from ballbot_rt.runtime.loop import RunSpec  # noqa: E402
from ballbot_rt.runtime.telemetry import load_telemetry  # noqa: E402

_robots: list[Any] = []  # the simulated robot of each run (for the plant's final yaw)
_yaw_deg: dict[str, float] = {}  # run dir → the plant's final yaw [°] (planar: 0)


class _KeptRobot(nodes_module.SimulatedRobot):  # type: ignore[misc,name-defined]
    """The session's simulator, remembered so the table can read the plant's yaw."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _robots.append(self)


nodes_module.SimulatedRobot = _KeptRobot  # type: ignore[attr-defined,misc]


def sim(cfg: HwConfig, **changes: Any) -> HwConfig:
    """``cfg`` with ``sim`` fields changed."""
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, **changes))


def run(
    cfg: HwConfig, log_dir: Path, name: str, plan: str | None, faults=(), **spec: Any
) -> SessionResult:
    """One lockstep session against the built-in simulator."""
    p = None
    if plan is not None:
        p = load_plan(REPO / "plans" / plan, rate_hz=cfg.control.rate_hz, limits=cfg.limits)
    opts = SessionOptions(
        cfg=cfg,
        spec=RunSpec(plan=p, lockstep=True, **spec),
        mode="run" if p is not None else "balance",
        sim=True,
        sim_faults=list(faults),
        log_dir=log_dir,
        run_name=name,
        install_signal_handlers=False,
    )
    res = run_session(opts)
    plant = _robots[-1].plant
    _yaw_deg[str(res.run_dir)] = math.degrees(plant.yaw_rad()) if hasattr(plant, "yaw_rad") else 0.0
    return res


def row(name: str, res: SessionResult, goal: tuple[float, float] | None, note: str = "") -> dict:
    """The table row of a run."""
    s = res.summary
    truth = s["sim_truth"]["position_m"]
    gx, gy = goal if goal is not None else (0.0, 0.0)
    yaw = _yaw_deg[str(res.run_dir)]
    return {
        "scenario": name,
        "end": f"{s['end']}/{s['final_state']}",
        "final_mm": 1e3 * (s["final_position_error_m"] or math.nan),
        "track_mm": 1e3 * (s["max_tracking_error_m"] or math.nan),
        "truth_mm": 1e3 * math.hypot(truth[0] - gx, truth[1] - gy),
        "tilt_deg": s["max_tilt_deg"],
        "rtf": s["real_time_factor"] or math.nan,
        "yaw_deg": yaw,
        "note": note,
        "ok": res.exit_code == 0,
    }


def telemetry(res: SessionResult) -> dict[str, np.ndarray]:
    """The run's telemetry arrays."""
    return load_telemetry(res.run_dir / "telemetry.npz")[0]


def main(argv: list[str] | None = None) -> int:
    """Run the scenarios; print the table; 1 if one missed its target."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="scenario names (default: all)")
    ap.add_argument("--log-dir", type=Path, help="keep the run dirs here")
    args = ap.parse_args(argv)
    base = load_robot_config()
    mj = sim(base, plant="mujoco")
    tmp = args.log_dir or Path(tempfile.mkdtemp(prefix="mujoco_scenarios_"))
    tmp.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    want = set(args.only or [])
    diag_goal = (1.0, 1.0)

    def on(name: str) -> bool:
        return not want or name in want

    if on("diag"):
        pl = run(base, tmp, "diag_planar", "1m_diag.npz")
        a = run(mj, tmp, "diag_mujoco", "1m_diag.npz")
        b = run(mj, tmp, "diag_mujoco2", "1m_diag.npz")
        ta, tb, tp = telemetry(a), telemetry(b), telemetry(pl)
        same = ta.keys() == tb.keys() and all(ta[k].tobytes() == tb[k].tobytes() for k in ta)
        n = min(len(ta["t"]), len(tp["t"]))
        d = np.linalg.norm(ta["pos"][:n] - tp["pos"][:n], axis=1).max()
        tpa = np.array(a.summary["sim_truth"]["position_m"])
        tpp = np.array(pl.summary["sim_truth"]["position_m"])
        rows.append(row("1m_diag planar", pl, diag_goal))
        rows.append(
            row(
                "1m_diag mujoco",
                a,
                diag_goal,
                f"vs planar: per cycle ≤ {1e3 * d:.2f} mm, final truth "
                f"{1e3 * np.linalg.norm(tpa - tpp):.2f} mm; 2nd run bit-identical: {same}",
            )
        )
        rows[-1]["ok"] &= same and d <= 0.005
    if on("arc"):
        r = run(mj, tmp, "arc", "arc.npz")
        t = telemetry(r)
        track = t["state"] >= 3  # TRACK and after
        pos = t["pos"][track]
        path = np.abs(np.hypot(pos[:, 0] - 1.0, pos[:, 1]) - 1.0).max()
        rows.append(
            row("arc mujoco", r, (1.0, 1.0), f"path off the quarter circle ≤ {1e3 * path:.1f} mm")
        )
    if on("balance60"):
        r = run(mj, tmp, "balance60", None, balance_duration_s=60.0)
        t = telemetry(r)
        drift = np.linalg.norm(t["pos"] - t["pos"][0], axis=1).max()
        rows.append(
            row("balance 60 s mujoco", r, None, f"max drift (encoders) {1e3 * drift:.2f} mm")
        )
        rows[-1]["ok"] &= rows[-1]["truth_mm"] <= 10.0
    if on("push"):
        for axis in ("x", "y"):
            r = run(
                mj,
                tmp,
                f"push_{axis}",
                None,
                faults=(f"push@3:torque=30,duration=0.1,axis={axis}",),
                balance_duration_s=10.0,
            )
            t = telemetry(r)
            after = t["t"] >= t["t"][-1] - 1.0
            resid = np.linalg.norm(t["pos"][after] - t["pos"][0], axis=1).max()
            rows.append(
                row(
                    f"push 30 N·m 0.1 s {axis} mujoco",
                    r,
                    None,
                    f"last 1 s within {1e3 * resid:.1f} mm of start",
                )
            )
    if on("mismatch"):
        for scale in (0.8, 1.2):
            cfg = sim(mj, mass_scale=scale, inertia_scale=scale)
            r = run(cfg, tmp, f"mismatch_{scale}", "1m_diag.npz")
            rows.append(row(f"1m_diag mass/inertia ×{scale} mujoco", r, diag_goal))
            rows[-1]["ok"] &= rows[-1]["truth_mm"] <= 30.0 and rows[-1]["track_mm"] <= 30.0
    print(
        "| scenario | end | final mm | max track mm | truth vs goal mm | max tilt ° | "
        "final yaw ° | RTF | note |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for x in rows:
        print(
            f"| {x['scenario']} | {x['end']} | {x['final_mm']:.2f} | {x['track_mm']:.2f} | "
            f"{x['truth_mm']:.2f} | {x['tilt_deg']:.2f} | {x['yaw_deg']:.3f} | {x['rtf']:.1f}× | "
            f"{x['note']} |"
        )
    print(f"(run dirs in {tmp})")
    return 0 if all(x["ok"] for x in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
