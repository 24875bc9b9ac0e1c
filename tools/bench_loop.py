#!/usr/bin/env python3
"""Benchmark of the on-board loop (docs/DESIGN.md §5). Not a test: prints numbers.

    .venv/bin/python tools/bench_loop.py [--seconds S] [--no-rt]

1. Per-cycle compute time (frames in → commands sent: safety, state machine, control,
   encode, send) p50/p99 at 500 Hz and 1 kHz, real-time ``balance`` with the best-effort
   RT set-up (SCHED_FIFO where permitted): (a) the simulator polled inline on the loop
   thread — the loop's own cost; (b) the simulator on its own thread (``--sim``), which
   shares the GIL with the loop. Target: p99 ≤ 10 % of the period at 1 kHz.
2. Wake-up lateness p50/p99 of this loop's absolute-deadline sleep vs a naive
   ``time.sleep(period)`` loop, same thread, same priority, same dummy work per cycle,
   back to back in this run. For the naive loop also the drift from the ideal schedule.
3. Lockstep real-time factor of ``run --plan plans/1m_diag.npz --sim --lockstep`` (target
   ≥ 50×, issue 13; run.mcap and can.log written as by the CLI; the best of 3 runs), with
   the share of wall time spent in the lockstep bus's ``send`` (a fourth run, timed;
   ``ballbot_rt.protocol.inproc.LockstepBus``: one shared frame per send, docs/DESIGN.md
   §5.8).
4. Bus load per cycle from the DBC's DLCs (nominal and worst-case bit stuffing).
5. SYNC → command time p50/p99 (collect + compute: SYNC sent → both commands sent) at
   500 Hz, the time by which a real drive's command lags the samples it was computed
   from — the default of ``sim.command_delay_s`` (docs/DESIGN.md §4.7). ``--latency``
   runs only this section.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from ballbot_rt import native_modules  # noqa: E402
from ballbot_rt.app.session import SessionOptions, run_session  # noqa: E402
from ballbot_rt.config import load_config  # noqa: E402
from ballbot_rt.planner.planfile import load_plan  # noqa: E402
from ballbot_rt.protocol.codec import Codec  # noqa: E402
from ballbot_rt.runtime import rtsetup  # noqa: E402
from ballbot_rt.runtime.clocks import MonotonicClock  # noqa: E402
from ballbot_rt.runtime.loop import RunSpec  # noqa: E402


def pct(values_us: np.ndarray) -> str:
    if values_us.size == 0:
        return "—"
    return (
        f"p50 {np.percentile(values_us, 50):7.1f} µs   p99 {np.percentile(values_us, 99):7.1f} µs"
    )


def compute_at(
    rate_hz: float, seconds: float, rt: rtsetup.RtOptions | None, log_dir: Path, *, inline: bool
):
    """``inline``: the simulator is polled on the loop thread between the loop's steps (its
    time advances one period per SYNC) while the loop keeps real deadlines — the loop's
    own compute time, without the GIL contention of an in-process simulator thread that
    a robot does not have. Otherwise the simulator runs on its own thread (``--sim``)."""
    cfg = load_config()
    # The plan-free balance run works at any rate (a plan is made for one rate).
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, rate_hz=rate_hz))
    spec = RunSpec(plan=None, balance_duration_s=seconds, lockstep=False)
    res = run_session(
        SessionOptions(
            cfg=cfg,
            spec=spec,
            mode="balance",
            sim=True,
            log_dir=log_dir,
            rt=rt,
            install_signal_handlers=False,
            clock=MonotonicClock() if inline else None,
        )
    )
    a = res.telemetry.arrays()
    bal = a["state"] >= 2
    return res, a["compute_ns"][bal] / 1e3, a["lateness_ns"][bal] / 1e3, a["collect_ns"][bal] / 1e3


def sync_to_command(seconds: float, rt: rtsetup.RtOptions | None, log_dir: Path) -> None:
    """Section 5: SYNC sent → commands sent, per cycle, both simulator placements."""
    print("\n## SYNC → command (collect + compute), 500 Hz, in-process bus")
    for inline, title in ((True, "simulator inline"), (False, "simulator on its own thread")):
        _res, comp, _late, coll = compute_at(500.0, seconds, rt, log_dir, inline=inline)
        print(f"   {title:<28} {pct(comp + coll)}")


def sleep_comparison(rate_hz: float, seconds: float, work_us: float) -> dict[str, np.ndarray]:
    period_ns = round(1e9 / rate_hz)
    n = int(seconds * rate_hz)
    work_ns = int(work_us * 1e3)

    def work() -> None:
        end = time.monotonic_ns() + work_ns
        while time.monotonic_ns() < end:
            pass

    # this loop: absolute deadlines, MonotonicClock.sleep_until_ns
    late = np.zeros(n)
    t0 = time.monotonic_ns() + period_ns
    for k in range(n):
        deadline = t0 + k * period_ns
        MonotonicClock.sleep_until_ns(deadline)
        late[k] = time.monotonic_ns() - deadline
        work()
    # naive: time.sleep(period) after the work; lateness against the ideal schedule
    naive_wake = np.zeros(n)
    naive_over = np.zeros(n)
    t0 = time.monotonic_ns()
    for k in range(n):
        before = time.monotonic_ns()
        time.sleep(period_ns * 1e-9)
        now = time.monotonic_ns()
        naive_over[k] = now - before - period_ns
        naive_wake[k] = now
        work()
    ideal = t0 + period_ns * np.arange(1, n + 1)
    return {
        "abs_late_us": late / 1e3,
        "naive_oversleep_us": naive_over / 1e3,
        "naive_drift_ms": (naive_wake - ideal) / 1e6,
    }


def lockstep_rtf(log_dir: Path, runs: int = 3) -> tuple[float, float, float, int, float]:
    """(best real-time factor of ``runs`` runs, send's share of the wall time, µs per cycle of
    the best run, sends, best factor of the whole session: set-up and write-up included). The share comes from one more run with ``LockstepBus.send`` timed:
    the timing wrapper's own cost (a Python call around a compiled one, 6 a cycle) stays out
    of the factor."""
    from ballbot_rt.protocol.inproc import LockstepBus

    cfg = load_config()
    plan = load_plan(REPO / "plans" / "1m_diag.npz", rate_hz=cfg.control.rate_hz)

    def run() -> tuple[float, int, float]:
        t0 = time.perf_counter()
        res = run_session(
            SessionOptions(
                cfg=cfg,
                spec=RunSpec(plan=plan, lockstep=True),
                plan_path="plans/1m_diag.npz",
                sim=True,
                log_dir=log_dir,
                install_signal_handlers=False,
            )
        )
        return res.result.wall_s, res.result.cycles, time.perf_counter() - t0

    results = [run() for _ in range(max(1, runs))]
    wall, cycles, _ = min(results)
    session_s = min(r[2] for r in results)  # set-up, loop and write-up (can.log, run.mcap)
    spent = [0.0, 0]
    orig = LockstepBus.send
    perf = time.perf_counter

    def timed_send(self, msg, timeout=None):  # type: ignore[no-untyped-def]
        t = perf()
        try:
            return orig(self, msg, timeout)
        finally:
            spent[0] += perf() - t
            spent[1] += 1

    LockstepBus.send = timed_send  # type: ignore[method-assign]  # measurement only
    try:
        timed_wall, _, _ = run()
    finally:
        LockstepBus.send = orig  # type: ignore[method-assign]
    sim_s = cycles * cfg.control.period_s
    return sim_s / wall, spent[0] / timed_wall, wall / cycles * 1e6, spent[1], sim_s / session_s


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=5.0, help="real-time run length per rate")
    ap.add_argument("--no-rt", action="store_true", help="skip SCHED_FIFO")
    ap.add_argument(
        "--bus-load", action="store_true", help="print only the bus-load tables (no timing runs)"
    )
    ap.add_argument("--latency", action="store_true", help="only the SYNC → command section")
    args = ap.parse_args()
    if args.bus_load:
        print_native_bus_load()
        print_odrive_bus_load()
        print_cia402_bus_load()
        return 0
    rt = None if args.no_rt else rtsetup.RtOptions(priority=50, lock_memory=False, gc_freeze=True)
    print(f"# bench_loop  (python {sys.version.split()[0]}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.2f})")  # fmt: skip
    if args.latency:
        with tempfile.TemporaryDirectory() as tmp:
            sync_to_command(args.seconds, rt, Path(tmp))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = Path(tmp)
        comp500 = None
        for inline, title in (
            (True, "loop compute time (frames in → commands out), simulator polled inline"),
            (False, "real-time --sim: simulator on its own thread (shares the GIL)"),
        ):
            print(f"\n## {title}")
            for rate in (500.0, 1000.0):
                res, comp, late, coll = compute_at(rate, args.seconds, rt, log_dir, inline=inline)
                if inline and rate == 500.0:
                    comp500 = comp
                period_us = 1e6 / rate
                p99 = np.percentile(comp, 99)
                fifo = next(
                    (s["ok"] for s in res.summary["rt_setup"] if s["name"] == "sched_fifo"), False
                )
                fault = res.summary["fault"]
                print(
                    f"{rate:6.0f} Hz  compute {pct(comp)}  (p99 = {100 * p99 / period_us:4.1f} % "
                    f"of the period)\n"
                    f"           wake-up lateness {pct(late)}   collect {pct(coll)}\n"
                    f"           overruns {res.summary['overruns']}, end {res.summary['end']}"
                    f"{' ' + fault['reason'][:60] if fault else ''}, "
                    f"SCHED_FIFO {'on' if fifo else 'off'}"
                )
        comp = comp500
        print("\n## wake-up lateness: absolute deadlines vs naive time.sleep(period), 500 Hz")
        if rt is not None:
            steps = rtsetup.apply(dataclasses.replace(rt, gc_freeze=False))
            print("   (" + ", ".join(f"{s.name}: {'ok' if s.ok else 'no'}" for s in steps) + ")")
        cmp_ = sleep_comparison(500.0, args.seconds, work_us=float(np.percentile(comp, 50)))
        print(f"   this loop (absolute deadline)  lateness {pct(cmp_['abs_late_us'])}")
        print(f"   naive sleep(period)            oversleep {pct(cmp_['naive_oversleep_us'])}")
        d = cmp_["naive_drift_ms"]
        print(f"   naive drift from the schedule after {args.seconds:g} s: {d[-1]:.1f} ms "
              f"(p99 of per-cycle lateness vs schedule {np.percentile(d, 99):.1f} ms)")  # fmt: skip
        if rt is not None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        print("\n## lockstep 1m_diag (controller + simulator + CAN logger, one process)")
        rtf, bus_share, us_per_cycle, sends, session_rtf = lockstep_rtf(log_dir)
        print(f"   real-time factor {rtf:5.1f}×  ({us_per_cycle:.0f} µs per cycle; best of 3; "
              f"target ≥ 50×, issue 13; compiled modules: {len(native_modules())})")  # fmt: skip
        print(f"   whole session    {session_rtf:5.1f}×  (set-up, loop and the write-up of "
              "can.log, run.mcap, telemetry.npz)")  # fmt: skip
        print(f"   lockstep bus send: {100 * bus_share:4.1f} % of the wall time "
              f"({sends} sends, one shared frame each)")  # fmt: skip
        sync_to_command(args.seconds, rt, log_dir)
    print_native_bus_load()
    print_odrive_bus_load()
    print_cia402_bus_load()
    return 0


TARGET_1KHZ_WORST_PERCENT = 70.0  # issue 13: worst-case bus load at 1 kHz, heartbeats included


def print_native_bus_load() -> None:
    """Bus load of the native protocol (hw_config/ballbot.yaml) at 500 Hz and 1 kHz, with
    and without the yaw drive; the 1 kHz line against the 70 % target (docs/DESIGN.md §4.5)."""
    cfg = load_config()
    yaw = dataclasses.replace(
        cfg,
        can=dataclasses.replace(cfg.can, nodes={**cfg.can.nodes, "drive_z": 5}),
        drive=dataclasses.replace(cfg.drive, yaw=True),
    )
    for title, c in (("", cfg), (", with the yaw drive (drive.yaw)", yaw)):
        codec = Codec.from_config(c)
        print(f"\n## bus load, native protocol (hw_config/ballbot.dbc){title}")
        sched = codec.schedule
        bl = sched.bus_load(codec, 500.0, c.can.bitrate, len(c.can.nodes), c.can.heartbeat_period_s)
        for f in bl["frames"]:
            print(
                f"   {f['name']:<15} DLC {f['dlc']}  {f['bits']:3d} bits ({f['bits_worst']} stuffed)"
            )
        for rate in (500.0, 1000.0):
            bl = sched.bus_load(
                codec, rate, c.can.bitrate, len(c.can.nodes), c.can.heartbeat_period_s
            )
            line = (
                f"   at {rate:g} Hz, {bl['bitrate'] / 1e6:g} Mbit/s: {bl['bits_per_cycle']} bits "
                f"per cycle ({bl['bits_per_cycle_worst']} worst) + "
                f"{bl['heartbeats_per_s']:.0f} heartbeats/s → {bl['load_percent']:.1f} % "
                f"nominal, {bl['load_percent_worst']:.1f} % worst case"
            )
            if rate == 1000.0:
                ok = bl["load_percent_worst"] <= TARGET_1KHZ_WORST_PERCENT
                line += (
                    f"  (target ≤ {TARGET_1KHZ_WORST_PERCENT:g} %: {'met' if ok else 'NOT met'})"
                )
            print(line)


def print_cia402_bus_load() -> None:
    """Bus load of the CiA 402 profile (hw_config/cia402.yaml) at 500 Hz and 1 kHz."""
    from ballbot_rt.protocol.profiles import cia402

    cfg = load_config(REPO / "hw_config" / "cia402.yaml")
    codec = Codec.from_config(cfg)
    print("\n## bus load, CiA 402 profile (hw_config/cia402.yaml)")
    bl = cia402.bus_load(codec, cfg, 500.0)
    for f in bl["frames"]:
        print(f"   {f['name']:<30} {f['bits']:3d} bits ({f['bits_worst']} stuffed)")
    for rate in (500.0, 1000.0):
        bl = cia402.bus_load(codec, cfg, rate)
        print(
            f"   at {rate:g} Hz, {bl['bitrate'] / 1e6:g} Mbit/s: {bl['bits_per_cycle']} bits per "
            f"cycle ({bl['bits_per_cycle_worst']} worst) + {bl['heartbeats_per_s']:.0f} "
            f"heartbeats/s → {bl['load_percent']:.1f} % nominal, "
            f"{bl['load_percent_worst']:.1f} % worst case"
        )


def print_odrive_bus_load() -> None:
    """Bus load of the ODrive CANSimple profile (hw_config/odrive.yaml) at 500 Hz and 1 kHz."""
    from ballbot_rt.protocol.profiles import odrive

    cfg = load_config(REPO / "hw_config" / "odrive.yaml")
    codec = Codec.from_config(cfg)
    print("\n## bus load, ODrive CANSimple profile (hw_config/odrive.yaml)")
    bl = odrive.bus_load(codec, cfg, 500.0)
    for f in bl["frames"]:
        print(f"   {f['name']:<30} {f['bits']:3d} bits ({f['bits_worst']} stuffed)")
    for rate in (500.0, 1000.0):
        bl = odrive.bus_load(codec, cfg, rate)
        print(
            f"   at {rate:g} Hz, {bl['bitrate'] / 1e6:g} Mbit/s: {bl['bits_per_cycle']} bits per "
            f"cycle ({bl['bits_per_cycle_worst']} worst) + {bl['heartbeats_per_s']:.0f} "
            f"heartbeats/s → {bl['load_percent']:.1f} % nominal, "
            f"{bl['load_percent_worst']:.1f} % worst case"
        )


if __name__ == "__main__":
    sys.exit(main())
