#!/usr/bin/env python3
"""What writing run.mcap costs a lockstep run. Not a test.

    nice .venv/bin/python tools/bench_mcap.py [--repeat N] [--thread] [--writers]

Runs the lockstep 1m_diag in-process ``--repeat`` times with and without run.mcap
(interleaved in pairs, A B / B A, so a change of the machine's load hits both alike) and
prints the load average; the wall time of the whole session (loop + write-up: what a user
waits for), its CPU time and its writer process's — min and median of each; and the
overhead of run.mcap: of the mins, of the medians, and the median of the pairs' ratios
(each run against its neighbour, the figure least moved by other processes' load).
``--thread`` adds a third variant, interleaved: run.mcap by the in-process writer thread
instead of the writer process (docs/DESIGN.md §6.7). ``--writers`` also times the
candidate MCAP writers per message (foxglove-sdk
``Channel.log``, the ``mcap`` package's ``Writer.add_message``, this project's block
writer) on 150 000 messages of 120 bytes.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def one_run(mcap: bool, log_dir: Path, *, thread: bool = False) -> tuple[float, float, float]:
    """(wall, CPU, writer CPU) seconds of one lockstep 1m_diag session (run_session start to end).

    CPU: this process's (every thread); writer CPU: its reaped children's — run.mcap's
    writer process (docs/DESIGN.md §6.7), on the other core when one is free.
    """
    from ballbot_rt.app.robot import load_robot_config
    from ballbot_rt.app.session import SessionOptions, run_session
    from ballbot_rt.planner.planfile import load_plan
    from ballbot_rt.runtime.loop import RunSpec
    from ballbot_rt.runtime.recorder import McapRecorder

    McapRecorder.USE_PROCESS = not thread  # --thread: the in-process writer thread

    cfg = load_robot_config(None)
    plan = load_plan(REPO / "plans/1m_diag.npz", rate_hz=cfg.control.rate_hz, limits=cfg.limits)
    opts = SessionOptions(
        cfg=cfg,
        spec=RunSpec(plan=plan, lockstep=True),
        sim=True,
        log_dir=log_dir,
        install_signal_handlers=False,
        mcap=mcap,
    )

    def cpu_s() -> tuple[float, float]:  # this process, its reaped children
        r = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
        return r[0].ru_utime + r[0].ru_stime, r[1].ru_utime + r[1].ru_stime

    c0 = cpu_s()
    t0 = time.perf_counter()
    res = run_session(opts)
    wall = time.perf_counter() - t0
    c1 = cpu_s()
    assert res.exit_code == 0
    return wall, c1[0] - c0[0], c1[1] - c0[1]


def writers(n: int = 150_000) -> None:
    """Per-message cost of the candidate writers."""
    import io

    import foxglove
    import numpy as np
    from foxglove import Channel, Context, Schema
    from mcap.writer import Writer

    from ballbot_rt.runtime.mcapfile import Block, McapBlockWriter

    payload = bytes(120)
    with tempfile.TemporaryDirectory() as d:
        ctx = Context()
        w = foxglove.open_mcap(Path(d) / "sdk.mcap", context=ctx)
        schema = Schema(name="x", encoding="protobuf", data=b"")
        chs = [
            Channel(f"/t{i}", schema=schema, message_encoding="protobuf", context=ctx)
            for i in range(10)
        ]
        t0 = time.perf_counter()
        for i in range(n):
            chs[i % 10].log(payload, log_time=i * 1000)
        w.close()
        print(
            f"foxglove-sdk Channel.log      {(time.perf_counter() - t0) / n * 1e6:6.2f} µs/message"
        )
    buf = io.BytesIO()
    mw = Writer(buf)
    mw.start()
    sid = mw.register_schema("x", "protobuf", b"")
    ids = [mw.register_channel(f"/t{i}", "protobuf", sid) for i in range(10)]
    t0 = time.perf_counter()
    for i in range(n):
        mw.add_message(ids[i % 10], i * 1000, payload, i * 1000)
    mw.finish()
    print(f"mcap Writer.add_message       {(time.perf_counter() - t0) / n * 1e6:6.2f} µs/message")
    buf = io.BytesIO()
    bw = McapBlockWriter(buf, library="bench")
    cids = [
        bw.add_channel(f"/t{i}", "protobuf", bw.add_schema("x", "protobuf", b""), {})
        for i in range(10)
    ]
    t0 = time.perf_counter()
    per_chunk = 5000  # 500 cycles × 10 channels, as the recorder writes them
    for start in range(0, n, per_chunk):
        blocks = []
        for c in cids:
            m = per_chunk // len(cids)
            t = np.arange(start, start + m, dtype=np.int64) * 1000
            blocks.append(
                Block(c, np.zeros((m, 120), np.uint8), t, np.zeros(m, np.uint32), t // 1000)
            )
        bw.write_chunk(blocks)
    bw.finish()
    print(f"ballbot_rt McapBlockWriter    {(time.perf_counter() - t0) / n * 1e6:6.2f} µs/message")


def main() -> int:
    """Print the wall times with and without run.mcap and the overhead."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--writers", action="store_true", help="also time the candidate writers")
    ap.add_argument(
        "--thread",
        action="store_true",
        help="also run the in-process writer thread (not the writer process), interleaved",
    )
    args = ap.parse_args()
    if args.writers:
        writers()
    variants = ["off", "on"] + (["thread"] if args.thread else [])
    runs: dict[str, list[tuple[float, float, float]]] = {v: [] for v in variants}
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        for v in variants:
            one_run(v != "off", Path(d) / f"warm-up-{v}", thread=v == "thread")
        for i in range(args.repeat):
            for v in variants if i % 2 == 0 else variants[::-1]:
                runs[v].append(one_run(v != "off", Path(d) / f"{i}-{v}", thread=v == "thread"))
    times = {False: runs["off"], True: runs["on"]}
    load1 = os.getloadavg()
    print(
        f"load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
        f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; {os.cpu_count()} CPUs"
    )
    for mcap in (False, True):
        wall, cpu, child = ([x[k] for x in times[mcap]] for k in range(3))
        print(
            f"lockstep 1m_diag {'with   ' if mcap else 'without'} run.mcap: wall min "
            f"{min(wall):.3f} s, median {statistics.median(wall):.3f} s; CPU min "
            f"{min(cpu):.3f} s, median {statistics.median(cpu):.3f} s; writer process CPU "
            f"median {statistics.median(child):.3f} s  ({args.repeat} runs)"
        )
    if args.thread:
        wall, cpu = ([x[k] for x in runs["thread"]] for k in range(2))
        print(
            f"lockstep 1m_diag with run.mcap, writer thread: wall min {min(wall):.3f} s, "
            f"median {statistics.median(wall):.3f} s; CPU min {min(cpu):.3f} s, median "
            f"{statistics.median(cpu):.3f} s"
        )
    for v in variants[1:]:
        for k, what in ((0, "wall"), (1, "CPU of the run's process")):
            on = [x[k] for x in runs[v]]
            off = [x[k] for x in runs["off"]]
            # each run with run.mcap against its neighbour without (same pair: same load)
            paired = statistics.median(a / b for a, b in zip(on, off, strict=True))
            print(
                f"overhead{' (writer thread)' if v == 'thread' else ''} ({what}): "
                f"{100 * (min(on) / min(off) - 1):+.1f} % (min), "
                f"{100 * (statistics.median(on) / statistics.median(off) - 1):+.1f} % (median), "
                f"{100 * (paired - 1):+.1f} % (median of the pairs)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
