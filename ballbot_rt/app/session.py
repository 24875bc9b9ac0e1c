"""One complete run of the controller: buses, simulator, logger, RT set-up, loop, run dir.

:func:`run_session` is what ``ballbot-rt run`` / ``balance`` execute (and what the
in-process tests call). Order of events:

1. open the controller's bus (kernel filters on socketcan: only the ids it needs) and a
   second handle on the same channel for ``can.log``;
2. ``sim``: the simulator on a third handle of an in-process virtual channel — polled by
   the loop in lockstep, or ``robot.run`` on its own thread in real time;
3. the run directory, the CAN logger thread, the status-line thread (tty only) — all
   started *before* the RT set-up so they stay ordinary threads (see :mod:`.rtsetup`);
4. SIGINT/SIGTERM → controlled STOP; RT set-up; the loop;
5. always (done, FAULT, interrupt, internal error): stop the helpers, write
   ``telemetry.npz`` and ``summary.json`` atomically, move ``can.log`` into place.

Exit codes (docs/DESIGN.md §6.6): 0 the run completed — including a stop requested by
SIGINT/SIGTERM, which is a controlled stop the operator asked for (``summary.json``
``end`` says which); 3 it ended in FAULT; 4 it completed but a record could not be
written (a full disk: ``SessionResult.extras["records_incomplete"]`` and summary.json
``records_incomplete`` say which); 1 internal error (the exception propagates after
the run dir is written).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import gc
import itertools
import logging
import math
import os
import signal
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from ..config import HwConfig, config_to_dict
from ..errors import EXIT_RECORDS_INCOMPLETE, FaultError, UsageError
from ..protocol.bus import id_filters, open_bus
from ..protocol.codec import Codec
from ..protocol.profiles import adapter_for
from ..protocol.profiles.odrive import UNREAD, watchdog_problems
from ..runtime import rtsetup
from ..runtime.clocks import MonotonicClock, SimTimeClock, SimTimeView, SimulatedClock
from ..runtime.link import ControllerLink, check_unwrap_bound
from ..runtime.loop import ControlLoop, RunResult, RunSpec, Stall
from ..runtime.reasons import Fault, FaultReason
from ..runtime.recorder import MCAP_NAME, McapRecorder
from ..runtime.safety import check_plan_matches_model
from ..runtime.states import State
from ..runtime.telemetry import (
    SUMMARY_SCHEMA,
    TELEMETRY_SCHEMA,
    CanLogger,
    FramePreroll,
    Telemetry,
    column_docs,
    percentiles_us,
    state_durations,
    write_summary,
    write_telemetry,
)
from .replay import CONFIG_FILE, replay_section, write_run_config

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_FAULT = 3

GIL_SWITCH_INTERVAL_S = 100e-6
HOST_STALL_EVENTS_KEPT = 20  # summary.json host_stalls.events: the longest ones, by time

if TYPE_CHECKING:
    from ..sim.faults import Fault as SimFault
    from .live import LiveServer

log = logging.getLogger(__name__)
_channel_numbers = itertools.count(1)


@dataclass(frozen=True)
class SafetyProfile:
    """A named adjustment of the YAML's safety values for one kind of run (never silent:
    printed at the start, recorded in ``summary.json`` ``safety_profile``; ``config``
    keeps the YAML's own values)."""

    name: str
    why: str
    sensor_deadline_fraction: float  # at least this fraction of the period
    stall_tolerance_s: float  # the cycle-count budgets cover at least this long

    _BUDGETS = ("sensor_timeout_cycles", "stale_limit_cycles", "overrun_in_a_row")

    def apply(self, cfg: HwConfig) -> HwConfig:
        """``cfg`` with this profile's safety values (each only ever widened)."""
        s = cfg.safety
        stall_cycles = round(self.stall_tolerance_s * cfg.control.rate_hz)
        widened: dict[str, Any] = {
            "sensor_deadline_fraction": max(
                s.sensor_deadline_fraction, self.sensor_deadline_fraction
            )
        }
        widened.update({k: max(getattr(s, k), stall_cycles) for k in self._BUDGETS})
        return dataclasses.replace(cfg, safety=dataclasses.replace(s, **widened))

    def record(self, yaml_cfg: HwConfig) -> dict[str, Any]:
        """``summary.json`` ``safety_profile``: name, why, effective and YAML values."""
        eff = self.apply(yaml_cfg).safety
        keys = ("sensor_deadline_fraction", *self._BUDGETS)
        return {
            "name": self.name,
            "why": self.why,
            "effective": {k: getattr(eff, k) for k in keys},
            "yaml": {k: getattr(yaml_cfg.safety, k) for k in keys},
        }

    def describe(self, yaml_cfg: HwConfig) -> str:
        """One line for the start of a run."""
        r = self.record(yaml_cfg)
        eff, yaml = r["effective"], r["yaml"]
        period_ms = 1e3 / yaml_cfg.control.rate_hz
        budgets = ", ".join(
            f"{k} {eff[k]} (= {eff[k] * period_ms:g} ms; YAML {yaml[k]})" for k in self._BUDGETS
        )
        return (
            f"safety profile: {self.name} (sensor deadline "
            f"{100 * eff['sensor_deadline_fraction']:.0f} % of the period, YAML "
            f"{100 * yaml['sensor_deadline_fraction']:.0f} %; {budgets})"
        )


