"""``ballbot-plan``: plan body-angle trajectories offline and inspect plan files.

    ballbot-plan static --to X,Y [--from X,Y] [--tf S] [--method exact|nelder-mead]
                        [--hw FILE] --out FILE [--plot PNG]
    ballbot-plan waypoints --via X,Y,VX,VY [--via …] --to X,Y [--from X,Y] [--hw FILE]
                        --out FILE [--plot PNG]
    ballbot-plan show FILE [--json]
    ballbot-plan plot FILE --out PNG

Nothing is written unless planning (and plotting, when asked) succeeded; every file is
written atomically, so an existing ``--out`` is never half-overwritten.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..app.robot import load_robot_config
from ..errors import PlanError, UsageError
from ..fileio import write_bytes_atomic
from .common import (
    DEBUG_FLAG,
    EXIT_OK,
    ArgumentParser,
    bounded_float,
    check_out_path,
    join_negative_values,
    parse_xy,
    phase,
    run_main,
)

#: Bounds of the planner's arguments (stated in --help): a move of more than this many
#: metres or a duration beyond this is not a ballbot manoeuvre, and t_f sizes the plan.
MAX_POSITION_M = 100.0
MAX_VIA_SPEED_MPS = 10.0
MAX_TF_S = 300.0
#: Value-taking options whose value may start with '-' (``--to -1,0``).
NUMBER_OPTIONS = frozenset({"--to", "--from", "--via", "--tf"})


def _xy(text: str) -> tuple[float, float]:
    values = parse_xy(text, "X,Y", MAX_POSITION_M)
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"expected X,Y (2 numbers), got {text[:80]!r}")
    return values[0], values[1]


def _via(text: str) -> tuple[float, float, float, float]:
    values = parse_xy(text, "X,Y,VX,VY")
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected X,Y,VX,VY (4 numbers), got {text[:80]!r}")
    if max(abs(values[0]), abs(values[1])) > MAX_POSITION_M:
        raise argparse.ArgumentTypeError(f"expected |X|, |Y| ≤ {MAX_POSITION_M:g} m, got {text!r}")
    if max(abs(values[2]), abs(values[3])) > MAX_VIA_SPEED_MPS:
        raise argparse.ArgumentTypeError(
            f"expected |VX|, |VY| ≤ {MAX_VIA_SPEED_MPS:g} m/s, got {text!r}"
        )
    return values[0], values[1], values[2], values[3]


_seconds = bounded_float(0.0, MAX_TF_S, lo_open=True)


_POS_HELP = f"goal [m], |X|, |Y| ≤ {MAX_POSITION_M:g}; negative values as --to -1,0"
_FROM_HELP = "start [m] (default 0,0)"


def build_parser() -> ArgumentParser:
    """The ``ballbot-plan`` parser: static, waypoints, show and plot."""
    parser = ArgumentParser(
        prog="ballbot-plan",
        description="Plan ballbot body-angle trajectories (ICRA 2009, §IV–V) and inspect plans.",
        epilog="Exit: 0 done, 1 internal error, 2 bad input (one line, nothing written).",
    )
    parser.add_argument(
        DEBUG_FLAG, action="store_true", help="full traceback on an internal error (any position)"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common_out(sp: argparse.ArgumentParser) -> None:
        sp.add_argument(
            "--hw", metavar="FILE", help="hardware YAML (default hw_config/ballbot.yaml)"
        )
        sp.add_argument("--out", metavar="FILE", required=True, help="plan file to write (.npz)")
        sp.add_argument("--plot", metavar="PNG", help="also write paper-style figures")

    st = sub.add_parser("static", help="static start → static goal")
    st.add_argument("--to", type=_xy, required=True, metavar="X,Y", help=_POS_HELP)
    st.add_argument(
        "--from", dest="start", type=_xy, default=(0.0, 0.0), metavar="X,Y", help=_FROM_HELP
    )
    st.add_argument(
        "--tf",
        type=_seconds,
        metavar="S",
        help=f"fixed duration, 0 < S ≤ {MAX_TF_S:g} (default: optimised)",
    )
    st.add_argument("--method", choices=("exact", "nelder-mead"), default="exact")
    common_out(st)
    st.set_defaults(func=_cmd_static)

    wp = sub.add_parser("waypoints", help="static start → non-static middles → static goal")
    wp.add_argument(
        "--via", type=_via, action="append", required=True, metavar="X,Y,VX,VY",
        help=f"middle configuration: position [m] (|X|, |Y| ≤ {MAX_POSITION_M:g}) and "
        f"velocity [m/s] (|VX|, |VY| ≤ {MAX_VIA_SPEED_MPS:g}); repeatable",
    )  # fmt: skip
    wp.add_argument("--to", type=_xy, required=True, metavar="X,Y", help=_POS_HELP)
    wp.add_argument(
        "--from", dest="start", type=_xy, default=(0.0, 0.0), metavar="X,Y", help=_FROM_HELP
    )
    common_out(wp)
    wp.set_defaults(func=_cmd_waypoints)

    sh = sub.add_parser("show", help="summary of a plan file")
    sh.add_argument("file", metavar="FILE")
    sh.add_argument("--json", action="store_true", help="machine-readable summary")
    sh.set_defaults(func=_cmd_show)

    pl = sub.add_parser("plot", help="paper-style figures of a plan file")
    pl.add_argument("file", metavar="FILE")
    pl.add_argument("--out", metavar="PNG", required=True)
    pl.set_defaults(func=_cmd_plot)
    return parser


# --- helpers --------------------------------------------------------------------------


class _Progress:
    """One self-overwriting status line on a terminal; silent otherwise."""

    def __init__(self, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.shown = False

    def __call__(self, iteration: int, objective: float, residual_m: float) -> None:
        if self.enabled:
            self.stream.write(
                f"\riteration {iteration:4d}  objective {objective:12.6g}  "
                f"residual {residual_m:9.3g} m"
            )
            self.stream.flush()
            self.shown = True

    def done(self, message: str) -> None:
        if self.enabled:
            self.stream.write(("\n" if self.shown else "") + message + "\n")
            self.stream.flush()


def _render_png(plan: Any) -> bytes:
    """Paper-style figures (Fig. 6, 11, 12): body angles, ball angles, floor path, currents."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise UsageError("plotting needs matplotlib: pip install 'ballbot_rt[plot]'") from None
    import numpy as np

    limits = plan.meta.get("limits", {})
    k_tau = float(limits.get("torque_per_amp_nm", 1.0))
    fig = Figure(figsize=(11, 8), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 2)
    t = plan.t
    for i, name in enumerate(("x (pitch)", "y (roll)")):
        ax[0, 0].plot(t, np.degrees(plan.phi[:, i]), label=f"φ {name}")
        ax[0, 1].plot(t, plan.theta[:, i], label=f"θ {name}")
        ax[1, 1].plot(t, plan.tau_ff[:, i] / k_tau, label=f"current {name}")
    ax[0, 0].set(xlabel="time [s]", ylabel="body angle [deg]", title="Planned body angles")
    ax[0, 1].set(xlabel="time [s]", ylabel="ball angle [rad]", title="Ball angles (Eq. 8)")
    ax[1, 1].set(xlabel="time [s]", ylabel="current [A]", title="Feedforward current (Eq. 14)")
    if "max_current_a" in limits:
        for s in (1, -1):
            ax[1, 1].axhline(s * limits["max_current_a"], color="k", ls="--", lw=0.8)
    start = np.array(plan.meta["start"]["pos_m"])
    path = plan.pos + start
    ax[1, 0].plot(path[:, 0], path[:, 1], label="planned")
    marks = [plan.meta["start"], *plan.meta.get("vias", []), plan.meta["goal"]]
    ax[1, 0].plot([m["pos_m"][0] for m in marks], [m["pos_m"][1] for m in marks], "o",
                  label="configurations")  # fmt: skip
    ax[1, 0].set(xlabel="x [m]", ylabel="y [m]", title="Floor path", aspect="equal")
    for a in ax.flat:
        a.grid(True, lw=0.3)
        a.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _finish(plan: Any, args: argparse.Namespace, progress: _Progress) -> int:
    from ..planner.planfile import save_plan

    png = _render_png(plan) if args.plot else None  # before anything is written
    out = Path(args.out)
    save_plan(plan, out)
    if png is not None:
        write_bytes_atomic(Path(args.plot), png)
    res = plan.meta["planner"]["residuals"]
    progress.done(
        f"wrote {out}: t_f {plan.t_f_s:.3f} s, peak tilt {plan.meta['peaks']['tilt_deg']:.2f}°, "
        f"residual {res['max_pos_m']:.2g} m / {res['max_vel_mps']:.2g} m/s"
    )
    return EXIT_OK


