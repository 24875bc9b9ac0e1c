#!/usr/bin/env python3
"""Soak test of the README's main job (issue 14). Not a test: prints numbers.

    .venv/bin/python tools/soak_sim.py [--runs 20] [--log-dir /tmp/soak] [-- EXTRA RUN ARGS]

Runs ``ballbot-rt run --plan plans/1m_diag.npz --sim --log-dir DIR`` (real time,
in-process simulator) N times in a row, one process each, and prints per run: end state,
final and max tracking error, host stalls (count, longest, when), overruns, and how much
of the sim-inprocess profile's widened budgets the run used (longest run of cycles with
a cyclic frame missing after arming, longest run of overrunning cycles). Exit 1 if any
run did not complete.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from ballbot_rt.runtime.states import State  # noqa: E402
from ballbot_rt.runtime.telemetry import load_telemetry  # noqa: E402


def longest_run(mask: np.ndarray) -> int:
    """Longest run of True in a 1-D boolean array."""
    best = cur = 0
    for v in mask.tolist():
        cur = cur + 1 if v else 0
        best = max(best, cur)
    return best


def one_run(i: int, log_dir: Path, extra: list[str]) -> dict:
    before = set(log_dir.iterdir()) if log_dir.exists() else set()
    cmd = [str(REPO / ".venv/bin/ballbot-rt"), "run", "--plan", "plans/1m_diag.npz", "--sim"]
    cmd += ["--log-dir", str(log_dir), *extra]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    created = set(log_dir.iterdir()) - before
    if len(created) != 1:  # it failed before writing a run dir (or something else wrote)
        tail = proc.stderr.strip().splitlines()[-1:] or ["?"]
        raise SystemExit(f"run {i}: exit {proc.returncode}, no run dir: {tail[0]}")
    (new,) = created
    s = json.loads((new / "summary.json").read_text())
    a, _ = load_telemetry(new / "telemetry.npz")
    armed = np.flatnonzero(a["state"] >= State.ARMED)
    after = slice(int(armed[0]) if armed.size else len(a["t"]), None)
    missing = a["valid_mask"][after] != 0b1111
    hs = s.get("host_stalls") or {}
    return {
        "run": i,
        "exit": proc.returncode,
        "end": s["end"],
        "fault": (s["fault"] or {}).get("reason"),
        "final_mm": 1e3 * s["final_position_error_m"] if s["final_position_error_m"] else None,
        "max_track_mm": 1e3 * (s["max_tracking_error_m"] or float("nan")),
        "stalls": hs.get("count", 0),
        "longest_stall_ms": hs.get("longest_ms", 0.0),
        "longest_stall_at_s": hs.get("longest_at_s"),
        "overruns": s["overruns"],
        "max_late_ms": float(a["lateness_ns"].max()) / 1e6,
        "missing_run_cycles": longest_run(missing),
        "overrun_run_cycles": longest_run(a["skipped_periods"] > 0),
        "run_dir": str(new),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--log-dir", type=Path, default=Path("/tmp/ballbot-soak"))
    ap.add_argument("extra", nargs="*", help="more arguments for ballbot-rt run (after --)")
    args = ap.parse_args()
    args.log_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    print("run exit end        final  maxtrk stalls longest(at)      overruns late  miss ovr")
    for i in range(1, args.runs + 1):
        r = one_run(i, args.log_dir, args.extra)
        rows.append(r)
        at = f"{r['longest_stall_at_s']:.1f}s" if r["longest_stall_at_s"] is not None else "-"
        final = f"{r['final_mm']:5.1f}" if r["final_mm"] is not None else "    -"
        print(
            f"{i:3d} {r['exit']:4d} {r['end']:<10} {final}mm {r['max_track_mm']:5.1f}mm "
            f"{r['stalls']:6d} {r['longest_stall_ms']:7.1f}ms ({at:>6}) {r['overruns']:8d} "
            f"{r['max_late_ms']:5.1f} {r['missing_run_cycles']:4d} {r['overrun_run_cycles']:3d}"
            + (f"  FAULT {r['fault']}" if r["fault"] else ""),
            flush=True,
        )
    done = sum(r["end"] == "completed" for r in rows)
    longest = max(rows, key=lambda r: r["longest_stall_ms"])
    print(
        f"completed {done}/{len(rows)}; longest host stall {longest['longest_stall_ms']:.1f} ms "
        f"(run {longest['run']}); stalls in all {sum(r['stalls'] for r in rows)}; "
        f"worst final error {max(r['final_mm'] or 0 for r in rows):.1f} mm, max tracking "
        f"{max(r['max_track_mm'] for r in rows):.1f} mm; longest missing-frame run "
        f"{max(r['missing_run_cycles'] for r in rows)} cycles, longest overrun run "
        f"{max(r['overrun_run_cycles'] for r in rows)} cycles"
    )
    (args.log_dir / "soak.json").write_text(json.dumps(rows, indent=1))
    return 0 if done == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