#: In-process real-time ``--sim`` only. The simulator is a Python thread sharing the GIL:
#: it answers a SYNC in ≈ 0.3 ms, up to ≈ 1 ms on a loaded machine — later than the
#: robot's IMU and drives. And while whole-process freezes pause the simulated time
#: (SimTimeClock), one thread alone can still be descheduled while the other runs (the
#: simulator misses a few SYNCs, the loop wakes late): the cycle-count budgets cover
#: 40 ms of that. The simulated drives' own watchdog (drive.watchdog_s) is unchanged.
SIM_INPROCESS = SafetyProfile(
    name="sim-inprocess",
    why="the in-process simulator thread shares the GIL: it answers later than the "
    "robot's nodes and is sometimes descheduled alone for a few cycles",
    sensor_deadline_fraction=0.8,
    stall_tolerance_s=0.04,
)


@dataclass
class SessionOptions:
    """What a session runs: config, run spec, mode, bus or simulator, faults, logging."""

    cfg: HwConfig
    spec: RunSpec
    mode: str = "run"  # "run" (plan) or "balance"
    plan_path: str | None = None  # default: the plan's own source file
    sim: bool = False
    sim_faults: Sequence[SimFault | str] = ()  # parsed faults (split_faults) or their text
    seed: int | None = None
    interface: str | None = None
    channel: str | None = None
    log_dir: Path = Path("runs")
    run_name: str | None = None
    rt: rtsetup.RtOptions | None = None
    status: TextIO | None = None  # live status line (a tty), None = off
    install_signal_handlers: bool = True
    # sim only: run the real-time loop logic on this clock with the simulator polled
    # inline (not on its own thread). SimulatedClock: deterministic timing tests;
    # MonotonicClock: the benchmark's compute time without GIL contention.
    clock: SimulatedClock | MonotonicClock | None = None
    mcap: bool = True  # write run.mcap (docs/DESIGN.md §6.7)
    live: tuple[str, int] | None = None  # (host, port): serve the channels (Foxglove WebSocket)
    live_rate_hz: float = 50.0


@dataclass
class SessionResult:
    """A finished session: its run dir, summary, loop result and exit code."""

    run_dir: Path
    summary: dict[str, Any]
    result: RunResult
    exit_code: int
    robot: Any = None  # the SimulatedRobot (truth for tests), None on a real bus
    telemetry: Telemetry | None = None
    extras: dict[str, Any] = field(default_factory=dict)


def parse_stall(text: str) -> Stall:
    """``stall@T:ms=X[,duration=S][,every=N]`` (controller-side fault) → :class:`Stall`."""
    head, _, args = text.partition(":")
    _, _, at_text = head.partition("@")
    syntax = (
        "expected stall@T:ms=X[,duration=S][,every=N] with 0 ≤ T ≤ 86400, 0 < X ≤ 1000, "
        "S > 0, 1 ≤ N ≤ 1000000"
    )
    try:
        at = float(at_text) if at_text.strip() else 0.0
        kv = dict(part.split("=", 1) for part in args.split(",") if part.strip())
        ms = float(kv.pop("ms"))
        duration = float(kv.pop("duration", "inf"))
        every = int(kv.pop("every", "1"))
    except (ValueError, KeyError):
        raise UsageError(f"--fault {text!r}: {syntax}") from None
    if kv:
        raise UsageError(f"--fault {text!r}: unknown argument {next(iter(kv))!r} for stall")
    if not (0 <= at <= 86400 and 0 < ms <= 1000 and duration > 0):  # NaN fails too
        raise UsageError(f"--fault {text!r}: {syntax}")
    if not 1 <= every <= 1_000_000:
        raise UsageError(f"--fault {text!r}: {syntax}")
    return Stall(at_s=at, ms=ms, until_s=at + duration, every=every)


