#!/usr/bin/env python3
"""Current noise and station keeping of a plan-free BALANCE (docs/DESIGN.md §3.5). Prints numbers.

    .venv/bin/python tools/bench_noise.py [--seconds 60] [--hw FILE] [--plant planar|mujoco]
                                    [--no-friction-comp]

Runs ``ballbot-rt balance --sim --lockstep`` in-process (the YAML's IMU noise, friction,
command delay) and prints per axis, over the BALANCE cycles after the first
:data:`~ballbot_rt.app.report.NOISE_SETTLE_S`:

* current noise: rms of the commanded current minus its 1 s centred moving mean [A]
  (``report.current_noise_rms_a``) — the buzz, without the slow station-keeping effort;
* the plain rms about the mean [A], for comparison;
* station-keeping error: the largest distance of the measured floor position (telemetry
  ``pos``, the controller's r(θ + φ)) from the start, and the final distance of the
  plant's ball from where it started (the simulator's truth) [mm].

``--plant`` picks the simulator's plant backend (default ``sim.plant``; docs/DESIGN.md §8.1).
``--no-friction-comp`` sets ``control.friction_comp_nm = 0`` (the linear feedback's own
noise).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from ballbot_rt.app.noise import balance_noise  # noqa: E402
from ballbot_rt.app.robot import load_robot_config  # noqa: E402
from ballbot_rt.cli.common import add_plant_option, with_plant  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=60.0, help="BALANCE duration [s]")
    ap.add_argument("--hw", type=Path, default=None, help="hardware YAML (default: the repo's)")
    add_plant_option(ap)
    ap.add_argument("--no-friction-comp", action="store_true", help="friction_comp_nm = 0")
    args = ap.parse_args()
    cfg = with_plant(load_robot_config(args.hw), args.plant)
    if args.no_friction_comp:
        cfg = dataclasses.replace(
            cfg, control=dataclasses.replace(cfg.control, friction_comp_nm=0.0)
        )
    with tempfile.TemporaryDirectory() as tmp:
        r = balance_noise(cfg, args.seconds, Path(tmp))
    print(
        f"# bench_noise: {args.seconds:g} s BALANCE, lockstep, plant {cfg.sim.plant}, IMU noise "
        f"{cfg.sim.imu_noise_deg:g}° / {cfg.sim.imu_rate_noise_dps:g}°/s, friction "
        f"{'on' if cfg.sim.friction else 'off'}, friction_comp_nm {cfg.control.friction_comp_nm:g}"
    )
    for i, axis in enumerate("xy"):
        print(
            f"   {axis}: current noise {r.noise_rms_a[i]:.3f} A rms (about the 1 s moving mean), "
            f"{r.rms_about_mean_a[i]:.3f} A rms about the mean"
        )
    print(
        f"   station keeping: max {1e3 * r.station_max_m:.2f} mm (measured), "
        f"final {1e3 * r.station_final_m:.2f} mm (plant truth); end {r.end}"
    )
    return 0 if np.isfinite(r.station_max_m) else 1


if __name__ == "__main__":
    sys.exit(main())
