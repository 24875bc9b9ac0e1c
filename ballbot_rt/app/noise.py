"""Current noise and station keeping of a plan-free BALANCE on the simulator (docs/DESIGN.md §3.5).

The measure of how loud the controller is at rest: the friction compensation must not turn
sensor noise into motor current (audible buzz, heat). Used by ``tools/bench_noise.py`` and
``tests/app/test_noise.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import HwConfig
from ..runtime.loop import RunSpec
from ..runtime.states import State
from ..sim.backend import make_plant
from .session import SessionOptions, run_session

__all__ = [
    "NOISE_SETTLE_S",
    "NOISE_WINDOW_S",
    "BalanceNoise",
    "balance_noise",
    "current_noise_rms_a",
]

NOISE_WINDOW_S = 1.0  # the moving mean the noise is measured about: slower is effort, not buzz
NOISE_SETTLE_S = 1.0  # BALANCE cycles skipped at the start (the take-over transient)


def current_noise_rms_a(
    current_a: np.ndarray, rate_hz: float, window_s: float = NOISE_WINDOW_S
) -> float:
    """rms of ``current_a`` minus its centred moving mean over ``window_s`` [A].

    Only samples with a full window are counted (the ends are left out).
    """
    n = max(1, round(window_s * rate_hz))
    x = np.asarray(current_a, dtype=np.float64)
    if x.size < n:
        raise ValueError(f"need at least {n} samples for a {window_s:g} s window, got {x.size}")
    c = np.concatenate(([0.0], np.cumsum(x)))
    mean = (c[n:] - c[:-n]) / n  # mean of x[i : i + n]
    centre = x[n // 2 : n // 2 + mean.size]
    return float(np.sqrt(np.mean((centre - mean) ** 2)))


@dataclass(frozen=True)
class BalanceNoise:
    """Per axis (x, y): noise about the moving mean, rms about the mean [A]; station [m]."""

    noise_rms_a: tuple[float, float]
    rms_about_mean_a: tuple[float, float]
    station_max_m: float  # max |pos| over the measured BALANCE cycles (controller's estimate)
    station_final_m: float  # the plant's ball at the end, from where it started (truth)
    end: str


def balance_noise(cfg: HwConfig, seconds: float, log_dir: Path) -> BalanceNoise:
    """Run ``seconds`` of lockstep BALANCE on the built-in simulator and measure it."""
    res = run_session(
        SessionOptions(
            cfg=cfg,
            spec=RunSpec(plan=None, balance_duration_s=seconds, lockstep=True),
            mode="balance",
            sim=True,
            log_dir=log_dir,
            install_signal_handlers=False,
        )
    )
    assert res.telemetry is not None
    a = res.telemetry.arrays()
    bal = np.flatnonzero(a["state"] == int(State.BALANCE))
    if bal.size == 0:
        raise RuntimeError(f"no BALANCE cycles (end {res.summary['end']})")
    rate = cfg.control.rate_hz
    sel = bal[bal >= bal[0] + round(NOISE_SETTLE_S * rate)]
    cur = a["current_cmd"][sel]
    noise = tuple(current_noise_rms_a(cur[:, i], rate) for i in range(2))
    about = tuple(float(np.std(cur[:, i])) for i in range(2))
    pos = a["pos"][sel]
    # Where the ball started: a fresh plant of the same config is at the initial pose.
    x0, y0 = make_plant(cfg).world_position_m()
    x1, y1 = res.robot.plant.world_position_m()
    final = math.hypot(x1 - x0, y1 - y0)
    return BalanceNoise(
        noise_rms_a=(noise[0], noise[1]),
        rms_about_mean_a=(about[0], about[1]),
        station_max_m=float(np.max(np.hypot(pos[:, 0], pos[:, 1]))),
        station_final_m=final,
        end=str(res.summary["end"]),
    )