def split_faults(
    texts: Sequence[str], cfg: HwConfig, *, sim: bool
) -> tuple[tuple[Stall, ...], tuple[SimFault, ...]]:
    """Controller-side stalls vs simulator faults, each parsed once, before anything starts."""
    from ..sim.faults import parse_fault

    stalls: list[Stall] = []
    sim_faults: list[SimFault] = []
    for text in texts:
        kind = text.strip().split("@", 1)[0].split(":", 1)[0].strip().lower()
        if kind == "stall":
            stalls.append(parse_stall(text))
            continue
        if not sim:
            raise UsageError(
                f"--fault {text!r}: {kind} is injected by the simulator; add --sim "
                "(only 'stall' works on a real bus)"
            )
        sim_faults.append(parse_fault(text, cfg))  # UsageError with the details on a bad spec
    return tuple(stalls), tuple(sim_faults)


def make_run_dir(log_dir: Path | str, name: str) -> Path:
    """Create and return a fresh ``<log_dir>/<YYYYmmdd-HHMMSS>-<name>[-n]`` directory."""
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    for n in itertools.count(1):
        d = log_dir / (f"{stamp}-{name}" if n == 1 else f"{stamp}-{name}-{n}")
        try:
            d.mkdir()
        except FileExistsError:
            continue
        return d
    raise AssertionError("unreachable")


def bus_load(codec: Codec, cfg: HwConfig) -> dict[str, Any]:
    """Bus load of this robot's cycle schedule at its rate and bitrate (protocol/schedule;
    a drive profile's own frames: protocol/profiles)."""
    if cfg.drives.profile == "odrive":
        from ..protocol.profiles import odrive

        return odrive.bus_load(codec, cfg)
    if cfg.drives.profile == "cia402":
        from ..protocol.profiles import cia402

        return cia402.bus_load(codec, cfg)
    return codec.schedule.bus_load(
        codec, cfg.control.rate_hz, cfg.can.bitrate, len(cfg.can.nodes), cfg.can.heartbeat_period_s
    )


class _StatusLine(threading.Thread):
    """Live one-line status on a terminal, read from the telemetry buffers (never the loop)."""

    def __init__(
        self,
        out: TextIO,
        tel: Telemetry,
        clock: SimTimeClock | None = None,
        period_s: float = 0.25,
    ) -> None:
        super().__init__(name="ballbot-status", daemon=True)
        self._out = out
        self._tel = tel
        self._clock = clock
        self._period_s = period_s
        self.stop_event = threading.Event()
        self.overruns = 0

    def run(self) -> None:
        while not self.stop_event.wait(self._period_s):
            self._print()
        self._print()
        self._out.write("\n")
        self._out.flush()

    def _print(self) -> None:
        n = self._tel.n
        if n == 0:
            return
        a = self._tel.views
        i = n - 1
        state = State(a["state"][i]).name
        tilt = math.degrees(max(abs(a["phi_x"][i]), abs(a["phi_y"][i])))
        lo = max(0, n - 500)
        late = self._tel.column("lateness_ns")[lo:n]
        late_us = float(late.max()) / 1e3 if late.size else 0.0
        skipped = int(np.count_nonzero(self._tel.column("skipped_periods")[:n]))
        c = self._clock
        stalled = ""
        if c is not None and c.stall_count:  # plain int reads: consistent enough for display
            stalled = (
                f"host stalled {c.longest_stall_ns / 1e6:.0f} ms at t = "
                f"{c.longest_stall_at_ns * 1e-9:.1f} s — simulated time paused "
                f"({c.stall_count}×) "
            )
        self._out.write(
            f"\r{state:<7} t={a['t'][i]:7.2f}s pos=({a['pos_x'][i]:+.3f},{a['pos_y'][i]:+.3f}) m "
            f"tilt={tilt:4.2f}° I=({a['current_cmd_x'][i]:+5.2f},{a['current_cmd_y'][i]:+5.2f}) A "
            f"late≤{late_us:6.0f}µs overruns={skipped} {stalled}  "
        )
        self._out.flush()


def _serve(robot: Any, stop: threading.Event, clock: SimTimeView | None) -> None:
    """The simulator thread: ``robot.run`` until ``stop``; on simulated time its receive
    waits are bounded well below the clock's stall threshold (an idle simulator never
    looks frozen), and it leaves the clock when it ends, however it ends."""
    if clock is None:
        robot.run(stop)
        return
    try:
        robot.run(stop, max_wait_s=clock.max_wait_s)
    finally:
        clock.leave()


