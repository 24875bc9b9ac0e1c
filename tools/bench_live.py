#!/usr/bin/env python3
"""Does a stalled live-view client change the loop's timing? Not a test.

    .venv/bin/python tools/bench_live.py [--duration S] [--repeat N]

Runs ``ballbot-rt balance --sim`` (real time, in-process) for ``--duration`` seconds,
``--repeat`` times each way, alternating: without ``--live``; with ``--live`` and no client;
with ``--live`` and a *stalled* client (connects with a 2 kB receive buffer, subscribes to
every channel, never reads again). Prints the loop's wake-up lateness and compute time
(p50 / p99 / max, µs), overruns and the live view's dropped count, per run and as medians.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SUB = "foxglove.websocket.v1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stall(port: int, stop: threading.Event) -> None:
    """Connect, subscribe to everything, never read again (until ``stop``)."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + 30
    while True:
        try:
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
            sock.connect(("127.0.0.1", port))
            break
        except OSError:
            sock.close()
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
    with connect(f"ws://127.0.0.1:{port}", sock=sock, subprotocols=[SUB]) as ws:
        ids: list[int] = []
        while not ids:
            m = json.loads(ws.recv(timeout=30))
            if m["op"] == "advertise":
                ids = [c["id"] for c in m["channels"]]
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": i, "channelId": c} for i, c in enumerate(ids)],
                }
            )
        )
        stop.wait()


def one(mode: str, duration: float, log_dir: Path) -> dict[str, float]:
    """One real-time balance run; its timing from summary.json."""
    cmd = [sys.executable, "-m", "ballbot_rt.cli.rt", "balance", "--sim", "--quiet"]
    cmd += ["--duration", str(duration), "--log-dir", str(log_dir)]
    port = _free_port()
    if mode != "off":
        cmd += ["--live", str(port)]
    stop = threading.Event()
    th = None
    if mode == "stalled":
        th = threading.Thread(target=_stall, args=(port, stop), daemon=True)
        th.start()
    subprocess.run(cmd, cwd=REPO, check=False, stderr=subprocess.DEVNULL)
    stop.set()
    if th is not None:
        th.join(timeout=5)
    summary = json.loads(sorted(log_dir.glob("*/summary.json"))[-1].read_text())
    t = summary["timing_us"]
    live = summary.get("live") or {}
    return {
        "late_p50": t["wake_lateness"]["p50"],
        "late_p99": t["wake_lateness"]["p99"],
        "late_max": t["wake_lateness"]["max"],
        "compute_p99": t["compute"]["p99"],
        "overruns": summary["overruns"],
        "dropped": live.get("dropped", 0),
        "fault": bool(summary["fault"]),
    }


def main() -> int:
    """Print the timing of each run and the medians per mode."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    modes = ("off", "live", "stalled")
    rows: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.repeat):
            for mode in modes if i % 2 == 0 else modes[::-1]:
                r = one(mode, args.duration, Path(d) / f"{i}-{mode}")
                rows[mode].append(r)
                print(f"{mode:8s} " + " ".join(f"{k} {v:g}" for k, v in r.items()), flush=True)
    print("median over runs (µs):")
    for mode in modes:
        med = {k: statistics.median(r[k] for r in rows[mode]) for k in rows[mode][0]}
        print(
            f"  {mode:8s} lateness p50 {med['late_p50']:7.1f} p99 {med['late_p99']:7.1f} "
            f"max {med['late_max']:7.1f} · compute p99 {med['compute_p99']:6.1f} · "
            f"overruns {med['overruns']:g} · dropped {med['dropped']:g}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
