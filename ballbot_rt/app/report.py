"""``ballbot-rt report``: read a run directory back; paper-style figures (cf. Figs. 8–11).

Panels: planned vs measured body angles (φ_d and φ per plane), ball angles (θ_p and θ),
the floor path (reference vs measured, x–y), motor currents against the limit, and loop
timing (wake-up lateness and compute time per cycle, or "simulated time" in lockstep).
State changes are marked on the time axes.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UsageError
from ..fileio import atomic_path, read_npz
from ..runtime.states import State
from ..runtime.telemetry import MAX_TELEMETRY_BYTES, SUMMARY_SCHEMA

#: summary.json is a few kB; anything far bigger is not one.
MAX_SUMMARY_BYTES = 16 * 2**20
_NUM = (int, float)
_OPT_NUM = (int, float, type(None))
_OPT_STR = (str, type(None))
#: What ``report`` reads from summary.json: key → allowed types (bool is refused as a
#: number). Other keys may be anything.
SUMMARY_FIELDS: dict[str, tuple[type, ...]] = {
    "mode": (str,),
    "plan": _OPT_STR,
    "end": (str,),
    "final_state": (str,),
    "lockstep": (bool,),
    "cycles": (int,),
    "duration_s": _NUM,
    "overruns": (int,),
    "skipped_periods": (int,),
    "final_position_error_m": _OPT_NUM,
    "max_tracking_error_m": _OPT_NUM,
    "max_tilt_deg": _OPT_NUM,
    "plan_max_tilt_deg": _OPT_NUM,
    "max_current_a": _NUM,
    "current_limit_a": _NUM,
    "real_time_factor": _OPT_NUM,
    "timing_us": (dict,),
    "bus_load": (dict,),
    "fault": (dict, type(None)),
}
_NESTED_FIELDS: dict[tuple[str, str], tuple[type, ...]] = {
    ("bus_load", "load_percent"): _NUM,
    ("bus_load", "load_percent_worst"): _NUM,
    ("fault", "reason"): (str,),
    ("fault", "cycle"): (int,),
}
#: Telemetry columns the report draws: (N,) scalar columns and (N, 2) per-plane ones.
SCALAR_NEEDED = ("t", "state", "lateness_ns", "compute_ns", "skipped_periods")
PLANE_NEEDED = ("phi", "phi_ref", "theta", "theta_ref", "pos", "pos_ref", "current_cmd")


@dataclass
class RunData:
    """A loaded run dir: its telemetry arrays, their meta and summary.json."""

    run_dir: Path
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    summary: dict[str, Any]


def _run_dir(run_dir: str | Path) -> Path:
    d = Path(run_dir)
    try:
        ok = d.is_dir()
    except (OSError, ValueError):
        ok = False
    if not ok:
        raise UsageError(f"{str(d)[:200]}: not a run directory")
    return d


def _type_ok(v: Any, types: tuple[type, ...]) -> bool:
    if isinstance(v, bool) and bool not in types:
        return False
    if isinstance(v, float) and float in types and not math.isfinite(v):
        return False
    return isinstance(v, types)


def load_summary(run_dir: str | Path) -> dict[str, Any]:
    """A run dir's summary.json, checked against :data:`SUMMARY_FIELDS` (UsageError)."""
    d = _run_dir(run_dir)
    path = d / "summary.json"
    if not path.is_file():
        raise UsageError(f"{d}: no summary.json (not a ballbot-rt run directory?)")
    try:
        if path.stat().st_size > MAX_SUMMARY_BYTES:
            raise UsageError(f"{path}: larger than {MAX_SUMMARY_BYTES >> 20} MiB: not a summary")
        summary = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError) as exc:
        raise UsageError(f"{path}: unreadable summary ({_one_line(exc)})") from None
    if not isinstance(summary, dict):
        raise UsageError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    if summary.get("schema") != SUMMARY_SCHEMA:
        raise UsageError(
            f"{path}: schema {_short(summary.get('schema'))}, expected {SUMMARY_SCHEMA!r}"
        )
    for key, types in SUMMARY_FIELDS.items():
        if key not in summary:
            raise UsageError(f"{path}: missing {key!r}")
        if not _type_ok(summary[key], types):
            raise UsageError(f"{path}: {key}: unexpected value {_short(summary[key])}")
    for (outer, key), types in _NESTED_FIELDS.items():
        section = summary[outer]
        if section is not None and not _type_ok(section.get(key), types):
            raise UsageError(f"{path}: {outer}.{key}: unexpected value {_short(section.get(key))}")
    for part in ("wake_lateness", "compute"):
        pct = summary["timing_us"].get(part)
        if not isinstance(pct, dict) or not all(
            _type_ok(pct.get(q), _OPT_NUM) for q in ("p50", "p99")
        ):
            raise UsageError(f"{path}: timing_us.{part}: unexpected value {_short(pct)}")
    return summary


def load_run_telemetry(run_dir: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A run dir's telemetry.npz, size-bounded and checked column by column (UsageError)."""
    d = _run_dir(run_dir)
    tel = d / "telemetry.npz"
    if not tel.is_file():
        raise UsageError(f"{d}: no telemetry.npz (records incomplete?)")
    try:
        raw = read_npz(tel, max_bytes=MAX_TELEMETRY_BYTES + MAX_SUMMARY_BYTES)
        meta_arr = raw.pop("meta", None)
        meta = json.loads(str(meta_arr)) if meta_arr is not None and meta_arr.ndim == 0 else {}
    except (ValueError, RecursionError) as exc:
        raise UsageError(f"{tel}: unreadable telemetry ({_one_line(exc)})") from None
    if not isinstance(meta, dict):
        raise UsageError(f"{tel}: meta: expected a JSON object")
    rate = meta.get("rate_hz", 500.0)
    if not (_type_ok(rate, _NUM) and rate > 0):
        raise UsageError(f"{tel}: meta.rate_hz: unexpected value {_short(rate)}")
    t = raw.get("t")
    n = len(t) if t is not None and t.ndim == 1 else -1
    for key in (*SCALAR_NEEDED, *PLANE_NEEDED):
        a = raw.get(key)
        if a is None:
            raise UsageError(f"{tel}: missing column {key!r}")
        if a.dtype.kind not in "biuf":
            raise UsageError(f"{tel}: column {key!r}: not numbers ({a.dtype})")
        want = (n,) if key in SCALAR_NEEDED else (n, 2)
        if a.shape != want:
            raise UsageError(f"{tel}: column {key!r}: shape {a.shape}, expected {want}")
    valid = np.isin(raw["state"], [s.value for s in State])
    if not valid.all():
        raise UsageError(f"{tel}: column 'state': {int((~valid).sum())} values are not a State")
    return raw, meta


def load_run(run_dir: str | Path) -> RunData:
    """summary.json and telemetry.npz of a run dir, both checked (one-line UsageError)."""
    summary = load_summary(run_dir)
    arrays, meta = load_run_telemetry(run_dir)
    return RunData(Path(run_dir), arrays, meta, summary)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200]


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "…"


def plot_run(run: RunData, png: Path) -> None:
    """Write the run's overview figure (3×2 panels against time [s]) to ``png``, atomically."""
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
    except OSError as exc:  # e.g. a full disk: nothing half-written remains
        raise UsageError(f"--plot {png}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