def run_session(opts: SessionOptions) -> SessionResult:
    """Run one controller session (real bus or simulated) and write its run dir."""
    cfg = opts.cfg
    spec = opts.spec
    if spec.plan is not None and opts.plan_path is None and spec.plan.source:
        opts = dataclasses.replace(opts, plan_path=spec.plan.source)
    if spec.plan is not None:  # a plan is only valid for the model and rate it was made for
        check_plan_matches_model(spec.plan.meta, cfg, opts.plan_path or "plan")
    # In-process real time (the simulator on its own thread): simulated time that pauses
    # while the whole process is frozen, shared by the loop and the simulator, and the
    # sim-inprocess safety profile. Lockstep, vcan and the robot keep the monotonic clock
    # and the YAML's values: there a stall is real.
    sim_time = opts.sim and not spec.lockstep and opts.clock is None
    profile = SIM_INPROCESS if sim_time else None
    sim_clock = SimTimeClock() if sim_time else None
    loop_time = sim_clock.view("loop") if sim_clock is not None else None
    sim_view = sim_clock.view("sim") if sim_clock is not None else None
    if profile is not None:
        log.info("%s", profile.describe(cfg))
        cfg = profile.apply(cfg)  # the loop's values; opts.cfg (the YAML's) is recorded
    codec = Codec.from_config(cfg)
    if opts.sim:
        interface = "virtual"
        channel = opts.channel or f"ballbot-sim-{os.getpid()}-{next(_channel_numbers)}"
    else:
        interface = opts.interface
        channel = opts.channel
    drive_profile = adapter_for(cfg)  # None: native (docs/DESIGN.md §9.1)
    if drive_profile is None:  # before any bus is opened or file written; the YAML's
        # values (the in-process profile's longer timeouts run on sim time, which pauses
        # with the host: the ball does not move in a freeze)
        check_unwrap_bound(opts.cfg, codec)
    wanted = codec.schedule.controller_rx_ids(codec, cfg.can.nodes)
    if drive_profile is not None:
        wanted = sorted(set(wanted) | set(drive_profile.rx_ids))
    iface_eff = interface or cfg.can.interface
    filters = id_filters(wanted) if iface_eff == "socketcan" else None
    # The controller never needs its own frames back (with them, socketcan could not tell
    # ours from another local process's: both arrive with is_rx False — see link.py).
    # In-process lockstep: every handle on the lockstep transport (docs/DESIGN.md §5.8).
    shared = opts.sim and spec.lockstep
    bus = open_bus(
        cfg.can,
        interface=interface,
        channel=channel,
        receive_own_messages=False,
        can_filters=filters,
        lockstep=shared,
    )
    closers: list[Any] = [bus]
    robot = None
    sim_thread: threading.Thread | None = None
    sim_stop = threading.Event()
    logger: CanLogger | None = None
    recorder: McapRecorder | None = None
    live: LiveServer | None = None
    mcap_error: str | None = None
    status: _StatusLine | None = None
    old_handlers: dict[int, Any] = {}
    steps: list[rtsetup.RtStep] = []
    result: RunResult | None = None
    error: BaseException | None = None
    run_dir: Path | None = None
    log_error: str | None = None
    tel = Telemetry(spec.capacity(cfg))
    link = ControllerLink(bus, codec, cfg, own_messages=False, profile=drive_profile)
    try:
        log_bus = open_bus(cfg.can, interface=interface, channel=channel, lockstep=shared)
        closers.append(log_bus)
        # Read from now on: the bring-up's frames belong in can.log (runtime/telemetry.py).
        preroll = FramePreroll(log_bus)
        closers.insert(closers.index(log_bus), preroll)  # stopped before its handle
        if opts.sim:
            from ..sim.nodes import SimulatedRobot

            robot_bus = open_bus(cfg.can, interface="virtual", channel=channel, lockstep=shared)
            closers.append(robot_bus)
            robot = SimulatedRobot(
                robot_bus,
                cfg,
                # With a SimulatedClock the simulator is polled like in lockstep (its time
                # advances one period per SYNC) while the loop runs its real-time logic.
                lockstep=spec.lockstep or opts.clock is not None,
                faults=opts.sim_faults,
                seed=opts.seed,
                codec=codec,
                truth_rows=tel.capacity,
                **({"clock": sim_view.now_s} if sim_view is not None else {}),
            )
        # The drive profile's non-cyclic bring-up, before anything exists on disk: a drive
        # whose own watchdog is off is refused here (nothing armed, nothing written).
        bring_poll = robot.poll if robot is not None else None
        bring_up = link.bring_up(poll=bring_poll)
        if cfg.drives.profile == "cia402":
            from ..protocol.profiles.cia402 import supervision_problems

            refused = supervision_problems(bring_up)
            if refused:
                raise FaultError("refusing to arm: " + "; ".join(refused))
        elif drive_profile is not None:
            problems = watchdog_problems(bring_up, cfg)
            refused = [p for p in problems if not p.endswith(UNREAD)]
            if refused:
                raise FaultError("refusing to arm: " + "; ".join(refused))
            for p in problems:
                log.warning("%s", p)
        # From the moment the run dir exists a SIGINT/SIGTERM is the run's controlled stop
        # (held until the loop exists, then handed to it): never a half-made run dir.
        stop_pending: list[str] = []
        loop_ref: list[ControlLoop] = []

        def on_signal(signum: int, _frame: Any) -> None:
            why = signal.Signals(signum).name
            if loop_ref:
                loop_ref[0].request_stop(why)
            else:
                stop_pending.append(why)

        if opts.install_signal_handlers and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, on_signal)
        if opts.live is not None:  # before the run dir: a port in use is bad input (exit 2)
            from .live import LiveServer

            live = LiveServer(*opts.live, rate_hz=opts.live_rate_hz)
            closers.append(_Stopper(live))
            log.info("live view: %s (Foxglove: Open connection → Foxglove WebSocket)", live.url)
        name = opts.run_name or (Path(opts.plan_path).stem if opts.plan_path else opts.mode)
        run_dir = make_run_dir(opts.log_dir, name)
        chan_name = str(channel or cfg.can.channel)
        if opts.mcap or live is not None:
            recorder = McapRecorder(
                run_dir / MCAP_NAME if opts.mcap else None,
                tel,
                codec,
                rate_hz=cfg.control.rate_hz,
                r_ball_m=cfg.model.r_ball_m,
                plan=spec.plan,
                fault_text=lambda: str(loop_ref[0].sm.fault_reason) if loop_ref else "",
                # lockstep: encoded and written by a child process, off this process's GIL
                # (docs/DESIGN.md §6.7); in real time (and for the live view) on a thread
                process=spec.lockstep and live is None,
            )
            if live is not None:
                live.set_channels(recorder.channels)
                recorder.add_sink(live.publish)
        logger = CanLogger(
            log_bus,
            run_dir / "can.log",
            chan_name,
            tap=recorder.frames if recorder is not None else None,
            preroll=preroll,
        )
        clock: Any = None if spec.lockstep else (opts.clock or loop_time or MonotonicClock())
        polled = spec.lockstep or opts.clock is not None
        poll = robot.poll if (robot is not None and polled) else None
        loop = ControlLoop(cfg, link, spec, tel, poll=poll, clock=clock)
        loop_ref.append(loop)
        if stop_pending:
            loop.request_stop(stop_pending[0])
        if robot is not None and poll is None:
            sim_thread = threading.Thread(
                target=_serve, args=(robot, sim_stop, sim_view), name="ballbot-sim", daemon=True
            )
            sim_thread.start()
        if opts.status is not None:
            status = _StatusLine(opts.status, tel, sim_clock)
            status.start()
        if not spec.lockstep:
            # Threads waiting in recv() get the GIL back only at the interpreter's switch
            # interval (5 ms by default: 2.5 periods at 500 Hz) while another thread (the
            # in-process simulator, the CAN logger) runs Python code.
            steps.append(rtsetup.set_switch_interval(GIL_SWITCH_INTERVAL_S))
        if opts.rt is not None:
            steps += rtsetup.apply(opts.rt)
            helpers = [("canlog", logger.native_id)]
            if recorder is not None:
                helpers.append(("mcap", recorder.native_id))
            if live is not None:
                helpers.append(("live", live.native_id))
            if sim_thread is not None:
                helpers.insert(0, ("sim", sim_thread.native_id))
            if status is not None:
                helpers.append(("status", status.native_id))
            steps += rtsetup.helper_threads(helpers, opts.rt.priority)
            for s in steps:
                if not s.ok and "not requested" not in s.detail:
                    log.warning("real-time set-up: %s %s", s.name, s.detail)
        # Lockstep: the cyclic gc off for the loop, the start-up heap (config, DBC, plan,
        # numpy …) frozen out of its sight, as the RT set-up does for a real-time loop
        # (§5.6): its passes cost ≈ 5 % of a lockstep cycle (docs/DESIGN.md §5.8), and the
        # loop makes no cyclic garbage. The RT set-up, when on, has done it already.
        gc_off = spec.lockstep and gc.isenabled()
        try:
            if sim_clock is not None:
                sim_clock.begin()  # host stalls count from here (not the set-up's)
            if gc_off:
                gc.freeze()
                gc.disable()
            result = loop.run()
        finally:
            if gc_off:
                gc.enable()
                gc.unfreeze()
            if loop_time is not None:
                loop_time.leave()  # the simulator's time no longer waits for the loop
            rtsetup.restore(steps)
    except BaseException as exc:  # written up below, re-raised after the run dir is complete
        error = exc
    finally:
        if status is not None:
            status.stop_event.set()
            status.join(timeout=1.0)
        if sim_thread is not None:
            sim_stop.set()
            sim_thread.join(timeout=2.0)
        if logger is not None:
            try:
                logger.stop()
            except Exception as exc:  # the run's other files still get written
                log_error = f"can.log not written ({_why(exc)}, {logger.frames_lost} frames lost)"
        if recorder is not None:  # after the CAN logger: its last frames come through its tap
            # a writer process (lockstep) finishes run.mcap while telemetry.npz is written;
            # _stop_recorder() below waits for it (docs/DESIGN.md §6.7)
            recorder.begin_stop()
            if recorder.writer_pid is None:
                mcap_error = _stop_recorder(recorder)
                recorder = None
        if live is not None:
            live.stop()
    if run_dir is None:  # failed before anything was started: nothing to write
        if recorder is not None:
            _stop_recorder(recorder)
        _restore_handlers(old_handlers)
        for b in closers:
            with contextlib.suppress(Exception):
                b.shutdown()
        assert error is not None
        raise error
    if result is None:
        result = RunResult(
            cycles=tel.n,
            state=State.FAULT,
            end_reason="internal_error",
            fault_reason=Fault(FaultReason.INTERNAL_ERROR, f"{type(error).__name__}: {error}"),
            fault_cycle=tel.n,
            final_position_error_m=math.nan,
            overruns=int(np.count_nonzero(tel.column("skipped_periods"))),
            skipped_periods=int(tel.column("skipped_periods").sum()),
            wall_s=math.nan,
        )
    # A full disk must not turn a completed run into a crash: each record is written on
    # its own (atomically: a failed one leaves no temp file), what is missing is listed in
    # summary.json (if that fits) and the result, and the exit code says so.
    tel_error: str | None = None
    try:
        arrays = tel.arrays()
        meta = {
            "schema": TELEMETRY_SCHEMA,
            "rate_hz": cfg.control.rate_hz,
            "lockstep": spec.lockstep,
            "sim": opts.sim,
            "mode": opts.mode,
            "plan": opts.plan_path,
            "cyclic_messages": list(codec.schedule.answers),
            "states": [s.name for s in State],
            "columns": column_docs(),
        }
        try:
            write_telemetry(run_dir / "telemetry.npz", arrays, meta)
        except OSError as exc:
            tel_error = f"telemetry.npz not written ({_why(exc)})"
        if recorder is not None:  # the writer process: run.mcap is complete (or not) now
            mcap_error = _stop_recorder(recorder)
            recorder = None
        lost = [e for e in (log_error, mcap_error, tel_error) if e]
        summary = build_summary(opts, result, tel, codec, link, steps, robot, channel)
        summary["safety_profile"] = profile.record(opts.cfg) if profile is not None else None
        summary["host_stalls"] = (
            host_stalls_summary(sim_clock, opts.cfg) if sim_clock is not None else None
        )
        summary["can_log"] = log_error or "can.log"
        summary["frames"]["logged"] = logger.frames if logger is not None else 0
        summary["replay"] = replay_section(opts, iface_eff)  # what `ballbot-rt replay` needs
        summary["mcap"] = (mcap_error or MCAP_NAME) if opts.mcap else None
        summary["live"] = live.stats() if live is not None else None
        summary["live_dropped"] = live.dropped if live is not None else None
        if lost:
            summary["records_incomplete"] = list(lost)
        try:
            write_summary(run_dir / "summary.json", summary)
        except OSError as exc:
            lost.append(f"summary.json not written ({_why(exc)})")
        try:  # last: the run's own records come first on a full disk
            write_run_config(run_dir, opts.cfg)
        except OSError as exc:
            lost.append(f"{CONFIG_FILE} not written ({_why(exc)})")
    finally:
        if recorder is not None:  # failed above: the writer process does not outlive the run
            _stop_recorder(recorder)
        # The loop's handlers (a stop request, harmless now) stay until the records are
        # written: a signal must not interrupt the write-up.
        _restore_handlers(old_handlers)
        for b in closers:
            with contextlib.suppress(Exception):
                b.shutdown()
    if error is not None:
        raise error
    code = EXIT_FAULT if result.state is State.FAULT else EXIT_OK
    if lost and code == EXIT_OK:
        code = EXIT_RECORDS_INCOMPLETE
    res = SessionResult(run_dir, summary, result, code, robot=robot, telemetry=tel)
    res.extras["records_incomplete"] = lost
    return res


