"""``ballbot-rt run | balance | check | report``: the on-board program.

    ballbot-rt run --plan FILE [--hw FILE] [--sim] [--lockstep] [--log-dir DIR]
                   [--fault KIND@T[:ARGS]]… [--hold S] [--settle S] [--[no-]feedforward]
    ballbot-rt balance [--duration S] [same bus / sim / log options]
    ballbot-rt check [--hw FILE] [--sim] [--duration S] [--sync] [--json]
    ballbot-rt report RUN_DIR [--plot PNG] [--json]

Exit codes (docs/DESIGN.md §6.6): 0 done (also after a SIGINT/SIGTERM controlled stop); 2 bad
input (one line, nothing written); 3 the run ended in FAULT (safe stop done, reason
printed) — for ``check``: a node is missing or frames fail their E2E checks; 4 the run
completed but its records are incomplete (one line says which file, e.g. disk full);
1 internal error (one line ``internal error: …``; ``--debug`` for the traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from ..errors import UsageError
from .common import (
    EXIT_FAULT,
    EXIT_OK,
    EXIT_RECORDS_INCOMPLETE,
    add_plant_option,
    bounded_float,
    bounded_int,
    check_log_dir,
    check_out_path,
    defer_signals,
    load_robot_config,
    parse_host,
    parse_live,
    parse_seed,
    phase,
    run_name,
    safe_run_name,
    with_plant,
)

RUN_EPILOG = """\
examples:
  ballbot-rt run --plan plans/1m_diag.npz --sim              # real time, built-in simulator
  ballbot-rt run --plan plans/1m_diag.npz --sim --lockstep   # simulated time, reproducible
  ballbot-rt run --plan plans/1m_diag.npz --sim --lockstep --fault push@8:torque=60
  ballbot-rt run --plan plans/1m_diag.npz                    # on the robot (socketcan can0)