def _prepare(args: argparse.Namespace) -> Any:
    cfg = load_robot_config(args.hw)
    check_out_path(args.out, "--out")
    if args.plot:
        check_out_path(args.plot, "--plot")
        if Path(args.plot).resolve() == Path(args.out).resolve():
            raise UsageError("--plot and --out name the same file")
    return cfg


# --- commands -------------------------------------------------------------------------


def _cmd_static(args: argparse.Namespace) -> int:
    from ..planner.optimize import plan_static

    cfg = _prepare(args)
    progress = _Progress()
    with phase("while planning: nothing was written"):
        plan = plan_static(
            cfg, args.start, args.to, method=args.method, t_f_s=args.tf, progress=progress
        )
        return _finish(plan, args, progress)


def _cmd_waypoints(args: argparse.Namespace) -> int:
    from ..planner.waypoints import Via, plan_waypoints

    cfg = _prepare(args)
    progress = _Progress()
    vias = [Via((v[0], v[1]), (v[2], v[3])) for v in args.via]
    with phase("while planning: nothing was written"):
        plan = plan_waypoints(cfg, vias, args.to, start_xy=args.start, progress=progress)
        return _finish(plan, args, progress)


def summary(plan: Any) -> dict[str, Any]:
    """What ``show`` prints: recomputed from the arrays, not copied from meta."""
    import numpy as np

    meta = plan.meta
    planner = meta["planner"]
    limits = meta.get("limits", {})
    k_tau = limits.get("torque_per_amp_nm")
    out: dict[str, Any] = {
        "schema": meta["schema"],
        "method": planner["method"],
        "rate_hz": plan.rate_hz,
        "rows": plan.n_rows,
        "t_f_s": plan.t_f_s,
        "start_m": meta["start"]["pos_m"],
        "goal_m": meta["goal"]["pos_m"],
        "vias": len(meta.get("vias", [])),
        "peak_tilt_deg": float(np.degrees(np.max(np.hypot(plan.phi[:, 0], plan.phi[:, 1])))),
        "peak_speed_mps": float(np.max(np.hypot(plan.vel[:, 0], plan.vel[:, 1]))),
        "peak_torque_nm": [float(v) for v in np.max(np.abs(plan.tau_ff), axis=0)],
        "objective": planner["objective"],
        "iterations": planner["iterations"],
        "residual_pos_m": planner["residuals"].get("max_pos_m"),
        "residual_vel_mps": planner["residuals"].get("max_vel_mps"),
    }
    if k_tau:
        out["peak_current_a"] = [v / float(k_tau) for v in out["peak_torque_nm"]]
    return out