def _stop_recorder(recorder: McapRecorder) -> str | None:
    """Wait for run.mcap to be complete; what is missing if it could not be written."""
    try:
        recorder.stop()
    except Exception as exc:
        return f"{MCAP_NAME} not written ({_why(exc)})"
    return None


class _Stopper:
    """A closer (``shutdown()``) for the live server, on the paths that never reach its stop."""

    def __init__(self, server: Any) -> None:
        self._server = server

    def shutdown(self) -> None:
        self._server.stop()


def _restore_handlers(old_handlers: dict[int, Any]) -> None:
    for sig, handler in old_handlers.items():
        signal.signal(sig, handler)


def _why(exc: BaseException) -> str:
    """``No space left on device`` rather than ``[Errno 28] … : '/path/…tmp-x'``."""
    return (exc.strerror if isinstance(exc, OSError) and exc.strerror else None) or (
        f"{type(exc).__name__}: {exc}"
    )


def build_summary(
    opts: SessionOptions,
    result: RunResult,
    tel: Telemetry,
    codec: Codec,
    link: ControllerLink,
    steps: list[rtsetup.RtStep],
    robot: Any,
    channel: str | None,
) -> dict[str, Any]:
    """summary.json's dict: outcome, errors [m], tilt [°], current [A], timing [µs], bus load."""
    cfg = opts.cfg
    spec = opts.spec
    a = tel.arrays()
    n = tel.n
    period_s = cfg.control.period_s
    state = a["state"]
    balancing = (state >= State.BALANCE) & (state <= State.STOP)
    tracking = (state == State.TRACK) | (state == State.HOLD)
    err = np.hypot(*(a["pos"] - a["pos_ref"]).T) if n else np.zeros(0)
    tilt_deg = np.degrees(np.abs(a["phi"])).max(axis=1) if n else np.zeros(0)
    limit_a = cfg.control.current_headroom * cfg.limits.max_current_a
    plan = spec.plan
    sim_s = n * period_s
    wall = result.wall_s
    summary: dict[str, Any] = {
        "schema": SUMMARY_SCHEMA,
        "mode": opts.mode,
        "plan": opts.plan_path,
        "hw_config": cfg.source,
        "sim": opts.sim,
        "lockstep": spec.lockstep,
        "channel": channel or cfg.can.channel,
        "interface": "virtual" if opts.sim else (opts.interface or cfg.can.interface),
        "sim_faults": [f if isinstance(f, str) else f.origin for f in opts.sim_faults],
        "stalls": [dataclasses.asdict(s) for s in spec.stalls],
        "seed": opts.seed if opts.seed is not None else cfg.sim.seed,
        "end": result.end_reason,
        "final_state": result.state.name,
        "fault": (
            {
                "reason": result.fault_reason,
                "cycle": result.fault_cycle,
                "t_s": float(a["t"][result.fault_cycle]) if 0 <= result.fault_cycle < n else None,
            }
            if result.state is State.FAULT
            else None
        ),
        "cycles": n,
        "duration_s": float(a["t"][-1]) if n else 0.0,
        "overruns": result.overruns,
        "skipped_periods": result.skipped_periods,
        "final_position_error_m": result.final_position_error_m,
        "max_tracking_error_m": float(err[tracking].max()) if tracking.any() else None,
        "max_tilt_deg": float(tilt_deg[balancing].max()) if balancing.any() else None,
        "plan_max_tilt_deg": float(np.degrees(np.abs(plan.phi)).max()) if plan else None,
        "max_current_a": float(np.abs(a["current_cmd"]).max()) if n else 0.0,
        "current_limit_a": limit_a,
        "final_position_m": a["pos"][-1].tolist() if n else None,
        "state_durations_s": state_durations(state, period_s),
        # lockstep runs on simulated time: its wall-clock columns are 0, not measurements
        "timing_us": {
            "wake_lateness": percentiles_us(a["lateness_ns"][: 0 if spec.lockstep else n]),
            "collect": percentiles_us(a["collect_ns"][: 0 if spec.lockstep else n]),
            "compute": percentiles_us(a["compute_ns"][: 0 if spec.lockstep else n]),
            "note": "lockstep: simulated time, see real_time_factor" if spec.lockstep else "",
        },
        "frames": {
            "received": link.rx_total,
            "late": int(a["frames_late"].sum()),
            "missing": int(a["frames_missing"].sum()),
            "crc_errors": link.crc_errors_total,
            "unknown": link.unknown_total,
            "tx_errors": link.tx_errors_total,
        },
        "bus_load": bus_load(codec, cfg),
        "rt_setup": [s.as_dict() for s in steps],
        "wall_s": wall,
        "real_time_factor": (sim_s / wall) if wall and math.isfinite(wall) and wall > 0 else None,
        "settle_s": spec.settle_s,
        "hold_s": spec.hold_s,
        "feedforward": (cfg.control.feedforward if spec.feedforward is None else spec.feedforward),
        "config": config_to_dict(cfg),
    }
    if robot is not None:
        summary["sim_truth"] = {
            "position_m": list(robot.plant.world_position_m()),
            # heading in [−180°, 180°) and the whole turn since the start (counts turns)
            "yaw_deg": (math.degrees(robot.plant.yaw_rad()) + 180.0) % 360.0 - 180.0,
            "yaw_turned_deg": math.degrees(robot.plant.yaw_rad()) - cfg.sim.initial_yaw_deg,
            **sim_truth_tracking(robot, a, tracking),
            "fallen": bool(robot.fallen),
            "drives_enabled": [bool(d.enabled) for d in robot.drives],
            "stats": dict(robot.stats),
        }
    return summary