controller-side fault: stall@T:ms=X[,duration=S] makes the loop thread busy X ms per cycle
(exercises the overrun budget); every other --fault KIND is injected by the simulator
(see `ballbot-rt sim --help`); 0 < X ≤ 1000. A whole run (arming + settle + plan + hold, or
--duration) may record at most 256 MiB of telemetry (≈ 236 bytes per cycle).
Exit: 0 done, 1 internal error, 2 bad input, 3 FAULT (reason printed), 4 completed but
records incomplete (e.g. disk full).
"""


# Bounds of the numeric arguments (stated in --help). Durations size the telemetry that is
# preallocated before the loop starts (``--hold``/``--settle``/``--duration`` × rate);
# the whole run is also checked against telemetry.MAX_TELEMETRY_BYTES.
MAX_HOLD_S = 600.0
MAX_SETTLE_S = 600.0
MAX_BALANCE_S = 1800.0
MAX_CHECK_S = 600.0
MAX_LOCKSTEP_TIMEOUT_S = 60.0
MAX_CPU = 1023  # CPU_SETSIZE − 1
MAX_CPUS_LISTED = 64

_hold_s = bounded_float(0.0, MAX_HOLD_S)
_settle_s = bounded_float(0.0, MAX_SETTLE_S)
_balance_s = bounded_float(0.0, MAX_BALANCE_S, lo_open=True)
_check_s = bounded_float(0.0, MAX_CHECK_S, lo_open=True)
_lockstep_timeout_s = bounded_float(0.0, MAX_LOCKSTEP_TIMEOUT_S, lo_open=True)
_rt_priority = bounded_int(1, 99, what="a SCHED_FIFO priority")


def _cpus(text: str) -> tuple[int, ...]:
    parts = text.split(",")
    try:
        cpus = tuple(int(p, 10) for p in parts) if len(parts) <= MAX_CPUS_LISTED else None
    except ValueError:
        cpus = None
    if cpus is None or any(not 0 <= c <= MAX_CPU for c in cpus):
        raise argparse.ArgumentTypeError(
            f"expected CPU numbers 0..{MAX_CPU} like 1 or 2,3 (at most {MAX_CPUS_LISTED}), "
            f"got {text[:80]!r}"
        )
    return cpus


def _bus_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hw", metavar="FILE", help="hardware YAML (default hw_config/ballbot.yaml)")
    p.add_argument(
        "--sim",
        action="store_true",
        help="start the built-in simulator on an in-process virtual bus",
    )
    p.add_argument("--interface", help="override can.interface (socketcan, virtual)")
    p.add_argument("--channel", help="override can.channel (e.g. can0, vcan0)")
    add_plant_option(p)


def _loop_options(p: argparse.ArgumentParser) -> None:
    _bus_options(p)
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="simulated time, no sleeping, bit-for-bit reproducible (simulator only)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=_lockstep_timeout_s,
        default=1.0,
        metavar="S",
        help="--lockstep without --sim (simulator in another process, e.g. over vcan): wait "
        f"at most S wall seconds for a cycle's frames, 0 < S ≤ {MAX_LOCKSTEP_TIMEOUT_S:g} "
        "(default 1)",
    )
    p.add_argument(
        "--log-dir",
        metavar="DIR",
        default="runs",
        help="where run dirs go (default: runs); must be a writable directory (or creatable "
        "in one), checked before anything starts",
    )
    p.add_argument(
        "--name",
        type=run_name,
        help="run dir name suffix: 1–64 letters, digits, '.', '_', '-', not starting with "
        "'.', '_' or '-' (anything else is refused, not rewritten; default: the plan file's "
        "name with other characters replaced by '_' / 'balance')",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@T[:ARGS]",
        help="inject a fault (repeatable); see below",
    )
    p.add_argument(
        "--seed",
        type=parse_seed,
        metavar="N",
        help="simulator seed, 0 ≤ N < 2**32 (default sim.seed)",
    )
    p.add_argument(
        "--rt",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="real-time set-up: SCHED_FIFO, mlockall (not with --sim), gc freeze "
        "(default: on, except with --lockstep)",
    )
    p.add_argument(
        "--rt-priority",
        type=_rt_priority,
        default=80,
        metavar="N",
        help="SCHED_FIFO priority 1..99 (default 80)",
    )
    p.add_argument(
        "--cpu", type=_cpus, metavar="N[,M]", help=f"pin the loop thread to CPUs 0..{MAX_CPU}"
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no status line, no summary")
    p.add_argument(
        "--no-mcap",
        dest="mcap",
        action="store_false",
        help="do not write run.mcap (the run for Foxglove / MCAP tools)",
    )
    p.add_argument(
        "--live",
        nargs="?",
        type=parse_live,
        const=(None, 8765),
        default=None,
        metavar="[ADDR:]PORT",
        help="serve the run's channels to the Foxglove app (WebSocket, read-only) while it "
        "runs; port 0..65535 (0: any free), default 8765, on 127.0.0.1 unless ADDR or "
        "--live-host is given",
    )
    p.add_argument(
        "--live-host",
        type=parse_host,
        metavar="ADDR",
        help="--live: listen on ADDR (e.g. 0.0.0.0 for every interface) instead of 127.0.0.1",
    )
    p.add_argument(
        "--feedforward",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="add the plan's torque τ_ff (Eq. 14) (default: control.feedforward)",
    )


def add_parser(sub: Any) -> None:
    """Add the ``run``, ``balance``, ``check`` and ``report`` subcommands to ``sub``."""
    run = sub.add_parser(
        "run",
        help="execute a plan: arm, balance, track, hold, stop",
        description="Run the fixed-rate controller and execute a plan table "
        "(INIT → ARMED → BALANCE → TRACK → HOLD → STOP). Writes a run dir with "
        "telemetry.npz, can.log and summary.json.",
        epilog=RUN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument("--plan", required=True, metavar="FILE", help="plan .npz (ballbot-plan)")
    _loop_options(run)
    run.add_argument(
        "--hold",
        type=_hold_s,
        default=5.0,
        metavar="S",
        help=f"HOLD time, 0 ≤ S ≤ {MAX_HOLD_S:g} (default 5)",
    )
    run.add_argument(
        "--settle",
        type=_settle_s,
        default=1.0,
        metavar="S",
        help=f"BALANCE time before TRACK starts, 0 ≤ S ≤ {MAX_SETTLE_S:g} (default 1)",
    )
    run.set_defaults(func=cmd_run)

    bal = sub.add_parser(
        "balance",
        help="station keeping without a plan",
        description="Arm and balance in place for --duration seconds, then stop.",
        epilog=RUN_EPILOG.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bal.add_argument(
        "--duration",
        type=_balance_s,
        default=10.0,
        metavar="S",
        help=f"balancing time, 0 < S ≤ {MAX_BALANCE_S:g} (default 10)",
    )
    _loop_options(bal)
    bal.set_defaults(func=cmd_balance)

    chk = sub.add_parser(
        "check",
        help="listen to the bus: nodes present, rates, E2E errors",
        description="Listen to the CAN bus and report which nodes are present (heartbeats), "
        "their frame rates and E2E errors. Exit 0 if every node is there and no frame "
        "failed its checks, else 3.",
    )
    _bus_options(chk)
    chk.add_argument(
        "--duration",
        type=_check_s,
        default=2.0,
        metavar="S",
        help=f"listen S seconds, 0 < S ≤ {MAX_CHECK_S:g} (default 2)",
    )
    chk.add_argument(
        "--sync",
        action="store_true",
        help="send SYNC at the control rate so the cyclic frames appear (drives stay off); "
        "only when no controller is running",
    )
    chk.add_argument("--json", action="store_true", help="machine-readable output")
    chk.set_defaults(func=cmd_check)

    rep = sub.add_parser(
        "report",
        help="summarise a run dir; paper-style figures",
        description="Summarise a run directory (summary.json, telemetry.npz); --plot writes "
        "planned vs measured body and ball angles, the floor path, currents and loop timing.",
    )
    rep.add_argument("run_dir", metavar="RUN_DIR")
    rep.add_argument("--plot", metavar="PNG", help="write the figure to PNG")
    rep.add_argument("--json", action="store_true", help="print summary.json")
    rep.set_defaults(func=cmd_report)


# --- run / balance --------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    """``ballbot-rt run``: execute a plan; returns the exit code."""
    return _run_or_balance(args, mode="run")


def cmd_balance(args: argparse.Namespace) -> int:
    """``ballbot-rt balance``: station keeping without a plan; returns the exit code."""
    return _run_or_balance(args, mode="balance")


def _run_or_balance(args: argparse.Namespace, *, mode: str) -> int:
    from ..app.session import SessionOptions, run_session, split_faults
    from ..planner.planfile import load_plan
    from ..runtime import rtsetup
    from ..runtime.loop import RunSpec

    cfg = load_robot_config(args.hw)
    plant = getattr(args, "plant", None)
    if plant is not None and not args.sim:
        raise UsageError("--plant chooses the built-in simulator's plant: use it with --sim")
    cfg = with_plant(cfg, plant)
    # --lockstep without --sim: the simulator is another process (``ballbot-rt sim
    # --lockstep`` over vcan); the loop then waits for each cycle's frames instead of polling.
    if args.sim and (args.interface or args.channel):
        raise UsageError("--sim uses an in-process virtual bus: drop --interface/--channel")
    stalls, sim_faults = split_faults(args.fault, cfg, sim=args.sim)
    plan = None
    if mode == "run":
        # (fits this robot's model: checked once, by the session, before anything starts)
        plan = load_plan(args.plan, rate_hz=cfg.control.rate_hz, limits=cfg.limits)
        spec = RunSpec(
            plan=plan,
            settle_s=args.settle,
            hold_s=args.hold,
            feedforward=args.feedforward,
            lockstep=args.lockstep,
            lockstep_timeout_s=args.lockstep_timeout,
            stalls=stalls,
        )
    else:
        spec = RunSpec(
            plan=None,
            balance_duration_s=args.duration,
            feedforward=args.feedforward,
            lockstep=args.lockstep,
            lockstep_timeout_s=args.lockstep_timeout,
            stalls=stalls,
        )
    # Real time (with or without the simulator) wants the RT set-up; lockstep has no
    # deadlines. mlockall only on the robot: it would pin this whole process's memory on a
    # development machine.
    rt_on = args.rt if args.rt is not None else not args.lockstep
    rt = (
        rtsetup.RtOptions(priority=args.rt_priority, cpus=args.cpu, lock_memory=not args.sim)
        if rt_on
        else None
    )
    _check_telemetry_size(spec, cfg, mode)
    log_dir = check_log_dir(args.log_dir)  # last: every other input is valid by now
    name = args.name or (safe_run_name(Path(args.plan).stem) if mode == "run" else mode)
    tty = sys.stderr.isatty() and not args.quiet
    opts = SessionOptions(
        cfg=cfg,
        spec=spec,
        mode=mode,
        sim=args.sim,
        sim_faults=sim_faults,
        seed=args.seed,
        interface=args.interface,
        channel=args.channel,
        log_dir=log_dir,
        run_name=name,
        rt=rt,
        status=sys.stderr if tty else None,
        mcap=args.mcap,
        live=_live_address(args),
    )
    res = run_session(opts)
    with defer_signals():  # the run is over: report it completely
        if not args.quiet:
            print(format_summary(res.summary, res.run_dir))
        if res.exit_code == EXIT_FAULT:
            f = res.summary["fault"]
            t = f"{f['t_s']:.3f} s" if f["t_s"] is not None else "?"
            print(f"FAULT at cycle {f['cycle']} (t = {t}): {f['reason']}", file=sys.stderr)
        lost = res.extras.get("records_incomplete")
        if lost:
            code = "" if res.exit_code == EXIT_FAULT else f" (exit {EXIT_RECORDS_INCOMPLETE})"
            print(f"warning: records incomplete{code}: {'; '.join(lost)}", file=sys.stderr)
    return res.exit_code


def _live_address(args: argparse.Namespace) -> tuple[str, int] | None:
    """(host, port) of ``--live`` / ``--live-host``; localhost unless an address is given."""
    if args.live is None:
        if args.live_host is not None:
            raise UsageError("--live-host needs --live")
        return None
    host, port = args.live
    if host is not None and args.live_host is not None and host != args.live_host:
        raise UsageError(f"--live {host}:{port} and --live-host {args.live_host} disagree")
    return (args.live_host or host or "127.0.0.1", port)


def _check_telemetry_size(spec: Any, cfg: Any, mode: str) -> None:
    """Refuse a run whose preallocated telemetry would not fit, before allocating it."""
    from ..runtime.telemetry import MAX_TELEMETRY_BYTES, telemetry_bytes

    capacity = spec.capacity(cfg)
    need = telemetry_bytes(capacity)
    if need > MAX_TELEMETRY_BYTES:
        args = "--settle, --hold or the plan" if mode == "run" else "--duration"
        raise UsageError(
            f"the run would take up to {spec.duration_s(cfg):.0f} s at "
            f"{cfg.control.rate_hz:g} Hz: {need / 2**20:.0f} MiB of telemetry, more than the "
            f"{MAX_TELEMETRY_BYTES / 2**20:.0f} MiB a run may record; shorten {args}"
        )


def _fmt(v: Any, fmt: str, unit: str = "") -> str:
    return (
        "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:{fmt}}{unit}"
    )


def _truth_lines(s: dict[str, Any]) -> list[str]:
    """With the simulator: the plan judged by the plant (``sim_truth``, docs/DESIGN.md §8.7)."""
    t = s.get("sim_truth") or {}
    if t.get("max_tracking_error_m") is None:
        return []
    return [
        f"  by the plant: final position error {_fmt(t['final_position_error_m'], '.4f', ' m')}"
        f" · max tracking error {t['max_tracking_error_m']:.4f} m · yaw {t['yaw_deg']:.1f}°"
    ]


def format_summary(s: dict[str, Any], run_dir: Path | str) -> str:
    """A summary as text: errors [m], tilt [°], current [A], timing [µs], bus load [%]."""
    from ..app.session import host_stall_lines

    timing = s["timing_us"]
    rtf = s.get("real_time_factor")
    mode = "lockstep" if s["lockstep"] else "real time"
    lines = [
        f"{s['mode']}{' ' + Path(s['plan']).stem if s.get('plan') else ''}: {s['end']} "
        f"({s['final_state']}) after {s['duration_s']:.2f} s, {s['cycles']} cycles, {mode}"
        + (f", {rtf:.1f}× real time" if rtf and s["lockstep"] else ""),
        f"  final position error {_fmt(s['final_position_error_m'], '.4f', ' m')} · "
        f"max tracking error {_fmt(s['max_tracking_error_m'], '.4f', ' m')} · "
        f"max tilt {_fmt(s['max_tilt_deg'], '.2f', '°')}"
        + (f" (plan {s['plan_max_tilt_deg']:.2f}°)" if s.get("plan_max_tilt_deg") else "")
        + f" · max current {s['max_current_a']:.2f} A (limit {s['current_limit_a']:.1f} A)",
        f"  overruns {s['overruns']} (skipped {s['skipped_periods']} periods) · "
        f"wake-up lateness p50/p99 {_fmt(timing['wake_lateness']['p50'], '.0f')}/"
        f"{_fmt(timing['wake_lateness']['p99'], '.0f')} µs · compute p50/p99 "
        f"{_fmt(timing['compute']['p50'], '.0f')}/{_fmt(timing['compute']['p99'], '.0f')} µs · "
        f"bus load {s['bus_load']['load_percent']:.1f} % "
        f"({s['bus_load']['load_percent_worst']:.1f} % worst case)",
        *host_stall_lines(s),  # in-process real time: host stalls, the safety profile
        *_truth_lines(s),
        f"  run dir {run_dir}",
    ]
    return "\n".join(lines)


# --- check -------------------------------------------------------------------------------


def cmd_check(args: argparse.Namespace) -> int:
    """``ballbot-rt check``: listen to the bus, print the report; exit 0 if OK, else 3."""
    from ..app.check import check_bus, format_check

    cfg = load_robot_config(args.hw)
    if args.sim and (args.interface or args.channel):
        raise UsageError("--sim uses an in-process virtual bus: drop --interface/--channel")
    with phase("while listening to the bus: no report"):
        report = check_bus(
            cfg,
            duration_s=args.duration,
            sim=args.sim,
            send_sync=args.sync,
            interface=args.interface,
            channel=args.channel,
        )
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(format_check(report))
    return EXIT_OK if report["ok"] else EXIT_FAULT


# --- report --------------------------------------------------------------------------------


def cmd_report(args: argparse.Namespace) -> int:
    """``ballbot-rt report``: print a run dir's summary (text or JSON), optionally plot it."""
    from ..app.report import RunData, load_run_telemetry, load_summary, plot_run

    summary = load_summary(args.run_dir)  # a damaged run dir: one line, exit 2
    run_dir = Path(args.run_dir)
    if args.plot:
        png = check_out_path(args.plot, "--plot")
        arrays, meta = load_run_telemetry(run_dir)  # before anything is written
        plot_run(RunData(run_dir, arrays, meta, summary), png)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(format_summary(summary, run_dir))
        if summary.get("fault"):
            f = summary["fault"]
            print(f"  FAULT at cycle {f['cycle']}: {f['reason']}")
        if args.plot:
            print(f"  figure {args.plot}")
    if not args.plot:  # the summary is shown; a missing/damaged telemetry is still an error
        load_run_telemetry(run_dir)
    return EXIT_OK
