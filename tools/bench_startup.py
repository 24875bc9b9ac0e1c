#!/usr/bin/env python3
"""Start-up time of the command lines, whole process, median of N runs (README "Start-up").

    .venv/bin/python tools/bench_startup.py [--runs 7] [--repo OTHER_CHECKOUT]

* ``ballbot-plan static --to 1,1 --out TMP`` — process start to exit (plans the 1 m move);
* ``ballbot-rt --help`` — process start to exit;
* ``ballbot-rt run --plan plans/1m_diag.npz --sim`` — process start to the loop's first
  cycle (the run is then stopped at once; real time, in-process simulator).

``--repo`` times another checkout's package (e.g. the code before a change) with this
interpreter: its directory goes first on ``sys.path``. The machine is shared: read the
median, compare before/after back to back; the children's CPU time (user + system; for
``run --sim`` the whole process to its exit) depends less on the load than wall time.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
_CPU: list[float] = []  # CPU time of each child, appended by the timers

# Every child starts with this: with --repo the other checkout's package wins over the
# editable install of this one (whose import hook would otherwise be found first).
_PRELUDE = """
import os, sys
_repo = os.environ.get("BENCH_REPO")
if _repo:
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f)]
    sys.path.insert(0, _repo)
"""
_MAIN = (
    _PRELUDE
    + """
from ballbot_rt.cli.{module} import main
sys.exit(main(sys.argv[1:]))
"""
)
# The child stamps the wall clock when the loop starts its first cycle and asks it to stop.
_FIRST_CYCLE = (
    _PRELUDE
    + """
import time
from ballbot_rt.runtime import loop
_run = loop.ControlLoop.run
def run(self):
    sys.stderr.write(f"FIRST_CYCLE {time.time():.6f}\\n"); sys.stderr.flush()
    self.request_stop("SIGINT")
    return _run(self)
loop.ControlLoop.run = run
from ballbot_rt.cli.rt import main
sys.exit(main(sys.argv[1:]))
"""
)


def _env(repo: Path) -> dict[str, str]:
    env = dict(os.environ)
    if repo != REPO:
        env["BENCH_REPO"] = str(repo)
    return env


def _cpu_s() -> float:
    """User + system CPU time [s] of the finished children so far."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _time_exit(module: str, argv: list[str], repo: Path) -> float:
    cpu0 = _cpu_s()
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", _MAIN.format(module=module), *argv],
        env=_env(repo),
        cwd=repo,
        check=True,
        capture_output=True,
    )
    _CPU.append(_cpu_s() - cpu0)
    return time.perf_counter() - t0


def _time_first_cycle(argv: list[str], repo: Path) -> float:
    cpu0 = _cpu_s()
    t0 = time.time()
    out = subprocess.run(
        [sys.executable, "-c", _FIRST_CYCLE, *argv],
        env=_env(repo),
        cwd=repo,
        capture_output=True,
        text=True,
        check=False,
    )
    _CPU.append(_cpu_s() - cpu0)  # the whole process (to its exit), an upper bound
    for line in out.stderr.splitlines():
        if line.startswith("FIRST_CYCLE "):
            return float(line.split()[1]) - t0
    raise RuntimeError(f"no first cycle: {out.stderr[-500:]}")


def main() -> int:
    """Print the median / min / max start-up time [s] of each command."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="runs per command (default 7)")
    ap.add_argument("--repo", type=Path, default=REPO, help="checkout whose package is timed")
    args = ap.parse_args()
    repo = args.repo.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        cases = {
            "ballbot-plan static --to 1,1": lambda: _time_exit(
                "plan", ["static", "--to", "1,1", "--out", f"{tmp}/p.npz"], repo
            ),
            "ballbot-rt --help": lambda: _time_exit("rt", ["--help"], repo),
            "ballbot-rt run --sim (to first cycle)": lambda: _time_first_cycle(
                [
                    "run",
                    "--plan",
                    "plans/1m_diag.npz",
                    "--sim",
                    "--no-rt",
                    "--quiet",
                    "--log-dir",
                    f"{tmp}/runs",
                ],
                repo,
            ),
        }
        print(f"package: {repo} · {args.runs} runs each · load {os.getloadavg()[0]:.2f}")
        for name, fn in cases.items():
            _CPU.clear()
            times = [fn() for _ in range(args.runs)]
            print(
                f"  {name:<40} median {statistics.median(times):.3f} s "
                f"(min {min(times):.3f}, max {max(times):.3f}); "
                f"CPU median {statistics.median(_CPU):.3f} s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