def sim_truth_tracking(
    robot: Any, a: dict[str, np.ndarray], tracking: np.ndarray
) -> dict[str, Any]:
    """The plan judged by the plant (docs/DESIGN.md §8.7): its world position at each SYNC,
    relative to where it stood at the controller's origin cycle (the first with every answer
    fresh), against the cycle's ``pos_ref`` — max over TRACK/HOLD, and at the last HOLD cycle."""
    n = len(a["t"])
    truth = robot.truth_pos_m
    fresh = np.flatnonzero(a["valid_mask"][:n] == (1 << len(robot.codec.schedule.answers)) - 1)
    if n == 0 or truth.shape[0] < n or robot.sync_count < n or fresh.size == 0:
        return {"max_tracking_error_m": None, "final_position_error_m": None, "origin_m": None}
    origin = truth[fresh[0]]
    err = np.hypot(*(truth[:n] - origin - a["pos_ref"]).T)
    hold = np.flatnonzero(a["state"] == State.HOLD)
    return {
        "origin_m": origin.tolist(),
        "max_tracking_error_m": float(err[tracking].max()) if tracking.any() else None,
        "final_position_error_m": float(err[hold[-1]]) if hold.size else None,
    }


def host_stalls_summary(clock: SimTimeClock, cfg: HwConfig) -> dict[str, Any]:
    """``summary.json`` ``host_stalls``: whole-process freezes the simulated time skipped."""
    events = clock.stalls()
    kept = sorted(sorted(events, key=lambda e: -e[1])[:HOST_STALL_EVENTS_KEPT])
    longest_s = clock.longest_stall_ns * 1e-9
    at_s = clock.longest_stall_at_ns * 1e-9
    watchdog_s = cfg.drive.watchdog_s
    warning = None
    if longest_s > watchdog_s:
        # On a robot the drives keep time while the computer stalls: their watchdog trips.
        warning = (
            f"would have faulted on hardware: host stalled {1e3 * longest_s:.0f} ms at "
            f"t = {at_s:.1f} s, longer than drive.watchdog_s ({1e3 * watchdog_s:g} ms)"
        )
    return {
        "clock": "simulated time: stops while the host has frozen the loop or simulator thread",
        "threshold_ms": clock.stall_threshold_ns / 1e6,
        "count": clock.stall_count,
        "total_ms": clock.stall_total_ns / 1e6,
        "longest_ms": 1e3 * longest_s,
        "longest_at_s": at_s if clock.stall_count else None,
        "longest_frozen": clock.longest_who() or None,
        "events": [{"at_s": a, "ms": 1e3 * d, "frozen": who} for a, d, who in kept],
        "events_not_listed": clock.stall_count - len(kept),
        "warning": warning,
    }


def host_stall_lines(summary: dict[str, Any]) -> list[str]:
    """Lines for the printed result: host stalls and the safety profile (may be none)."""
    lines = []
    hs = summary.get("host_stalls")
    if hs and hs["count"]:
        more = f" ({hs['count']} stalls, {hs['total_ms']:.0f} ms in all)" if hs["count"] > 1 else ""
        lines.append(
            f"  host stalled {hs['longest_ms']:.0f} ms at t = {hs['longest_at_s']:.1f} s "
            f"({hs['longest_frozen']}) — simulated time paused{more}"
        )
        if hs["warning"]:
            lines.append(f"  warning: {hs['warning']}")
    prof = summary.get("safety_profile")
    if prof:
        lines.append(f"  safety profile {prof['name']} (summary.json safety_profile)")
    return lines
