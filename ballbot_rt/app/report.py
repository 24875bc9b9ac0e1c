"""``ballbot-rt report``: read a run directory back; paper-style figures (cf. Figs. 8–11).

Panels: planned vs measured body angles (φ_d and φ per plane), ball angles (θ_p and θ),
the floor path (reference vs measured, x–y), motor currents against the limit, and loop
timing (wake-up lateness and compute time per cycle, or "simulated time" in lockstep).
State changes are marked on the time axes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UsageError
from ..fileio import atomic_path
from ..runtime.states import State
from ..runtime.telemetry import load_telemetry


@dataclass
class RunData:
    run_dir: Path
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    summary: dict[str, Any]


def load_run(run_dir: str | Path) -> RunData:
    d = Path(run_dir)
    if not d.is_dir():
        raise UsageError(f"{d}: not a run directory")
    tel = d / "telemetry.npz"
    summ = d / "summary.json"
    for p in (tel, summ):
        if not p.is_file():
            raise UsageError(f"{d}: no {p.name} (not a ballbot-rt run directory?)")
    try:
        arrays, meta = load_telemetry(tel)
    except (OSError, ValueError, KeyError) as exc:
        raise UsageError(f"{tel}: unreadable telemetry ({exc})") from None
    try:
        summary = json.loads(summ.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise UsageError(f"{summ}: unreadable summary ({exc})") from None
    for key in ("t", "state", "phi", "theta", "pos", "pos_ref", "current_cmd"):
        if key not in arrays:
            raise UsageError(f"{tel}: missing column {key!r}")
    return RunData(d, arrays, meta, summary)


def plot_run(run: RunData, png: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UsageError("--plot needs matplotlib (pip install 'ballbot_rt[plot]')") from None
    a = run.arrays
    t = a["t"]
    state = a["state"]
    s = run.summary
    fig, axes = plt.subplots(3, 2, figsize=(12, 11), constrained_layout=True)
    title = (
        f"{s.get('mode', 'run')} {Path(s['plan']).stem if s.get('plan') else ''} — {s.get('end')}"
    )
    if s.get("fault"):
        title += f": {s['fault']['reason'][:80]}"
    fig.suptitle(title)
    labels = ("x (pitch)", "y (roll)")

    def mark_states(ax: Any) -> None:
        changes = np.flatnonzero(np.diff(state)) + 1
        for i in changes:
            ax.axvline(t[i], color="0.8", lw=0.8, zorder=0)
            ax.text(t[i], 1.0, State(int(state[i])).name, rotation=90, va="top", ha="right",
                    fontsize=7, color="0.5", transform=ax.get_xaxis_transform())  # fmt: skip

    ax = axes[0, 0]
    for j, c in enumerate(("C0", "C1")):
        ax.plot(t, np.degrees(a["phi_ref"][:, j]), c, ls="--", lw=1, label=f"φ_d {labels[j]}")
        ax.plot(t, np.degrees(a["phi"][:, j]), c, lw=0.8, label=f"φ {labels[j]}")
    ax.set(title="body angles: commanded vs measured", xlabel="t [s]", ylabel="[deg]")
    ax.legend(fontsize=8)
    mark_states(ax)

    ax = axes[0, 1]
    for j, c in enumerate(("C0", "C1")):
        ax.plot(t, a["theta_ref"][:, j], c, ls="--", lw=1, label=f"θ_p {labels[j]}")
        ax.plot(t, a["theta"][:, j], c, lw=0.8, label=f"θ {labels[j]}")
    ax.set(title="ball angles: planned vs measured", xlabel="t [s]", ylabel="[rad]")
    ax.legend(fontsize=8)
    mark_states(ax)

    ax = axes[1, 0]
    ref = a["pos_ref"]
    pos = a["pos"]
    active = state >= State.BALANCE
    ax.plot(ref[active, 0], ref[active, 1], "k--", lw=1, label="reference")
    ax.plot(pos[active, 0], pos[active, 1], "C3", lw=1, label="measured")
    ax.set(title="floor path", xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    err = np.hypot(*(pos - ref).T)
    ax.plot(t, err * 100.0, "C3", lw=0.8)
    ax.set(title="position error |pos − pos_ref|", xlabel="t [s]", ylabel="[cm]")
    mark_states(ax)

    ax = axes[2, 0]
    lim = s.get("current_limit_a")
    for j, c in enumerate(("C0", "C1")):
        ax.plot(t, a["current_cmd"][:, j], c, lw=0.8, label=f"I {labels[j]}")
    if lim:
        for sign in (1, -1):
            ax.axhline(sign * lim, color="r", ls=":", lw=1)
    ax.set(title="motor current commands", xlabel="t [s]", ylabel="[A]")
    ax.legend(fontsize=8)
    mark_states(ax)

    ax = axes[2, 1]
    if s.get("lockstep"):
        ax.text(0.5, 0.5, "lockstep: simulated time\n(no wall-clock timing recorded)",
                ha="center", va="center", transform=ax.transAxes)  # fmt: skip
        ax.set(title="loop timing")
    else:
        period_us = 1e6 / float(run.meta.get("rate_hz", 500.0))
        ax.plot(t, a["lateness_ns"] / 1e3, "C0", lw=0.5, label="wake-up lateness")
        ax.plot(t, a["compute_ns"] / 1e3, "C2", lw=0.5, label="compute")
        ax.axhline(period_us, color="r", ls=":", lw=1, label="period")
        sk = a["skipped_periods"] > 0
        if sk.any():
            ax.plot(t[sk], np.full(sk.sum(), period_us), "rx", label="overrun")
        ax.set(title="loop timing", xlabel="t [s]", ylabel="[µs]", yscale="log")
        ax.legend(fontsize=8)
    png = Path(png)
    directory = png.parent if str(png.parent) else Path(".")
    if not directory.is_dir():
        raise UsageError(f"--plot {png}: directory {directory} does not exist")
    try:
        with atomic_path(png, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