def _cmd_show(args: argparse.Namespace) -> int:
    from ..planner.planfile import load_plan

    plan = load_plan(args.file)
    s = summary(plan)
    if args.json:
        print(json.dumps(s, indent=2))
        return EXIT_OK
    cur = s.get("peak_current_a")
    lines = [
        f"{args.file}: {s['schema']}, method {s['method']}, {s['rows']} rows at {s['rate_hz']:g} Hz",
        f"  t_f            {s['t_f_s']:.3f} s",
        f"  start → goal   {s['start_m']} → {s['goal_m']} m ({s['vias']} middle configurations)",
        f"  peak tilt      {s['peak_tilt_deg']:.3f}°",
        "  peak current   "
        + (f"{cur[0]:.3f} A (x), {cur[1]:.3f} A (y)" if cur else "n/a (no limits in meta)"),
        f"  peak speed     {s['peak_speed_mps']:.3f} m/s",
        f"  residuals      {s['residual_pos_m']:.3g} m, {s['residual_vel_mps']:.3g} m/s",
        f"  objective      {s['objective']:.6g} ({s['iterations']} iterations)",
    ]
    print("\n".join(lines))
    return EXIT_OK


def _cmd_plot(args: argparse.Namespace) -> int:
    from ..planner.planfile import load_plan

    out = check_out_path(args.out, "--out")
    plan = load_plan(args.file)
    if out.resolve() == Path(args.file).resolve():
        raise UsageError("--out would overwrite the plan file")
    write_bytes_atomic(out, _render_png(plan))
    return EXIT_OK


def _main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(join_negative_values(argv, NUMBER_OPTIONS))
    try:
        return int(args.func(args))
    except OSError as exc:  # e.g. disk full while writing: nothing half-written remains
        raise PlanError(f"{exc.filename or 'output'}: {exc.strerror or exc}") from None


def main(argv: Sequence[str] | None = None) -> int:
    """``ballbot-plan`` entry point; returns the exit code."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
